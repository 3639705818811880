"""The semi-dense coarse-to-fine matcher of GIM (§3.1, Fig. 2), after EfficientLoFTR.

Pipeline of :class:`SemiDenseMatcher` for a pair (image0 = reference r, image1 = target t):

1. :class:`~mambavo.nets.encoders.Backbone`: 1/2, 1/4 and 1/8 maps of each image.
2. :class:`CoarseTransformer`: ``layers`` × (self, cross) *aggregated* attention on the 1/8
   tokens: queries are aggregated by a stride-``agg`` depthwise conv, keys/values by
   ``agg`` max-pooling, the message is upsampled back and merged by an MLP (ELoFTR §3.2).
3. Coarse matching: S = ⟨f0, f1⟩ / (C τ); dual softmax P = softmax_row(S) ⊙ softmax_col(S);
   matches are the mutual nearest neighbours of P with P > ``threshold``.
4. :class:`~mambavo.nets.encoders.FinePyramid`: the fine map (FPN of the attended tokens
   with the 1/4 and 1/2 maps), sampled at pixels.
5. Fine stage 1 (pixel level): for a coarse match (i, j) the 8×8 pixels of cell i in image0
   against the 10×10 pixels around cell j in image1, dual softmax, best pair → (p_r, q).
6. Fine stage 2 (sub-pixel): soft-argmax of ⟨g(p_r), g(q + δ)⟩ over δ ∈ {−1, 0, 1}² on the
   last ``regress_dim`` channels: p_t = q + E[δ].

Outputs: the matches {[p_r^i, p_t^i]} with their coarse confidences, and the fine maps, from
which the pixel-wise geometric features G_t^i (fine map of image1 at p_t^i) are sampled.

:func:`select_spread` is the top-k selection that spreads matches over the image (one per
grid cell first, by confidence), and :class:`FeatureFusion` is eq. 4:
F_t^i = ReLU(Conv1d(concat(G_t^i, C_t^i))).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import FeatureMap, sine_pe_2d
from .config import COARSE_STRIDE, MatcherConfig
from .encoders import Backbone, BackboneFeatures, FinePyramid

__all__ = ["AggregatedAttention", "CoarseTransformer", "SemiDenseMatcher", "MatcherOutput",
           "Matches", "select_spread", "FeatureFusion", "mutual_nearest", "WINDOW"]

WINDOW = COARSE_STRIDE  # fine window: the 8×8 pixels of a coarse cell (ELoFTR W = 8)
_OFF3 = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def _pad_to(x: Tensor, mult: int) -> Tensor:
    ph, pw = (-x.shape[-2]) % mult, (-x.shape[-1]) % mult
    return F.pad(x, (0, pw, 0, ph), mode="replicate") if ph or pw else x


class AggregatedAttention(nn.Module):
    """One EfficientLoFTR aggregated-attention layer (self when ``source is x``).

    ``forward(x (B, C, H, W), source (B, C, H', W')) -> (B, C, H, W)``: queries from a
    stride-``agg`` depthwise conv of x, keys/values from ``agg`` max-pooling of the source,
    multi-head attention on the aggregated tokens, bilinear upsampling of the message,
    x + LN(MLP(concat(x, message))).
    """

    def __init__(self, dim: int, heads: int, agg: int, ffn_ratio: float = 2.0):
        super().__init__()
        self.heads, self.agg = heads, agg
        self.aggregate = (nn.Conv2d(dim, dim, agg, agg, bias=False, groups=dim)
                          if agg > 1 else nn.Identity())
        self.pool = nn.MaxPool2d(agg, agg) if agg > 1 else nn.Identity()
        self.norm1 = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        hidden = int(round(dim * ffn_ratio))
        self.mlp = nn.Sequential(nn.Linear(2 * dim, hidden, bias=False), nn.LeakyReLU(),
                                 nn.Linear(hidden, dim, bias=False))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: Tensor, source: Tensor) -> Tensor:
        b, c, h, w = x.shape
        a = self.agg
        q = self.aggregate(_pad_to(x, a))
        s = self.pool(_pad_to(source, a))
        ha, wa = q.shape[-2:]
        q = self.norm1(q.flatten(2).transpose(1, 2))
        s = self.norm1(s.flatten(2).transpose(1, 2))
        nh = self.heads
        qh = self.q(q).reshape(b, -1, nh, c // nh).transpose(1, 2)
        kh = self.k(s).reshape(b, -1, nh, c // nh).transpose(1, 2)
        vh = self.v(s).reshape(b, -1, nh, c // nh).transpose(1, 2)
        m = F.scaled_dot_product_attention(qh, kh, vh)
        m = self.merge(m.transpose(1, 2).reshape(b, ha * wa, c))
        m = m.transpose(1, 2).reshape(b, c, ha, wa)
        if a > 1:
            m = F.interpolate(m, scale_factor=float(a), mode="bilinear", align_corners=False)
            m = m[..., :h, :w]
        y = torch.cat([x, m], 1).permute(0, 2, 3, 1)
        y = self.norm2(self.mlp(y)).permute(0, 3, 1, 2)
        return x + y


class CoarseTransformer(nn.Module):
    """``layers`` × (self, cross) aggregated attention on the 1/8 tokens of a pair, after
    a fixed sine position encoding. ``forward(c0, c1) -> (c0', c1')``, (B, C, h, w)."""

    def __init__(self, cfg: MatcherConfig):
        super().__init__()
        d = cfg.coarse_dim
        self.self_layers = nn.ModuleList(AggregatedAttention(d, cfg.heads, cfg.agg,
                                                             cfg.ffn_ratio)
                                         for _ in range(cfg.layers))
        self.cross_layers = nn.ModuleList(AggregatedAttention(d, cfg.heads, cfg.agg,
                                                              cfg.ffn_ratio)
                                          for _ in range(cfg.layers))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, c0: Tensor, c1: Tensor) -> Tuple[Tensor, Tensor]:
        b = c0.shape[0]
        pe0 = sine_pe_2d(c0.shape[1], *c0.shape[-2:], device=c0.device, dtype=c0.dtype)
        pe1 = sine_pe_2d(c1.shape[1], *c1.shape[-2:], device=c1.device, dtype=c1.dtype)
        c0, c1 = c0 + pe0, c1 + pe1
        same = c0.shape == c1.shape
        for sa, ca in zip(self.self_layers, self.cross_layers):
            if same:  # one call for both images
                both = torch.cat([c0, c1], 0)
                c0, c1 = sa(both, both).split(b, 0)
            else:
                c0, c1 = sa(c0, c0), sa(c1, c1)
            c0 = ca(c0, c1)
            c1 = ca(c1, c0)
        return c0, c1


def mutual_nearest(conf: Tensor, threshold: float, border: int, hw0: Tuple[int, int],
                   hw1: Tuple[int, int]) -> Tuple[Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours of the dual-softmax ``conf`` (B, L0, L1) above
    ``threshold``, ``border`` cells away from the image borders: (b, i, j) index tensors."""
    mask = conf > threshold
    if border > 0:
        mask = mask & _border_mask(hw0, border, conf.device)[None, :, None]
        mask = mask & _border_mask(hw1, border, conf.device)[None, None, :]
    mask = mask & (conf == conf.amax(2, keepdim=True)) & (conf == conf.amax(1, keepdim=True))
    b, i, j = torch.nonzero(mask, as_tuple=True)
    return b, i, j


