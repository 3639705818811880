"""A start for a bundle adjustment over many frames from their tracks alone, as global
structure-from-motion starts: rotations first (rotation averaging), then the camera centres
and points that those rotations make a linear problem.

On rotation-dominant motion the chained rotation-only fits of consecutive frames are
biased by the translation they ignore (about t / z per frame: 0.07 deg per frame on the
synthetic 2.2 rad/s preset at 640x480, 2-4 deg after 90 frames), and a batch bundle
adjustment started from them (or from a tracker that bootstrapped on a wrong pair) ends in
a minimum several times the cost of the true one. The essential matrix of a pair some
frames apart models the translation, so its rotation is unbiased though noisier (median
0.16 deg at 10 frames apart there); averaging both bounds the drift (max 0.8 deg instead of
3.8). Given the rotations, each observation's world bearing ``b`` must be parallel to
``X - c``: ``(I - b b^T)(X - c) = 0`` is linear in the point ``X`` and the centre ``c``.
Eliminating the points leaves a 3F x 3F quadratic form in the centres whose smallest
eigenvector (first centre at the origin) is the least-squares trajectory up to scale
(the known-rotation problem; Kahl and Hartley 2008, and the linear global-translation
methods of OpenMVG and Theia). From there the bundle adjustment reaches the true minimum
(same preset, seed 4: 0.78 % of the path, where every other start ends at 6-14 %).
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["essential_rotations", "average_rotations", "turned_by_drift",
           "known_rotation_centres"]

#: Relative rotations from essential matrices this many frames apart.
DEFAULT_GAPS = (5, 10, 15)


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors to (..., 3, 3) matrices (Rodrigues)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = w / np.maximum(th[..., 0], 1e-300)
    Kx = np.zeros(w.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    Kx = Kx - np.swapaxes(Kx, -1, -2)
    return np.eye(3) + np.sin(th) * Kx + (1.0 - np.cos(th)) * (Kx @ Kx)


def _so3_log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations to (..., 3) rotation vectors (angles below pi)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.where(th < 1e-8, 0.5, th / (2.0 * np.sin(np.maximum(th, 1e-12))))
    return v * s[..., None]


def essential_rotations(ids: Sequence[np.ndarray], uvs: Sequence[np.ndarray], K,
                        *, gaps: Sequence[int] = DEFAULT_GAPS, threshold_px: float = 0.5,
                        min_tracks: int = 30, seed: int = 0
                        ) -> List[Tuple[int, int, np.ndarray]]:
    """``(a, b, R_ba)`` for frames ``b = a + gap``: the rotation of the essential matrix
    (RANSAC, ``threshold_px``) of their common tracks, ``R_cw,b ≈ R_ba R_cw,a``. Pairs
    with fewer than ``min_tracks`` common tracks, or no solution, are left out."""
    import cv2

    K = np.asarray(K, np.float64)
    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    cv2.setRNGSeed(int(seed))
    out = []
    for gap in gaps:
        for a in range(len(ids) - int(gap)):
            b = a + int(gap)
            _, x, y = np.intersect1d(ids[a], ids[b], return_indices=True)
            if len(x) < max(min_tracks, 8):
                continue
            p1 = np.ascontiguousarray(uvs[a][x], np.float64)
            p2 = np.ascontiguousarray(uvs[b][y], np.float64)
            try:
                E, mask = cv2.findEssentialMat(p1, p2, Km, cv2.RANSAC, 0.999,
                                               float(threshold_px))
                if E is None or E.shape != (3, 3):
                    continue
                _, R, _, _ = cv2.recoverPose(E, p1, p2, Km, mask=mask)
            except cv2.error:
                continue
            if np.all(np.isfinite(R)):
                out.append((a, b, np.asarray(R, np.float64)))
    return out


def average_rotations(R_chain: np.ndarray,
                      pairs: Sequence[Tuple[int, int, np.ndarray]], *,
                      chain_sigma_deg: float = 0.15, pair_sigma_deg: float = 0.25,
                      reject_deg: Sequence[float] = (30.0, 5.0, 2.0)) -> np.ndarray:
    """Rotations ``R_cw`` (F, 3, 3) that agree best, in weighted least squares on the
    rotation vectors of their disagreements, with the consecutive relative rotations of
    ``R_chain`` (each ``chain_sigma_deg``) and the ``pairs`` ``(a, b, R_ba)``
    (``pair_sigma_deg``). One Gauss-Newton step per entry of ``reject_deg``, each leaving
    out the pairs that far (degrees) from the current estimate: first only the wrong
    decompositions (turned by ~180 deg), then tighter, since the chain itself may drift
    by more than a few degrees over a pair's gap. The first frame keeps ``R_chain[0]``."""
    R_chain = np.asarray(R_chain, np.float64)
    F = len(R_chain)
    if F < 2:
        return R_chain.copy()
    meas = [(k, k + 1, R_chain[k + 1] @ R_chain[k].T, chain_sigma_deg, False)
            for k in range(F - 1)]
    meas += [(a, b, R_ba, pair_sigma_deg, True) for a, b, R_ba in pairs]
    a_i = np.array([m[0] for m in meas])
    b_i = np.array([m[1] for m in meas])
    R_m = np.array([m[2] for m in meas])
    w = 1.0 / np.radians(np.array([m[3] for m in meas]))
    robust = np.array([m[4] for m in meas])
    R = R_chain.copy()
    for limit in reject_deg:
        # R_b R_a^T = exp(w_b) D exp(-w_a) = exp(w_b - D w_a) D with D = R_b0 R_a0^T.
        D = np.einsum("nij,nkj->nik", R[b_i], R[a_i])
        e = _so3_log(np.einsum("nij,nkj->nik", R_m, D))
        use = ~robust | (np.degrees(np.linalg.norm(e, axis=1)) <= limit)
        n = int(use.sum())
        A = np.zeros((3 * n, 3 * F))
        rows = 3 * np.arange(n)
        for r in range(3):
            A[rows + r, 3 * b_i[use] + r] = 1.0
            for c in range(3):
                A[rows + r, 3 * a_i[use] + c] = -D[use, r, c]
        A *= np.repeat(w[use], 3)[:, None]
        rhs = (e[use] * w[use, None]).ravel()
        omega = np.linalg.lstsq(A[:, 3:], rhs, rcond=None)[0]
        omega = np.vstack([np.zeros(3), omega.reshape(F - 1, 3)])
        R = np.einsum("nij,njk->nik", _so3_exp(omega), R)
    return R


