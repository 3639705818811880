"""Bundle adjustment on numpy arrays, solved by the Rust core (`rust/ba/`).

The problem is the paper's eq. 8: min over the free poses T and the points P of
Σ_edges ρ_huber(‖Π(T_j, P_i) − (p + Δp)‖²_w), with the targets `p + Δp` and the diagonal
weights `w` given per edge. Poses are world-to-camera `T_cw` as `[tx ty tz qx qy qz qw]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from mambavo import _core
from mambavo.solvers._convert import as_float64, as_index


@dataclass(frozen=True)
class EdgeJacobians:
    """Jacobians of the pixel residual π(·) − target per edge, at the returned state.

    ``d_host`` (E, 2, 6) and ``d_target`` (E, 2, 6) are w.r.t. left perturbations
    ``T_cw ← exp(δ) T_cw`` of the host and observing poses (``d_host`` is zero for 3-D
    points); ``d_point`` (E, 2, D) w.r.t. the inverse depth (D = 1) or the 3-D point (D = 3).
    """

    d_host: np.ndarray
    d_target: np.ndarray
    d_point: np.ndarray


@dataclass(frozen=True)
class BundleAdjustmentResult:
    poses_cw: np.ndarray
    inverse_depth: Optional[np.ndarray]
    points: Optional[np.ndarray]
    residuals: np.ndarray
    active: np.ndarray
    robust_weight: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    status: str
    jacobians: Optional[EdgeJacobians] = None
    #: How many iterations were chord steps (see ``chord_threshold``).
    chord_steps: int = 0


def bundle_adjust(
    poses_cw,
    intrinsics,
    edge_points,
    edge_frames,
    targets,
    weights=None,
    *,
    n_fixed: int = 1,
    huber=None,
    inverse_depth=None,
    point_hosts=None,
    host_pixels=None,
    points=None,
    depth_prior=None,
    depth_prior_weight=None,
    max_iterations: int = 20,
    initial_lambda: float = 1e-4,
    function_tolerance: float = 1e-10,
    step_tolerance: float = 1e-12,
    min_depth: float = 1e-3,
    max_residual: float = float("inf"),
    linear_solver: str = "auto",
    return_jacobians: bool = False,
    chord_threshold: float = 1e-2,
    weights_xy=None,
) -> BundleAdjustmentResult:
    """Levenberg–Marquardt bundle adjustment with the points eliminated by Schur complement.

    Args:
        poses_cw: (N, 7) world-to-camera poses; the first ``n_fixed`` stay constant (gauge).
        intrinsics: (N, 4) or (4,) pinhole ``[fx fy cx cy]``, per frame or shared.
        edge_points, edge_frames: (E,) integer indices of each observation's point and frame.
        targets: (E, 2) observed pixels (the paper's p + Δp).
        weights: (E, 2) diagonal information per edge, > 0 (default 1).
        weights_xy: (E,) optional off-diagonal information: edge e then has the full
            information ``[[w_x, w_xy], [w_xy, w_y]]`` (positive definite), e.g. the
            structure tensor of its image patch, whose weak axis is where the match is
            unsure (a point on an edge slides along it). Not with ``return_jacobians``.
        huber: None, a scalar or (E,) Huber thresholds on the whitened residual norm (px).
        inverse_depth, point_hosts, host_pixels: (M,), (M,), (M, 2): anchored inverse-depth
            points (DPVO): ρ = 1/z in the host frame at the host pixel. Or instead:
        points: (M, 3) world points.
        depth_prior, depth_prior_weight: (M,) each, inverse-depth points only: a prior
            ``½ w (ρ − ρ₀)²`` per point (e.g. a depth sensor's reading at the host pixel),
            ``w`` in the units of ``weights`` (w = 1/σ_ρ² with σ in the pixel units of w = 1);
            w = 0 leaves a point free (its ρ₀ may then be NaN). Not differentiated by
            :class:`mambavo.ba.DifferentiableBA`.
        max_iterations: LM iterations (each linear solve counts, accepted or not).
        initial_lambda: initial damping, relative to the Hessian diagonal.
        function_tolerance, step_tolerance: convergence on relative cost decrease / step norm.
        min_depth: edges whose point is nearer than this in front of the camera are masked.
        max_residual: edges with a residual norm above this (px) are masked.
        linear_solver: "auto" (dense up to 64 free poses, sparse above), "dense" or "sparse".
        return_jacobians: also return the per-edge Jacobians at the final state.
        chord_threshold: dense reduced systems only (≤ 64 free poses), at light damping
            (λ ≤ 1e-2): when a step's predicted decrease is below this fraction of the cost
            and below 0.05 × the last actual decrease (fast convergence), its factorised
            reduced system is kept and the next steps re-evaluate only cost and gradient
            (chord steps, a lighter pass with no Hessian, GEMM or factorisation); a chord
            step that converges slower, is rejected or masks more edges returns to full
            steps. 0 turns them off.

    Returns:
        A `BundleAdjustmentResult`. ``status`` is "converged", "max_iterations",
        "no_progress" (damping could not find a decrease) or "degenerate" (no active edge).
        Masking rules and cost: see the README's bundle-adjustment section.
    """
    poses_cw = as_float64(poses_cw, "poses_cw")
    if poses_cw.ndim != 2 or poses_cw.shape[-1] != 7:
        raise ValueError(f"poses_cw must have shape (N, 7), got {poses_cw.shape}")
    n = poses_cw.shape[0]
    intrinsics = as_float64(intrinsics, "intrinsics")
    if intrinsics.shape == (4,):
        intrinsics = np.ascontiguousarray(np.broadcast_to(intrinsics, (n, 4)))
    targets = as_float64(targets, "targets")
    n_edges = targets.shape[0] if targets.ndim == 2 else -1
    if weights is None:
        weights = np.ones_like(targets)
    weights = as_float64(weights, "weights")
    if huber is not None:
        if np.ndim(huber) == 0:
            huber = np.full(max(n_edges, 0), huber)
        huber = as_float64(huber, "huber")
    if not isinstance(n_fixed, (int, np.integer)) or isinstance(n_fixed, bool) or n_fixed < 0:
        raise ValueError(f"n_fixed must be a non-negative integer, got {n_fixed!r}")
    if n_fixed > n:
        raise ValueError(f"n_fixed must be ≤ the number of poses ({n}), got {n_fixed}")
    kwargs = dict(
        max_iterations=int(max_iterations),
        initial_lambda=float(initial_lambda),
        function_tolerance=float(function_tolerance),
        step_tolerance=float(step_tolerance),
        min_depth=float(min_depth),
        max_residual=float(max_residual),
        linear_solver=linear_solver,
        return_jacobians=bool(return_jacobians),
        chord_threshold=float(chord_threshold),
    )
    if weights_xy is not None:
        kwargs["weights_xy"] = as_float64(weights_xy, "weights_xy")
    if points is not None:
        kwargs["points"] = as_float64(points, "points")
    if inverse_depth is not None or point_hosts is not None or host_pixels is not None:
        if inverse_depth is None or point_hosts is None or host_pixels is None:
            raise ValueError("inverse_depth, point_hosts and host_pixels must be given together")
        kwargs["inverse_depth"] = as_float64(inverse_depth, "inverse_depth")
        kwargs["point_hosts"] = as_index(point_hosts, "point_hosts")
        kwargs["host_pixels"] = as_float64(host_pixels, "host_pixels")
    if depth_prior is not None or depth_prior_weight is not None:
        if depth_prior is None or depth_prior_weight is None:
            raise ValueError("depth_prior and depth_prior_weight must be given together")
        depth_prior_weight = as_float64(depth_prior_weight, "depth_prior_weight")
        depth_prior = as_float64(depth_prior, "depth_prior")
        if depth_prior.shape == depth_prior_weight.shape:
            # Unweighted entries carry no measurement: NaN there is allowed.
            depth_prior = np.where(depth_prior_weight > 0, depth_prior, 0.0)
        kwargs["depth_prior"] = depth_prior
        kwargs["depth_prior_weight"] = depth_prior_weight
    out = _core.bundle_adjust(
        poses_cw,
        intrinsics,
        int(n_fixed),
        as_index(edge_points, "edge_points"),
        as_index(edge_frames, "edge_frames"),
        targets,
        weights,
        huber,
        **kwargs,
    )
    jac = None
    if return_jacobians:
        jac = EdgeJacobians(out["d_host"], out["d_target"], out["d_point"])
    return BundleAdjustmentResult(
        poses_cw=out["poses_cw"],
        inverse_depth=out.get("inverse_depth"),
        points=out.get("points"),
        residuals=out["residuals"],
        active=out["active"],
        robust_weight=out["robust_weight"],
        initial_cost=out["initial_cost"],
        final_cost=out["final_cost"],
        iterations=out["iterations"],
        status=out["status"],
        jacobians=jac,
        chord_steps=out["chord_steps"],
    )
