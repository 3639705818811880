"""Training configuration: nested dataclasses and named presets, in the style of
:mod:`mambavo.config` (``section__field=value`` overrides, ``to_dict``/``from_dict``).

    from mambavo.train.config import TrainConfig

    cfg = TrainConfig.from_preset("default")
    cfg = TrainConfig.from_preset("tiny", steps=8, optim__lr=1e-3)
    cfg = TrainConfig.from_preset("default", tap={"grad_weight": False})   # an ablation
    cfg2 = cfg.replace(device="cpu")

Presets: ``default`` (the default network preset, small synthetic images, a CPU-sized run),
``tiny`` (a CI-sized network and data: seconds per run), ``paper`` (the paper's network
sizes and window, for a GPU).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

from ..config import merge_overrides

__all__ = ["TrainConfig", "DataConfig", "ModelConfig", "LossConfig", "TAPConfig",
           "OptimConfig", "PRESETS", "preset_names"]


def _check(cond: bool, name: str, expected: str, value: Any) -> None:
    if not cond:
        raise ValueError(f"train config {name}: expected {expected}, got {value!r}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass
class DataConfig:
    """Where training windows come from.

    ``source``: ``synthetic`` (:mod:`mambavo.data.synthetic`: exact depth, poses and
    correspondences) or ``tartanair`` (the ``tartanair_root`` folders of TartanAir
    trajectories: ``image_left``, ``pose_left.txt`` and ``depth_left`` — depth is required;
    correspondences from depth and poses; validation stays on the synthetic sequences).
    ``train_sequences``/``val_sequences`` synthetic sequences of ``frames`` frames
    (seeds ``seed``… and ``seed + 1000``…); windows of ``window`` frames with a random
    frame stride in ``[1, max_stride]``; images ``width``×``height``. ``depth_noise``:
    std of the log-normal error put on the host frame's depth (the paper's depth prior is
    a network, Metric3D, not exact).
    """

    source: str = "synthetic"
    tartanair_root: Optional[str] = None
    window: int = 5
    max_stride: int = 2
    width: int = 160
    height: int = 120
    frames: int = 60
    train_sequences: int = 8
    val_sequences: int = 2
    val_frames: int = 33
    motion: str = "slow"
    scene: str = "room"
    noise: float = 1.0
    depth_noise: float = 0.05
    cache_frames: int = 512

    def validate(self) -> None:
        _check(self.source in ("synthetic", "tartanair"), "data.source",
               "'synthetic' or 'tartanair'", self.source)
        _check(self.source != "tartanair" or bool(self.tartanair_root), "data.tartanair_root",
               "a folder when source is 'tartanair'", self.tartanair_root)
        for n in ("window", "max_stride", "width", "height", "frames", "train_sequences",
                  "val_frames", "cache_frames"):
            v = getattr(self, n)
            _check(_is_int(v) and v >= 1, f"data.{n}", "an integer >= 1", v)
        _check(_is_int(self.val_sequences) and self.val_sequences >= 0, "data.val_sequences",
               "an integer >= 0", self.val_sequences)
        _check(self.window >= 2, "data.window", "at least 2 frames", self.window)
        _check(self.width % 8 == 0 and self.height % 8 == 0, "data.width/height",
               "multiples of 8", (self.width, self.height))
        _check(self.frames >= (self.window - 1) * self.max_stride + 1, "data.frames",
               "enough frames for one window at max_stride", self.frames)
        _check(self.val_frames >= self.window, "data.val_frames", ">= window", self.val_frames)
        for n in ("noise", "depth_noise"):
            v = getattr(self, n)
            _check(_is_num(v) and v >= 0, f"data.{n}", "a number >= 0", v)


@dataclass
class ModelConfig:
    """The networks (a :mod:`mambavo.nets.config` preset, ``k`` points per window) and the
    differentiable BA (``ba_iterations`` Rust LM iterations before the differentiable
    Gauss–Newton step, ``ba_damping``). ``obs_noise_px``: the largest σ (px) of the
    training-only noise on the observations fed to the GMM
    (:class:`~mambavo.train.model.WindowModel`)."""

    net: str = "default"
    k: int = 48
    ba_iterations: int = 4
    ba_damping: float = 1e-4
    pnp_threshold_px: float = 2.0
    obs_noise_px: float = 0.0
    # overrides of the net preset's sections (tiny networks for tests), e.g.
    # {"matcher": {"dims": [16, 24, 32]}, "gmm": {"dim": 32}}
    net_overrides: Dict[str, Dict[str, Any]] = field(default_factory=dict)

    def validate(self) -> None:
        from mambavo.nets.config import PRESETS as NET_PRESETS

        _check(self.net in NET_PRESETS, "model.net", f"one of {tuple(NET_PRESETS)}", self.net)
        _check(_is_int(self.k) and self.k >= 4, "model.k", "an integer >= 4", self.k)
        _check(_is_int(self.ba_iterations) and self.ba_iterations >= 0, "model.ba_iterations",
               "an integer >= 0", self.ba_iterations)
        _check(_is_num(self.ba_damping) and self.ba_damping >= 0, "model.ba_damping",
               "a number >= 0", self.ba_damping)
        _check(_is_num(self.obs_noise_px) and self.obs_noise_px >= 0, "model.obs_noise_px",
               "a number >= 0", self.obs_noise_px)
        _check(_is_num(self.pnp_threshold_px) and self.pnp_threshold_px > 0,
               "model.pnp_threshold_px", "a number > 0", self.pnp_threshold_px)
        _check(isinstance(self.net_overrides, Mapping), "model.net_overrides", "a mapping",
               self.net_overrides)


@dataclass
class LossConfig:
    """Loss options. ``pose_pairs``: ``'unordered'`` (τ1 < τ2) or ``'ordered'`` (τ1 ≠ τ2)
    pairs of eq. 10; ``reduction``: ``'sum'`` (the paper's Σ) or ``'mean'``;
    ``normalize_weights``: divide w by its mean over the window in eq. 11 (otherwise the
    match loss alone drives every w to 0); ``max_match_error``: edges whose refined match
    is further than this (px) from the truth are left out of eq. 11 (None: keep all);
    ``matcher_weight``: weight of the LoFTR-family matcher loss added during joint
    training (0: none; pre-training always uses it); ``epe_weight``: weight of an
    unweighted end-point loss of p + Δp (mean ‖p̃ − p‖ over the edges, same
    ``max_match_error``) added during joint training (0: none, the paper's losses only);
    ``weight_anchor``: weight of (mean(w) − 0.5)² (the normalised eq. 11 leaves the scale of
    w free, and the BA's damping lets small w switch the BA off; 0: none)."""

    pose_pairs: str = "unordered"
    reduction: str = "mean"
    normalize_weights: bool = True
    max_match_error: Optional[float] = 32.0
    matcher_weight: float = 0.0
    epe_weight: float = 0.0
    weight_anchor: float = 0.0

    def validate(self) -> None:
        _check(self.pose_pairs in ("unordered", "ordered"), "loss.pose_pairs",
               "'unordered' or 'ordered'", self.pose_pairs)
        _check(self.reduction in ("sum", "mean"), "loss.reduction", "'sum' or 'mean'",
               self.reduction)
        _check(isinstance(self.normalize_weights, bool), "loss.normalize_weights", "a bool",
               self.normalize_weights)
        _check(self.max_match_error is None or (_is_num(self.max_match_error)
                                                and self.max_match_error > 0),
               "loss.max_match_error", "None or a number > 0", self.max_match_error)
        _check(_is_num(self.matcher_weight) and self.matcher_weight >= 0,
               "loss.matcher_weight", "a number >= 0", self.matcher_weight)
        _check(_is_num(self.epe_weight) and self.epe_weight >= 0,
               "loss.epe_weight", "a number >= 0", self.epe_weight)
        _check(_is_num(self.weight_anchor) and self.weight_anchor >= 0,
               "loss.weight_anchor", "a number >= 0", self.weight_anchor)


@dataclass
class TAPConfig:
    """The Trending-Aware Penalty (§3.3). ``grad_weight``: eq. 12 (recomputed every
    ``grad_every`` iterations); ``history_balance``: eq. 13 over the last ``history``
    iterations. Both off: L = L_pose + L̂_match."""

    grad_weight: bool = True
    history_balance: bool = True
    grad_every: int = 50
    history: int = 4
    eps: float = 1e-12

    def validate(self) -> None:
        for n in ("grad_weight", "history_balance"):
            _check(isinstance(getattr(self, n), bool), f"tap.{n}", "a bool", getattr(self, n))
        for n in ("grad_every", "history"):
            v = getattr(self, n)
            _check(_is_int(v) and v >= 1, f"tap.{n}", "an integer >= 1", v)
        _check(_is_num(self.eps) and self.eps > 0, "tap.eps", "a number > 0", self.eps)


@dataclass
class OptimConfig:
    """AdamW with linear warm-up and cosine decay to ``min_lr_ratio`` × ``lr``; gradient
    clipping at ``clip`` (global norm; 0: off). ``matcher_lr_scale``: multiplier of the
    learning rate of GIM's matcher (``gim.matcher.*``) in the joint phase (e.g. 0.1 keeps
    a pre-trained matcher from drifting; 0 freezes it)."""

    lr: float = 3e-4
    weight_decay: float = 1e-4
    betas: Tuple[float, float] = (0.9, 0.999)
    warmup: int = 50
    min_lr_ratio: float = 0.05
    clip: float = 1.0
    matcher_lr_scale: float = 1.0

    def validate(self) -> None:
        _check(_is_num(self.lr) and self.lr > 0, "optim.lr", "a number > 0", self.lr)
        _check(_is_num(self.weight_decay) and self.weight_decay >= 0, "optim.weight_decay",
               "a number >= 0", self.weight_decay)
        _check(len(tuple(self.betas)) == 2 and all(0 <= b < 1 for b in self.betas),
               "optim.betas", "two numbers in [0, 1)", self.betas)
        _check(_is_int(self.warmup) and self.warmup >= 0, "optim.warmup", "an integer >= 0",
               self.warmup)
        _check(_is_num(self.min_lr_ratio) and 0 <= self.min_lr_ratio <= 1,
               "optim.min_lr_ratio", "a number in [0, 1]", self.min_lr_ratio)
        _check(_is_num(self.clip) and self.clip >= 0, "optim.clip", "a number >= 0", self.clip)
        _check(_is_num(self.matcher_lr_scale) and self.matcher_lr_scale >= 0,
               "optim.matcher_lr_scale", "a number >= 0", self.matcher_lr_scale)


_SECTIONS = {"data": DataConfig, "model": ModelConfig, "loss": LossConfig, "tap": TAPConfig,
             "optim": OptimConfig}


def _coerce(section: str, changes: Dict[str, Any]) -> Dict[str, Any]:
    """JSON and the command line give lists where the optimiser wants a tuple."""
    if section == "optim" and "betas" in changes:
        return dict(changes, betas=tuple(changes["betas"]))
    return changes


@dataclass
class TrainConfig:
    """The whole training configuration. Build it with :meth:`from_preset`.

    ``steps``: optimiser steps in all; the first ``pretrain_steps`` of them pre-train
    GIM's matcher alone on image pairs (LoFTR coarse + fine losses), the rest train GIM
    and GMM jointly through the BA with eq. 10–14. ``val_every``/``ckpt_every``/
    ``log_every``: in steps (0: never; validation and a checkpoint also run at the end).
    ``device``: ``'auto'`` (CUDA when available), ``'cpu'``, ``'cuda'``, ``'cuda:1'``…;
    ``amp``: bfloat16 autocast of the networks on the training device (CPU or CUDA; the
    coordinate stages, PnP, losses and BA stay float32/float64, see
    :mod:`mambavo.train.model`); off by default, on in the ``paper`` preset (a GPU run);
    ``threads``: torch CPU threads (0: leave torch's default).
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    tap: TAPConfig = field(default_factory=TAPConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    steps: int = 800
    pretrain_steps: int = 200
    val_every: int = 100
    ckpt_every: int = 50
    log_every: int = 1
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    threads: int = 0
    preset: str = "default"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name, cls in _SECTIONS.items():
            section = getattr(self, name)
            _check(isinstance(section, cls), name, cls.__name__, section)
            section.validate()
        for n in ("steps", "pretrain_steps", "val_every", "ckpt_every", "log_every", "seed",
                  "threads"):
            v = getattr(self, n)
            _check(_is_int(v) and v >= 0, n, "an integer >= 0", v)
        _check(isinstance(self.device, str) and (self.device in ("auto", "cpu")
                                                 or self.device.startswith("cuda")),
               "device", "'auto', 'cpu' or 'cuda[:N]'", self.device)
        _check(isinstance(self.amp, bool), "amp", "a bool", self.amp)

    @property
    def joint_steps(self) -> int:
        return max(self.steps - self.pretrain_steps, 0)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str = "default", **overrides: Any) -> "TrainConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown training preset {name!r}; expected one of "
                             f"{tuple(PRESETS)}")
        cfg = PRESETS[name]()
        cfg.preset = name
        return cfg.replace(**overrides) if overrides else cfg

    def replace(self, **overrides: Any) -> "TrainConfig":
        """A copy with ``overrides``: a top-level field, a section (instance or mapping of
        its fields) or ``section__field=value``."""
        return TrainConfig(**merge_overrides(self, overrides, _SECTIONS, "train config",
                                             coerce=_coerce))

    def to_dict(self) -> Dict[str, Any]:
        """Plain nested mapping of str/int/float/bool/None/list/dict (JSON and
        ``torch.load(weights_only=True)`` safe)."""
        def plain(v):
            if isinstance(v, dict):
                return {str(k): plain(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [plain(x) for x in v]
            return v
        return plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        d = dict(d)
        preset = d.pop("preset", "default")
        cfg = cls.from_preset(preset if preset in PRESETS else "default")
        out = cfg.replace(**d)
        out.preset = preset
        return out

    def net_config(self):
        """The :class:`~mambavo.nets.config.NetConfig` of ``model``."""
        from mambavo.nets import config as nc

        base = nc.get_config(self.model.net)
        parts: Dict[str, Any] = {"k": self.model.k}
        classes = {"context": nc.ContextConfig, "matcher": nc.MatcherConfig,
                   "gmm": nc.GMMConfig}
        for sec, changes in self.model.net_overrides.items():
            if sec not in classes:
                raise ValueError(f"model.net_overrides: unknown section {sec!r}; expected "
                                 f"one of {tuple(classes)}")
            ch = {k: (tuple(v) if isinstance(v, list) else v) for k, v in changes.items()}
            parts[sec] = dataclasses.replace(getattr(base, sec), **ch)
        gmm = parts.get("gmm", base.gmm)
        if gmm.window < self.data.window - 1:
            parts["gmm"] = dataclasses.replace(gmm, window=self.data.window - 1)
        return dataclasses.replace(base, **parts)


def _default() -> TrainConfig:
    return TrainConfig()


def _tiny() -> TrainConfig:
    """CI-sized: a tiny network, 64×48 images, 3-frame windows, a few steps."""
    return TrainConfig(
        data=DataConfig(window=3, max_stride=1, width=64, height=48, frames=12,
                        train_sequences=1, val_sequences=1, val_frames=5, noise=0.0,
                        depth_noise=0.0, cache_frames=64),
        model=ModelConfig(k=16, ba_iterations=2, net_overrides={
            "context": {"dim": 16, "depth": 1, "heads": 2, "patch": 16},
            "matcher": {"dims": [16, 16, 16], "heads": 2, "layers": 1, "regress_dim": 4},
            "gmm": {"dim": 16, "heads": 2, "blocks": 1, "d_state": 4, "window": 2}}),
        optim=OptimConfig(lr=2e-3, warmup=0, min_lr_ratio=1.0, clip=1.0),
        tap=TAPConfig(grad_every=50),
        steps=12, pretrain_steps=0, val_every=0, ckpt_every=0, amp=False, device="cpu",
    )


def _paper() -> TrainConfig:
    """The paper's network sizes (net preset ``paper``), W = 10 frames, 640×480."""
    return TrainConfig(
        data=DataConfig(window=10, max_stride=3, width=640, height=480, frames=200,
                        train_sequences=64, val_sequences=4, val_frames=100),
        model=ModelConfig(net="paper", k=96, ba_iterations=4),
        optim=OptimConfig(lr=1e-4, warmup=500),
        steps=100000, pretrain_steps=20000, val_every=2000, ckpt_every=1000, amp=True,
    )


#: Named presets: functions returning a fresh :class:`TrainConfig`.
PRESETS = {"default": _default, "tiny": _tiny, "paper": _paper}


def preset_names() -> Tuple[str, ...]:
    return tuple(PRESETS)
