"""Private helpers shared by the Lie-group modules: shape checks, series, small linear algebra."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

# Below this angle the trigonometric coefficients switch to their Taylor series. The series
# kept (six terms in θ²) are exact to double precision there; the closed forms above it lose
# at most ~1e-13 relative to cancellation, ~1e-16 in absolute terms once multiplied by [φ]×ᵏ.
SMALL_ANGLE = 0.1
SMALL_ANGLE_SQ = SMALL_ANGLE * SMALL_ANGLE


def check_vector(x: Tensor, n: int, name: str) -> None:
    """Raise unless ``x`` is a tensor of shape (..., n)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")


def check_matrix(x: Tensor, n: int, m: int, name: str) -> None:
    """Raise unless ``x`` is a tensor of shape (..., n, m)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < 2 or x.shape[-2:] != (n, m):
        raise ValueError(f"{name} must have shape (..., {n}, {m}), got {tuple(x.shape)}")


def horner(x: Tensor, coeffs: Sequence[float]) -> Tensor:
    """Evaluate Σ_k coeffs[k] x^k."""
    out = torch.full_like(x, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * x + c
    return out


def angle_coefficient(
    theta2: Tensor,
    series: Sequence[float],
    closed: Callable[[Tensor, Tensor], Tensor],
) -> Tensor:
    """A function of θ given θ², by its series in θ² below SMALL_ANGLE, else ``closed(θ, θ²)``.

    The closed form only ever sees θ ≥ SMALL_ANGLE (masked inputs become 1), so neither branch
    of the ``torch.where`` is infinite and autograd stays finite at θ = 0.
    """
    small = theta2 < SMALL_ANGLE_SQ
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    return torch.where(small, horner(theta2, series), closed(theta2_safe.sqrt(), theta2_safe))


def cross(a: Tensor, b: Tensor) -> Tensor:
    """a × b over the last dimension, broadcasting the leading ones."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def matvec(m: Tensor, v: Tensor) -> Tensor:
    """m v for m (..., n, k) and v (..., k), broadcasting the leading dimensions."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def eye_like(x: Tensor, n: int, batch: Sequence[int]) -> Tensor:
    """Identity (*batch, n, n) with the dtype and device of ``x``."""
    return torch.eye(n, dtype=x.dtype, device=x.device).expand(*batch, n, n)


def blocks(rows: Sequence[Sequence[Tensor]]) -> Tensor:
    """Assemble a block matrix from (..., r_i, c_j) blocks with a common batch shape."""
    return torch.cat([torch.cat(list(row), dim=-1) for row in rows], dim=-2)
