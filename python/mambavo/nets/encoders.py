"""GIM encoders (§3.1, Fig. 2): the context encoder and the matcher's CNN backbone.

* :class:`ContextEncoder` stands in for DINOv2 ViT-S/14: a plain ViT over ``patch`` × ``patch``
  patches whose output tokens form a stride-``patch`` :class:`~mambavo.nets.common.FeatureMap`.
  Sampled at the matched pixels of frame t it gives the context features C_t^i of eq. 4.
  (It is trained from scratch; DINOv2 weights are not loaded.)
* :class:`Backbone` is the RepVGG-like CNN of EfficientLoFTR: feature maps at 1/2, 1/4 and
  1/8; the 1/8 map is the coarse level, the 1/2 and 1/4 maps feed the fine FPN
  (:class:`FinePyramid`) whose output yields the geometric features G_t^i.

Images are float tensors in [0, 1], (B, 3, H, W) (or (B, 1, H, W)).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import FeatureMap, sine_pe_2d
from .config import COARSE_STRIDE, ContextConfig, MatcherConfig

__all__ = ["ContextEncoder", "Backbone", "BackboneFeatures", "FinePyramid", "to_gray",
           "to_rgb"]

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def to_gray(image: Tensor) -> Tensor:
    """(B, 3|1, H, W) -> (B, 1, H, W) luminance (ITU-R 601)."""
    if image.shape[1] == 1:
        return image
    w = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (image * w).sum(1, keepdim=True)


def to_rgb(image: Tensor) -> Tensor:
    """(B, 1|3, H, W) -> (B, 3, H, W)."""
    return image.expand(-1, 3, -1, -1) if image.shape[1] == 1 else image


def _check_image(image: Tensor) -> None:
    if image.dim() != 4 or image.shape[1] not in (1, 3):
        raise ValueError(f"images must be (B, 1 or 3, H, W), got {tuple(image.shape)}")


class _ViTBlock(nn.Module):
    """Pre-norm ViT block (fused qkv projection, as DINOv2's blocks)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, d // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        x = x + self.proj(a)
        return x + self.mlp(self.norm2(x))


class ContextEncoder(nn.Module):
    """ViT context encoder (DINOv2 ViT-S/14 sized in the ``paper`` preset).

    ``forward(image (B, 3|1, H, W)) -> FeatureMap`` of (B, dim, ⌈H/p⌉, ⌈W/p⌉) patch tokens
    with stride p; ``FeatureMap.sample(points (B, N, 2))`` gives C (B, N, dim) at any
    pixel. The image is padded (edge-replicated) to a multiple of p at the right and
    bottom, so token (a, b) is centred at pixel (p b + (p−1)/2, p a + (p−1)/2).
    Positions are a fixed 2-D sine encoding, so any image size works.
    """

    def __init__(self, cfg: ContextConfig):
        super().__init__()
        self.cfg = cfg
        self.patch_embed = nn.Conv2d(3, cfg.dim, cfg.patch, stride=cfg.patch)
        self.blocks = nn.ModuleList(_ViTBlock(cfg.dim, cfg.heads, cfg.mlp_ratio)
                                    for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: Tensor) -> FeatureMap:
        _check_image(image)
        p = self.cfg.patch
        x = (to_rgb(image) - self.mean.to(image.dtype)) / self.std.to(image.dtype)
        h, w = x.shape[-2:]
        ph, pw = (-h) % p, (-w) % p
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        x = self.patch_embed(x)
        b, d, hp, wp = x.shape
        x = x + sine_pe_2d(d, hp, wp, device=x.device, dtype=x.dtype)[None]
        t = x.flatten(2).transpose(1, 2)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return FeatureMap(t.transpose(1, 2).reshape(b, d, hp, wp), float(p))


class _ConvGN(nn.Sequential):
    def __init__(self, cin: int, cout: int, stride: int, groups: int):
        super().__init__(nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
                         nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class _RepBlock(nn.Module):
    """A RepVGG-style block as deployed (one 3×3 conv) with an identity branch."""

    def __init__(self, dim: int, groups: int):
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, 3, 1, 1, bias=False)
        self.norm = nn.GroupNorm(groups, dim)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.norm(self.conv(x)) + x)


