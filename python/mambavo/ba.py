"""Differentiable bundle adjustment (paper §3.2, eq. 8; DESIGN.md §4).

Forward: the Rust core runs ``iterations`` Levenberg–Marquardt steps on the window
(no autograd) and returns the state x_K with the per-edge Jacobians and residuals there.
The layer's output is then one more Gauss–Newton step taken in torch from those Jacobians,

    x_out = x_K ⊕ δ(x_K; p + Δp, w),   δ = −(H + λ D)⁻¹ Jᵀ W r,   r = π(x_K) − (p + Δp),

so gradients flow to the targets p + Δp and the weights w through that step: the
"unrolled last step" of DPVO. At a converged x_K (δ ≈ 0) this equals the implicit-function
gradient with the Gauss–Newton Hessian. The Huber factors and the edge masks of x_K are held
constant in the step. Points are anchored inverse depths (D = 1), so the Schur complement's
point block is a scalar.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from mambavo.geometry import se3_compose, se3_exp
from mambavo.solvers import bundle_adjust

ABSOLUTE_DAMPING = 1e-9  # as the Rust solver: keeps S definite for poses without edges


@dataclass
class WindowLinearization:
    """Per-edge quantities at the linearisation point x_K (all tensors, float64)."""

    d_host: Tensor  # (E, 2, 6)
    d_target: Tensor  # (E, 2, 6)
    d_point: Tensor  # (E, 2)
    residual: Tensor  # (E, 2): π(x_K) − targets used by the forward solve
    robust_mask: Tensor  # (E,): Huber factor × active mask


def gauss_newton_step(
    lin: WindowLinearization,
    targets_used: Tensor,
    targets: Tensor,
    weights: Tensor,
    edge_hosts: Tensor,
    edge_frames: Tensor,
    edge_points: Tensor,
    n_poses: int,
    n_points: int,
    n_fixed: int,
    damping: float,
) -> Tuple[Tensor, Tensor]:
    """One damped Gauss–Newton step (δ poses (N−n_fixed, 6), δ inverse depth (M,)).

    Differentiable in ``targets`` and ``weights``: r = residual + (targets_used − targets),
    W = weights × robust_mask. Schur complement on the scalar point blocks, then a dense
    Cholesky solve of the reduced camera system (small windows).
    """
    dtype = lin.residual.dtype
    n_free = n_poses - n_fixed
    if n_free == 0:
        return lin.residual.new_zeros(0, 6), lin.residual.new_zeros(n_points)
    r = lin.residual + (targets_used - targets)
    w = weights.to(dtype) * lin.robust_mask[:, None]
    # Jacobians w.r.t. free poses only; a fixed pose's column is dropped.
    slot_h = edge_hosts - n_fixed
    slot_t = edge_frames - n_fixed
    free_h = (slot_h >= 0) & (edge_hosts != edge_frames)
    free_t = slot_t >= 0
    jh = lin.d_host * free_h[:, None, None]
    jt = lin.d_target * free_t[:, None, None]
    jp = lin.d_point  # (E, 2)
    sh = slot_h.clamp(min=0)
    st = slot_t.clamp(min=0)

    def wt(j):  # Jᵀ W, (E, 6, 2)
        return j.transpose(1, 2) * w[:, None, :]

    wjh, wjt = wt(jh), wt(jt)
    B = torch.zeros(n_free, n_free, 6, 6, dtype=dtype, device=r.device)
    flat = B.view(n_free * n_free, 6, 6)
    flat = flat.index_add(0, sh * n_free + sh, wjh @ jh)
    flat = flat.index_add(0, st * n_free + st, wjt @ jt)
    flat = flat.index_add(0, sh * n_free + st, wjh @ jt)
    flat = flat.index_add(0, st * n_free + sh, wjt @ jh)
    B = flat.view(n_free, n_free, 6, 6).permute(0, 2, 1, 3).reshape(6 * n_free, 6 * n_free)
    g_pose = torch.zeros(n_free, 6, dtype=dtype, device=r.device)
    g_pose = g_pose.index_add(0, sh, (wjh @ r[:, :, None])[..., 0])
    g_pose = g_pose.index_add(0, st, (wjt @ r[:, :, None])[..., 0]).reshape(-1)

    wjp = jp * w  # (E, 2)
    C = torch.zeros(n_points, dtype=dtype, device=r.device).index_add(0, edge_points, (wjp * jp).sum(-1))
    g_point = torch.zeros(n_points, dtype=dtype, device=r.device).index_add(0, edge_points, (wjp * r).sum(-1))
    E = torch.zeros(n_free, n_points, 6, dtype=dtype, device=r.device)
    Ef = E.view(n_free * n_points, 6)
    Ef = Ef.index_add(0, sh * n_points + edge_points, (wjh @ jp[:, :, None])[..., 0])
    Ef = Ef.index_add(0, st * n_points + edge_points, (wjt @ jp[:, :, None])[..., 0])
    E = Ef.view(n_free, n_points, 6).permute(0, 2, 1).reshape(6 * n_free, n_points)

    C_damped = C + damping * C + ABSOLUTE_DAMPING
    C_inv = torch.where(C > 0, 1.0 / C_damped, torch.zeros_like(C))
    diag = torch.diagonal(B)
    S = B - (E * C_inv) @ E.T
    S = S + torch.diag(damping * diag + ABSOLUTE_DAMPING)
    v = g_pose - E @ (C_inv * g_point)
    dpose = torch.linalg.solve(S, -v[:, None])[:, 0]
    dpoint = -C_inv * (g_point + E.T @ dpose)
    return dpose.view(n_free, 6), dpoint


class DifferentiableBA(torch.nn.Module):
    """The window BA layer: Rust forward, torch gradient of the last Gauss–Newton step.

    Args:
        iterations: LM iterations the Rust solver runs before the differentiable step.
        damping: λ of the differentiable step (relative to the Hessian diagonal).
        huber: optional Huber threshold (whitened px) for the Rust iterations.
    """

    def __init__(self, iterations: int = 2, damping: float = 1e-4, huber: Optional[float] = None):
        super().__init__()
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if damping < 0:
            raise ValueError(f"damping must be >= 0, got {damping}")
        self.iterations = iterations
        self.damping = damping
        self.huber = huber

    def forward(
        self,
        poses_cw: Tensor,
        intrinsics: Tensor,
        inverse_depth: Tensor,
        point_hosts: Tensor,
        host_pixels: Tensor,
        edge_points: Tensor,
        edge_frames: Tensor,
        targets: Tensor,
        weights: Tensor,
        n_fixed: int = 1,
    ) -> Tuple[Tensor, Tensor]:
        """Returns the refined poses T_cw (N, 7) and inverse depths (M,), in targets' dtype.

        ``targets`` (E, 2) are the paper's p + Δp and ``weights`` (E, 2) its w; gradients
        reach both. The other inputs are treated as constants.
        """
        for name, t in [("targets", targets), ("weights", weights)]:
            if not isinstance(t, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        n, m = poses_cw.shape[0], inverse_depth.shape[0]

        def np64(t):
            return t.detach().cpu().to(torch.float64).numpy()

        targets_np = np64(targets)
        result = bundle_adjust(
            np64(poses_cw),
            np64(intrinsics),
            edge_points.cpu().numpy(),
            edge_frames.cpu().numpy(),
            targets_np,
            np64(weights),
            n_fixed=n_fixed,
            huber=self.huber,
            inverse_depth=np64(inverse_depth),
            point_hosts=point_hosts.cpu().numpy(),
            host_pixels=np64(host_pixels),
            max_iterations=self.iterations,
            return_jacobians=True,
            # `iterations` Gauss-Newton steps, as trained: a truncated solve is not where
            # chord steps (the same optimum, reached differently) are equivalent.
            chord_threshold=0.0,
        )
        device = targets.device

        def t64(a):
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=torch.float64)

        jac = result.jacobians
        lin = WindowLinearization(
            d_host=t64(jac.d_host),
            d_target=t64(jac.d_target),
            d_point=t64(jac.d_point[..., 0]),
            residual=t64(result.residuals),
            robust_mask=t64(result.robust_weight * result.active),
        )
        edge_points_t = edge_points.to(device=device, dtype=torch.long)
        edge_frames_t = edge_frames.to(device=device, dtype=torch.long)
        edge_hosts = point_hosts.to(device=device, dtype=torch.long)[edge_points_t]
        dpose, dpoint = gauss_newton_step(
            lin,
            t64(targets_np),
            targets.to(torch.float64),
            weights.to(torch.float64),
            edge_hosts,
            edge_frames_t,
            edge_points_t,
            n,
            m,
            n_fixed,
            self.damping,
        )
        poses_k = t64(result.poses_cw)
        free = se3_compose(se3_exp(dpose), poses_k[n_fixed:])
        poses_out = torch.cat([poses_k[:n_fixed], free], dim=0)
        depth_out = t64(result.inverse_depth) + dpoint
        return poses_out.to(targets.dtype), depth_out.to(targets.dtype)
