"""The training loop: GIM pre-training on pairs, then joint GIM + GMM training through the
differentiable BA with the losses of eq. 10–11 balanced by TAP (eq. 12–14).

    from mambavo.train import TrainConfig, Trainer

    cfg = TrainConfig.from_preset("tiny", steps=20)
    Trainer(cfg, "out/tiny").train()

Per step: one window (per process) from :class:`~mambavo.train.data.WindowSampler`, AdamW
with a per-phase linear warm-up + cosine schedule, gradient clipping, bfloat16 autocast of
the networks on the training device (CPU or CUDA) when ``cfg.amp``. Rank 0 writes ``log.csv`` (every loss term, g and
Λ, the learning rate, the gradient norm, validation ATE), ``last.pt`` (everything needed to
resume: plain state dicts, the config as a dict, the step; ``torch.load(path,
weights_only=True)`` reads it) and ``model.pt`` (the network weights and config only).

Multi-process: launched by ``torchrun`` (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` in the
environment) the trainer joins the process group (gloo on CPU, NCCL on CUDA) and wraps the
model in DistributedDataParallel; every rank draws its own windows.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
import torch
import torch.distributed as dist

from .config import TrainConfig
from .data import WindowSampler, make_validation_sequences
from .model import WindowModel
from .tap import TrendingAwarePenalty

__all__ = ["Trainer", "LOG_COLUMNS", "load_model", "init_weights", "validate", "resolve_device",
           "lr_factor", "chain_windows", "spawn_local", "default_weights_path"]

PathLike = Union[str, "os.PathLike[str]"]

LOG_COLUMNS = ("step", "phase", "lr", "loss", "loss_pose", "loss_match_hat", "loss_match",
               "grad_weight", "lambda_match", "lambda_pose", "lambda", "loss_matcher", "loss_epe",
               "pose_init", "epe_init", "epe", "pnp_ok", "num_matches", "grad_norm",
               "seconds", "val_ate", "val_ate_init")

CHECKPOINT_FORMAT = 1


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``'auto'`` → ``cuda:<local_rank>`` when CUDA is available, else CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Learning-rate multiplier at ``step``: each phase (pre-training, joint) has its own
    linear warm-up over ``optim.warmup`` steps and cosine decay to ``optim.min_lr_ratio``."""
    if step < cfg.pretrain_steps:
        s, n = step, cfg.pretrain_steps
    else:
        s, n = step - cfg.pretrain_steps, max(cfg.joint_steps, 1)
    o = cfg.optim
    warm = min(o.warmup, max(n - 1, 0))
    if warm > 0 and s < warm:
        return (s + 1) / warm
    frac = (s - warm) / max(n - warm, 1)
    frac = min(max(frac, 0.0), 1.0)
    return o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac))


def _dist_info():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    return world, rank, local