@dataclass
class BackboneFeatures:
    """Backbone outputs of a batch of images: ``x1`` (1/2), ``x2`` (1/4), ``coarse`` (1/8)."""

    x1: Tensor
    x2: Tensor
    coarse: Tensor

    @property
    def coarse_hw(self):
        return tuple(self.coarse.shape[-2:])


class Backbone(nn.Module):
    """CNN backbone with 1/2, 1/4 and 1/8 maps (EfficientLoFTR's RepVGG layout: a stride-2
    stem, then ``blocks`` blocks per stage, each later stage starting with a stride-2
    block). GroupNorm keeps it per-sample (no batch statistics). Input: gray or RGB
    images (B, 1|3, H, W) in [0, 1], H and W multiples of 8."""

    def __init__(self, cfg: MatcherConfig):
        super().__init__()
        d0, d1, d2 = cfg.dims
        n0, n1, n2 = cfg.blocks
        g = cfg.norm_groups
        self.stem = _ConvGN(1, d0, 2, g)
        self.stage1 = nn.Sequential(*[_RepBlock(d0, g) for _ in range(n0)])
        self.stage2 = nn.Sequential(_ConvGN(d0, d1, 2, g), *[_RepBlock(d1, g)
                                                             for _ in range(n1 - 1)])
        self.stage3 = nn.Sequential(_ConvGN(d1, d2, 2, g), *[_RepBlock(d2, g)
                                                             for _ in range(n2 - 1)])
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, image: Tensor) -> BackboneFeatures:
        _check_image(image)
        h, w = image.shape[-2:]
        if h % COARSE_STRIDE or w % COARSE_STRIDE:
            raise ValueError(f"image size {h}x{w}: height and width must be multiples of "
                             f"{COARSE_STRIDE}")
        x = to_gray(image) * 2.0 - 1.0
        x1 = self.stage1(self.stem(x))
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        return BackboneFeatures(x1, x2, x3)


class FinePyramid(nn.Module):
    """EfficientLoFTR's fine preprocessing: an FPN from the attended 1/8 tokens through
    the 1/4 and 1/2 backbone maps to a 1/2 map of ``dims[0]`` channels. It is stored at
    1/2 and sampled at pixels (bilinear = the ×2 upsampling to 1/1 of EfficientLoFTR)."""

    def __init__(self, cfg: MatcherConfig):
        super().__init__()
        d0, d1, d2 = cfg.dims
        g = cfg.norm_groups
        self.out3 = nn.Conv2d(d2, d2, 1, bias=False)
        self.out2 = nn.Conv2d(d1, d2, 1, bias=False)
        self.out2b = nn.Sequential(nn.Conv2d(d2, d2, 3, 1, 1, bias=False), nn.GroupNorm(g, d2),
                                   nn.LeakyReLU(), nn.Conv2d(d2, d1, 3, 1, 1, bias=False))
        self.out1 = nn.Conv2d(d0, d1, 1, bias=False)
        self.out1b = nn.Sequential(nn.Conv2d(d1, d1, 3, 1, 1, bias=False), nn.GroupNorm(g, d1),
                                   nn.LeakyReLU(), nn.Conv2d(d1, d0, 3, 1, 1, bias=False))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, coarse: Tensor, x2: Tensor, x1: Tensor) -> FeatureMap:
        c = F.interpolate(self.out3(coarse), scale_factor=2.0, mode="bilinear",
                          align_corners=False)
        y2 = self.out2b(self.out2(x2) + c)
        y2 = F.interpolate(y2, scale_factor=2.0, mode="bilinear", align_corners=False)
        y1 = self.out1b(self.out1(x1) + y2)
        return FeatureMap(y1, 2.0)
