"""SO(3) on unit quaternions ``[qx qy qz qw]`` and rotation vectors φ (docs/conventions.md).

All functions batch over arbitrary leading dimensions (broadcast where two inputs meet),
keep the input dtype and device, and are differentiable with finite gradients at θ = 0,
at tiny angles and up to θ = π. Quaternions are taken as unit (not renormalised) except
in ``so3_from_matrix``, which returns a normalised one.
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import torch
from torch import Tensor

from ._common import (
    angle_coefficient,
    check_matrix,
    check_vector,
    cross,
    eye_like,
    horner,
)

_TERMS = 6  # series terms in θ²; the first one dropped is < 1e-20 relative at θ < 0.1


def _series(term) -> list[float]:
    return [float(term(k)) for k in range(_TERMS)]


# sin(θ/2)/θ and cos(θ/2): the quaternion of exp.
_SIN_HALF_OVER = _series(lambda k: Fraction((-1) ** k, 2 ** (2 * k + 1) * factorial(2 * k + 1)))
_COS_HALF = _series(lambda k: Fraction((-1) ** k, 4**k * factorial(2 * k)))
# A = (1 − cos θ)/θ², B = (θ − sin θ)/θ³ (Jl, the SE(3) V).
_COEF_A = _series(lambda k: Fraction((-1) ** k, factorial(2 * k + 2)))
_COEF_B = _series(lambda k: Fraction((-1) ** k, factorial(2 * k + 3)))
# D = (1 − (θ/2) cot(θ/2))/θ² = −Σ_{n≥1} (−1)^n B_2n θ^{2n−2}/(2n)!  (Jl⁻¹; Bernoulli numbers).
_BERNOULLI_EVEN = [
    Fraction(1, 6),
    Fraction(-1, 30),
    Fraction(1, 42),
    Fraction(-1, 30),
    Fraction(5, 66),
    Fraction(-691, 2730),
]
_COEF_D = _series(lambda k: -((-1) ** (k + 1)) * _BERNOULLI_EVEN[k] / factorial(2 * k + 2))
# 2 atan(x)/x in x² = (|v|/w)²: the log near the identity.
_ATAN_TERMS = 9  # x² < 1e-2: the first one dropped is 2e-18/19
_TWO_ATAN_OVER = [float(Fraction(2 * (-1) ** k, 2 * k + 1)) for k in range(_ATAN_TERMS)]
_LOG_SERIES_RATIO_SQ = 1e-2  # use the series while |v|² < 1e-2 w²


def _coef_a(theta2: Tensor) -> Tensor:
    """(1 − cos θ)/θ², written 2 sin²(θ/2)/θ² against cancellation."""
    return angle_coefficient(theta2, _COEF_A, lambda t, t2: 2.0 * torch.sin(0.5 * t) ** 2 / t2)


def _coef_b(theta2: Tensor) -> Tensor:
    """(θ − sin θ)/θ³."""
    return angle_coefficient(theta2, _COEF_B, lambda t, t2: (t - torch.sin(t)) / (t2 * t))


def _coef_d(theta2: Tensor) -> Tensor:
    """(1 − (θ/2) cot(θ/2))/θ²: the [φ]×² coefficient of Jl⁻¹ (finite for θ < 2π)."""

    def closed(t: Tensor, t2: Tensor) -> Tensor:
        h = 0.5 * t
        return (1.0 - h * torch.cos(h) / torch.sin(h)) / t2

    return angle_coefficient(theta2, _COEF_D, closed)


def so3_hat(phi: Tensor) -> Tensor:
    """Skew matrix [φ]× (..., 3, 3) of φ (..., 3), so that [φ]× w = φ × w."""
    check_vector(phi, 3, "phi")
    x, y, z = phi.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*phi.shape[:-1], 3, 3)


def so3_vee(omega: Tensor) -> Tensor:
    """Inverse of ``so3_hat``: (..., 3, 3) skew matrix -> (..., 3)."""
    check_matrix(omega, 3, 3, "omega")
    return torch.stack([omega[..., 2, 1], omega[..., 0, 2], omega[..., 1, 0]], dim=-1)


def so3_exp(phi: Tensor) -> Tensor:
    """exp: φ (..., 3) -> q (..., 4) = [sin(θ/2) φ/θ, cos(θ/2)].

    Not canonicalised: qw = cos(θ/2) < 0 for θ > π.
    """
    check_vector(phi, 3, "phi")
    theta2 = (phi * phi).sum(-1, keepdim=True)
    k = angle_coefficient(theta2, _SIN_HALF_OVER, lambda t, t2: torch.sin(0.5 * t) / t)
    w = angle_coefficient(theta2, _COS_HALF, lambda t, t2: torch.cos(0.5 * t))
    return torch.cat([k * phi, w], dim=-1)


def so3_log(q: Tensor) -> Tensor:
    """log: q (..., 4) -> φ (..., 3) with θ ∈ [0, π]; q and −q give the same φ.

    φ = v · 2 atan2(|v|, w)/|v| after flipping q to w ≥ 0; the atan2 form is stable at both
    θ → 0 (series in |v|²/w²) and θ → π (w → 0). It is invariant to the scale of q.
    """
    check_vector(q, 4, "q")
    q = torch.where(q[..., 3:4] < 0, -q, q)
    v, w = q[..., :3], q[..., 3:4]
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < _LOG_SERIES_RATIO_SQ * (w * w)
    w_safe = torch.where(small, w, torch.ones_like(w))
    n_safe = torch.where(small, torch.ones_like(n2), n2).sqrt()
    k_small = horner(n2 / (w_safe * w_safe), _TWO_ATAN_OVER) / w_safe
    k_large = 2.0 * torch.atan2(n_safe, w) / n_safe
    return torch.where(small, k_small, k_large) * v


def so3_compose(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b (..., 4), so that R(a ⊗ b) = R(a) R(b)."""
    check_vector(a, 4, "a")
    check_vector(b, 4, "b")
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        dim=-1,
    )