def _all_reduce_mean(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t / dist.get_world_size()


@torch.no_grad()
def chain_windows(model: WindowModel, seq, window: int, depth_noise: float = 0.0,
                  seed: int = 0, device=None) -> np.ndarray:
    """Odometry by consecutive windows sharing their end frames ([0…W−1], [W−1…2W−2], …):
    each window's relative poses are composed onto its host's estimate. Returns (N', 4, 4)
    ``T_wc`` of the frames covered (N' = 1 + (W−1)·⌊(N−1)/(W−1)⌋) for the BA output and,
    as a second array, for the PnP initialisation alone."""
    from mambavo.data.synthetic import SyntheticSequence
    from mambavo.geometry import se3_matrix
    from mambavo.train.data import Window, image_tensor

    device = device or next(model.parameters()).device
    n = len(seq)
    step = window - 1
    n_win = (n - 1) // step
    if n_win < 1:
        raise ValueError(f"sequence of {n} frames is shorter than one window of {window}")
    rng = np.random.default_rng([seed, 4242])
    cam = seq.camera
    K = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    est = [np.eye(4)]
    est0 = [np.eye(4)]
    for wi in range(n_win):
        idx = [wi * step + k for k in range(window)]
        frames = [seq.render(i) if isinstance(seq, SyntheticSequence) else
                  (seq[i].image, seq[i].depth) for i in idx]
        depth = np.array(frames[0][1], dtype=np.float32)
        depth[~np.isfinite(depth) | (depth > 1e6)] = 0.0
        if depth_noise > 0:
            depth = depth * np.exp(rng.normal(0, depth_noise, depth.shape)).astype(np.float32)
        h, w = depth.shape
        win = Window(torch.stack([image_tensor(f[0]) for f in frames]),
                     torch.zeros(window, 7, dtype=torch.float64), torch.from_numpy(depth), K,
                     torch.zeros(window - 1, h, w, 2), torch.zeros(window - 1, h, w,
                                                                   dtype=torch.bool),
                     tuple(idx), -1).to(device)
        out = model.run(win, seed=seed + wi)
        rel = se3_matrix(out.poses_wc).cpu().numpy()
        rel0 = se3_matrix(out.poses_wc_init).cpu().numpy()
        base, base0 = est[-1], est0[-1]
        est.extend(base @ rel[k] for k in range(1, window))
        est0.extend(base0 @ rel0[k] for k in range(1, window))
    return np.stack(est), np.stack(est0)


def validate(model: WindowModel, sequences: Sequence, window: int, depth_noise: float = 0.0,
             seed: int = 0) -> Dict[str, object]:
    """Sim(3)-aligned ATE RMSE (m) of :func:`chain_windows` on each sequence:
    ``{'ate': mean, 'ate_init': mean of the PnP-only poses, 'per_sequence': [...]}``."""
    from mambavo.eval import ate
    from mambavo.eval.trajectory import Trajectory

    was = model.training
    model.eval()
    per, per0 = [], []
    try:
        for v, seq in enumerate(sequences):
            est, est0 = chain_windows(model, seq, window, depth_noise, seed + v)
            gt = seq.ground_truth
            m = len(est)
            ts = gt.timestamps[:m] if gt.timestamps is not None else None
            gt_t = Trajectory(gt.matrices[:m], ts)
            per.append(_sim3_ate(ate, gt_t, Trajectory(est, ts)))
            per0.append(_sim3_ate(ate, gt_t, Trajectory(est0, ts)))
    finally:
        model.train(was)
    return {"ate": float(np.mean(per)) if per else float("nan"),
            "ate_init": float(np.mean(per0)) if per0 else float("nan"),
            "per_sequence": per, "per_sequence_init": per0}


def _sim3_ate(ate, gt, est) -> float:
    """Sim(3) ATE RMSE; an estimate whose positions are degenerate (e.g. every pose the
    identity: Umeyama is undefined) scores as the zero-scale alignment would, the RMS
    distance of the ground-truth positions from their centroid."""
    try:
        return float(ate(gt, est, align="sim3").stats.rmse)
    except ValueError:
        p = gt.positions
        return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))


