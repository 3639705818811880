"""The trainable window pipeline: GIM → (PnP) → GMM → differentiable BA (§3.1–3.3).

For a window of W frames with frame 0 as the host (the reference keyframe r):

1. GIM's matcher matches frame 0 with every frame τ = 1 … W−1 (one batch of W−1 pairs).
2. Points: k pixels of frame 0 — the spread top-k of the matched reference pixels, filled
   up with grid pixels — at integer positions, with the depth prior d_r of frame 0.
3. Pose initialisation (eq. 2–3): PnP-RANSAC (Rust) on each pair's matches with the depth
   prior; where it fails the previous frame's pose is kept.
4. Observations p_τ^i: the points reprojected with the initial poses (the Point-Frame
   Graph's edges), tokens F_τ^i = ReLU(Conv1d(concat(G, C))) there (eq. 4).
5. GMM over the frames in order (history fusion, Mamba blocks, RefineHead, GRU; eq. 5–9):
   its last call gives Δp_τ^i and w_τ^i for every edge of the window. With
   ``GMMConfig.corr_radius`` > 0 each frame's tokens also get the local correlation of the
   host pixel's fine feature around p_τ^i (:meth:`GIM.correlation_at`; not in the paper).
6. Differentiable BA (eq. 8) on targets p + Δp with weights w; frame 0 fixed.

Poses are window-local: frame 0 is the world (identity). Gradients reach GIM (through the
tokens) and GMM (through Δp and w); the matches and the PnP are constants.

Mixed precision (``WindowModel.amp``): the networks' layers (backbone, coarse transformer,
fine pyramid, context encoder, token fusion, GMM) run under ``torch.autocast`` with
bfloat16 on the input's device type (CPU or CUDA alike). Everything that computes or reads
pixel coordinates runs in float32 on float32 copies of the maps — the matcher's mutual
nearest neighbours and fine sub-pixel stages, the bilinear sampling of tokens and
correlations (the nets take a coordinate's dtype from its map, and bfloat16's step is
0.5 px at 100 px) — and the PnP, reprojection, losses and the BA stay float64/float32
outside autocast.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Dict

import numpy as np
import torch
from torch import Tensor, nn

from mambavo.ba import DifferentiableBA
from mambavo.geometry import project_inverse_depth, se3_inverse
from mambavo.nets import make_gim, make_gmm
from mambavo.nets.common import FeatureMap
from mambavo.nets.encoders import BackboneFeatures
from mambavo.nets.gim import PairFeatures
from mambavo.nets.losses import build_targets, correspondence_at, matcher_loss
from mambavo.nets.matcher import select_spread

from .data import Window
from .losses import match_loss, pose_loss

__all__ = ["WindowModel", "WindowOutput"]

_IDENTITY7 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@dataclass
class WindowOutput:
    """Everything :meth:`WindowModel.run` computes for a window (N = k points).

    ``poses_wc`` (W, 7) float64 after BA, ``poses_wc_init`` (W, 7) the PnP initialisation;
    ``host_px`` (N, 2), ``point_mask`` (N,), ``inverse_depth`` (N,) the prior;
    ``p_init`` (W−1, N, 2) the initial observations, ``edge_mask`` (W−1, N);
    ``refined`` (W−1, N, 2) = p + Δp, ``weights`` (W−1, N, 2) w; ``pnp_ok`` (W−1,) bool;
    ``num_matches`` per pair; ``matcher`` the matcher's output (with fine supervision when
    targets were given)."""

    poses_wc: Tensor
    poses_wc_init: Tensor
    host_px: Tensor
    point_mask: Tensor
    inverse_depth: Tensor
    p_init: Tensor
    edge_mask: Tensor
    refined: Tensor
    weights: Tensor
    pnp_ok: Tensor
    num_matches: Tensor
    matcher: object


def _grid_pixels(k: int, h: int, w: int, margin: int = 2) -> np.ndarray:
    """About k integer pixels on a regular grid, in a fixed shuffled order."""
    n = max(int(np.ceil(np.sqrt(k * w / h))), 1)
    m = max(int(np.ceil(k / n)), 1)
    xs = np.linspace(margin, w - 1 - margin, n)
    ys = np.linspace(margin, h - 1 - margin, m)
    g = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    order = np.random.default_rng(0).permutation(len(g))
    return np.rint(g[order]).astype(np.float32)


def _slice_feats(f: BackboneFeatures, sl) -> BackboneFeatures:
    return BackboneFeatures(f.x1[sl], f.x2[sl], f.coarse[sl])


def _expand_feats(f: BackboneFeatures, n: int) -> BackboneFeatures:
    return BackboneFeatures(*(t.expand(n, *t.shape[1:]) for t in (f.x1, f.x2, f.coarse)))


class WindowModel(nn.Module):
    """GIM + GMM + differentiable BA for a window (see the module docstring).

    Args:
        net_cfg: :class:`~mambavo.nets.config.NetConfig`.
        k: points per window.
        ba_iterations, ba_damping: of :class:`~mambavo.ba.DifferentiableBA`.
        pnp_threshold_px: RANSAC threshold of the pose initialisation.
        seed: initialisation seed of the networks.
        obs_noise_px: in training mode only, Gaussian noise added to the observations
            p_τ^i before the GMM, with a per-edge σ uniform in [0, obs_noise_px] px
            (clipped at 3σ; 0: none), so that Δp sees both exact and perturbed edges.
    """

    def __init__(self, net_cfg, k: int = 48, ba_iterations: int = 4, ba_damping: float = 1e-4,
                 pnp_threshold_px: float = 2.0, seed: int = 0, obs_noise_px: float = 0.0):
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not obs_noise_px >= 0:
            raise ValueError(f"obs_noise_px must be >= 0, got {obs_noise_px}")
        self.obs_noise_px = float(obs_noise_px)
        self.net_cfg = net_cfg
        self.k = int(k)
        self.pnp_threshold_px = float(pnp_threshold_px)
        self.gim = make_gim(net_cfg, seed=seed)
        self.gmm = make_gmm(net_cfg, seed=seed + 1)
        self.ba = DifferentiableBA(iterations=ba_iterations, damping=ba_damping)
        self.amp = False

    @classmethod
    def from_config(cls, cfg) -> "WindowModel":
        """From a :class:`~mambavo.train.config.TrainConfig`."""
        m = cfg.model
        return cls(cfg.net_config(), m.k, m.ba_iterations, m.ba_damping, m.pnp_threshold_px,
                   cfg.seed, m.obs_noise_px)

    def _autocast(self, device: torch.device):
        """bfloat16 autocast on ``device``'s type when :attr:`amp` (else a no-op)."""
        if self.amp:
            return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _match(self, images: Tensor, targets=None):
        """GIM's matcher on the pairs (frame 0, frame τ). With :attr:`amp` its layers run in
        bfloat16 (the matcher keeps its coordinate stages in float32)."""
        m = self.gim.matcher
        W = images.shape[0]
        with self._autocast(images.device):
            feats = m.extract(images)
            f0 = _expand_feats(_slice_feats(feats, slice(0, 1)), W - 1)
            ft = _slice_feats(feats, slice(1, W))
            return m(images[:1].expand(W - 1, -1, -1, -1), images[1:], feats0=f0, feats1=ft,
                     targets=targets)

    # --- the pieces ------------------------------------------------------------------------
    def _host_points(self, allm, depth: Tensor):
        """(host pixels (N, 2) float32, point mask (N,), inverse depth (N,) float64)."""
        h, w = depth.shape
        k = self.k
        p = allm.p_r.detach().reshape(1, -1, 2)
        conf = allm.conf.detach().reshape(1, -1)
        mask = allm.mask.reshape(1, -1)
        grid = torch.from_numpy(_grid_pixels(k, h, w)).to(depth.device)
        if p.shape[1] > 0:
            idx, ok = select_spread(p, conf, mask, k, (h, w))
            chosen = torch.round(p[0, idx[0]]).float()
            n_have = int(ok[0].sum())
        else:
            chosen, n_have = grid[:0], 0
        px = torch.cat([chosen[:n_have], grid[: k - n_have]], 0)
        if px.shape[0] < k:
            px = torch.cat([px, grid[: k - px.shape[0]]], 0)
        px[:, 0] = px[:, 0].clamp(0, w - 1)
        px[:, 1] = px[:, 1].clamp(0, h - 1)
        d = depth[px[:, 1].long(), px[:, 0].long()].double()
        valid = torch.isfinite(d) & (d > 1e-3)
        inv = torch.where(valid, 1.0 / d.clamp(min=1e-3), torch.ones_like(d))
        return px, valid, inv

    def _pnp(self, allm, depth: np.ndarray, K: np.ndarray, seed: int):
        """Initial T_cw (W, 4, 4) of the window frames (frame 0 = identity)."""
        from mambavo.vo_geometry import solve_pnp

        n_pairs = allm.mask.shape[0]
        h, w = depth.shape
        poses = [np.eye(4)]
        ok = []
        pr = allm.p_r.detach().float().cpu().numpy()
        pt = allm.p_t.detach().float().cpu().numpy()
        mk = allm.mask.cpu().numpy()
        for b in range(n_pairs):
            sel = mk[b]
            uv_r, uv_t = pr[b, sel], pt[b, sel]
            T = None
            if len(uv_r) >= 8:
                ui = np.clip(np.rint(uv_r[:, 0]), 0, w - 1).astype(int)
                vi = np.clip(np.rint(uv_r[:, 1]), 0, h - 1).astype(int)
                z = depth[vi, ui].astype(np.float64)
                good = np.isfinite(z) & (z > 1e-3)
                if good.sum() >= 8:
                    x = (uv_r[good, 0] - K[2]) / K[0] * z[good]
                    y = (uv_r[good, 1] - K[3]) / K[1] * z[good]
                    X = np.stack([x, y, z[good]], -1)
                    res = solve_pnp(X, uv_t[good].astype(np.float64), K,
                                    self.pnp_threshold_px, min_inliers=8, seed=seed + b)
                    if res.ok and np.all(np.isfinite(res.T_cw)):
                        T = res.T_cw
            ok.append(T is not None)
            poses.append(T if T is not None else poses[-1])
        return np.stack(poses), np.array(ok, dtype=bool)

    def run(self, window: Window, *, matcher_targets=None, seed: int = 0,
            geometry: bool = True) -> WindowOutput:
        """The whole pipeline on ``window`` (``geometry=False``: stop after the matcher;
        the pose fields are then the identity)."""
        from mambavo.vo_geometry import to_pose7

        images = window.images
        dev = images.device
        W, _, h, w = images.shape
        if W < 2:
            raise ValueError(f"a window needs at least 2 frames, got {W}")
        K = window.intrinsics.detach().double().cpu().numpy()
        mout = self._match(images, matcher_targets)
        allm = mout.matches
        nm = allm.mask.sum(1)
        if not geometry:
            z = torch.tensor(_IDENTITY7, dtype=torch.float64, device=dev).expand(W, 7)
            e = images.new_zeros(0)
            return WindowOutput(z, z, e, e, e, e, e, e, e, e, nm, mout)
        depth = window.depth.to(dev)
        px, pmask, inv = self._host_points(allm, depth)
        T_cw_init, pnp_ok = self._pnp(allm, depth.cpu().numpy(), K, seed)
        poses_cw0 = torch.as_tensor(np.stack([to_pose7(T) for T in T_cw_init]),
                                    dtype=torch.float64, device=dev)
        Kt = window.intrinsics.to(dev).double()
        ident = poses_cw0[:1].expand(W - 1, 7)
        p_init, zt = project_inverse_depth(ident[:, None], poses_cw0[1:, None], Kt, Kt,
                                           px.double()[None], inv[None])     # (W-1, N, 2)
        inside = ((p_init[..., 0] >= 0) & (p_init[..., 0] <= w - 1) & (p_init[..., 1] >= 0)
                  & (p_init[..., 1] <= h - 1) & torch.isfinite(p_init).all(-1) & (zt > 1e-3))
        edge = inside & pmask[None]
        p_init = torch.where(edge[..., None], p_init, px.double()[None].expand_as(p_init))
        if self.training and self.obs_noise_px > 0:
            # training only: perturbed observations, so that Δp has errors to undo (a
            # match of a front end is off by a few pixels; PnP reprojections much less);
            # σ per edge uniform in [0, obs_noise_px]: exact edges must be left alone
            g = torch.Generator().manual_seed(int(seed) * 7919 + 17)
            noise = torch.randn(p_init.shape, generator=g, dtype=torch.float64)
            sigma = torch.rand(p_init.shape[:-1] + (1,), generator=g, dtype=torch.float64)
            noise = (noise.clamp(-3, 3) * sigma * self.obs_noise_px).to(dev)
            p_init = torch.where(edge[..., None], p_init + noise, p_init)
            p_init[..., 0] = p_init[..., 0].clamp(0, w - 1)
            p_init[..., 1] = p_init[..., 1].clamp(0, h - 1)
        p_init32 = p_init.float()
        with self._autocast(dev):
            ctx = self.gim.context(images).float()     # float32 maps: exact sampling
            pair = PairFeatures(mout.fine0, mout.fine1, FeatureMap(ctx.data[1:], ctx.stride))
            _, _, F_t = self.gim.tokens_at(pair, p_init32, edge)               # (W-1, N, D)
            gcfg = self.gmm.cfg
            corr = (self.gim.correlation_at(pair, px[None].expand(W - 1, -1, -1), p_init32,
                                            gcfg.corr_radius, gcfg.corr_spacing, edge)
                    if gcfg.corr_radius > 0 else None)                       # (W-1, N, S)
            host = PairFeatures(FeatureMap(mout.fine0.data[:1], mout.fine0.stride),
                                FeatureMap(mout.fine0.data[:1], mout.fine0.stride),
                                FeatureMap(ctx.data[:1], ctx.stride))
            _, _, F_0 = self.gim.tokens_at(host, px[None], pmask[None])       # (1, N, D)
            pm = pmask[None]
            H = self.gmm.init_history(F_0, pm)
            out = self.gmm(F_0, H, None, point_mask=pm, edge_mask=pm[..., None])
            H, M = out.history, out.tokens
            cols = [pm]
            for tau in range(1, W):
                cols.append(edge[tau - 1][None])
                em = torch.stack(cols, -1)                                     # (1, N, tau+1)
                past = M[:, :, -self.gmm.cfg.window:] if self.gmm.cfg.window else M[:, :, :0]
                em = em[:, :, -(past.shape[2] + 1):]
                out = self.gmm(F_t[tau - 1:tau], H, past, point_mask=pm, edge_mask=em,
                               corr=None if corr is None else corr[tau - 1:tau])
                H, M = out.history, out.tokens
        ncols = out.delta.shape[2]
        delta = out.delta[0, :, ncols - (W - 1):].transpose(0, 1).float()       # (W-1, N, 2)
        weight = out.weight[0, :, ncols - (W - 1):].transpose(0, 1).float()
        refined = p_init + delta.double()
        poses_cw = poses_cw0
        if bool(edge.any()):
            fr, pt_ = torch.nonzero(edge, as_tuple=True)
            # points are re-indexed to the valid ones (the BA has no unobserved unknowns)
            used = torch.zeros_like(pmask)
            used[pt_] = True
            remap = torch.cumsum(used.long(), 0) - 1
            n_used = int(used.sum())
            poses_cw, _ = self.ba(poses_cw0, Kt[None].expand(W, 4), inv[used],
                                  torch.zeros(n_used, dtype=torch.long, device=dev),
                                  px.double()[used], remap[pt_], fr + 1,
                                  refined[fr, pt_], weight[fr, pt_].double(), n_fixed=1)
        return WindowOutput(se3_inverse(poses_cw), se3_inverse(poses_cw0), px, pmask, inv,
                            p_init, edge, refined, weight, torch.as_tensor(pnp_ok), nm, mout)

    # --- losses ----------------------------------------------------------------------------
    def forward(self, window: Window, mode: str = "joint", loss_cfg=None,
                seed: int = 0) -> Dict[str, Tensor]:
        """Loss tensors of ``window``: ``mode='pretrain'`` → ``{'matcher'}`` (LoFTR coarse
        + fine); ``'joint'`` → ``{'pose', 'match_hat'}`` (eq. 10, 11), ``'matcher'``
        when ``loss_cfg.matcher_weight`` > 0 and ``'epe_loss'`` (mean end-point error of
        p + Δp, w = 1) when ``loss_cfg.epe_weight`` > 0. Diagnostics are returned as 0-d tensors
        without gradient (``'ate_init'`` … see :meth:`run`)."""
        if mode not in ("pretrain", "joint"):
            raise ValueError(f"mode must be 'pretrain' or 'joint', got {mode!r}")
        want_matcher = mode == "pretrain" or (loss_cfg is not None
                                              and loss_cfg.matcher_weight > 0)
        targets = (build_targets(window.corr_coords, window.corr_valid)
                   if want_matcher else None)
        out = self.run(window, matcher_targets=targets, seed=seed,
                       geometry=(mode == "joint"))
        losses: Dict[str, Tensor] = {}
        if targets is not None:
            lm, _ = matcher_loss(out.matcher, targets)
            losses["matcher"] = lm.float()
        losses["num_matches"] = out.num_matches.float().mean().detach()
        if mode == "pretrain":
            return losses
        pairs = loss_cfg.pose_pairs if loss_cfg is not None else "unordered"
        red = loss_cfg.reduction if loss_cfg is not None else "sum"
        losses["pose"] = pose_loss(out.poses_wc, window.poses_wc.to(out.poses_wc), pairs=pairs,
                                   reduction=red).float()
        Wn = window.size
        b = torch.arange(Wn - 1, device=out.host_px.device)[:, None].expand(-1, self.k)
        gt, ok = correspondence_at(window.corr_coords, window.corr_valid, b,
                                   out.host_px[None].expand(Wn - 1, -1, -1))
        losses["match_hat"] = match_loss(
            out.refined.float(), gt.float(), out.weights, ok & out.edge_mask,
            normalize_weights=loss_cfg.normalize_weights if loss_cfg is not None else False,
            max_error=loss_cfg.max_match_error if loss_cfg is not None else None,
            reduction=red)
        epe_w = loss_cfg.epe_weight if loss_cfg is not None else 0.0
        if epe_w > 0:
            # unweighted end-point term for Δp (w = 1): eq. 11's normalised w can move all
            # its weight onto a few edges, leaving Δp of the others without gradient
            losses["epe_loss"] = match_loss(
                out.refined.float(), gt.float(), torch.ones_like(out.weights),
                ok & out.edge_mask, max_error=loss_cfg.max_match_error, reduction="mean")
        anchor = loss_cfg.weight_anchor if loss_cfg is not None else 0.0
        sel_w = ok & out.edge_mask
        if anchor > 0 and bool(sel_w.any()):
            # eq. 11 with normalised w (and the BA) leave the scale of w free; pin its mean
            losses["w_anchor"] = (out.weights[sel_w].mean() - 0.5) ** 2
        with torch.no_grad():
            losses["pose_init"] = pose_loss(out.poses_wc_init, window.poses_wc.to(
                out.poses_wc), pairs=pairs, reduction=red).float()
            err0 = (out.p_init.float() - gt).norm(dim=-1)
            err1 = (out.refined.float() - gt).norm(dim=-1)
            sel = ok & out.edge_mask
            n = sel.sum().clamp(min=1)
            losses["epe_init"] = (err0 * sel).sum() / n
            losses["epe"] = (err1 * sel).sum() / n
            losses["pnp_ok"] = out.pnp_ok.float().mean()
        return losses
