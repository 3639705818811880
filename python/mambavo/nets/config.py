"""Network configuration: one frozen dataclass per part and the named presets.

``paper`` follows the paper's sizes (§3.1–3.2): 384-d tokens (F_t, H_t, M_t ∈ R^{k×384}),
a ViT-S/14-sized context encoder in place of DINOv2, an EfficientLoFTR-sized matcher
(RepVGG-like backbone 64/128/256, four self/cross aggregated-attention pairs at 1/8, an
8×8 fine window), and a window of W = 10 keyframes. The paper does not state the number
of Mamba blocks B, the state size or k; we use B = 4, the Mamba defaults (d_state 16,
d_conv 4, expand 2) and k = 96 (DPVO's patches per frame, the baseline of Table 5).

``default`` keeps the same structure at sizes that train and run on a 2-core CPU.

    >>> from mambavo.nets.config import get_config
    >>> cfg = get_config("default")
    >>> cfg.gmm.dim, cfg.k
    (64, 96)
    >>> small = get_config("default", k=32)   # top-level fields can be overridden
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Dict, Tuple

__all__ = ["ContextConfig", "MatcherConfig", "GMMConfig", "NetConfig", "PRESETS",
           "get_config", "COARSE_STRIDE"]

COARSE_STRIDE = 8  # the matcher's coarse level is 1/8, as in (Efficient)LoFTR


@dataclass(frozen=True)
class ContextConfig:
    """The context encoder (in place of DINOv2 ViT-S/14): a plain ViT whose patch tokens
    form a feature map sampled at the matched pixels to give C_t^i (§3.1, eq. 4)."""

    dim: int = 64          # token width (ViT-S: 384)
    patch: int = 16        # patch size in pixels (DINOv2: 14)
    depth: int = 2         # transformer layers (ViT-S: 12)
    heads: int = 4         # attention heads (ViT-S: 6)
    mlp_ratio: float = 4.0

    def __post_init__(self) -> None:
        _check(self.dim % self.heads == 0, f"context dim {self.dim} not divisible by "
                                           f"{self.heads} heads")
        _check(self.patch >= 1 and self.depth >= 0, "context patch >= 1 and depth >= 0")


@dataclass(frozen=True)
class MatcherConfig:
    """The EfficientLoFTR-style semi-dense matcher.

    ``dims`` are the backbone widths at 1/2, 1/4 and 1/8 (the 1/8 width is the coarse
    token width, the 1/2 width the fine width, whose FPN output is G). ``blocks`` are the
    residual blocks per stage. ``layers`` self/cross pairs of aggregated attention run on
    the 1/8 tokens, with queries aggregated by a stride-``agg`` depthwise convolution and
    keys/values by ``agg`` max-pooling. The fine map is stored at 1/2 and sampled at
    pixels (bilinear: EfficientLoFTR's ×2 upsampling to 1/1). The fine stage matches the
    8×8 pixels of a coarse cell against the 10×10 around its partner (pixel level, dual
    softmax) and refines the winner in a 3×3 neighbourhood by a soft-argmax on the last
    ``regress_dim`` channels.
    """

    dims: Tuple[int, int, int] = (32, 48, 64)
    blocks: Tuple[int, int, int] = (1, 1, 1)
    heads: int = 4
    layers: int = 2
    agg: int = 2
    ffn_ratio: float = 2.0
    temperature: float = 0.1      # coarse dual-softmax temperature (LoFTR/ELoFTR: 0.1)
    threshold: float = 0.2        # coarse confidence threshold (ELoFTR: 0.2)
    border: int = 0               # coarse cells removed at the image border (ELoFTR: 2)
    regress_dim: int = 8          # channels of the sub-pixel stage (ELoFTR: 8)
    regress_temperature: float = 10.0  # ELoFTR: 10
    norm_groups: int = 8          # GroupNorm groups in the backbone (per-sample norm)

    def __post_init__(self) -> None:
        _check(len(self.dims) == 3 and len(self.blocks) == 3, "three backbone stages")
        _check(self.dims[2] % self.heads == 0, f"coarse dim {self.dims[2]} not divisible "
                                               f"by {self.heads} heads")
        _check(self.dims[0] > self.regress_dim >= 1, "regress_dim must be in [1, fine dim)")
        _check(self.agg >= 1 and self.layers >= 0, "agg >= 1 and layers >= 0")
        _check(0.0 <= self.threshold < 1.0, "threshold in [0, 1)")
        _check(all(d % self.norm_groups == 0 for d in self.dims),
               f"backbone dims {self.dims} must be multiples of norm_groups")

    @property
    def coarse_dim(self) -> int:
        return self.dims[2]

    @property
    def fine_dim(self) -> int:
        """Width of G (the fine map's channels)."""
        return self.dims[0]


@dataclass(frozen=True)
class GMMConfig:
    """The Geometric Mamba Module (§3.2): token width D (F, H, M ∈ R^{·×D}), history
    fusion heads, B Mamba blocks and their sizes, the window W of past keyframes."""

    dim: int = 64
    heads: int = 4
    blocks: int = 2          # B
    d_state: int = 8
    d_conv: int = 4
    expand: int = 2
    window: int = 10         # W: past frames; the sequence is [H_{t-1}, M_{t-W}, ..., M_t]
    fusion_kernel: int = 1   # Conv1d kernel over the edges in eq. 6 (1: no mixing)
    head_hidden: int = 0     # RefineHead hidden width (0: = dim)
    # Local correlation cue (not in the paper; 0: off, the paper's tokens): the reference
    # pixel's fine feature correlated with the target's fine map on a (2r+1)² grid of
    # ``corr_spacing`` px around the observation, embedded and added to F_t.
    corr_radius: int = 0
    corr_spacing: float = 1.5
    delta_scale: float = 1.0  # RefineHead's Δp output is multiplied by this (pixels)

    def __post_init__(self) -> None:
        _check(self.corr_radius >= 0 and self.corr_spacing > 0 and self.delta_scale > 0,
               "corr_radius must be >= 0, corr_spacing and delta_scale > 0")
        _check(self.dim % self.heads == 0, f"GMM dim {self.dim} not divisible by "
                                           f"{self.heads} heads")
        _check(self.blocks >= 1 and self.d_state >= 1 and self.d_conv >= 1
               and self.expand >= 1 and self.window >= 0, "GMM sizes must be positive")
        _check(self.fusion_kernel >= 1 and self.fusion_kernel % 2 == 1,
               "fusion_kernel must be odd and >= 1")


@dataclass(frozen=True)
class NetConfig:
    """All network sizes. ``k``: matches kept per frame (top-k spread over the image);
    ``image_size``: the nominal (H, W) the preset is meant for (benchmarks use it)."""

    name: str = "default"
    context: ContextConfig = field(default_factory=ContextConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    gmm: GMMConfig = field(default_factory=GMMConfig)
    k: int = 96
    image_size: Tuple[int, int] = (240, 320)

    def __post_init__(self) -> None:
        _check(self.k >= 1, "k must be >= 1")
        h, w = self.image_size
        _check(h % COARSE_STRIDE == 0 and w % COARSE_STRIDE == 0,
               f"image_size must be multiples of {COARSE_STRIDE}")

    @property
    def token_dim(self) -> int:
        """D: the width of F_t (eq. 4), H_t and M_t."""
        return self.gmm.dim

    def to_dict(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = ({g.name: getattr(v, g.name) for g in fields(v)}
                           if hasattr(v, "__dataclass_fields__") else v)
        return out


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


PRESETS: Dict[str, NetConfig] = {
    "paper": NetConfig(
        name="paper",
        context=ContextConfig(dim=384, patch=14, depth=12, heads=6, mlp_ratio=4.0),
        matcher=MatcherConfig(dims=(64, 128, 256), blocks=(2, 4, 14), heads=8, layers=4,
                              agg=4, ffn_ratio=2.0, border=2, norm_groups=8),
        gmm=GMMConfig(dim=384, heads=6, blocks=4, d_state=16, d_conv=4, expand=2,
                      window=10),
        k=96,
        image_size=(480, 640),
    ),
    "default": NetConfig(name="default"),
}


def get_config(name: str = "default", **overrides: Any) -> NetConfig:
    """The preset ``name`` (``'paper'`` or ``'default'``) with top-level fields replaced
    (``k=...``, ``gmm=GMMConfig(...)``, ...)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {tuple(PRESETS)}")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]
