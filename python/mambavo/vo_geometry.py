"""Numpy geometry of the tracker: poses as 4x4 matrices, projection, triangulation, and
the PnP-RANSAC / two-view solvers.

The solvers are the Rust ones (`mambavo.solvers.pnp_ransac`, `relative_pose`,
`triangulate`) when the installed extension has them; otherwise an OpenCV implementation
with the same inputs and outputs is used (`solver_backend()` says which). Conventions
(docs/conventions.md): ``T_cw`` maps world to camera, poses at the public boundary are
``T_wc`` as ``[tx ty tz qx qy qz qw]``, intrinsics are ``[fx fy cx cy]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from .eval.transforms import matrices_to_poses, poses_to_matrices

__all__ = [
    "to_pose7", "from_pose7", "invert", "project", "bearings", "triangulate_linear",
    "solve_pnp", "solve_two_view", "PnPOutcome", "TwoViewOutcome", "solver_backend",
    "interpolate_pose", "sampson_distance", "rotation_flows", "rotation_only_fit",
    "robust_rotation_only_fit", "rotation_homography", "apply_homography",
    "rotation_angle_deg",
]


# --- poses ------------------------------------------------------------------------------
def to_pose7(T: np.ndarray) -> np.ndarray:
    """4x4 (or N x 4 x 4) -> ``[tx ty tz qx qy qz qw]`` with a unit quaternion, qw >= 0."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        return matrices_to_poses(T[None])[0]
    return matrices_to_poses(T)


