"""Shared pieces: feature maps sampled at arbitrary pixels, masked attention, norms.

Pixel convention (docs/conventions.md): pixel centres are at integer coordinates
``(u, v)``. A map of stride ``s`` has cell ``a`` covering pixels ``s a … s a + s − 1``, so
its centre is at ``s a + (s − 1) / 2`` and a pixel ``p`` sits at feature coordinate
``(p − (s − 1) / 2) / s``. Sampling is bilinear with border clamping, which equals
``F.grid_sample(..., align_corners=False, padding_mode="border")`` and, for ``s = 2``
sampled at integer pixels, the bilinear ×2 upsampling EfficientLoFTR uses for its fine map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor, nn

__all__ = ["FeatureMap", "sample_bilinear", "masked_attention", "RMSNorm", "sine_pe_2d",
           "MultiHeadAttention", "cell_centers"]


def sample_bilinear(fmap: Tensor, batch: Tensor, points: Tensor, stride: float) -> Tensor:
    """Bilinear samples of ``fmap`` (B, C, h, w) at pixel ``points`` (..., 2) (``u, v``)
    of the images ``batch`` (...) (long): returns (..., C). Coordinates are clamped to the
    map (border padding); differentiable in ``fmap`` and ``points``."""
    b, c, h, w = fmap.shape
    shape = points.shape[:-1]
    pts = points.reshape(-1, 2).to(fmap.dtype)
    bi = batch.reshape(-1).to(torch.long)
    off = (stride - 1.0) / 2.0
    x = ((pts[:, 0] - off) / stride).clamp(0, w - 1)
    y = ((pts[:, 1] - off) / stride).clamp(0, h - 1)
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0, y0 = x0f.long(), y0f.long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    flat = fmap.permute(0, 2, 3, 1).reshape(b * h * w, c)
    base = bi * (h * w)
    v00 = flat[base + y0 * w + x0]
    v01 = flat[base + y0 * w + x1]
    v10 = flat[base + y1 * w + x0]
    v11 = flat[base + y1 * w + x1]
    out = (v00 * (1 - fx) + v01 * fx) * (1 - fy) + (v10 * (1 - fx) + v11 * fx) * fy
    return out.reshape(*shape, c)


@dataclass
class FeatureMap:
    """A dense feature map ``data`` (B, C, h, w) of an image, with its ``stride`` in
    pixels; :meth:`sample` gives the features at any pixels."""

    data: Tensor
    stride: float

    def sample(self, points: Tensor) -> Tensor:
        """Features at pixel ``points`` (B, N, 2) -> (B, N, C)."""
        b, n = points.shape[:2]
        batch = torch.arange(b, device=points.device)[:, None].expand(b, n)
        return sample_bilinear(self.data, batch, points, self.stride)

    @property
    def channels(self) -> int:
        return self.data.shape[1]

    def float(self) -> "FeatureMap":
        """This map with float32 data (itself when already float32; keeps the gradient)."""
        return self if self.data.dtype == torch.float32 else FeatureMap(self.data.float(), self.stride)


def cell_centers(h: int, w: int, stride: int, *, device=None, dtype=torch.float32) -> Tensor:
    """(h w, 2) pixel centres ``(u, v)`` of the cells of an ``h`` × ``w`` map, row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                            torch.arange(w, device=device, dtype=dtype), indexing="ij")
    off = (stride - 1) / 2.0
    return torch.stack([xs * stride + off, ys * stride + off], -1).reshape(-1, 2)


def masked_attention(q: Tensor, k: Tensor, v: Tensor, key_mask: Optional[Tensor] = None
                     ) -> Tensor:
    """Softmax attention (..., Lq, d) x (..., Lk, d) -> (..., Lq, dv). ``key_mask``
    (..., Lk) bool, True = attend, broadcast over queries. Masked keys get exactly zero
    weight (their values cannot leak); a query whose keys are all masked gets a uniform
    average (finite, and callers mask such rows out)."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = torch.matmul(q, k.transpose(-1, -2)) * scale
    if key_mask is not None:
        m = key_mask[..., None, :]
        any_valid = m.any(-1, keepdim=True)
        m = m | ~any_valid
        logits = logits.masked_fill(~m, torch.finfo(logits.dtype).min)
    attn = torch.softmax(logits, -1)
    if key_mask is not None:
        attn = attn * m.to(attn.dtype)  # exact zeros for masked keys (0 * v stays 0)
    return torch.matmul(attn, v)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate q/k/v projections and a key mask."""

    def __init__(self, dim: int, heads: int, bias: bool = False):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=bias)
        self.k = nn.Linear(dim, dim, bias=bias)
        self.v = nn.Linear(dim, dim, bias=bias)
        self.out = nn.Linear(dim, dim, bias=bias)

    def forward(self, x: Tensor, source: Tensor, key_mask: Optional[Tensor] = None) -> Tensor:
        """``x`` (B, Lq, D) attends to ``source`` (B, Lk, D); ``key_mask`` (B, Lk)."""
        b, lq, d = x.shape
        lk = source.shape[1]
        h = self.heads
        q = self.q(x).reshape(b, lq, h, d // h).transpose(1, 2)
        k = self.k(source).reshape(b, lk, h, d // h).transpose(1, 2)
        v = self.v(source).reshape(b, lk, h, d // h).transpose(1, 2)
        km = None if key_mask is None else key_mask[:, None, :]
        o = masked_attention(q, k, v, km)
        return self.out(o.transpose(1, 2).reshape(b, lq, d))


class RMSNorm(nn.Module):
    """Root-mean-square norm (as in Mamba), with a learned gain."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def sine_pe_2d(dim: int, h: int, w: int, *, device=None, dtype=torch.float32,
               temperature: float = 10000.0) -> Tensor:
    """(dim, h, w) fixed 2-D sine/cosine position encoding (LoFTR-style): a quarter of the
    channels each for sin/cos of x and y; defined for any map size."""
    if dim % 4:
        raise ValueError(f"sine position encoding needs dim % 4 == 0, got {dim}")
    q = dim // 4
    freq = torch.exp(torch.arange(q, device=device, dtype=torch.float64)
                     * (-math.log(temperature) / q))
    ys = torch.arange(h, device=device, dtype=torch.float64)[:, None, None] * freq
    xs = torch.arange(w, device=device, dtype=torch.float64)[None, :, None] * freq
    pe = torch.cat([torch.sin(xs).expand(h, w, q), torch.cos(xs).expand(h, w, q),
                    torch.sin(ys).expand(h, w, q), torch.cos(ys).expand(h, w, q)], -1)
    return pe.permute(2, 0, 1).to(dtype)
