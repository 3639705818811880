"""SE(3) on poses ``[tx ty tz qx qy qz qw]`` and tangents ξ = [ρ, φ] (docs/conventions.md).

``T = (R, t)`` acts as ``T·p = R p + t``. Batched over leading dimensions (broadcasting where
two inputs meet), dtype- and device-preserving, and differentiable with finite gradients from
θ = 0 up to θ = π.
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import torch
from torch import Tensor

from ._common import angle_coefficient, blocks, check_matrix, check_vector, cross
from .so3 import (
    _TERMS,
    _coef_a,
    _coef_b,
    _coef_d,
    _rotate,
    so3_compose,
    so3_exp,
    so3_from_matrix,
    so3_hat,
    so3_inverse,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    so3_matrix,
)

# Barfoot's Q(ρ, φ) coefficients beyond B = (θ − sin θ)/θ³:
# Q2 = (θ² + 2cos θ − 2)/(2θ⁴) = Σ (−1)^k θ^{2k}/(2k+4)!,
# Q3 = (2θ − 3 sin θ + θ cos θ)/(2θ⁵) = Σ (−1)^k (k+1) θ^{2k}/(2k+5)!.
_COEF_Q2 = [float(Fraction((-1) ** k, factorial(2 * k + 4))) for k in range(_TERMS)]
_COEF_Q3 = [float(Fraction((-1) ** k * (k + 1), factorial(2 * k + 5))) for k in range(_TERMS)]


def _coef_q2(theta2: Tensor) -> Tensor:
    # 2cos θ − 2 = −4 sin²(θ/2) avoids one cancellation.
    return angle_coefficient(
        theta2, _COEF_Q2, lambda t, t2: (t2 - 4.0 * torch.sin(0.5 * t) ** 2) / (2.0 * t2 * t2)
    )


def _coef_q3(theta2: Tensor) -> Tensor:
    return angle_coefficient(
        theta2,
        _COEF_Q3,
        lambda t, t2: (2.0 * t - 3.0 * torch.sin(t) + t * torch.cos(t)) / (2.0 * t2 * t2 * t),
    )


def _split(xi: Tensor) -> tuple[Tensor, Tensor]:
    return xi[..., :3], xi[..., 3:6]


def se3_hat(xi: Tensor) -> Tensor:
    """4×4 algebra matrix [[ [φ]×, ρ ], [0, 0]] (..., 4, 4) of ξ = [ρ, φ] (..., 6)."""
    check_vector(xi, 6, "xi")
    rho, phi = _split(xi)
    top = torch.cat([so3_hat(phi), rho.unsqueeze(-1)], dim=-1)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], dim=-2)


def se3_ad(xi: Tensor) -> Tensor:
    """Algebra adjoint ad_ξ = [[ [φ]×, [ρ]× ], [0, [φ]×]] (..., 6, 6)."""
    check_vector(xi, 6, "xi")
    rho, phi = _split(xi)
    P = so3_hat(phi)
    return blocks([[P, so3_hat(rho)], [torch.zeros_like(P), P]])


def se3_exp(xi: Tensor) -> Tensor:
    """exp: ξ = [ρ, φ] (..., 6) -> pose (..., 7) = [V(φ) ρ, exp(φ)], V = Jl_SO3(φ)."""
    check_vector(xi, 6, "xi")
    rho, phi = _split(xi)
    theta2 = (phi * phi).sum(-1, keepdim=True)
    c = cross(phi, rho)
    t = rho + _coef_a(theta2) * c + _coef_b(theta2) * cross(phi, c)
    return torch.cat([t, so3_exp(phi)], dim=-1)


def se3_log(pose: Tensor) -> Tensor:
    """log: pose (..., 7) -> ξ = [ρ, φ] (..., 6), θ ∈ [0, π], ρ = V⁻¹(φ) t."""
    check_vector(pose, 7, "pose")
    t = pose[..., :3]
    phi = so3_log(pose[..., 3:7])
    theta2 = (phi * phi).sum(-1, keepdim=True)
    c = cross(phi, t)
    rho = t - 0.5 * c + _coef_d(theta2) * cross(phi, c)
    return torch.cat([rho, phi], dim=-1)


def se3_compose(a: Tensor, b: Tensor) -> Tensor:
    """a ∘ b (..., 7) = (R_a R_b, R_a t_b + t_a)."""
    check_vector(a, 7, "a")
    check_vector(b, 7, "b")
    qa = a[..., 3:7]
    return torch.cat([_rotate(qa, b[..., :3]) + a[..., :3], so3_compose(qa, b[..., 3:7])], dim=-1)


def se3_inverse(pose: Tensor) -> Tensor:
    """T⁻¹ (..., 7) = (Rᵀ, −Rᵀ t)."""
    check_vector(pose, 7, "pose")
    q_inv = so3_inverse(pose[..., 3:7])
    return torch.cat([-_rotate(q_inv, pose[..., :3]), q_inv], dim=-1)


def se3_act(pose: Tensor, points: Tensor) -> Tensor:
    """T·p = R p + t: pose (..., 7), points (..., 3) -> (..., 3)."""
    check_vector(pose, 7, "pose")
    check_vector(points, 3, "points")
    return _rotate(pose[..., 3:7], points) + pose[..., :3]


def se3_matrix(pose: Tensor) -> Tensor:
    """Homogeneous 4×4 matrix [[R, t], [0, 1]] (..., 4, 4)."""
    check_vector(pose, 7, "pose")
    top = torch.cat([so3_matrix(pose[..., 3:7]), pose[..., :3].unsqueeze(-1)], dim=-1)
    zero, one = torch.zeros_like(top[..., :1, :3]), torch.ones_like(top[..., :1, :1])
    bottom = torch.cat([zero, one], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def se3_from_matrix(T: Tensor) -> Tensor:
    """Pose (..., 7) of a homogeneous matrix T (..., 4, 4) (rotation by ``so3_from_matrix``)."""
    check_matrix(T, 4, 4, "T")
    return torch.cat([T[..., :3, 3], so3_from_matrix(T[..., :3, :3])], dim=-1)


def se3_adjoint(pose: Tensor) -> Tensor:
    """Ad_T = [[R, [t]× R], [0, R]] (..., 6, 6): T exp(ξ) T⁻¹ = exp(Ad_T ξ)."""
    check_vector(pose, 7, "pose")
    R = so3_matrix(pose[..., 3:7])
    return blocks([[R, so3_hat(pose[..., :3]) @ R], [torch.zeros_like(R), R]])


def _se3_q(rho: Tensor, phi: Tensor) -> Tensor:
    """Barfoot's Q(ρ, φ) (..., 3, 3), the top-right block of the SE(3) left Jacobian."""
    theta2 = (phi * phi).sum(-1)[..., None, None]
    P, Rh = so3_hat(phi), so3_hat(rho)
    PR, RP = P @ Rh, Rh @ P
    PRP = PR @ P
    return (
        0.5 * Rh
        + _coef_b(theta2) * (PR + RP + PRP)
        + _coef_q2(theta2) * (P @ PR + RP @ P - 3.0 * PRP)
        + _coef_q3(theta2) * (PRP @ P + P @ PRP)
    )