def _border_mask(hw: Tuple[int, int], border: int, device) -> Tensor:
    h, w = hw
    m = torch.zeros(h, w, dtype=torch.bool, device=device)
    m[border:h - border, border:w - border] = True
    return m.reshape(-1)


def _cell_pixels(idx: Tensor, wc: int, size: int, start: int, device) -> Tensor:
    """(M, size², 2) integer pixels (u, v) of a ``size`` × ``size`` window whose corner is
    ``start`` pixels off the top-left pixel of coarse cell ``idx`` (row-major)."""
    cy, cx = idx // wc, idx % wc
    ar = torch.arange(size, device=device)
    gy, gx = torch.meshgrid(ar, ar, indexing="ij")
    u = cx[:, None] * COARSE_STRIDE + start + gx.reshape(1, -1)
    v = cy[:, None] * COARSE_STRIDE + start + gy.reshape(1, -1)
    return torch.stack([u, v], -1)


@dataclass
class Matches:
    """Padded per-pair matches: ``p_r``, ``p_t`` (B, K, 2) pixels (u, v) in the reference
    and target images, ``conf`` (B, K), ``mask`` (B, K) bool (False: padding)."""

    p_r: Tensor
    p_t: Tensor
    conf: Tensor
    mask: Tensor

    def take(self, idx: Tensor, mask: Tensor) -> "Matches":
        """The matches at ``idx`` (B, k) (long), with validity ``mask`` (B, k)."""
        if self.mask.shape[1] == 0:  # no match in any pair
            z = self.p_t.new_zeros(*idx.shape, 2)
            return Matches(z, z.clone(), self.conf.new_zeros(idx.shape),
                           torch.zeros_like(mask))
        g2 = idx[..., None].expand(*idx.shape, 2)
        m = mask & torch.gather(self.mask, 1, idx)
        mf = m.to(self.p_t.dtype)
        return Matches(torch.gather(self.p_r, 1, g2) * mf[..., None],
                       torch.gather(self.p_t, 1, g2) * mf[..., None],
                       torch.gather(self.conf, 1, idx) * mf, m)


