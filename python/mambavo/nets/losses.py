"""Matcher supervision from dense ground-truth correspondences (LoFTR / EfficientLoFTR).

* :func:`correspondence_at`: the ground-truth partner of arbitrary pixels, bilinear in the
  dense map of :meth:`mambavo.data.synthetic.SyntheticSequence.correspondences`, refused
  where a used neighbour is invalid or the neighbours disagree (a depth edge).
* :func:`build_targets`: coarse partners of every 1/8 cell and the per-pixel fine targets of
  the supervised pairs (:class:`MatchTargets`), passed to the matcher as ``targets``.
* :func:`coarse_loss`: focal loss on the dual-softmax confidences (LoFTR: positives at the
  ground-truth cells, negatives elsewhere) or cross-entropy on the positives.
* :func:`fine_losses`: stage-1 cross-entropy on the pixel-level dual softmax and stage-2
  L2 (Euclidean) error of the sub-pixel positions.
* :func:`match_errors`: end-point errors of predicted matches.

Arrays from numpy go through :func:`correspondence_tensors`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .config import COARSE_STRIDE
from .matcher import WINDOW, MatcherOutput, Matches, _cell_pixels

__all__ = ["MatchTargets", "correspondence_at", "correspondence_tensors", "build_targets",
           "coarse_loss", "fine_losses", "matcher_loss", "match_errors"]


def correspondence_tensors(corrs: Sequence, device=None) -> Tuple[Tensor, Tensor]:
    """Stack :class:`~mambavo.data.synthetic.Correspondences` into ``coords`` (B, H, W, 2)
    float32 and ``valid`` (B, H, W) bool."""
    coords = torch.stack([torch.as_tensor(c.coords, dtype=torch.float32) for c in corrs])
    valid = torch.stack([torch.as_tensor(c.valid, dtype=torch.bool) for c in corrs])
    valid = valid & torch.isfinite(coords).all(-1)
    coords = torch.nan_to_num(coords, nan=0.0, posinf=0.0, neginf=0.0)
    return coords.to(device), valid.to(device)


def correspondence_at(coords: Tensor, valid: Tensor, batch: Tensor, points: Tensor,
                      max_spread: float = 2.0) -> Tuple[Tensor, Tensor]:
    """Ground-truth partners of pixel ``points`` (..., 2) of images ``batch`` (...):
    bilinear in ``coords`` (B, H, W, 2); ``ok`` where every neighbour with non-zero weight
    is valid and those neighbours' partners lie within ``max_spread`` pixels of each other.
    Integer pixels read their own entry exactly."""
    _, h, w, _ = coords.shape
    shape = points.shape[:-1]
    p = points.reshape(-1, 2).to(torch.float64)
    bi = batch.reshape(-1).long()
    x, y = p[:, 0], p[:, 1]
    inside = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    x, y = x.clamp(0, w - 1), y.clamp(0, h - 1)
    x0, y0 = x.floor().long(), y.floor().long()
    fx, fy = x - x0, y - y0
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    corners = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)),
               (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy)]
    acc = torch.zeros(p.shape[0], 2, dtype=torch.float64, device=p.device)
    ok = inside.clone()
    vals = []
    for yy, xx, wt in corners:
        c = coords[bi, yy, xx].to(torch.float64)
        used = wt > 0
        ok &= ~used | valid[bi, yy, xx]
        acc += c * wt[:, None]
        vals.append((c, used))
    for c, used in vals:
        dev = (c - acc).norm(dim=-1)
        ok &= ~used | (dev <= max_spread)
    return acc.to(coords.dtype).reshape(*shape, 2), ok.reshape(shape)


@dataclass
class MatchTargets:
    """Supervision of one batch of pairs.

    ``coarse_j`` (B, L0): the 1/8 cell of image1 that most pixels of each cell of image0
    map to (−1: none). ``b, i, j`` (M,): the supervised coarse pairs (``coarse_j ≥ 0``).
    For the 64 pixels of each supervised cell of image0: ``fine_gt`` (M, 64, 2) partners,
    ``fine_valid`` (M, 64), ``fine_index`` (M, 64) their pixel in the 10×10 window of
    image1 (−1: outside), ``centers`` (M, 64, 2) the nearest integer pixels (the stage-2
    window centres). ``coords``/``valid``: the dense maps, for :func:`match_errors`.
    """

    coarse_j: Tensor
    b: Tensor
    i: Tensor
    j: Tensor
    fine_gt: Tensor
    fine_valid: Tensor
    fine_index: Tensor
    centers: Tensor
    coords: Tensor
    valid: Tensor


def build_targets(coords: Tensor, valid: Tensor, min_votes: int = 16) -> MatchTargets:
    """:class:`MatchTargets` from dense correspondences ``coords`` (B, H, W, 2) (pixel in
    image1 of each pixel of image0) and ``valid`` (B, H, W).

    The coarse partner of a cell is the cell of image1 that receives most of its valid
    pixels, if at least ``min_votes`` of its 64 pixels go there (else −1: the row is a
    negative). Every pixel keeps its own exact partner for the fine stages."""
    bsz, h, w, _ = coords.shape
    s = COARSE_STRIDE
    hc, wc = h // s, w // s
    l0 = hc * wc
    dev = coords.device
    cells = torch.arange(l0, device=dev)
    px = _cell_pixels(cells, wc, WINDOW, 0, dev)                           # (L0, 64, 2)
    gt = coords[:, px[..., 1], px[..., 0]].to(torch.float64)               # (B, L0, 64, 2)
    ok = valid[:, px[..., 1], px[..., 0]]
    jx = torch.floor((gt[..., 0] + 0.5) / s).long()
    jy = torch.floor((gt[..., 1] + 0.5) / s).long()
    ok = ok & (jx >= 0) & (jx < wc) & (jy >= 0) & (jy < hc)
    target = torch.where(ok, jy * wc + jx, torch.full_like(jx, l0))          # l0: "none"
    votes = torch.zeros(bsz, l0, l0 + 1, device=dev)
    votes.scatter_add_(2, target, torch.ones_like(target, dtype=votes.dtype))
    best, arg = votes[..., :l0].max(-1)
    coarse_j = torch.where(best >= min_votes, arg, torch.full_like(arg, -1))
    b, i = torch.nonzero(coarse_j >= 0, as_tuple=True)
    j = coarse_j[b, i]
    fine_gt = coords[:, px[..., 1], px[..., 0]][b, i]                      # (M, 64, 2)
    fine_valid = valid[:, px[..., 1], px[..., 0]][b, i]
    centers = torch.round(fine_gt.to(torch.float64)).long()
    origin = _cell_pixels(j, wc, 1, -1, dev)                                # (M, 1, 2)
    rel = centers - origin
    n1 = WINDOW + 2
    inside = fine_valid & (rel >= 0).all(-1) & (rel < n1).all(-1)
    fine_index = torch.where(inside, rel[..., 1] * n1 + rel[..., 0],
                             torch.full_like(rel[..., 0], -1))
    return MatchTargets(coarse_j, b, i, j, fine_gt, fine_valid, fine_index, centers,
                        coords, valid)


def coarse_loss(log_conf: Tensor, coarse_j: Tensor, kind: str = "focal",
                alpha: float = 0.25, gamma: float = 2.0, neg_weight: float = 1.0) -> Tensor:
    """Coarse-level loss on the dual-softmax ``log_conf`` (B, L0, L1).

    ``'focal'`` (LoFTR): −α (1−P)^γ log P averaged over the ground-truth entries, plus
    ``neg_weight`` × −(1−α) P^γ log(1−P) summed over the other entries and averaged over
    the rows (cells of image0; rows without ground truth are all negatives, which keeps
    unmatched cells below the threshold); ``'ce'``: −log P at the ground-truth entries.
    """
    pos = coarse_j >= 0
    b, i = torch.nonzero(pos, as_tuple=True)
    if b.numel() == 0:
        return log_conf.sum() * 0.0
    lp = log_conf[b, i, coarse_j[b, i]]
    if kind == "ce":
        return -lp.mean()
    if kind != "focal":
        raise ValueError(f"unknown coarse loss {kind!r}; expected 'focal' or 'ce'")
    p = lp.exp()
    loss_pos = -(alpha * (1 - p).pow(gamma) * lp).mean()
    conf = log_conf.exp().clamp(max=1 - 1e-6)
    neg = torch.ones_like(conf)
    neg[b, i, coarse_j[b, i]] = 0.0
    term = -(1 - alpha) * conf.pow(gamma) * torch.log1p(-conf)
    loss_neg = (term * neg).sum() / (conf.shape[0] * conf.shape[1])   # per row of image0
    return loss_pos + neg_weight * loss_neg


def fine_losses(out: MatcherOutput, targets: MatchTargets, *, neg_weight: float = 1.0,
                gamma: float = 2.0) -> Tuple[Tensor, Tensor]:
    """(stage-1 loss, stage-2 mean Euclidean error in pixels) on the supervised pairs;
    ``out`` must come from the matcher called with ``targets``.

    Stage 1: −log P at each window pixel's ground-truth partner in the 10×10 window, plus
    ``neg_weight`` × the focal negative term −P^γ log(1−P) over every other entry of the
    window's dual softmax (pixels whose partner is outside the window have only
    negatives, so they are not picked). Stage 2: ‖p̂ − p̃‖ at every pixel with ground truth,
    the 3×3 window centred at the pixel nearest p̃."""
    if out.fine_logp is None or out.fine_pred is None:
        raise ValueError("call the matcher with targets= to get the fine outputs")
    logp = out.fine_logp
    idx = targets.fine_index
    sel = idx >= 0
    if sel.any():
        lp = torch.gather(logp, 2, idx.clamp(min=0)[..., None])[..., 0]
        l1 = -(lp[sel]).mean()
    else:
        l1 = logp.sum() * 0.0
    if neg_weight > 0 and logp.numel():
        p = logp.exp().clamp(max=1 - 1e-6)
        # dense weights, not boolean indexing: (M, 64, 100) masks are large
        neg = targets.fine_valid[..., None].to(p.dtype).expand_as(p).clone()
        neg.scatter_(2, idx.clamp(min=0)[..., None], (~sel)[..., None].to(p.dtype) *
                     neg[..., :1])
        term = -(p.pow(gamma) * torch.log1p(-p))
        l1 = l1 + neg_weight * (term * neg).sum() / max(int(sel.sum()), 1)
    v = targets.fine_valid
    if v.any():
        err = (out.fine_pred - targets.fine_gt.to(out.fine_pred.dtype)).norm(dim=-1)
        l2 = err[v].mean()
    else:
        l2 = out.fine_pred.sum() * 0.0
    return l1, l2


def matcher_loss(out: MatcherOutput, targets: MatchTargets, *, coarse: str = "focal",
                 weights: Tuple[float, float, float] = (1.0, 1.0, 1.0),
                 fine_neg_weight: float = 1.0, fine_gamma: float = 2.0
                 ) -> Tuple[Tensor, Dict[str, float]]:
    """Weighted sum of the coarse, fine stage-1 and fine stage-2 losses, and the parts."""
    lc = coarse_loss(out.log_conf, targets.coarse_j, coarse)
    l1, l2 = fine_losses(out, targets, neg_weight=fine_neg_weight, gamma=fine_gamma)
    total = weights[0] * lc + weights[1] * l1 + weights[2] * l2
    return total, {"coarse": float(lc.detach()), "fine1": float(l1.detach()),
                   "fine2": float(l2.detach())}


def match_errors(matches: Matches, coords: Tensor, valid: Tensor,
                 max_spread: float = 2.0) -> Tuple[Tensor, Tensor]:
    """End-point errors ‖p_t − p̃_t(p_r)‖ (B, K) of padded ``matches`` against dense
    ground truth, and where that ground truth exists (``ok`` (B, K))."""
    bsz, k = matches.mask.shape
    bb = torch.arange(bsz, device=coords.device)[:, None].expand(bsz, k)
    gt, ok = correspondence_at(coords, valid, bb, matches.p_r, max_spread)
    err = (matches.p_t.to(gt.dtype) - gt).norm(dim=-1)
    return err, ok & matches.mask


def coarse_accuracy(out: MatcherOutput, targets: MatchTargets) -> Optional[float]:
    """Fraction of predicted coarse matches whose image0 cell has ground truth and is
    paired with its ground-truth cell (None if no such match)."""
    gt = targets.coarse_j[out.b, out.i]
    has = gt >= 0
    if not has.any():
        return None
    return float((gt[has] == out.j[has]).float().mean())
