"""The Geometric Initialization Module (§3.1, Fig. 2), without its PnP.

For the nearest keyframe r and the new frame t, :class:`GIM` runs

1. the semi-dense matcher (:class:`~mambavo.nets.matcher.SemiDenseMatcher`): matches
   {[p_r^i, p_t^i]} with confidences, and the fine maps;
2. the spread top-k selection (:func:`~mambavo.nets.matcher.select_spread`, k = ``cfg.k``);
3. G_t^i = fine map of frame t at p_t^i (the geometric features of the fine stage);
4. C_t^i = context map of frame t at p_t^i (:class:`~mambavo.nets.encoders.ContextEncoder`);
5. F_t^i = ReLU(Conv1d(concat(G_t^i, C_t^i))) (eq. 4, :class:`~mambavo.nets.matcher.FeatureFusion`).

The matches then go to PnP (with depths d_r of the reference pixels, eq. 2–3), which lives
in the solvers, and F_t to the GMM. :meth:`GIM.tokens_at` builds G, C and F at any pixels
(e.g. from a classical front end) from :meth:`GIM.pair_features`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor, nn

from .common import FeatureMap
from .config import NetConfig
from .encoders import BackboneFeatures, ContextEncoder
from .matcher import FeatureFusion, Matches, SemiDenseMatcher, select_spread

__all__ = ["GIM", "GIMOutput", "PairFeatures"]


@dataclass
class PairFeatures:
    """Maps of a (reference, target) pair from which tokens are sampled: the matcher's
    fine maps (pair-dependent: they include the coarse cross-attention) and the target's
    context map."""

    fine_r: FeatureMap
    fine_t: FeatureMap
    context_t: FeatureMap


@dataclass
class GIMOutput:
    """``matches``: the k selected matches (p_r, p_t (B, k, 2), conf, mask (B, k));
    ``G`` (B, k, d_fine), ``C`` (B, k, d_ctx), ``F`` (B, k, D) the tokens of eq. 4 (zeros
    at padded matches); ``all_matches``: every match before the selection; ``features``:
    the maps (for :meth:`GIM.tokens_at`); ``feats_t``: frame t's backbone features (reuse
    them as the reference when t becomes a keyframe)."""

    matches: Matches
    G: Tensor
    C: Tensor
    F: Tensor
    all_matches: Matches
    features: PairFeatures
    feats_t: BackboneFeatures


class GIM(nn.Module):
    """Context encoder + semi-dense matcher + top-k + fusion (eq. 4).

    ``forward(image_r, image_t, *, k=None, feats_r=None, feats_t=None) -> GIMOutput`` with
    images (B, 3|1, H, W) in [0, 1], H and W multiples of 8.
    """

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.context = ContextEncoder(cfg.context)
        self.matcher = SemiDenseMatcher(cfg.matcher)
        self.fusion = FeatureFusion(cfg.matcher.fine_dim, cfg.context.dim, cfg.token_dim)

    def forward(self, image_r: Tensor, image_t: Tensor, *, k: Optional[int] = None,
                feats_r: Optional[BackboneFeatures] = None,
                feats_t: Optional[BackboneFeatures] = None) -> GIMOutput:
        fr = feats_r if feats_r is not None else self.matcher.extract(image_r)
        ft = feats_t if feats_t is not None else self.matcher.extract(image_t)
        out = self.matcher(image_r, image_t, feats0=fr, feats1=ft)
        allm = out.matches
        kk = k or self.cfg.k
        idx, valid = select_spread(allm.p_t, allm.conf, allm.mask, kk,
                                   tuple(image_t.shape[-2:]))
        sel = allm.take(idx, valid)
        ctx = self.context(image_t)
        feats = PairFeatures(out.fine0, out.fine1, ctx)
        G, C, F = self.tokens_at(feats, sel.p_t, sel.mask)
        return GIMOutput(sel, G, C, F, allm, feats, ft)

    def pair_features(self, image_r: Tensor, image_t: Tensor, *,
                      feats_r: Optional[BackboneFeatures] = None,
                      feats_t: Optional[BackboneFeatures] = None) -> PairFeatures:
        """The maps of a pair without matching (for matches from another front end)."""
        m = self.matcher
        fr = feats_r if feats_r is not None else m.extract(image_r)
        ft = feats_t if feats_t is not None else m.extract(image_t)
        c0, c1 = m.transformer(fr.coarse, ft.coarse)
        return PairFeatures(m.pyramid(c0, fr.x2, fr.x1), m.pyramid(c1, ft.x2, ft.x1),
                            self.context(image_t))

    def tokens_at(self, feats: PairFeatures, points_t: Tensor,
                  mask: Optional[Tensor] = None):
        """(G, C, F) at pixels ``points_t`` (B, N, 2) of the target frame: G from the fine
        map, C from the context map, F = ReLU(Conv1d(concat(G, C))) (eq. 4)."""
        G = feats.fine_t.sample(points_t)
        C = feats.context_t.sample(points_t)
        if mask is not None:
            m = mask[..., None].to(G.dtype)
            G, C = G * m, C * m
        return G, C, self.fusion(G, C, mask)

    @staticmethod
    def correlation_at(feats: PairFeatures, points_r: Tensor, points_t: Tensor,
                       radius: int, spacing: float, mask: Optional[Tensor] = None
                       ) -> Tensor:
        """Local correlation (B, N, (2r+1)²): the reference fine feature at ``points_r``
        (B, N, 2) dotted (÷ √C) with the target fine map sampled on the grid
        ``points_t + spacing · (dx, dy)``, dx, dy ∈ [−r, r] (row-major, dy outer).
        Parameter-free; zeros where ``mask`` (B, N) is False. Not part of the paper's
        tokens: the GMM's optional correlation cue (``GMMConfig.corr_radius``)."""
        if radius < 0 or spacing <= 0:
            raise ValueError(f"radius must be >= 0 and spacing > 0, got {radius}, {spacing}")
        b, n = points_t.shape[:2]
        f_r = feats.fine_r.sample(points_r)                                  # (B, N, C)
        r = torch.arange(-radius, radius + 1, device=points_t.device,
                         dtype=points_t.dtype) * spacing
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        off = torch.stack([dx, dy], -1).reshape(-1, 2)                       # (S, 2)
        grid = (points_t[:, :, None, :] + off).reshape(b, -1, 2)             # (B, N S, 2)
        f_t = feats.fine_t.sample(grid).reshape(b, n, off.shape[0], -1)      # (B, N, S, C)
        corr = (f_t * f_r[:, :, None, :]).sum(-1) / float(f_r.shape[-1]) ** 0.5
        if mask is not None:
            corr = corr * mask[..., None].to(corr.dtype)
        return corr