def from_pose7(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim == 1:
        return poses_to_matrices(p[None])[0]
    return poses_to_matrices(p)


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def rotation_angle_deg(Ra: np.ndarray, Rb: Optional[np.ndarray] = None):
    """Angle in degrees of the rotation between ``Ra`` and ``Rb`` (of ``Ra`` alone without
    it), over any leading axes: ``trace(Ra Rbᵀ) = Σ Ra ∘ Rb``."""
    Ra = np.asarray(Ra, np.float64)
    t = np.trace(Ra, axis1=-2, axis2=-1) if Rb is None else \
        np.einsum("...ij,...ij->...", Ra, np.asarray(Rb, np.float64))
    return np.degrees(np.arccos(np.clip((t - 1.0) / 2.0, -1.0, 1.0)))


def orthonormalise(T: np.ndarray) -> np.ndarray:
    """Nearest rotation (SVD) in the rotation block; keeps poses exact after compositions."""
    out = np.array(T, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    out[:3, :3] = r
    return out


def interpolate_pose(Ta: np.ndarray, Tb: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction ``s`` of the way from ``Ta`` to ``Tb`` (slerp + lerp)."""
    qa, qb = to_pose7(Ta)[3:], to_pose7(Tb)[3:]
    if np.dot(qa, qb) < 0:
        qb = -qb
    dot = float(np.clip(np.dot(qa, qb), -1.0, 1.0))
    theta = np.arccos(dot)
    if theta < 1e-8:
        q = qa
    else:
        q = (np.sin((1 - s) * theta) * qa + np.sin(s * theta) * qb) / np.sin(theta)
    q /= np.linalg.norm(q)
    t = (1 - s) * Ta[:3, 3] + s * Tb[:3, 3]
    return from_pose7(np.concatenate([t, q]))


# --- projection -------------------------------------------------------------------------
def bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) normalised rays ``[(u - cx)/fx, (v - cy)/fy, 1]``."""
    fx, fy, cx, cy = K
    return np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], 1)


def project(T_cw: np.ndarray, X: np.ndarray, K: np.ndarray):
    """Pixels (N, 2) and depths (N,) of world points ``X`` (N, 3)."""
    fx, fy, cx, cy = K
    P = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([fx * P[:, 0] / z + cx, fy * P[:, 1] / z + cy], 1)
    return uv, z


def dlt_points(b1: np.ndarray, b2: np.ndarray, P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """World points (N, 3) of N pairs of normalised rays ``b1``, ``b2`` (N, 3) seen by the
    world-to-camera ``[R | t]`` rows ``P1``, ``P2``: (3, 4) shared by all pairs or (N, 3, 4)
    per pair. DLT with row-normalised equations, the null vector by SVD; NaN/inf where the
    point is at infinity."""
    P1 = np.broadcast_to(P1, (len(b1), 3, 4))
    P2 = np.broadcast_to(P2, (len(b2), 3, 4))
    A = np.stack([b1[:, 0, None] * P1[:, 2] - P1[:, 0], b1[:, 1, None] * P1[:, 2] - P1[:, 1],
                  b2[:, 0, None] * P2[:, 2] - P2[:, 0], b2[:, 1, None] * P2[:, 2] - P2[:, 1]],
                 1)
    A /= np.linalg.norm(A, axis=2, keepdims=True) + 1e-300
    Xh = np.linalg.svd(A)[2][:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def triangulate_linear(uv1: np.ndarray, uv2: np.ndarray, T1_cw: np.ndarray,
                       T2_cw: np.ndarray, K: np.ndarray):
    """Linear (DLT, normalised coordinates) triangulation of N pairs, vectorised.

    Returns world points (N, 3), depths in both views, the parallax angle (degrees) and
    the larger reprojection error (pixels)."""
    X = dlt_points(bearings(uv1, K), bearings(uv2, K), T1_cw[:3], T2_cw[:3])
    uv1p, z1 = project(T1_cw, X, K)
    uv2p, z2 = project(T2_cw, X, K)
    err = np.maximum(np.linalg.norm(uv1p - uv1, axis=1), np.linalg.norm(uv2p - uv2, axis=1))
    c1, c2 = invert(T1_cw)[:3, 3], invert(T2_cw)[:3, 3]
    r1, r2 = X - c1, X - c2
    with np.errstate(divide="ignore", invalid="ignore"):
        cosang = np.sum(r1 * r2, 1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1))
    parallax = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    bad = ~np.all(np.isfinite(X), axis=1)
    err[bad] = np.inf
    parallax[bad] = 0.0
    z1[bad] = -1.0
    z2[bad] = -1.0
    return X, z1, z2, parallax, err


def sampson_distance(uv1: np.ndarray, uv2: np.ndarray, T_21: np.ndarray, K: np.ndarray):
    """Sampson distance in pixels of pairs under the relative pose ``x2 = R x1 + t``."""
    t = T_21[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ T_21[:3, :3]
    fx, fy, cx, cy = K
    Kinv = np.array([[1 / fx, 0, -cx / fx], [0, 1 / fy, -cy / fy], [0, 0, 1]])
    F = Kinv.T @ E @ Kinv
    x1 = np.c_[uv1, np.ones(len(uv1))]
    x2 = np.c_[uv2, np.ones(len(uv2))]
    Fx1 = x1 @ F.T
    Ftx2 = x2 @ F
    num = np.sum(x2 * Fx1, 1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(num / np.maximum(den, 1e-300))


# --- solvers ----------------------------------------------------------------------------
def rotation_only_fit(uv1: np.ndarray, uv2: np.ndarray, K) -> np.ndarray:
    """The rotation ``R`` (3x3) that best maps the bearings of ``uv1`` onto those of
    ``uv2`` (``b2 ≈ R b1``, least squares on unit bearings: Kabsch), i.e. the pair's motion
    if the camera only turned."""
    K = np.asarray(K, np.float64)
    uv1, uv2 = np.asarray(uv1, np.float64), np.asarray(uv2, np.float64)
    if uv1.ndim != 2 or uv1.shape[1] != 2 or uv2.shape != uv1.shape:
        raise ValueError(f"uv1 and uv2 must both be (N, 2) arrays; got uv1 {uv1.shape}, "
                         f"uv2 {uv2.shape}")
    if len(uv1) < 3:
        raise ValueError(f"a rotation-only fit needs at least 3 pairs, got {len(uv1)}")
    b1, b2 = bearings(uv1, K), bearings(uv2, K)
    n1 = b1 / np.linalg.norm(b1, axis=1, keepdims=True)
    n2 = b2 / np.linalg.norm(b2, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(n2.T @ n1)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def robust_rotation_only_fit(uv1: np.ndarray, uv2: np.ndarray, K, min_pairs: int):
    """:func:`rotation_only_fit` in two passes, the second without the pairs the first
    leaves more than 3 px (or 3x the median) off. Returns ``(R, good)``: ``good`` marks the
    pairs the second pass kept; with fewer than ``min_pairs`` of them ``R`` is the first
    pass's."""
    K = np.asarray(K, np.float64)
    R = rotation_only_fit(uv1, uv2, K)
    e = np.linalg.norm(apply_homography(rotation_homography(R, K), uv1) - uv2, axis=1)
    good = e <= max(3.0, 3.0 * float(np.median(e)))
    if good.sum() >= min_pairs:
        R = rotation_only_fit(uv1[good], uv2[good], K)
    return R, good


def rotation_homography(R: np.ndarray, K) -> np.ndarray:
    """The image homography ``K R K⁻¹`` of a pure camera rotation ``R`` (x2 = R x1)."""
    fx, fy, cx, cy = K
    Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return Km @ np.asarray(R, np.float64) @ np.linalg.inv(Km)


def apply_homography(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) mapped by the 3x3 homography ``H`` (non-finite where a pixel maps to
    infinity)."""
    q = np.c_[uv, np.ones(len(uv))] @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def rotation_flows(uv1: np.ndarray, uv2: np.ndarray, R_21: np.ndarray, K
                    ) -> Tuple[float, float]:
    """Median image motion (px) of the pair ``uv1`` -> ``uv2`` left after compensating
    (a) the best rotation-only fit (least squares on the bearings), (b) the rotation ``R_21``
    (x2 = R x1 + t) of a two-view motion. (b) much larger than (a) means the motion's
    translation stands in for rotation: the small-baseline rotation-translation ambiguity
    (used by the monocular bootstrap, ``init.rotation_ratio``)."""
    K = np.asarray(K, np.float64)
    b1 = bearings(uv1, K)
    R_rot = rotation_only_fit(uv1, uv2, K)

    def residual(R):
        T = np.eye(4)
        T[:3, :3] = R
        e = np.linalg.norm(project(T, b1, K)[0] - uv2, axis=1)
        return float(np.median(np.where(np.isfinite(e), e, np.inf)))

    return residual(R_rot), residual(np.asarray(R_21, np.float64))


def _rust_solvers():
    """`mambavo.solvers` when it and the built extension have PnP and two-view, else None
    (the Python API may be installed before the extension is rebuilt)."""
    from . import _core, solvers

    if all(hasattr(solvers, n) for n in ("pnp_ransac", "relative_pose")) and \
            all(hasattr(_core, n) for n in ("_pnp_ransac", "_relative_pose")):
        return solvers
    return None


def solver_backend() -> str:
    """``"rust"`` when the extension has the PnP/two-view solvers, else ``"opencv"``."""
    return "rust" if _rust_solvers() is not None else "opencv"


@dataclass
class PnPOutcome:
    ok: bool
    T_cw: np.ndarray          # 4x4 (identity when not ok)
    inliers: np.ndarray       # (N,) bool
    num_inliers: int
    status: str


@dataclass
class TwoViewOutcome:
    ok: bool                  # enough parallax to initialise
    T_21: np.ndarray          # 4x4, x2 = R x1 + t, |t| = 1
    inliers: np.ndarray       # (N,) bool, inliers of the model
    points1: np.ndarray       # (N, 3) triangulated points in camera 1 (NaN: none)
    triangulated: np.ndarray  # (N,) bool
    parallax_deg: float
    status: str
    ambiguous: bool = False   # another motion explains the pair about as well (planes)


def two_view_candidates(uv1: np.ndarray, uv2: np.ndarray, K: np.ndarray, thr: float,
                        max_reproj: float):
    """The physically plausible motions of a pair: the essential-matrix solution and
    those of the homography's decomposition (the planar two-fold ambiguity gives two),
    each with its triangulation. Returns a list of (T_21, points1, valid) with distinct
    motions, best supported first."""
    import cv2

    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    p1 = np.ascontiguousarray(uv1, dtype=np.float64)
    p2 = np.ascontiguousarray(uv2, dtype=np.float64)
    cands = []
    try:
        E, mask = cv2.findEssentialMat(p1, p2, Km, method=cv2.USAC_MAGSAC, prob=0.999,
                                       threshold=float(thr))
        if E is not None and E.shape[0] >= 3:
            R1, R2, t = cv2.decomposeEssentialMat(E[:3])
            for R in (R1, R2):
                for sgn in (1.0, -1.0):
                    cands.append((R, sgn * t.reshape(3)))
        H, _ = cv2.findHomography(p1, p2, cv2.RANSAC, float(thr) * 1.25)
        if H is not None:
            _, Rs, ts, _ = cv2.decomposeHomographyMat(H, Km)
            for R, tt in zip(Rs, ts):
                if np.linalg.norm(tt) > 1e-9:
                    cands.append((R, tt.reshape(3) / np.linalg.norm(tt)))
    except cv2.error:
        return []
    out = []
    for R, tt in cands:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tt / max(np.linalg.norm(tt), 1e-12)
        X, z1, z2, par, err = triangulate_linear(p1, p2, np.eye(4), T, K)
        valid = (z1 > 0) & (z2 > 0) & (err < max_reproj)
        if valid.sum() < max(8, 0.6 * len(p1)):
            continue
        if any(_same_motion(T, o[0]) for o in out):
            continue
        out.append((T, X, valid))
    out.sort(key=lambda c: -int(c[2].sum()))
    return out


def solve_pnp(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, threshold_px: float,
              *, min_inliers: int = 6, seed: int = 0) -> PnPOutcome:
    """World-to-camera pose from 3-D-2-D correspondences (RANSAC + refinement)."""
    n = len(points3d)
    none = PnPOutcome(False, np.eye(4), np.zeros(n, bool), 0, "too_few_points")
    if n < max(4, min_inliers):
        return none
    s = _rust_solvers()
    if s is not None:
        r = s.pnp_ransac(points3d, points2d, K, threshold_px=threshold_px,
                         min_inliers=int(min_inliers), seed=int(seed))
        if not r.success or not np.all(np.isfinite(r.pose_cw)):
            return PnPOutcome(False, np.eye(4), np.asarray(r.inliers, bool), 0, r.status)
        return PnPOutcome(True, from_pose7(r.pose_cw), np.asarray(r.inliers, bool),
                          int(r.num_inliers), r.status)
    return _pnp_opencv(points3d, points2d, K, threshold_px, min_inliers, seed)


def _pnp_opencv(X, uv, K, thr, min_inliers, seed) -> PnPOutcome:
    import cv2

    n = len(X)
    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X.astype(np.float64), uv.astype(np.float64), Km, None, iterationsCount=200,
            reprojectionError=float(thr), confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        ok = False
    if not ok or inl is None or len(inl) < min_inliers:
        return PnPOutcome(False, np.eye(4), np.zeros(n, bool), 0, "no_consensus")
    idx = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], Km, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    proj, z = project(T, X, K)
    err = np.linalg.norm(proj - uv, axis=1)
    inliers = (z > 0) & (err < thr)
    if inliers.sum() < min_inliers or not np.all(np.isfinite(T)):
        return PnPOutcome(False, np.eye(4), inliers, 0, "no_consensus")
    return PnPOutcome(True, T, inliers, int(inliers.sum()), "success")


def solve_two_view(uv1: np.ndarray, uv2: np.ndarray, K: np.ndarray, *, threshold_px: float,
                   min_parallax_deg: float, min_triangulated: int,
                   max_reprojection_px: Optional[float] = None, seed: int = 0
                   ) -> TwoViewOutcome:
    """Relative pose of view 2 w.r.t. view 1 and whether it can initialise a map."""
    n = len(uv1)
    fail = TwoViewOutcome(False, np.eye(4), np.zeros(n, bool), np.full((n, 3), np.nan),
                          np.zeros(n, bool), 0.0, "too_few_points")
    if n < 8:
        return fail
    s = _rust_solvers()
    if s is not None:
        r = s.relative_pose(uv1, uv2, K, threshold_px=threshold_px,
                            min_parallax_deg=min_parallax_deg,
                            min_triangulated=int(min_triangulated),
                            max_reprojection_px=max_reprojection_px, seed=int(seed))
        if not r.success or not np.all(np.isfinite(r.pose_21)):
            fail.status = r.status
            return fail
        tri = np.asarray(r.triangulated, bool)
        return TwoViewOutcome(bool(r.enough_parallax), from_pose7(r.pose_21),
                              np.asarray(r.inliers, bool), np.asarray(r.points3d),
                              tri, float(r.parallax_deg), r.status, bool(r.ambiguous))
    return _two_view_opencv(uv1, uv2, K, threshold_px, min_parallax_deg, min_triangulated,
                            max_reprojection_px or 2 * threshold_px, seed)


def _same_motion(Ta: np.ndarray, Tb: np.ndarray) -> bool:
    ang = np.degrees(np.arccos(np.clip(np.dot(Ta[:3, 3], Tb[:3, 3]), -1.0, 1.0)))
    return ang < 5.0 and rotation_angle_deg(Ta[:3, :3], Tb[:3, :3]) < 0.5


def _refine_two_view(T, X, p1, p2, K, sel) -> np.ndarray:
    """Two-view bundle adjustment (Rust) of the motion ``T`` (first camera fixed) and
    the points ``sel``; returns the refined motion with a unit baseline."""
    from .solvers import bundle_adjust

    idx = np.nonzero(sel & np.all(np.isfinite(X), axis=1))[0]
    if len(idx) < 8:
        return T
    m = len(idx)
    poses = np.stack([to_pose7(np.eye(4)), to_pose7(T)])
    e_pt = np.concatenate([np.arange(m), np.arange(m)])
    e_fr = np.concatenate([np.zeros(m, np.int64), np.ones(m, np.int64)])
    tg = np.concatenate([p1[idx], p2[idx]])
    try:
        r = bundle_adjust(poses, K, e_pt, e_fr, tg, n_fixed=1, huber=1.5, points=X[idx],
                          max_iterations=15)
    except ValueError:
        return T
    if r.status == "degenerate" or not np.all(np.isfinite(r.poses_cw)):
        return T
    Tn = from_pose7(r.poses_cw[1])
    nt = np.linalg.norm(Tn[:3, 3])
    if nt < 1e-12:
        return T
    Tn[:3, 3] /= nt
    return Tn


def _two_view_opencv(uv1, uv2, K, thr, min_par, min_tri, max_reproj, seed) -> TwoViewOutcome:
    """Essential matrix (MAGSAC) and homography; every motion either decomposes into is
    scored by triangulation (in front of both cameras, reprojection within
    ``max_reproj``). The pair initialises only when one motion clearly wins (not the planar
    two-fold ambiguity), with enough parallax and triangulated points."""
    import cv2

    n = len(uv1)
    fail = TwoViewOutcome(False, np.eye(4), np.zeros(n, bool), np.full((n, 3), np.nan),
                          np.zeros(n, bool), 0.0, "no_consensus")
    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    cv2.setRNGSeed(int(seed))
    p1 = np.ascontiguousarray(uv1, dtype=np.float64)
    p2 = np.ascontiguousarray(uv2, dtype=np.float64)
    try:
        E, mask = cv2.findEssentialMat(p1, p2, Km, method=cv2.USAC_MAGSAC, prob=0.999,
                                       threshold=float(thr))
    except cv2.error:
        return fail
    if E is None or E.shape[0] < 3 or mask is None:
        return fail
    E = E[:3]
    inl = mask.reshape(-1).astype(bool)
    if inl.sum() < 8:
        return fail
    cands = []
    R1, R2, t = cv2.decomposeEssentialMat(E)
    for R in (R1, R2):
        for sgn in (1.0, -1.0):
            cands.append((R, sgn * t.reshape(3)))
    try:
        H, _ = cv2.findHomography(p1[inl], p2[inl], cv2.RANSAC, float(thr) * 1.25)
    except cv2.error:
        H = None
    if H is not None:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, Km)
        for R, tt in zip(Rs, ts):
            nt = np.linalg.norm(tt)
            if nt > 1e-9:
                cands.append((R, tt.reshape(3) / nt))
    # Distinct physically plausible motions, each refined by a two-view bundle
    # adjustment, compared by their robust cost.
    scored = []
    for R, tt in cands:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tt / max(np.linalg.norm(tt), 1e-12)
        X, z1, z2, par, err = triangulate_linear(p1, p2, np.eye(4), T, K)
        good = inl & (z1 > 0) & (z2 > 0) & (err < max_reproj)
        if good.sum() < max(8, 0.5 * inl.sum()):
            continue
        if any(_same_motion(T, c[0]) for c in scored):
            continue
        T = _refine_two_view(T, X, p1, p2, K, good)
        X, z1, z2, par, err = triangulate_linear(p1, p2, np.eye(4), T, K)
        good = inl & (z1 > 0) & (z2 > 0) & (err < max_reproj)
        cost = float(np.sum(np.minimum(err[inl] ** 2, thr ** 2)))
        scored.append((T, X, par, good, cost))
    if not scored:
        return fail
    scored.sort(key=lambda c: c[4])
    T, X, par, good, best_cost = scored[0]
    floor = 0.05 ** 2 * inl.sum()      # costs this small are noise: no preference
    ambiguous = any(c[4] < 1.5 * best_cost + floor and not _same_motion(T, c[0])
                    for c in scored[1:])
    tri = good & (par >= 0.5 * min_par)
    med = float(np.median(par[good])) if good.any() else 0.0
    enough = (not ambiguous and tri.sum() >= min_tri and med >= min_par and
              good.sum() >= 0.9 * inl.sum())
    pts = np.where(tri[:, None], X, np.nan)
    return TwoViewOutcome(bool(enough), T, inl, pts, tri, med, "success", bool(ambiguous))
