"""Sim(3) on ``[tx ty tz qx qy qz qw s]`` (s > 0) and tangents ζ = [ρ, φ, σ] (docs/conventions.md).

``S = (sR, t)`` acts as ``S·p = s R p + t``; exp(ζ) = (e^σ exp(φ), W(σ, φ) ρ) with
W = ∫₀¹ e^{σu} exp(u[φ]×) du = C I + A [φ]× + B [φ]×². Batched over leading dimensions
(broadcasting where two inputs meet), dtype- and device-preserving, differentiable with finite
gradients from θ = 0 up to θ = π and at σ = 0.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import torch
from torch import Tensor

from ._common import blocks, check_vector, cross, eye_like
from .so3 import _rotate, so3_compose, so3_exp, so3_hat, so3_inverse, so3_log, so3_matrix

# W's A and B use their θ-series below θ = 0.5 (as rust/lie.rs): the first term dropped is
# ≤ 0.25¹¹/24! ≈ 4e-31 relative, and above it the closed forms lose at most ~eps/θ² to cancellation.
_W_SERIES_ANGLE_SQ = 0.25
_W_TERMS = 11
_N_MOMENTS = 2 * _W_TERMS + 1  # h_0 … h_22
# h_n(σ) = ∫₀¹ e^{σu} uⁿ/n! du: power series for |σ| < 1 (24 terms: 1/24! ≈ 2e-24), else the
# forward recurrence h_n = (e^σ/n! − h_{n−1})/σ, which damps errors by 1/|σ| ≤ 1 per step.
_SIGMA_SERIES = 1.0
_SIGMA_TERMS = 24


@lru_cache(maxsize=None)
def _moment_series_matrix(dtype: torch.dtype, device: torch.device) -> Tensor:
    # h_n(σ) = Σ_j σ^j/j! · 1/(n! (n + j + 1)); rows j, columns n.
    rows = [
        [1.0 / (factorial(n) * (n + j + 1)) for n in range(_N_MOMENTS)] for j in range(_SIGMA_TERMS)
    ]
    return torch.tensor(rows, dtype=dtype, device=device)


def _moments(sigma: Tensor) -> Tensor:
    """h_n(σ) for n = 0 … 22: sigma (..., 1) -> (..., 23)."""
    ones = torch.ones_like(sigma)
    series = sigma.abs() < _SIGMA_SERIES
    s = torch.where(series, sigma, torch.zeros_like(sigma))
    powers = [ones]
    for j in range(1, _SIGMA_TERMS):
        powers.append(powers[-1] * s / j)
    h_series = torch.cat(powers, dim=-1) @ _moment_series_matrix(sigma.dtype, sigma.device)

    s = torch.where(series, ones, sigma)
    e = torch.exp(s)
    h = torch.expm1(s) / s
    rec = [h]
    for n in range(1, _N_MOMENTS):
        h = (e / float(factorial(n)) - h) / s
        rec.append(h)
    return torch.where(series, h_series, torch.cat(rec, dim=-1))


def _w_coefficients(sigma: Tensor, theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(C, A, B) of W(σ, φ) = C I + A [φ]× + B [φ]×², for sigma, theta2 (..., 1).

    C = ∫e^{σu}, A = ∫e^{σu} sin(uθ)/θ, B = ∫e^{σu}(1 − cos uθ)/θ² (Sophus ``calcW``).
    Below θ² = 0.25 both are series in θ² over the moments h_n(σ); above, the closed forms
    from ∫₀¹ e^{(σ+iθ)u} du = (e^{σ+iθ} − 1)/(σ + iθ), which has no removable singularity there.
    """
    h = _moments(sigma)
    C = h[..., 0:1]

    small = theta2 < _W_SERIES_ANGLE_SQ
    t2 = torch.where(small, theta2, torch.zeros_like(theta2))
    powers = [torch.ones_like(t2)]
    for _ in range(1, _W_TERMS):
        powers.append(powers[-1] * -t2)
    powers = torch.cat(powers, dim=-1)  # (−θ²)^k
    a_series = (h[..., 1 : 2 * _W_TERMS : 2] * powers).sum(-1, keepdim=True)
    b_series = (h[..., 2 : 2 * _W_TERMS + 1 : 2] * powers).sum(-1, keepdim=True)

    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = t2.sqrt()
    e = torch.exp(sigma)
    im = e * torch.sin(theta)  # e^σ sin θ
    one_minus_re = 2.0 * e * torch.sin(0.5 * theta) ** 2 - torch.expm1(sigma)  # 1 − e^σ cos θ
    den = t2 + sigma * sigma
    a_closed = (im * sigma + one_minus_re * theta) / (theta * den)
    b_closed = (C - (im * theta - one_minus_re * sigma) / den) / t2
    return C, torch.where(small, a_series, a_closed), torch.where(small, b_series, b_closed)


