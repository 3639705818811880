"""Geometric verification of a loop candidate and its Sim(3) constraint.

Method (documented choice: *PnP + scale from the depth ratio*):

1. ORB descriptors of the query keyframe q are matched to those of the candidate c
   (nearest neighbour, Lowe ratio, maximum Hamming distance, one match per candidate
   feature).
2. The matched candidate features that have a depth are lifted to 3-D in c's camera frame
   (``X_c = d K⁻¹ [u v 1]``, in c's own map units) and the Rust PnP-RANSAC
   (`mambavo.solvers.pnp_ransac`: P3P in LO-RANSAC, LM refinement) estimates the rigid
   ``(R, t)`` with ``x_q ~ π(R X_c + t)``. The loop is accepted with at least
   ``min_inliers`` inliers (and an inlier ratio of at least ``min_inlier_ratio``).
3. Monocular maps drift in scale, so q's depths are in other units than c's. For the
   PnP inliers that also have a depth in q, ``s_i = d_q / (R X_c + t)_z``; the scale is the
   median ``s``, and the loop is rejected when fewer than ``min_scale_points`` such points
   exist or their spread (median |log s_i − log s|) exceeds ``max_scale_spread``.

The result is the Sim(3) ``S_qc = (s R, s t)`` mapping c's camera coordinates (c's units) to
q's (q's units): ``X_q = s (R X_c + t)``. Why not 3-D–3-D Umeyama: PnP uses the pixel
measurements of q directly, so its rotation and translation do not suffer q's depth noise,
and it reuses the tested Rust solver; the scale, the only quantity that needs q's depths,
comes from a robust median of per-point ratios.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mambavo.loop._util import as_intrinsics, check_int, check_real
from mambavo.loop.features import match_descriptors
from mambavo.loop.keyframe import Keyframe
from mambavo.eval.transforms import quat_to_matrix

__all__ = ["LoopConstraint", "VerifyConfig", "verify_loop"]


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds of `verify_loop` (see the module docstring)."""

    max_hamming: int = 64
    ratio: float = 0.85
    min_matches: int = 20
    threshold_px: float = 3.0
    min_inliers: int = 25
    min_inlier_ratio: float = 0.25
    min_scale_points: int = 8
    max_scale_spread: float = 0.1
    scale_bounds: tuple = (0.2, 5.0)
    seed: int = 0

    def __post_init__(self):
        check_int(self.max_hamming, "max_hamming", 0)
        check_real(self.ratio, "ratio", 0.0, strict=True)
        check_int(self.min_matches, "min_matches", 4)
        check_real(self.threshold_px, "threshold_px", 0.0, strict=True)
        check_int(self.min_inliers, "min_inliers", 4)
        check_real(self.min_inlier_ratio, "min_inlier_ratio", 0.0)
        check_int(self.min_scale_points, "min_scale_points", 1)
        check_real(self.max_scale_spread, "max_scale_spread", 0.0, strict=True)
        lo, hi = self.scale_bounds
        if not (0 < check_real(lo, "scale_bounds[0]") < check_real(hi, "scale_bounds[1]")):
            raise ValueError(f"scale_bounds must be 0 < lo < hi, got {self.scale_bounds}")
        check_int(self.seed, "seed", 0)


@dataclass(frozen=True, eq=False)
class LoopConstraint:
    """Outcome of `verify_loop`.

    ``sim3_qc``: (8,) ``[t q s]`` with ``X_q = s R X_c + t`` (NaN unless ``success``);
    ``matches`` (K, 2) ``[query_feature, candidate_feature]`` of the descriptor matches used
    by PnP, ``inliers`` (K,) bool; ``scale_spread``: median |log s_i − log s|; ``status``:
    "success", "too_few_matches", "pnp_failed", "too_few_inliers", "no_scale",
    "scale_inconsistent" or "scale_out_of_bounds".
    """

    query_index: int
    match_index: int
    status: str
    sim3_qc: np.ndarray
    num_matches: int
    num_inliers: int
    num_scale_points: int
    scale_spread: float
    matches: np.ndarray
    inliers: np.ndarray

    @property
    def success(self) -> bool:
        return self.status == "success"

    @property
    def scale(self) -> float:
        return float(self.sim3_qc[7])