def se3_left_jacobian(xi: Tensor) -> Tensor:
    """Jl(ξ) = [[Jl(φ), Q(ρ, φ)], [0, Jl(φ)]] (..., 6, 6): exp(ξ + δ) ≈ exp(Jl δ) exp(ξ)."""
    check_vector(xi, 6, "xi")
    rho, phi = _split(xi)
    J = so3_left_jacobian(phi)
    return blocks([[J, _se3_q(rho, phi)], [torch.zeros_like(J), J]])


def se3_right_jacobian(xi: Tensor) -> Tensor:
    """Jr(ξ) = Jl(−ξ) (..., 6, 6): exp(ξ + δ) ≈ exp(ξ) exp(Jr δ)."""
    check_vector(xi, 6, "xi")
    return se3_left_jacobian(-xi)


def se3_left_jacobian_inv(xi: Tensor) -> Tensor:
    """Jl⁻¹(ξ) = [[Jl⁻¹, −Jl⁻¹ Q Jl⁻¹], [0, Jl⁻¹]] (..., 6, 6), closed form."""
    check_vector(xi, 6, "xi")
    rho, phi = _split(xi)
    Ji = so3_left_jacobian_inv(phi)
    return blocks([[Ji, -(Ji @ _se3_q(rho, phi) @ Ji)], [torch.zeros_like(Ji), Ji]])


def se3_right_jacobian_inv(xi: Tensor) -> Tensor:
    """Jr⁻¹(ξ) = Jl⁻¹(−ξ) (..., 6, 6)."""
    check_vector(xi, 6, "xi")
    return se3_left_jacobian_inv(-xi)


__all__ = [
    "se3_hat",
    "se3_ad",
    "se3_exp",
    "se3_log",
    "se3_compose",
    "se3_inverse",
    "se3_act",
    "se3_matrix",
    "se3_from_matrix",
    "se3_adjoint",
    "se3_left_jacobian",
    "se3_right_jacobian",
    "se3_left_jacobian_inv",
    "se3_right_jacobian_inv",
]