@dataclass
class MatcherOutput:
    """What :class:`SemiDenseMatcher` returns.

    ``conf`` (B, L0, L1): coarse dual-softmax confidences; ``log_conf`` their logarithm
    (for the losses). ``matches``: the predicted matches, padded per pair
    (:class:`Matches`); ``b, i, j`` (M,): their flat coarse indices. ``fine0``/``fine1``:
    the fine maps (G_t^i = ``fine1.sample(p_t)``). ``coarse_hw``: (h, w) of the 1/8 grid.
    With ``targets`` given (training): ``fine_logp`` (M', 64, 100) stage-1 log dual-softmax
    on the supervised pairs, and ``fine_pred`` (M', 64, 2) the stage-2 positions from
    windows centred at ``targets.centers``.
    """

    conf: Tensor
    log_conf: Tensor
    matches: Matches
    b: Tensor
    i: Tensor
    j: Tensor
    fine0: FeatureMap
    fine1: FeatureMap
    coarse_hw: Tuple[int, int]
    fine_logp: Optional[Tensor] = None
    fine_pred: Optional[Tensor] = None


def _pad_matches(batch: int, b: Tensor, p_r: Tensor, p_t: Tensor, conf: Tensor) -> Matches:
    """Flat matches (per-pair ids ``b``, sorted) -> padded (B, K_max)."""
    dev = p_r.device
    counts = torch.bincount(b, minlength=batch) if b.numel() else torch.zeros(
        batch, dtype=torch.long, device=dev)
    kmax = int(counts.max().item()) if batch else 0
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(b.numel(), device=dev) - start[b]
    out_r = p_r.new_zeros(batch, kmax, 2)
    out_t = p_t.new_zeros(batch, kmax, 2)
    out_c = conf.new_zeros(batch, kmax)
    mask = torch.zeros(batch, kmax, dtype=torch.bool, device=dev)
    out_r = out_r.index_put((b, slot), p_r)
    out_t = out_t.index_put((b, slot), p_t)
    out_c = out_c.index_put((b, slot), conf)
    mask[b, slot] = True
    return Matches(out_r, out_t, out_c, mask)