def _fail(q, c, status, matches=None, inliers=None, n_inl=0, n_scale=0, spread=float("nan")):
    m = np.zeros((0, 2), np.int64) if matches is None else matches
    return LoopConstraint(q.index, c.index, status, np.full(8, np.nan), int(len(m)), int(n_inl), int(n_scale),
                          float(spread), m, np.zeros(len(m), bool) if inliers is None else inliers)


def verify_loop(query: Keyframe, candidate: Keyframe, intrinsics, config: VerifyConfig = VerifyConfig()) -> LoopConstraint:
    """Verifies the loop ``query`` ↔ ``candidate`` (both `Keyframe`s seen through the same
    camera ``intrinsics`` ``[fx fy cx cy]``) and estimates its Sim(3) constraint."""
    from mambavo.solvers import pnp_ransac

    for name, kf in (("query", query), ("candidate", candidate)):
        if not isinstance(kf, Keyframe):
            raise TypeError(f"{name} must be a Keyframe, got {type(kf).__name__}")
    if not isinstance(config, VerifyConfig):
        raise TypeError(f"config must be a VerifyConfig, got {type(config).__name__}")
    k = as_intrinsics(intrinsics)
    c_has = candidate.has_depth
    c_idx = np.nonzero(c_has)[0]
    if len(c_idx) < config.min_matches or len(query) < config.min_matches:
        return _fail(query, candidate, "too_few_matches")
    m = match_descriptors(query.descriptors, candidate.descriptors[c_idx], max_distance=config.max_hamming,
                          ratio=config.ratio)
    if len(m) < config.min_matches:
        return _fail(query, candidate, "too_few_matches", matches=np.column_stack([m[:, 0], c_idx[m[:, 1]]]) if len(m) else None)
    matches = np.column_stack([m[:, 0], c_idx[m[:, 1]]])
    xc = candidate.points_local(k)[matches[:, 1]]
    uq = query.keypoints[matches[:, 0]].astype(np.float64)
    res = pnp_ransac(xc, uq, k, config.threshold_px, seed=config.seed)
    if not res.success:
        return _fail(query, candidate, "pnp_failed", matches, res.inliers, res.num_inliers)
    inl = np.asarray(res.inliers, bool)
    n_inl = int(inl.sum())
    if n_inl < config.min_inliers or n_inl < config.min_inlier_ratio * len(matches):
        return _fail(query, candidate, "too_few_inliers", matches, inl, n_inl)
    r = quat_to_matrix(res.pose_cw[3:7])
    t = np.asarray(res.pose_cw[:3], np.float64)
    zq_pred = (xc @ r.T + t)[:, 2]
    dq = query.depths[matches[:, 0]].astype(np.float64)
    ok = inl & np.isfinite(dq) & (dq > 0) & (zq_pred > 0)
    n_scale = int(ok.sum())
    if n_scale < config.min_scale_points:
        return _fail(query, candidate, "no_scale", matches, inl, n_inl, n_scale)
    log_s = np.log(dq[ok] / zq_pred[ok])
    log_med = float(np.median(log_s))
    spread = float(np.median(np.abs(log_s - log_med)))
    if spread > config.max_scale_spread:
        return _fail(query, candidate, "scale_inconsistent", matches, inl, n_inl, n_scale, spread)
    s = float(np.exp(log_med))
    if not (config.scale_bounds[0] <= s <= config.scale_bounds[1]):
        return _fail(query, candidate, "scale_out_of_bounds", matches, inl, n_inl, n_scale, spread)
    sim3 = np.concatenate([s * t, res.pose_cw[3:7], [s]])
    return LoopConstraint(query.index, candidate.index, "success", sim3, len(matches), n_inl, n_scale, spread,
                          matches, inl)