def _split(zeta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    return zeta[..., :3], zeta[..., 3:6], zeta[..., 6:7]


def sim3_hat(zeta: Tensor) -> Tensor:
    """4×4 algebra matrix [[ [φ]× + σI, ρ ], [0, 0]] (..., 4, 4) of ζ = [ρ, φ, σ] (..., 7)."""
    check_vector(zeta, 7, "zeta")
    rho, phi, sigma = _split(zeta)
    top = torch.cat(
        [so3_hat(phi) + sigma[..., None] * eye_like(zeta, 3, zeta.shape[:-1]), rho[..., None]],
        dim=-1,
    )
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], dim=-2)


def sim3_ad(zeta: Tensor) -> Tensor:
    """Algebra adjoint ad_ζ = [[ [φ]× + σI, [ρ]×, −ρ ], [0, [φ]×, 0], [0, 0, 0]] (..., 7, 7)."""
    check_vector(zeta, 7, "zeta")
    rho, phi, sigma = _split(zeta)
    P = so3_hat(phi)
    sI = sigma[..., None] * eye_like(zeta, 3, zeta.shape[:-1])
    Z = torch.zeros_like(P)
    z_col = torch.zeros_like(P[..., :1])
    z_row = torch.zeros_like(P[..., :1, :])
    return blocks(
        [
            [P + sI, so3_hat(rho), -rho[..., None]],
            [Z, P, z_col],
            [z_row, z_row, torch.zeros_like(z_row[..., :1])],
        ]
    )


def sim3_exp(zeta: Tensor) -> Tensor:
    """exp: ζ = [ρ, φ, σ] (..., 7) -> pose (..., 8) = [W(σ, φ) ρ, exp(φ), e^σ]."""
    check_vector(zeta, 7, "zeta")
    rho, phi, sigma = _split(zeta)
    C, A, B = _w_coefficients(sigma, (phi * phi).sum(-1, keepdim=True))
    c = cross(phi, rho)
    t = C * rho + A * c + B * cross(phi, c)
    return torch.cat([t, so3_exp(phi), torch.exp(sigma)], dim=-1)


def _w_matrix(sigma: Tensor, phi: Tensor) -> Tensor:
    C, A, B = _w_coefficients(sigma, (phi * phi).sum(-1, keepdim=True))
    P = so3_hat(phi)
    eye = eye_like(phi, 3, phi.shape[:-1])
    return C[..., None] * eye + A[..., None] * P + B[..., None] * (P @ P)


def sim3_log(pose: Tensor) -> Tensor:
    """log: pose (..., 8) -> ζ = [ρ, φ, σ] (..., 7), θ ∈ [0, π], σ = ln s, ρ = W⁻¹ t.

    W is invertible for θ ≤ π (its eigenvalues C and (e^{σ±iθ} − 1)/(σ ± iθ) are nonzero).
    """
    check_vector(pose, 8, "pose")
    t = pose[..., :3]
    phi = so3_log(pose[..., 3:7])
    sigma = torch.log(pose[..., 7:8])
    rho = torch.linalg.solve(_w_matrix(sigma, phi), t.unsqueeze(-1)).squeeze(-1)
    return torch.cat([rho, phi, sigma], dim=-1)


def sim3_compose(a: Tensor, b: Tensor) -> Tensor:
    """a ∘ b (..., 8) = (s_a s_b R_a R_b, s_a R_a t_b + t_a)."""
    check_vector(a, 8, "a")
    check_vector(b, 8, "b")
    qa, sa = a[..., 3:7], a[..., 7:8]
    t = sa * _rotate(qa, b[..., :3]) + a[..., :3]
    return torch.cat([t, so3_compose(qa, b[..., 3:7]), sa * b[..., 7:8]], dim=-1)