def init_weights(model: WindowModel, path: PathLike,
                 device: Union[str, torch.device] = "cpu") -> List[str]:
    """Load the network weights of checkpoint ``path`` into ``model`` (warm start). Keys
    the checkpoint lacks are kept as initialised and returned; keys ``model`` does not
    have, or of another shape, raise ValueError."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"init_from: no such file {str(path)!r}")
    ck = torch.load(p, map_location=device, weights_only=True)
    if not isinstance(ck, dict) or not isinstance(ck.get("model"), dict):
        raise ValueError(f"init_from: {path} is not a mambavo training checkpoint")
    own = model.state_dict()
    state = ck["model"]
    extra = sorted(set(state) - set(own))
    if extra:
        raise ValueError(f"init_from: {path} has parameters the model lacks: {extra[:5]}")
    bad = [k for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"init_from: {path} has parameters of another shape: {bad[:5]}")
    missing = sorted(set(own) - set(state))
    model.load_state_dict(state, strict=False)
    return missing


def load_model(path: PathLike, device: Union[str, torch.device] = "cpu") -> WindowModel:
    """A :class:`WindowModel` from ``model.pt`` or ``last.pt`` (``weights_only=True``)."""
    ck = torch.load(Path(path), map_location=device, weights_only=True)
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"{path}: not a mambavo training checkpoint")
    cfg = TrainConfig.from_dict(ck["config"])
    model = WindowModel.from_config(cfg).to(device)
    model.load_state_dict(ck["model"])
    model.eval()
    return model


class Trainer:
    """Owns the model, optimiser, TAP state, data and logs of one run in ``out_dir``.

    ``resume=True`` continues from ``out_dir/last.pt`` when it exists (same results as an
    uninterrupted run: windows and RANSAC seeds are functions of the step).
    ``init_from``: a ``model.pt``/``last.pt`` whose network weights start this run (warm
    start; the optimiser and the step start fresh). Parameters the checkpoint lacks keep
    their initialisation (listed in :attr:`init_missing`); a shape mismatch is an error.
    Ignored when ``resume`` finds ``last.pt``.
    """

    def __init__(self, cfg: TrainConfig, out_dir: PathLike, *, resume: bool = False,
                 progress: bool = True, init_from: Optional[PathLike] = None):
        if not isinstance(cfg, TrainConfig):
            raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
        cfg.validate()
        self.cfg = cfg
        self.out = Path(out_dir)
        self.world, self.rank, self.local_rank = _dist_info()
        self.distributed = self.world > 1
        self.device = resolve_device(cfg.device, self.local_rank)
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.is_main = self.rank == 0
        self.progress = progress and self.is_main
        self.model = WindowModel.from_config(cfg).to(self.device)
        self.model.amp = bool(cfg.amp)
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = DDP(self.model, device_ids=ids, find_unused_parameters=True)
        else:
            self.net = self.model
        o = cfg.optim
        named = list(self.model.named_parameters())
        groups = [{"params": [p for n, p in named if not n.startswith("gim.matcher.")],
                   "name": "rest"},
                  {"params": [p for n, p in named if n.startswith("gim.matcher.")],
                   "name": "matcher"}]
        self.optimizer = torch.optim.AdamW([g for g in groups if g["params"]], lr=o.lr,
                                           betas=tuple(o.betas), weight_decay=o.weight_decay)
        self.tap = TrendingAwarePenalty.from_config(
            cfg.tap, _all_reduce_mean if self.distributed else None)
        self.sampler = WindowSampler(cfg.data, seed=cfg.seed, rank=self.rank)
        self.val_sequences = (make_validation_sequences(cfg.data, cfg.seed)
                              if self.is_main and cfg.data.val_sequences > 0 else [])
        self.step = 0
        self.history: List[Dict[str, float]] = []
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.init_missing: List[str] = []
        if resume and (self.out / "last.pt").is_file():
            self.load_checkpoint(self.out / "last.pt")
        elif init_from is not None:
            self.init_missing = init_weights(self.model, init_from, self.device)
        if self.is_main:
            self._init_log()

    # --- logs ------------------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        return self.out / "log.csv"

    def _init_log(self) -> None:
        rows = []
        if self.step > 0 and self.log_path.is_file():
            with open(self.log_path, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) < self.step]
        with open(self.log_path, "w", newline="", encoding="utf-8") as f:
            wr = csv.DictWriter(f, fieldnames=LOG_COLUMNS)
            wr.writeheader()
            wr.writerows(rows)

    def _log(self, row: Dict[str, object]) -> None:
        with open(self.log_path, "a", newline="", encoding="utf-8") as f:
            wr = csv.DictWriter(f, fieldnames=LOG_COLUMNS)
            wr.writerow({k: _fmt(row.get(k, "")) for k in LOG_COLUMNS})

    # --- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> Dict[str, object]:
        return {"format": CHECKPOINT_FORMAT, "step": self.step,
                "config": self.cfg.to_dict(), "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(), "tap": self.tap.state_dict()}

    def save_checkpoint(self) -> None:
        if not self.is_main:
            return
        full = self.state_dict()
        _atomic_save(full, self.out / "last.pt")
        _atomic_save({"format": CHECKPOINT_FORMAT, "step": self.step,
                      "config": full["config"], "model": full["model"]},
                     self.out / "model.pt")

    def load_checkpoint(self, path: PathLike) -> None:
        ck = torch.load(Path(path), map_location=self.device, weights_only=True)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: unsupported checkpoint format {ck.get('format')!r}")
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.tap.load_state_dict(ck["tap"])
        self.step = int(ck["step"])

    # --- training --------------------------------------------------------------------------
    def train_step(self) -> Dict[str, float]:
        """One optimiser step at ``self.step``; returns the log row."""
        cfg = self.cfg
        step = self.step
        t0 = time.perf_counter()
        lr = cfg.optim.lr * lr_factor(step, cfg)
        phase = "pretrain" if step < cfg.pretrain_steps else "joint"
        for g in self.optimizer.param_groups:
            scale = (cfg.optim.matcher_lr_scale
                     if phase == "joint" and g.get("name") == "matcher" else 1.0)
            g["lr"] = lr * scale
        window = self.sampler.sample(step).to(self.device)
        self.model.train()
        losses = self.net(window, phase, cfg.loss, seed=cfg.seed * 1_000_003 + step)
        row: Dict[str, object] = {"step": step, "phase": phase, "lr": lr}
        if phase == "pretrain":
            total = losses["matcher"]
            row.update(loss=float(total.detach()), loss_matcher=float(total.detach()))
        else:
            total, stats = self.tap.combine(losses["pose"], losses["match_hat"],
                                            params=list(self.model.parameters()))
            row.update(stats)
            if "matcher" in losses:
                total = total + cfg.loss.matcher_weight * losses["matcher"]
                row["loss_matcher"] = float(losses["matcher"].detach())
                row["loss"] = float(row["loss"]) + cfg.loss.matcher_weight * row["loss_matcher"]
            if "w_anchor" in losses:
                total = total + cfg.loss.weight_anchor * losses["w_anchor"]
                row["loss"] = float(row["loss"]) + cfg.loss.weight_anchor * float(
                    losses["w_anchor"].detach())
            if "epe_loss" in losses:
                total = total + cfg.loss.epe_weight * losses["epe_loss"]
                row["loss_epe"] = float(losses["epe_loss"].detach())
                row["loss"] = float(row["loss"]) + cfg.loss.epe_weight * row["loss_epe"]
        for key in ("pose_init", "epe_init", "epe", "pnp_ok", "num_matches"):
            if key in losses:
                row[key] = float(losses[key])
        self.optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(total.detach()):
            total.backward()
            params = [p for p in self.model.parameters() if p.grad is not None]
            if cfg.optim.clip > 0 and params:
                gn = torch.nn.utils.clip_grad_norm_(params, cfg.optim.clip)
            else:
                gn = torch.sqrt(sum((p.grad.detach() ** 2).sum() for p in params)) \
                    if params else torch.zeros(())
            row["grad_norm"] = float(gn)
            if math.isfinite(float(gn)):
                self.optimizer.step()
        else:
            row["grad_norm"] = float("nan")
        row["seconds"] = time.perf_counter() - t0
        self.step += 1
        return row

    def validate(self) -> Dict[str, object]:
        """Validation ATE on the held-out synthetic sequences (rank 0)."""
        return validate(self.model, self.val_sequences, self.cfg.data.window,
                        self.cfg.data.depth_noise, seed=self.cfg.seed)

    def train(self, steps: Optional[int] = None) -> List[Dict[str, float]]:
        """Train until step ``steps`` (default ``cfg.steps``); returns the log rows of this
        call."""
        cfg = self.cfg
        end = cfg.steps if steps is None else min(int(steps), cfg.steps)
        bar = None
        if self.progress and end > self.step:
            try:
                from tqdm import tqdm
            except ImportError:
                bar = None
            else:
                bar = tqdm(total=end, initial=self.step, desc="train", dynamic_ncols=True)
        rows = []
        while self.step < end:
            row = self.train_step()
            done = self.step
            last = done == end
            if self.is_main and self.val_sequences and (
                    (cfg.val_every and done % cfg.val_every == 0) or
                    (last and done == cfg.steps)):
                v = self.validate()
                row["val_ate"], row["val_ate_init"] = v["ate"], v["ate_init"]
            if self.is_main:
                if cfg.log_every and (row["step"] % cfg.log_every == 0 or "val_ate" in row):
                    self._log(row)
                if (cfg.ckpt_every and done % cfg.ckpt_every == 0) or last:
                    self.save_checkpoint()
            rows.append(row)
            self.history.append(row)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(row['loss']):.3f}",
                                lam=f"{float(row.get('lambda', 1.0)):.2f}")
        if bar is not None:
            bar.close()
        return rows

    def close(self) -> None:
        if self.distributed and dist.is_initialized():
            dist.destroy_process_group()


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _spawn_worker(rank: int, world: int, port: int, cfg_dict: dict, out_dir: str,
                  steps: Optional[int]) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
                       "WORLD_SIZE": str(world), "RANK": str(rank), "LOCAL_RANK": str(rank)})
    trainer = Trainer(TrainConfig.from_dict(cfg_dict), out_dir, progress=False)
    try:
        trainer.train(steps)
        flat = torch.cat([p.detach().reshape(-1).cpu() for p in trainer.model.parameters()])
        torch.save({"params": flat, "step": trainer.step},
                   Path(out_dir) / f"rank{rank}_params.pt")
    finally:
        trainer.close()


def spawn_local(cfg: TrainConfig, out_dir: PathLike, nprocs: int = 2, *, port: int = 0,
                steps: Optional[int] = None) -> None:
    """Train with ``nprocs`` local processes and DDP (gloo on CPU) without ``torchrun``
    (``torch.multiprocessing.spawn``). Each rank also writes ``rank<r>_params.pt`` (its
    flattened parameters) so the ranks can be compared."""
    import socket

    import torch.multiprocessing as mp

    if nprocs < 1:
        raise ValueError(f"nprocs must be >= 1, got {nprocs}")
    if port == 0:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    mp.spawn(_spawn_worker, args=(nprocs, port, cfg.to_dict(), str(out_dir), steps),
             nprocs=nprocs, join=True)


def default_weights_path() -> Path:
    """The shipped checkpoint of the default preset (``mambavo/weights/default.pt``);
    load it with :func:`load_model`."""
    return Path(__file__).resolve().parent.parent / "weights" / "default.pt"
