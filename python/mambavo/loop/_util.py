"""Small numpy helpers of the loop-closure package: argument checks and Sim(3) algebra.

Sim(3) elements are stored as ``[tx ty tz qx qy qz qw s]`` (the layout of
``mambavo.solvers.optimize_pose_graph``) and act as ``x ↦ s R x + t``; SE(3) poses are
``[tx ty tz qx qy qz qw]``. Matrices are 4×4 ``[[s R, t], [0, 1]]``.
"""

from __future__ import annotations

import operator
from typing import Optional

import numpy as np

from mambavo.eval.transforms import matrix_to_quat, quat_to_matrix


# --- argument checks ------------------------------------------------------------------------
def check_int(value, name: str, minimum: Optional[int] = None) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be an integer, got bool")
    try:
        v = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}") from None
    if minimum is not None and v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")
    return int(v)


def check_real(value, name: str, minimum: Optional[float] = None, *, strict: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    if minimum is not None and (v <= minimum if strict else v < minimum):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum}, got {v}")
    return v


def as_real_array(value, name: str, shape: Optional[tuple] = None, *, allow_nan: bool = False) -> np.ndarray:
    """Float64 copy of ``value``; ``shape`` may hold ``None`` for free dimensions."""
    if value is None:
        raise TypeError(f"{name} must be an array, got None")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be array-like of numbers: {exc}") from exc
    if arr.dtype == object or arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise TypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    arr = np.array(arr, dtype=np.float64)
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if allow_nan:
        if np.isinf(arr).any():
            raise ValueError(f"{name} must not contain inf")
    elif not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def as_intrinsics(value, name: str = "intrinsics") -> np.ndarray:
    k = as_real_array(value, name).reshape(-1)
    if k.shape != (4,):
        raise ValueError(f"{name} must be [fx, fy, cx, cy], got {k.size} values")
    if k[0] <= 0 or k[1] <= 0:
        raise ValueError(f"{name} must have fx, fy > 0, got {k.tolist()}")
    return k


def as_gray_image(image, name: str = "image") -> np.ndarray:
    """A contiguous H×W uint8 grey image from H×W or H×W×3 (RGB) / H×W×4 uint8 input."""
    import cv2

    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"{name} must have dtype uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    else:
        raise ValueError(f"{name} must be H×W or H×W×3, got shape {image.shape}")
    if gray.shape[0] < 16 or gray.shape[1] < 16:
        raise ValueError(f"{name} is empty or too small ({gray.shape[1]}×{gray.shape[0]} pixels, need ≥ 16×16)")
    return np.ascontiguousarray(gray)


def as_pose(value, name: str = "pose") -> np.ndarray:
    """SE(3) camera-to-world ``[tx ty tz qx qy qz qw]`` from a 4×4 matrix or a 7-vector."""
    arr = as_real_array(value, name)
    if arr.shape == (4, 4):
        r = arr[:3, :3]
        if not np.allclose(arr[3], [0, 0, 0, 1], atol=1e-9):
            raise ValueError(f"{name} must have last row [0, 0, 0, 1]")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
            raise ValueError(f"{name} rotation block is not a rotation matrix")
        return np.concatenate([arr[:3, 3], matrix_to_quat(r)])
    if arr.shape == (7,):
        n = np.linalg.norm(arr[3:])
        if n < 1e-9:
            raise ValueError(f"{name} quaternion has zero norm")
        out = arr.copy()
        out[3:] /= n
        return out
    raise ValueError(f"{name} must be a 4×4 matrix or [tx ty tz qx qy qz qw], got shape {arr.shape}")


# --- Sim(3) -----------------------------------------------------------------------------------
def sim3_to_matrix(p: np.ndarray) -> np.ndarray:
    """(…, 8) ``[t q s]`` or (…, 7) ``[t q]`` (s = 1) → (…, 4, 4)."""
    p = np.asarray(p, dtype=np.float64)
    s = p[..., 7] if p.shape[-1] == 8 else np.ones(p.shape[:-1])
    m = np.zeros(p.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(p[..., 3:7]) * s[..., None, None]
    m[..., :3, 3] = p[..., :3]
    m[..., 3, 3] = 1.0
    return m


def matrix_to_sim3(m: np.ndarray) -> np.ndarray:
    """(…, 4, 4) ``[[s R, t], [0, 1]]`` → (…, 8) ``[t q s]``."""
    m = np.asarray(m, dtype=np.float64)
    a = m[..., :3, :3]
    s = np.cbrt(np.linalg.det(a))
    r = a / s[..., None, None]
    q = matrix_to_quat(r)
    return np.concatenate([m[..., :3, 3], q, s[..., None]], axis=-1)


def sim3_inverse_matrix(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    a = m[..., :3, :3]
    s2 = np.linalg.det(a) ** (2.0 / 3.0)
    a_inv = np.swapaxes(a, -1, -2) / s2[..., None, None]
    out = np.zeros_like(m)
    out[..., :3, :3] = a_inv
    out[..., :3, 3] = -(a_inv @ m[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def sim3_scale(m: np.ndarray) -> np.ndarray:
    return np.cbrt(np.linalg.det(np.asarray(m)[..., :3, :3]))


def transform_points(m: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Apply a 4×4 (Sim(3)) matrix to (N, 3) points."""
    return x @ m[:3, :3].T + m[:3, 3]