def turned_by_drift(R_cw: np.ndarray, drift_deg: float) -> np.ndarray:
    """The rotations ``R_cw`` (F, 3, 3) turned, in camera coordinates, about their mean
    turning axis (that of the consecutive relative rotations) by an angle growing linearly
    from 0 at the first frame to ``drift_deg`` at the last: another hypothesis for
    averaged rotations whose error is mostly such a slow drift (the chain's bias, about
    t / z per frame, is about the turning axis). Unchanged when they do not turn."""
    R_cw = np.asarray(R_cw, np.float64)
    F = len(R_cw)
    if F < 2 or drift_deg == 0:
        return R_cw.copy()
    axis = _so3_log(np.einsum("nij,nkj->nik", R_cw[1:], R_cw[:-1])).mean(axis=0)
    norm = float(np.linalg.norm(axis))
    if not norm > 1e-12:
        return R_cw.copy()
    angle = np.radians(float(drift_deg)) * np.arange(F) / (F - 1)
    return np.einsum("nij,njk->nik", _so3_exp(angle[:, None] * (axis / norm)[None]), R_cw)


def known_rotation_centres(R_cw: np.ndarray, frame: np.ndarray, point: np.ndarray,
                           bearing: np.ndarray, *, chunk: int = 4_000_000
                           ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Camera centres (F, 3) and points (P, 3) from the rotations ``R_cw`` and the edges
    (``frame``, ``point``, unit camera ``bearing`` (E, 3)): the least squares of
    ``|(I - b b^T)(X - c)|^2`` with the first centre at the origin and the centres of unit
    norm overall (the smallest eigenvector), its sign the one that puts most points in
    front. Points seen along one direction only are NaN. ``None`` when the problem is
    degenerate (non-finite)."""
    F, P = len(R_cw), int(point.max()) + 1 if len(point) else 0
    if F < 2 or P == 0:
        return None
    bw = np.einsum("nji,nj->ni", R_cw[frame], bearing)            # world bearings
    Q = np.eye(3)[None] - bw[:, :, None] * bw[:, None, :]         # (E, 3, 3) projectors
    M = np.zeros((P, 3, 3))
    np.add.at(M, point, Q)
    # A point seen along (nearly) one direction says nothing about the centres, and its
    # M is singular: it is left out of their problem (X is NaN), which needs no ridge
    # (a ridge biases the form: 1e-9 moved exact centres by 1 %).
    lam = np.linalg.eigvalsh(M)
    informative = lam[:, 0] > 1e-10 * np.maximum(lam[:, 2], 1e-300)
    edge_ok = informative[point]
    if not edge_ok.any():
        return None
    Minv = np.full((P, 3, 3), np.nan)
    Minv[informative] = np.linalg.inv(M[informative])
    frame, point, Q, bw = frame[edge_ok], point[edge_ok], Q[edge_ok], bw[edge_ok]
    # L = sum_j [blockdiag_i(Q_ij) - U_j M_j^-1 U_j^T], U_j the (3F, 3) column of point
    # j's blocks Q_ij. With M_j^-1 = S_j S_j^T the second term is W W^T, W = [U_j S_j]_j,
    # formed densely over chunks of points (BLAS; a loop over each point's pairs of views
    # took 21 s for 300 frames with tracks 60 views long).
    D = np.zeros((F, 3, 3))
    np.add.at(D, frame, Q)
    L = np.zeros((3 * F, 3 * F))
    for i in range(F):
        L[3 * i:3 * i + 3, 3 * i:3 * i + 3] = D[i]
    chol = np.zeros((P, 3, 3))
    chol[informative] = np.linalg.cholesky(Minv[informative])
    G = Q @ chol[point]                                            # (E, 3, 3)
    order = np.argsort(point, kind="stable")
    pts = np.unique(point)
    bounds = np.searchsorted(point[order], pts)                    # each point's first edge
    per = max(1, chunk // (9 * F))
    r3 = np.arange(3)
    for c0 in range(0, len(pts), per):
        c1 = min(c0 + per, len(pts))
        sel = order[bounds[c0]:(bounds[c1] if c1 < len(pts) else len(order))]
        col = np.searchsorted(pts[c0:c1], point[sel])
        rows = np.broadcast_to((3 * frame[sel])[:, None, None] + r3[None, :, None],
                               G[sel].shape)
        cols = np.broadcast_to((3 * col)[:, None, None] + r3[None, None, :], G[sel].shape)
        W = np.zeros((3 * F, 3 * (c1 - c0)))
        W[rows, cols] = G[sel]
        L -= W @ W.T
    L = L[3:, 3:]
    if not np.all(np.isfinite(L)):
        return None
    _, vecs = np.linalg.eigh(0.5 * (L + L.T))
    c = np.vstack([np.zeros(3), vecs[:, 0].reshape(F - 1, 3)])
    rhs = np.zeros((P, 3))
    np.add.at(rhs, point, np.einsum("nij,nj->ni", Q, c[frame]))
    X = np.einsum("pij,pj->pi", Minv, rhs)
    ahead = np.einsum("ni,ni->n", X[point] - c[frame], bw)
    if np.sum(ahead > 0) < np.sum(ahead < 0):
        c, X = -c, -X
    if not np.all(np.isfinite(c)):
        return None
    return c, X