def so3_inverse(q: Tensor) -> Tensor:
    """Inverse (conjugate) of a unit quaternion (..., 4)."""
    check_vector(q, 4, "q")
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def _rotate(q: Tensor, p: Tensor) -> Tensor:
    # R p = p + 2 (w (u × p) + u × (u × p)) for q = [u, w]; no 3×3 matrix needed.
    u, w = q[..., :3], q[..., 3:4]
    c = cross(u, p)
    return p + 2.0 * (w * c + cross(u, c))


def so3_act(q: Tensor, points: Tensor) -> Tensor:
    """Rotate points: q (..., 4), points (..., 3) -> R points (..., 3)."""
    check_vector(q, 4, "q")
    check_vector(points, 3, "points")
    return _rotate(q, points)


def so3_matrix(q: Tensor) -> Tensor:
    """Rotation matrix R (..., 3, 3) of a unit quaternion q (..., 4)."""
    check_vector(q, 4, "q")
    x, y, z, w = q.unbind(-1)
    rows = [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def so3_from_matrix(R: Tensor) -> Tensor:
    """Unit quaternion (..., 4) of a rotation matrix R (..., 3, 3), by Shepperd's method.

    Each element takes the branch of the largest of (trace, R00, R11, R22), i.e. of the
    largest quaternion component, whose square root argument is then ≥ 1; the branch order
    and signs are those of ``rust/lie.rs`` ``SO3::from_matrix`` (no canonical sign), and the
    result is normalised.
    """
    check_matrix(R, 3, 3, "R")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22

    def root(arg: Tensor) -> Tensor:
        # Unselected branches may have arg ≤ 0; clamping keeps them (and their grads) finite.
        return 2.0 * arg.clamp_min(1e-12).sqrt()

    s = root(1.0 + tr)
    cand_w = torch.stack([(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s], -1)
    s = root(1.0 + r00 - r11 - r22)
    cand_x = torch.stack([0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s], -1)
    s = root(1.0 + r11 - r00 - r22)
    cand_y = torch.stack([(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s], -1)
    s = root(1.0 + r22 - r00 - r11)
    cand_z = torch.stack([(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s], -1)

    use_w = (tr > r00) & (tr > r11) & (tr > r22)
    use_x = (r00 >= r11) & (r00 >= r22)
    use_y = r11 >= r22
    q = torch.where(
        use_w[..., None],
        cand_w,
        torch.where(use_x[..., None], cand_x, torch.where(use_y[..., None], cand_y, cand_z)),
    )
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def so3_adjoint(q: Tensor) -> Tensor:
    """Adjoint Ad_R = R (..., 3, 3): R exp(φ) R⁻¹ = exp(R φ)."""
    return so3_matrix(q)


def so3_left_jacobian(phi: Tensor) -> Tensor:
    """Jl(φ) = I + A [φ]× + B [φ]×² (..., 3, 3): exp(φ + δ) ≈ exp(Jl δ) exp(φ)."""
    W = so3_hat(phi)
    theta2 = (phi * phi).sum(-1)[..., None, None]
    return eye_like(phi, 3, phi.shape[:-1]) + _coef_a(theta2) * W + _coef_b(theta2) * (W @ W)


def so3_right_jacobian(phi: Tensor) -> Tensor:
    """Jr(φ) = Jl(−φ) (..., 3, 3): exp(φ + δ) ≈ exp(φ) exp(Jr δ)."""
    check_vector(phi, 3, "phi")
    return so3_left_jacobian(-phi)


def so3_left_jacobian_inv(phi: Tensor) -> Tensor:
    """Jl⁻¹(φ) = I − ½[φ]× + D [φ]×² (..., 3, 3), D = (1 − (θ/2)cot(θ/2))/θ²; singular at θ = 2π."""
    W = so3_hat(phi)
    theta2 = (phi * phi).sum(-1)[..., None, None]
    return eye_like(phi, 3, phi.shape[:-1]) - 0.5 * W + _coef_d(theta2) * (W @ W)


def so3_right_jacobian_inv(phi: Tensor) -> Tensor:
    """Jr⁻¹(φ) = Jl⁻¹(−φ) (..., 3, 3)."""
    check_vector(phi, 3, "phi")
    return so3_left_jacobian_inv(-phi)


__all__ = [
    "so3_hat",
    "so3_vee",
    "so3_exp",
    "so3_log",
    "so3_compose",
    "so3_inverse",
    "so3_act",
    "so3_matrix",
    "so3_from_matrix",
    "so3_adjoint",
    "so3_left_jacobian",
    "so3_right_jacobian",
    "so3_left_jacobian_inv",
    "so3_right_jacobian_inv",
]
