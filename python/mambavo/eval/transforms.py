"""Small numpy pose helpers: quaternions, SE(3) matrices, rotation angles, Umeyama.

Quaternions are ``[qx qy qz qw]`` (TUM/evo order); poses are ``[tx ty tz qx qy qz qw]``.
All functions accept batches (leading dimensions) unless stated otherwise.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "poses_to_matrices",
    "matrices_to_poses",
    "se3_inverse",
    "orthonormalize",
    "rotation_angle",
    "umeyama",
]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) ``[qx qy qz qw]``.

    Quaternions are normalised first; the arithmetic follows evo's
    ``transformations.quaternion_matrix`` so that results agree bit for bit.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have 4 components, got shape {q.shape}")
    x, y, z, w = (q[..., i] for i in range(4))
    n = w * w + x * x + y * y + z * z
    if np.any(n < np.finfo(np.float64).eps * 4.0):
        raise ValueError("quaternion with (near) zero norm")
    s = np.sqrt(2.0 / n)
    # evo scales q by sqrt(2/n) and takes the outer product; we do the same.
    w, x, y, z = w * s, x * s, y * s, z * s
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - y * y - z * z
    r[..., 0, 1] = x * y - z * w
    r[..., 0, 2] = x * z + y * w
    r[..., 1, 0] = x * y + z * w
    r[..., 1, 1] = 1.0 - x * x - z * z
    r[..., 1, 2] = y * z - x * w
    r[..., 2, 0] = x * z - y * w
    r[..., 2, 1] = y * z + x * w
    r[..., 2, 2] = 1.0 - x * x - y * y
    return r


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (polar factor ``U Vᵀ``) of (..., 3, 3) matrices."""
    r = np.asarray(r, dtype=np.float64)
    flat = r.reshape(-1, 3, 3)
    u, _, vt = np.linalg.svd(flat)
    out = u @ vt
    # A reflection (det < 0) is not a rotation: flip the weakest singular direction.
    bad = np.linalg.det(out) < 0
    if np.any(bad):
        u[bad, :, 2] *= -1.0
        out = u @ vt
    return out.reshape(r.shape)


def _project_if_needed(r: np.ndarray) -> np.ndarray:
    """Replace non-orthogonal matrices by their polar factor, as scipy's ``from_matrix``."""
    r = np.array(r, dtype=np.float64, copy=True)
    flat = r.reshape(-1, 3, 3)
    gram = flat @ np.swapaxes(flat, -1, -2)
    ortho = np.all(np.isclose(gram, np.eye(3), atol=1e-12), axis=(-2, -1))
    if not np.all(ortho):
        flat[~ortho] = orthonormalize(flat[~ortho])
    return flat.reshape(r.shape)


def _markley(r: np.ndarray) -> np.ndarray:
    """Quaternions ``[x y z w]`` (unit) of rotation matrices, Markley's method."""
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    choice = np.argmax(np.stack([r[..., 0, 0], r[..., 1, 1], r[..., 2, 2], tr], -1), -1)
    cases = [
        (1 - tr + 2 * r[..., 0, 0], r[..., 1, 0] + r[..., 0, 1],
         r[..., 2, 0] + r[..., 0, 2], r[..., 2, 1] - r[..., 1, 2]),
        (r[..., 1, 0] + r[..., 0, 1], 1 - tr + 2 * r[..., 1, 1],
         r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0]),
        (r[..., 2, 0] + r[..., 0, 2], r[..., 2, 1] + r[..., 1, 2],
         1 - tr + 2 * r[..., 2, 2], r[..., 1, 0] - r[..., 0, 1]),
        (r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
         r[..., 1, 0] - r[..., 0, 1], 1 + tr),
    ]
    q = np.zeros(r.shape[:-2] + (4,))
    for k, comps in enumerate(cases):
        sel = choice == k
        q[sel] = np.stack(comps, -1)[sel]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[qx qy qz qw]`` with ``qw >= 0`` from (..., 3, 3) matrices.

    Slightly non-orthonormal inputs (KITTI files) are first projected onto SO(3).
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be 3x3, got shape {r.shape}")
    if np.any(np.linalg.det(r) <= 0):
        raise ValueError("rotation matrix with non-positive determinant")
    q = _markley(_project_if_needed(r))
    q[q[..., 3] < 0] *= -1.0
    return q


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """4x4 matrices (N, 4, 4) from poses (N, 7) ``[tx ty tz qx qy qz qw]``."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses must have shape (N, 7), got {poses.shape}")
    m = np.zeros((len(poses), 4, 4))
    m[:, :3, :3] = quat_to_matrix(poses[:, 3:])
    m[:, :3, 3] = poses[:, :3]
    m[:, 3, 3] = 1.0
    return m


def matrices_to_poses(m: np.ndarray) -> np.ndarray:
    """Poses (N, 7) ``[tx ty tz qx qy qz qw]`` from (N, 4, 4) or (N, 3, 4) matrices."""
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"matrices must have shape (N, 4, 4) or (N, 3, 4), got {m.shape}")
    return np.concatenate([m[:, :3, 3], matrix_to_quat(m[:, :3, :3])], axis=1)


def se3_inverse(m: np.ndarray) -> np.ndarray:
    """``[Rᵀ, -Rᵀ t]`` of (..., 4, 4) matrices, even for slightly non-orthonormal R (as evo)."""
    m = np.asarray(m, dtype=np.float64)
    out = np.zeros(m.shape)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Rotation angles in radians, in [0, π], of (..., 3, 3) matrices.

    Same rule as evo (through scipy): non-orthogonal matrices are replaced by their
    polar factor, then the angle is taken from the quaternion, which stays accurate
    for small angles where ``acos((tr R - 1) / 2)`` does not.
    """
    r = np.asarray(r, dtype=np.float64)
    q = _markley(_project_if_needed(r))
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False):
    """Least-squares ``y ≈ s R x + t`` (Umeyama 1991) for (N, 3) point sets.

    Returns ``(R, t, s)``; ``s = 1`` unless ``with_scale``. Follows evo's
    ``umeyama_alignment`` step for step, including its degeneracy check.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(f"point sets must have the same (N, m) shape, got {x.shape} and {y.shape}")
    n, m = x.shape
    if n < 2:
        raise ValueError(f"Umeyama alignment needs at least 2 points, got {n}")
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    sigma_x = np.linalg.norm(x - mean_x) ** 2 / n
    cov = (y - mean_y).T @ (x - mean_x) / n
    u, d, v = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise ValueError("degenerate point configuration: Umeyama alignment is not possible")
    s_mat = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        s_mat[m - 1, m - 1] = -1.0
    rot = u @ s_mat @ v
    scale = float(np.trace(np.diag(d) @ s_mat) / sigma_x) if with_scale else 1.0
    t = mean_y - scale * (rot @ mean_x)
    return rot, t, scale
