"""Pinhole projection of 3-D and anchored inverse-depth points (docs/conventions.md).

Intrinsics are ``[fx fy cx cy]``; poses are world-to-camera ``T_cw`` (..., 7). Jacobians are
with respect to left perturbations ``T_cw ← exp(δ) T_cw``, δ = [ρ, φ] ∈ se(3). Points with
Pz ≤ 0 are projected anyway (no masking): cheirality is the caller's test.
"""

from __future__ import annotations

from typing import Tuple, Union

import torch
from torch import Tensor

from ._common import check_vector, eye_like, matvec
from .se3 import se3_act, se3_adjoint, se3_compose, se3_inverse
from .so3 import _rotate, so3_hat, so3_matrix


def _pinhole(intrinsics: Tensor, P: Tensor, jacobians: bool) -> Tuple[Tensor, Union[Tensor, None]]:
    """π(P) (..., 2) and, if asked, dπ/dP (..., 2, 3)."""
    fx, fy, cx, cy = intrinsics.unbind(-1)
    iz = 1.0 / P[..., 2]
    x, y = P[..., 0] * iz, P[..., 1] * iz
    pixels = torch.stack([fx * x + cx, fy * y + cy], dim=-1)
    if not jacobians:
        return pixels, None
    o = torch.zeros_like(x)
    dpi = torch.stack(
        [fx * iz, o, -fx * x * iz, o, fy * iz, -fy * y * iz], dim=-1
    ).reshape(*x.shape, 2, 3)
    return pixels, dpi


def _point_perturbation(P: Tensor, w: Tensor) -> Tensor:
    """dP/dδ = [w I, −[P]×] (..., 3, 6) for a homogeneous point [P; w] under T ← exp(δ) T."""
    wI = w[..., None, None] * eye_like(P, 3, P.shape[:-1])
    return torch.cat([wI, -so3_hat(P)], dim=-1)


def project_points(
    pose_cw: Tensor,
    intrinsics: Tensor,
    points: Tensor,
    jacobians: bool = False,
) -> Union[Tensor, Tuple[Tensor, Tensor, Tensor]]:
    """Project world points X into camera T_cw: π(T_cw X).

    Args:
        pose_cw: world-to-camera poses (..., 7).
        intrinsics: ``[fx fy cx cy]`` (..., 4).
        points: world points X (..., 3).
        jacobians: also return the analytic Jacobians.

    Returns:
        ``pixels`` (..., 2) if ``jacobians`` is False, else ``(pixels, J_pose, J_point)`` with
        ``J_pose = dπ/dδ`` (..., 2, 6) for ``T_cw ← exp(δ) T_cw`` (dP/dδ = [I, −[P]×]) and
        ``J_point = dπ/dX`` (..., 2, 3). Leading dimensions broadcast.
    """
    check_vector(pose_cw, 7, "pose_cw")
    check_vector(intrinsics, 4, "intrinsics")
    check_vector(points, 3, "points")
    P = se3_act(pose_cw, points)
    pixels, dpi = _pinhole(intrinsics, P, jacobians)
    if not jacobians:
        return pixels
    J_pose = dpi @ _point_perturbation(P, torch.ones_like(P[..., 0]))
    J_point = dpi @ so3_matrix(pose_cw[..., 3:7])
    return pixels, J_pose, J_point


def project_inverse_depth(
    host_pose_cw: Tensor,
    target_pose_cw: Tensor,
    host_intrinsics: Tensor,
    target_intrinsics: Tensor,
    host_pixels: Tensor,
    inverse_depth: Tensor,
    jacobians: bool = False,
) -> Union[Tuple[Tensor, Tensor], Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """Reproject anchored inverse-depth points from a host frame into a target frame (DPVO).

    With bearing b = [(u − cx_h)/fx_h, (v − cy_h)/fy_h, 1] and T_th = T_tw T_hw⁻¹, the
    homogeneous target point is P = R_th b + ρ t_th, projected with the target intrinsics.

    Args:
        host_pose_cw: host world-to-camera poses T_hw (..., 7).
        target_pose_cw: target world-to-camera poses T_tw (..., 7).
        host_intrinsics, target_intrinsics: ``[fx fy cx cy]`` (..., 4).
        host_pixels: host pixels (u, v) (..., 2).
        inverse_depth: ρ = 1/z in the host camera (...,).
        jacobians: also return the analytic Jacobians.

    Returns:
        ``(pixels, depth)`` if ``jacobians`` is False, else
        ``(pixels, depth, J_host, J_target, J_inverse_depth)``:
        ``pixels`` (..., 2) in the target; ``depth`` = Pz/ρ (...,), the depth in the target
        (±inf at ρ = 0; the sign of Pz is the cheirality test there);
        ``J_host`` (..., 2, 6) and ``J_target`` (..., 2, 6) w.r.t. the left perturbations of
        T_hw and T_tw, from dP/dδ_t = [ρI, −[P]×] and dP/dδ_h = −[ρI, −[P]×] Ad_{T_th};
        ``J_inverse_depth`` (..., 2) from dP/dρ = t_th. Leading dimensions broadcast.
    """
    check_vector(host_pose_cw, 7, "host_pose_cw")
    check_vector(target_pose_cw, 7, "target_pose_cw")
    check_vector(host_intrinsics, 4, "host_intrinsics")
    check_vector(target_intrinsics, 4, "target_intrinsics")
    check_vector(host_pixels, 2, "host_pixels")
    if not isinstance(inverse_depth, torch.Tensor):
        raise TypeError(
            f"inverse_depth must be a torch.Tensor, got {type(inverse_depth).__name__}"
        )

    fx, fy, cx, cy = host_intrinsics.unbind(-1)
    bx = (host_pixels[..., 0] - cx) / fx
    by = (host_pixels[..., 1] - cy) / fy
    b = torch.stack([bx, by, torch.ones_like(bx)], dim=-1)

    T_th = se3_compose(target_pose_cw, se3_inverse(host_pose_cw))
    t_th = T_th[..., :3]
    rho = inverse_depth
    P = _rotate(T_th[..., 3:7], b) + rho[..., None] * t_th
    pixels, dpi = _pinhole(target_intrinsics, P, jacobians)
    depth = P[..., 2] / rho
    if not jacobians:
        return pixels, depth

    rho_b = torch.broadcast_to(rho, P.shape[:-1])
    J_target = dpi @ _point_perturbation(P, rho_b)
    J_host = -(J_target @ se3_adjoint(T_th))
    J_inverse_depth = matvec(dpi, t_th)
    return pixels, depth, J_host, J_target, J_inverse_depth


__all__ = ["project_points", "project_inverse_depth"]