class SemiDenseMatcher(nn.Module):
    """EfficientLoFTR-style semi-dense matcher (see the module docstring).

    ``forward(image0, image1, *, feats0=None, feats1=None, targets=None) -> MatcherOutput``
    with images (B, 1|3, H, W) in [0, 1] (H, W multiples of 8); ``feats0/1``: precomputed
    :meth:`extract` outputs (a keyframe's are reused); ``targets``: an object with
    ``b, i, j`` (M',) supervised coarse pairs and ``centers`` (M', 64, 2) stage-2 window
    centres (see :func:`mambavo.nets.losses.build_targets`).
    """

    def __init__(self, cfg: MatcherConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.transformer = CoarseTransformer(cfg)
        self.pyramid = FinePyramid(cfg)

    def extract(self, image: Tensor) -> BackboneFeatures:
        """Per-image backbone features (cacheable: they do not depend on the partner)."""
        return self.backbone(image)

    def coarse(self, f0: BackboneFeatures, f1: BackboneFeatures
               ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Attended coarse maps and the (log) dual-softmax confidence matrix."""
        c0, c1 = self.transformer(f0.coarse, f1.coarse)
        d = c0.shape[1]
        t0 = c0.flatten(2).transpose(1, 2) / math.sqrt(d)
        t1 = c1.flatten(2).transpose(1, 2) / math.sqrt(d)
        sim = torch.einsum("bld,bsd->bls", t0, t1) / self.cfg.temperature
        log_conf = torch.log_softmax(sim, 1) + torch.log_softmax(sim, 2)
        return c0, c1, log_conf.exp(), log_conf

    def forward(self, image0: Tensor, image1: Tensor, *,
                feats0: Optional[BackboneFeatures] = None,
                feats1: Optional[BackboneFeatures] = None, targets=None) -> MatcherOutput:
        f0 = feats0 if feats0 is not None else self.extract(image0)
        f1 = feats1 if feats1 is not None else self.extract(image1)
        batch = f0.coarse.shape[0]
        hw0, hw1 = f0.coarse_hw, f1.coarse_hw
        c0, c1, conf, log_conf = self.coarse(f0, f1)
        fine0 = self.pyramid(c0, f0.x2, f0.x1)
        fine1 = self.pyramid(c1, f1.x2, f1.x1)
        # Under a (bfloat16) autocast the layers above run in low precision; the coordinate
        # stages always run in float32 (bfloat16's step is 0.5 px at 100 px).
        with torch.autocast(device_type=conf.device.type, enabled=False):
            return self._select(conf.float(), log_conf.float(), fine0.float(), fine1.float(),
                                hw0, hw1, batch, targets)

    def _select(self, conf: Tensor, log_conf: Tensor, fine0: FeatureMap, fine1: FeatureMap,
                hw0: Tuple[int, int], hw1: Tuple[int, int], batch: int, targets=None
                ) -> MatcherOutput:
        """The coordinate stages after the networks: mutual nearest neighbours of the
        coarse confidences, fine (sub-pixel) refinement and, with ``targets``, the supervised
        fine outputs."""
        with torch.no_grad():
            b, i, j = mutual_nearest(conf, self.cfg.threshold, self.cfg.border, hw0, hw1)
        p_r, p_t = self._refine(fine0, fine1, b, i, j, hw0[1], hw1[1])
        matches = _pad_matches(batch, b, p_r, p_t, conf[b, i, j])
        out = MatcherOutput(conf, log_conf, matches, b, i, j, fine0, fine1, hw0)
        if targets is not None:
            out.fine_logp, out.fine_pred = self._supervised_fine(
                fine0, fine1, targets.b, targets.i, targets.j, targets.centers,
                hw0[1], hw1[1])
        return out

    # --- fine stages -------------------------------------------------------------------
    @staticmethod
    def _full_res(fine: FeatureMap) -> Tensor:
        """The fine map at 1/1, (B, H, W, C): bilinear ×2 upsampling of the 1/2 map, equal
        to sampling it at the integer pixels (see :mod:`mambavo.nets.common`)."""
        # Channels-last in and out: the permuted view is then already contiguous (saves a
        # full-resolution copy per image).
        src = fine.data.contiguous(memory_format=torch.channels_last)
        up = F.interpolate(src, scale_factor=fine.stride, mode="bilinear", align_corners=False)
        return up.permute(0, 2, 3, 1).contiguous()

    @staticmethod
    def _gather(full: Tensor, b: Tensor, px: Tensor) -> Tensor:
        """Features of the 1/1 map ``full`` (B, H, W, C) at integer pixels ``px`` (..., 2)
        of images ``b`` (broadcast to ``px.shape[:-1]``); clamped at the border."""
        bsz, h, w, c = full.shape
        u = px[..., 0].clamp(0, w - 1)
        v = px[..., 1].clamp(0, h - 1)
        bb = b.reshape(b.shape + (1,) * (u.dim() - b.dim())).expand(u.shape)
        idx = (bb * h + v) * w + u
        return full.reshape(-1, c)[idx.reshape(-1)].reshape(*u.shape, c)

    def _windows(self, full0: Tensor, full1: Tensor, b: Tensor, i: Tensor, j: Tensor,
                 wc0: int, wc1: int):
        dev = full0.device
        px0 = _cell_pixels(i, wc0, WINDOW, 0, dev)                  # (M, 64, 2)
        px1 = _cell_pixels(j, wc1, WINDOW + 2, -1, dev)             # (M, 100, 2)
        return px0, px1, self._gather(full0, b, px0), self._gather(full1, b, px1)

    def _stage1_logp(self, g0: Tensor, g1: Tensor) -> Tensor:
        r = self.cfg.regress_dim
        a, c = g0[..., :-r], g1[..., :-r]
        d = a.shape[-1]
        sim = torch.einsum("mlc,msc->mls", a, c) / d
        return torch.log_softmax(sim, 1) + torch.log_softmax(sim, 2)

    def _stage2(self, reg1: Tensor, b: Tensor, query: Tensor, center: Tensor) -> Tensor:
        """Soft-argmax sub-pixel positions: ``query`` (..., C) fine features of the
        reference pixels, ``center`` (..., 2) integer pixels in image1, ``reg1`` the 1/1
        regression channels of image1 (B, H, W, r) -> (..., 2)."""
        r = self.cfg.regress_dim
        off = center.new_tensor(_OFF3)                               # (9, 2)
        pts = center[..., None, :] + off                             # (..., 9, 2)
        g = self._gather(reg1, b, pts)                               # (..., 9, r)
        logits = torch.einsum("...c,...kc->...k", query[..., -r:], g)
        w = torch.softmax(logits / (math.sqrt(r) * self.cfg.regress_temperature), -1)
        return center.to(g.dtype) + torch.einsum("...k,kd->...d", w, off.to(g.dtype))

    def _refine(self, fine0: FeatureMap, fine1: FeatureMap, b: Tensor, i: Tensor, j: Tensor,
                wc0: int, wc1: int) -> Tuple[Tensor, Tensor]:
        if b.numel() == 0:
            z = fine0.data.new_zeros(0, 2)
            return z, z
        full0, full1 = self._full_res(fine0), self._full_res(fine1)
        px0, px1, g0, g1 = self._windows(full0, full1, b, i, j, wc0, wc1)
        logp = self._stage1_logp(g0, g1)                             # (M, 64, 100)
        with torch.no_grad():
            flat = logp.flatten(1).argmax(1)
            li, si = flat // logp.shape[2], flat % logp.shape[2]
        ar = torch.arange(b.numel(), device=b.device)
        p_r = px0[ar, li].to(fine0.data.dtype)
        q = px1[ar, si]
        reg1 = full1[..., -self.cfg.regress_dim:]
        p_t = self._stage2(reg1, b, g0[ar, li], q)
        return p_r, p_t

    def _supervised_fine(self, fine0: FeatureMap, fine1: FeatureMap, b: Tensor, i: Tensor,
                         j: Tensor, centers: Tensor, wc0: int, wc1: int
                         ) -> Tuple[Tensor, Tensor]:
        if b.numel() == 0:
            z = fine0.data.new_zeros(0, WINDOW * WINDOW)
            return (z[..., None].expand(-1, -1, (WINDOW + 2) ** 2),
                    z[..., None].expand(-1, -1, 2))
        full0, full1 = self._full_res(fine0), self._full_res(fine1)
        _, _, g0, g1 = self._windows(full0, full1, b, i, j, wc0, wc1)
        logp = self._stage1_logp(g0, g1)
        reg1 = full1[..., -self.cfg.regress_dim:]
        pred = self._stage2(reg1, b, g0, centers.to(torch.long))
        return logp, pred


def select_spread(points: Tensor, conf: Tensor, mask: Tensor, k: int,
                  image_hw: Tuple[int, int], cell: Optional[float] = None
                  ) -> Tuple[Tensor, Tensor]:
    """Top-k selection spread over the image.

    The image is cut into square cells of side ``cell`` pixels (default √(H W / k), so
    about k cells); each match gets its rank by confidence within its cell, and matches
    are taken by (rank, −confidence): first the best of every cell, then the second best,
    and so on. ``points`` (B, K, 2), ``conf`` (B, K), ``mask`` (B, K) ->
    ``idx`` (B, k) long and ``valid`` (B, k) bool (False where a pair has fewer than k).
    """
    bsz, kk = conf.shape
    h, w = image_hw
    side = float(cell) if cell is not None else math.sqrt(h * w / max(k, 1))
    nx = max(1, int(math.ceil(w / side)))
    dev = conf.device
    idx = torch.zeros(bsz, k, dtype=torch.long, device=dev)
    valid = torch.zeros(bsz, k, dtype=torch.bool, device=dev)
    for bi in range(bsz):
        sel = torch.nonzero(mask[bi], as_tuple=True)[0]
        if sel.numel() == 0:
            continue
        p = points[bi, sel].detach()
        cx = torch.clamp((p[:, 0] + 0.5) / side, 0, None).floor().long()
        cy = torch.clamp((p[:, 1] + 0.5) / side, 0, None).floor().long()
        cid = cy * nx + cx
        c = conf[bi, sel].detach()
        o1 = torch.sort(c, descending=True, stable=True).indices
        o2 = o1[torch.sort(cid[o1], stable=True).indices]            # by cell, then conf
        cs = cid[o2]
        first = torch.ones_like(cs, dtype=torch.bool)
        first[1:] = cs[1:] != cs[:-1]
        pos = torch.arange(cs.numel(), device=dev)
        start = torch.cummax(torch.where(first, pos, torch.zeros_like(pos)), 0).values
        rank = pos - start
        # order by (rank, -conf): rank ties broken by confidence
        o3 = torch.sort(-c[o2], stable=True).indices
        o4 = o3[torch.sort(rank[o3], stable=True).indices]
        chosen = sel[o2[o4]][:k]
        n = chosen.numel()
        idx[bi, :n] = chosen
        valid[bi, :n] = True
    return idx, valid


class FeatureFusion(nn.Module):
    """Eq. 4: F_t^i = ReLU(Conv1d(concat(G_t^i, C_t^i))), i ∈ [1, k].

    ``forward(G (B, k, d_g), C (B, k, d_c), mask (B, k) | None) -> F (B, k, D)``; the
    Conv1d runs over the k matches with kernel 1 (a match's F depends on that match
    only); padded matches give zeros.
    """

    def __init__(self, geo_dim: int, ctx_dim: int, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(geo_dim + ctx_dim, dim, kernel_size=1)

    def forward(self, G: Tensor, C: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        x = torch.cat([G, C], -1).transpose(1, 2)
        f = F.relu(self.conv(x)).transpose(1, 2)
        return f if mask is None else f * mask[..., None].to(f.dtype)