def sim3_inverse(pose: Tensor) -> Tensor:
    """S⁻¹ (..., 8) = (s⁻¹ Rᵀ, −s⁻¹ Rᵀ t)."""
    check_vector(pose, 8, "pose")
    q_inv = so3_inverse(pose[..., 3:7])
    s_inv = 1.0 / pose[..., 7:8]
    return torch.cat([-s_inv * _rotate(q_inv, pose[..., :3]), q_inv, s_inv], dim=-1)


def sim3_act(pose: Tensor, points: Tensor) -> Tensor:
    """S·p = s R p + t: pose (..., 8), points (..., 3) -> (..., 3)."""
    check_vector(pose, 8, "pose")
    check_vector(points, 3, "points")
    return pose[..., 7:8] * _rotate(pose[..., 3:7], points) + pose[..., :3]


def sim3_matrix(pose: Tensor) -> Tensor:
    """Homogeneous 4×4 matrix [[sR, t], [0, 1]] (..., 4, 4)."""
    check_vector(pose, 8, "pose")
    sR = pose[..., 7:8, None] * so3_matrix(pose[..., 3:7])
    top = torch.cat([sR, pose[..., :3].unsqueeze(-1)], dim=-1)
    zero, one = torch.zeros_like(top[..., :1, :3]), torch.ones_like(top[..., :1, :1])
    bottom = torch.cat([zero, one], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def sim3_adjoint(pose: Tensor) -> Tensor:
    """Ad_S = [[sR, [t]× R, −t], [0, R, 0], [0, 0, 1]] (..., 7, 7): S exp(ζ) S⁻¹ = exp(Ad_S ζ)."""
    check_vector(pose, 8, "pose")
    t = pose[..., :3]
    R = so3_matrix(pose[..., 3:7])
    Z = torch.zeros_like(R)
    z_col = torch.zeros_like(R[..., :1])
    z_row = torch.zeros_like(R[..., :1, :])
    return blocks(
        [
            [pose[..., 7:8, None] * R, so3_hat(t) @ R, -t[..., None]],
            [Z, R, z_col],
            [z_row, z_row, torch.ones_like(z_row[..., :1])],
        ]
    )


def sim3_left_jacobian(zeta: Tensor) -> Tensor:
    """Jl(ζ) = Σ_k ad_ζ^k/(k+1)! (..., 7, 7): exp(ζ + δ) ≈ exp(Jl δ) exp(ζ).

    Exact via the top-right block of matrix_exp([[ad_ζ, I], [0, 0]]) (14×14).
    """
    ad = sim3_ad(zeta)
    Z = torch.zeros_like(ad)
    big = blocks([[ad, eye_like(zeta, 7, zeta.shape[:-1])], [Z, Z]])
    return torch.linalg.matrix_exp(big)[..., :7, 7:]


def sim3_right_jacobian(zeta: Tensor) -> Tensor:
    """Jr(ζ) = Jl(−ζ) (..., 7, 7): exp(ζ + δ) ≈ exp(ζ) exp(Jr δ)."""
    check_vector(zeta, 7, "zeta")
    return sim3_left_jacobian(-zeta)


def sim3_left_jacobian_inv(zeta: Tensor) -> Tensor:
    """Jl⁻¹(ζ) (..., 7, 7), by inversion (singular only at θ = 2πk, k ≠ 0)."""
    return torch.linalg.inv(sim3_left_jacobian(zeta))


def sim3_right_jacobian_inv(zeta: Tensor) -> Tensor:
    """Jr⁻¹(ζ) = Jl⁻¹(−ζ) (..., 7, 7)."""
    return torch.linalg.inv(sim3_right_jacobian(zeta))


__all__ = [
    "sim3_hat",
    "sim3_ad",
    "sim3_exp",
    "sim3_log",
    "sim3_compose",
    "sim3_inverse",
    "sim3_act",
    "sim3_matrix",
    "sim3_adjoint",
    "sim3_left_jacobian",
    "sim3_right_jacobian",
    "sim3_left_jacobian_inv",
    "sim3_right_jacobian_inv",
]
