"""Training losses of §3.3.

* :func:`pose_loss` — eq. 10: Σ_{τ1,τ2} ‖Log_SE(3)[(T̃_τ1⁻¹ T̃_τ2)⁻¹ (T_τ1⁻¹ T_τ2)]‖ over the
  pairs of frames of a window, with camera-to-world poses ``T_wc`` (the project's
  convention), so T_τ1⁻¹ T_τ2 is the pose of camera τ2 in camera τ1.
* :func:`match_loss` — eq. 11: Σ_{(i,τ)} ‖p̃_τ^i − p_τ^i‖_{w_τ^i}, the Mahalanobis norm
  sqrt(Σ_d w_d (p̃_d − p_d)²) of the refined matches against the ground truth.
* :func:`matcher_pretrain_loss` — the LoFTR-family coarse + fine losses of GIM's matcher
  on image pairs with dense ground truth; the losses themselves live in
  :mod:`mambavo.nets.losses` and are reused here.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from mambavo.geometry import se3_compose, se3_inverse, se3_log
from mambavo.nets.losses import build_targets, matcher_loss

__all__ = ["pose_loss", "pose_errors", "match_loss", "matcher_pretrain_loss", "pair_indices"]


def _tensor(x, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def pair_indices(n: int, pairs: str = "unordered", device=None) -> Tuple[Tensor, Tensor]:
    """Indices (τ1, τ2) of the frame pairs of a window of ``n`` frames: ``'unordered'``
    (τ1 < τ2) or ``'ordered'`` (τ1 ≠ τ2)."""
    if pairs not in ("unordered", "ordered"):
        raise ValueError(f"pairs must be 'unordered' or 'ordered', got {pairs!r}")
    a, b = torch.meshgrid(torch.arange(n, device=device), torch.arange(n, device=device),
                          indexing="ij")
    keep = (a < b) if pairs == "unordered" else (a != b)
    return a[keep], b[keep]


def pose_errors(poses_wc: Tensor, gt_wc: Tensor, pairs: str = "unordered") -> Tensor:
    """The se(3) vectors Log[(T̃_1⁻¹ T̃_2)⁻¹ (T_1⁻¹ T_2)] (P, 6) of every pair (eq. 10)."""
    _tensor(poses_wc, "poses_wc")
    _tensor(gt_wc, "gt_wc")
    if poses_wc.ndim != 2 or poses_wc.shape[-1] != 7 or gt_wc.shape != poses_wc.shape:
        raise ValueError(f"poses_wc and gt_wc must both be (N, 7), got "
                         f"{tuple(poses_wc.shape)} and {tuple(gt_wc.shape)}")
    gt = gt_wc.to(poses_wc.dtype)
    i, j = pair_indices(poses_wc.shape[0], pairs, poses_wc.device)
    rel = se3_compose(se3_inverse(poses_wc[i]), poses_wc[j])
    rel_gt = se3_compose(se3_inverse(gt[i]), gt[j])
    return se3_log(se3_compose(se3_inverse(rel_gt), rel))


def pose_loss(poses_wc: Tensor, gt_wc: Tensor, *, pairs: str = "unordered",
              reduction: str = "sum", eps: float = 1e-12) -> Tensor:
    """Eq. 10 for one window: poses (N, 7) ``[t, q]`` camera-to-world, prediction and
    ground truth. ``reduction``: ``'sum'`` (the paper) or ``'mean'`` over the pairs.
    The norm is smoothed (sqrt(‖ξ‖² + eps)) so its gradient is finite at zero error."""
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    xi = pose_errors(poses_wc, gt_wc, pairs)
    if xi.shape[0] == 0:
        return poses_wc.sum() * 0.0
    norms = torch.sqrt((xi * xi).sum(-1) + eps)
    return norms.sum() if reduction == "sum" else norms.mean()


def match_loss(pred: Tensor, gt: Tensor, weights: Tensor, valid: Optional[Tensor] = None,
               *, normalize_weights: bool = False, max_error: Optional[float] = None,
               reduction: str = "sum", eps: float = 1e-12) -> Tensor:
    """Eq. 11: Σ ‖p̃ − p‖_w over the edges, with ‖r‖_w = sqrt(w_u r_u² + w_v r_v² + eps).

    ``pred``, ``gt`` (..., 2) pixels, ``weights`` (..., 2) w ≥ 0 (GMM's, with gradient),
    ``valid`` (...) edges that have ground truth. ``normalize_weights``: use w / mean(w)
    over the valid edges (keeps the total weight fixed, so the loss cannot be lowered by
    shrinking every w; the relative weights still focus it). ``max_error``: drop edges
    whose error ‖p̃ − p‖ exceeds it (unrecoverable outliers). ``reduction``: ``'sum'``
    (the paper) or ``'mean'`` over the kept edges. The ground truth carries no gradient.
    """
    for name, t in (("pred", pred), ("gt", gt), ("weights", weights)):
        _tensor(t, name)
    if pred.shape != gt.shape or pred.shape != weights.shape or pred.shape[-1] != 2:
        raise ValueError(f"pred, gt and weights must have the same shape (..., 2), got "
                         f"{tuple(pred.shape)}, {tuple(gt.shape)}, {tuple(weights.shape)}")
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    if max_error is not None and max_error <= 0:
        raise ValueError(f"max_error must be > 0, got {max_error}")
    r = gt.detach().to(pred.dtype) - pred
    keep = torch.ones(pred.shape[:-1], dtype=torch.bool, device=pred.device)
    if valid is not None:
        keep = keep & valid.to(torch.bool)
    keep = keep & torch.isfinite(r).all(-1)
    if max_error is not None:
        keep = keep & (r.detach().norm(dim=-1) <= max_error)
    if not bool(keep.any()):
        return (pred.sum() + weights.sum()) * 0.0
    r = r[keep]
    w = weights[keep].to(pred.dtype)
    if normalize_weights:
        w = w / w.mean().clamp(min=eps)
    per_edge = torch.sqrt((w * r * r).sum(-1) + eps)
    return per_edge.sum() if reduction == "sum" else per_edge.mean()


def matcher_pretrain_loss(matcher, image0: Tensor, image1: Tensor, coords: Tensor,
                          valid: Tensor, *, feats0=None, feats1=None, **kwargs
                          ) -> Tuple[Tensor, Dict[str, float]]:
    """GIM pre-training on image pairs: run ``matcher``
    (:class:`~mambavo.nets.matcher.SemiDenseMatcher`) with the targets of the dense ground
    truth ``coords`` (B, H, W, 2) / ``valid`` (B, H, W) and return
    :func:`mambavo.nets.losses.matcher_loss` (coarse focal + fine stage 1 + stage 2)."""
    targets = build_targets(coords, valid)
    out = matcher(image0, image1, feats0=feats0, feats1=feats1, targets=targets)
    return matcher_loss(out, targets, **kwargs)
