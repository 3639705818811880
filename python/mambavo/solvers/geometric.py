"""Geometric solvers on numpy arrays, solved by the Rust core (`rust/pnp/`, `rust/twoview.rs`).

* :func:`pnp_ransac` — absolute pose from 3-D–2-D correspondences: P3P (Lambda Twist
  structure) in LO-RANSAC with MSAC scoring, an adaptive number of samples, local
  optimisation and a final Levenberg–Marquardt refinement on the inliers.
* :func:`relative_pose` — two-view initialisation: five-point essential matrix and
  homography, each in LO-RANSAC; ORB-SLAM's rule picks one; the inliers are triangulated and
  a verdict says whether the pair has enough parallax to initialise.
* :func:`triangulate` — two-view triangulation with known poses, with parallax, depth and
  reprojection checks.

Conventions (docs/conventions.md): poses are ``[tx ty tz qx qy qz qw]``; the solvers name
world-to-camera poses ``T_cw`` (a world point X is seen at π(R X + t)); intrinsics are
``[fx fy cx cy]`` in pixels. Arrays may be lists or any real dtype: they are converted to
contiguous float64. Bad input (NaN/inf, wrong shapes, mismatched lengths, fx or fy ≤ 0,
threshold ≤ 0, ...) raises ``ValueError`` or ``TypeError``; geometric failures (too few
points, no consensus, a degenerate configuration) are a ``status``, never an exception, and
then carry no pose (NaN). The GIL is released while the Rust core works. Every solve is
seeded and reproducible.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mambavo import _core
from mambavo.solvers._convert import as_float64

#: Status strings shared by the solvers.
SUCCESS = "success"
TOO_FEW_POINTS = "too_few_points"
NO_CONSENSUS = "no_consensus"
DEGENERATE = "degenerate"


def _real(value, name: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    return float(value)


def _count(value, name: str, minimum: int = 0) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be an integer, got bool")
    try:
        v = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}") from None
    if v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")
    return v


def _seed(value) -> int:
    v = _count(value, "seed")
    if v >= 2**64:
        raise ValueError(f"seed must be < 2**64, got {v}")
    return v


def _optional_intrinsics(value, name: str) -> Optional[np.ndarray]:
    return None if value is None else as_float64(value, name)


@dataclass(frozen=True, eq=False)
class PnPResult:
    """Result of :func:`pnp_ransac`.

    Attributes:
        pose_cw: (7,) world-to-camera pose ``[tx ty tz qx qy qz qw]`` (X_cam = R X + t);
            NaN unless ``success``.
        inliers: (N,) bool, reprojection error below ``threshold_px`` (all False on failure).
        num_inliers: number of inliers.
        iterations: RANSAC samples drawn.
        score: MSAC cost Σ min(‖r‖², τ²) of the pose over all points, in px² (lower is
            better).
        status: ``"success"``, ``"too_few_points"`` (N < 4), ``"no_consensus"`` (no pose has
            more inliers than chance would give) or ``"degenerate"`` (the inliers' pixels
            lie within ``threshold_px`` of one image line: all points coplanar with the
            camera centre, or collinear).
    """

    pose_cw: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    iterations: int
    score: float
    status: str

    @property
    def success(self) -> bool:
        return self.status == SUCCESS


@dataclass(frozen=True, eq=False)
class RelativePoseResult:
    """Result of :func:`relative_pose`.

    Attributes:
        pose_21: (7,) pose of camera 2 relative to camera 1, ``x2 = R x1 + t`` with
            ‖t‖ = 1, as ``[tx ty tz qx qy qz qw]`` (camera 1 is the world); NaN unless
            ``success``. Its translation direction is only meaningful when
            ``enough_parallax``.
        model: ``"essential"``, ``"homography"`` or ``"none"``.
        inliers: (N,) bool, inliers of the chosen model.
        num_inliers: their number.
        points3d: (N, 3) triangulated points in camera 1, in units of the baseline; NaN
            where not ``triangulated``.
        triangulated: (N,) bool: inlier in front of both cameras, reprojection within
            ``max_reprojection_px`` in both views, parallax ≥ ``min_point_parallax_deg``.
        num_triangulated: their number.
        parallax_deg: median parallax of the consistent inliers (degrees).
        enough_parallax: the verdict: not ``ambiguous``, ≥ ``min_triangulated``
            triangulated points, ≥ 90 % of the inliers consistent (reproject well, in front
            or too far to tell) and ``parallax_deg`` ≥ ``min_parallax_deg``.
        ambiguous: another motion explains more than 75 % as many points (e.g. the planar
            two-fold ambiguity); the pose is then one of them.
        score_essential, score_homography: ORB-SLAM's scores S_E and S_H.
        homography_ratio: R_H = S_H / (S_H + S_E).
        iterations: samples drawn by both RANSACs.
        status: ``"success"``, ``"too_few_points"`` (N < 5), ``"no_consensus"`` or
            ``"degenerate"`` (the homography is a pure rotation: no translation).
    """

    pose_21: np.ndarray
    model: str
    inliers: np.ndarray
    num_inliers: int
    points3d: np.ndarray
    triangulated: np.ndarray
    num_triangulated: int
    parallax_deg: float
    enough_parallax: bool
    ambiguous: bool
    score_essential: float
    score_homography: float
    homography_ratio: float
    iterations: int
    status: str

    @property
    def success(self) -> bool:
        return self.status == SUCCESS


@dataclass(frozen=True, eq=False)
class TriangulationResult:
    """Result of :func:`triangulate` (one entry per correspondence).

    Attributes:
        points3d: (N, 3) world points (NaN where the rays are parallel).
        valid: (N,) bool: in front of both cameras, reprojection within
            ``max_reprojection_px`` in both views, parallax ≥ ``min_parallax_deg``.
        parallax_deg: (N,) angle between the two viewing rays at the point.
        depth1, depth2: (N,) depths in cameras 1 and 2.
        reprojection_px: (N,) the larger of the two reprojection errors.
    """

    points3d: np.ndarray
    valid: np.ndarray
    parallax_deg: np.ndarray
    depth1: np.ndarray
    depth2: np.ndarray
    reprojection_px: np.ndarray


def pnp_ransac(
    points3d,
    points2d,
    intrinsics,
    threshold_px: float = 4.0,
    *,
    confidence: float = 0.9999,
    max_iterations: int = 10_000,
    min_iterations: int = 0,
    min_inliers: Optional[int] = None,
    seed: int = 0,
    refine: bool = True,
) -> PnPResult:
    """Robust world-to-camera pose from 3-D–2-D correspondences.

    Args:
        points3d: (N, 3) world points.
        points2d: (N, 2) their pixels.
        intrinsics: (4,) ``[fx fy cx cy]``.
        threshold_px: inlier threshold τ on the reprojection error in pixels (> 0).
        confidence: probability in (0, 1) of drawing at least one all-inlier sample; the
            number of samples adapts to the best inlier ratio w as
            log(1 − confidence) / log(1 − w³).
        max_iterations, min_iterations: bounds on the number of samples.
        min_inliers: inliers a pose needs; ``None`` derives it from the chance that random
            correspondences agree with a wrong pose (image area guessed as 2cx × 2cy), and
            at least 4.
        seed: seed of the sampler (same seed and input, same result).
        refine: final Levenberg–Marquardt refinement on the inliers (local optimisation
            during the search is always on).

    Returns:
        :class:`PnPResult`; ``pose_cw`` maps world to camera.
    """
    out = _core._pnp_ransac(
        as_float64(points3d, "points3d"),
        as_float64(points2d, "points2d"),
        as_float64(intrinsics, "intrinsics"),
        _real(threshold_px, "threshold_px"),
        _real(confidence, "confidence"),
        _count(max_iterations, "max_iterations", 1),
        _count(min_iterations, "min_iterations"),
        None if min_inliers is None else _count(min_inliers, "min_inliers"),
        _seed(seed),
        bool(refine),
    )
    return PnPResult(**out)


def relative_pose(
    points1,
    points2,
    intrinsics,
    *,
    intrinsics2=None,
    threshold_px: float = 2.0,
    confidence: float = 0.9999,
    max_iterations: int = 10_000,
    min_iterations: int = 0,
    min_inliers: Optional[int] = None,
    seed: int = 0,
    refine: bool = True,
    homography_ratio: float = 0.45,
    min_parallax_deg: float = 1.0,
    min_point_parallax_deg: float = 0.5,
    min_triangulated: int = 50,
    max_reprojection_px: Optional[float] = None,
) -> RelativePoseResult:
    """Relative pose of view 2 with respect to view 1, and the initialisation verdict.

    Both models are estimated: the essential matrix by five-point LO-RANSAC (Sampson error,
    threshold τ = ``threshold_px``, ≈ 2σ for pixel noise σ; Levenberg–Marquardt on (R, t)
    as local optimisation and final refinement, the latter with a Cauchy loss of scale τ/2)
    and the homography by four-point
    LO-RANSAC (symmetric transfer error, threshold τ√(5.99/3.84)). ORB-SLAM's scores with
    σ² = τ²/3.84 give R_H = S_H / (S_H + S_E); the homography is chosen when
    R_H > ``homography_ratio``. The candidate motions (4 from E, 8 from H) are scored by
    triangulating the inliers; the best one is refined (H case) and its points returned.

    Args:
        points1, points2: (N, 2) corresponding pixels in views 1 and 2.
        intrinsics: (4,) ``[fx fy cx cy]`` of view 1; ``intrinsics2`` those of view 2
            (default: the same).
        threshold_px: Sampson-error inlier threshold in pixels (> 0).
        confidence, max_iterations, min_iterations, min_inliers, seed, refine: as in
            :func:`pnp_ransac` (samples of 5; the homography RANSAC draws at most as many
            samples as the essential one, and at least 200).
        homography_ratio: R_H above which the homography is chosen.
        min_parallax_deg: median parallax the verdict asks for.
        min_point_parallax_deg: parallax below which a point is not triangulated.
        min_triangulated: triangulated points the verdict asks for.
        max_reprojection_px: reprojection bound of a triangulated point in each view
            (default 2 τ).

    Returns:
        :class:`RelativePoseResult`.
    """
    out = _core._relative_pose(
        as_float64(points1, "points1"),
        as_float64(points2, "points2"),
        as_float64(intrinsics, "intrinsics"),
        _optional_intrinsics(intrinsics2, "intrinsics2"),
        _real(threshold_px, "threshold_px"),
        _real(confidence, "confidence"),
        _count(max_iterations, "max_iterations", 1),
        _count(min_iterations, "min_iterations"),
        None if min_inliers is None else _count(min_inliers, "min_inliers"),
        _seed(seed),
        bool(refine),
        _real(homography_ratio, "homography_ratio"),
        _real(min_parallax_deg, "min_parallax_deg"),
        _real(min_point_parallax_deg, "min_point_parallax_deg"),
        _count(min_triangulated, "min_triangulated"),
        None if max_reprojection_px is None else _real(max_reprojection_px, "max_reprojection_px"),
    )
    return RelativePoseResult(**out)


def triangulate(
    points1,
    points2,
    pose1_cw,
    pose2_cw,
    intrinsics,
    *,
    intrinsics2=None,
    max_reprojection_px: float = 4.0,
    min_parallax_deg: float = 1.0,
    refine: bool = True,
) -> TriangulationResult:
    """Triangulates correspondences between two views with known poses.

    Linear (DLT) triangulation, then (``refine``) Gauss–Newton on the reprojection errors in
    pixels of both views.

    Args:
        points1, points2: (N, 2) corresponding pixels.
        pose1_cw, pose2_cw: (7,) world-to-camera poses ``[tx ty tz qx qy qz qw]``.
        intrinsics: (4,) ``[fx fy cx cy]`` of view 1; ``intrinsics2`` of view 2 (default:
            the same).
        max_reprojection_px: reprojection bound of a valid point in each view (> 0).
        min_parallax_deg: parallax below which a point is not valid (≥ 0).
        refine: Gauss–Newton after the linear solution.

    Returns:
        :class:`TriangulationResult`, points in the world frame.
    """
    out = _core._triangulate(
        as_float64(points1, "points1"),
        as_float64(points2, "points2"),
        as_float64(pose1_cw, "pose1_cw"),
        as_float64(pose2_cw, "pose2_cw"),
        as_float64(intrinsics, "intrinsics"),
        _optional_intrinsics(intrinsics2, "intrinsics2"),
        _real(max_reprojection_px, "max_reprojection_px"),
        _real(min_parallax_deg, "min_parallax_deg"),
        bool(refine),
    )
    return TriangulationResult(**out)
