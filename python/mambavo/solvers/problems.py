"""Synthetic bundle-adjustment problems with known answers, for tests and benchmarks.

A camera moves forward along a gently curving path; points are spread over the image of
their host frame at 3–8 m and observed by the frames of the window. Everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from mambavo import _core

DEFAULT_INTRINSICS = np.array([320.0, 320.0, 320.0, 240.0])
IMAGE_SIZE = (640, 480)


@dataclass
class WindowProblem:
    """Arrays in the layout of `mambavo.solvers.bundle_adjust` (poses are T_cw)."""

    poses_cw: np.ndarray
    intrinsics: np.ndarray
    edge_points: np.ndarray
    edge_frames: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    n_fixed: int
    inverse_depth: Optional[np.ndarray] = None
    point_hosts: Optional[np.ndarray] = None
    host_pixels: Optional[np.ndarray] = None
    points: Optional[np.ndarray] = None
    extras: dict = field(default_factory=dict)

    def kwargs(self) -> dict:
        out = dict(
            poses_cw=self.poses_cw, intrinsics=self.intrinsics, edge_points=self.edge_points,
            edge_frames=self.edge_frames, targets=self.targets, weights=self.weights,
            n_fixed=self.n_fixed,
        )
        if self.points is not None:
            out["points"] = self.points
        else:
            out.update(inverse_depth=self.inverse_depth, point_hosts=self.point_hosts,
                       host_pixels=self.host_pixels)
        return out


def trajectory_cw(n: int, rng: np.random.Generator, step: float = 0.25) -> np.ndarray:
    """World-to-camera poses of a forward-moving camera with small jitter."""
    t = np.arange(n, dtype=float)[:, None]
    xi = np.concatenate([t * [0.6 * step, 0.08 * step, step], t * [0.01, 0.02, 0.005]], axis=1)
    jitter = np.concatenate([rng.normal(scale=0.01, size=(n, 3)), rng.normal(scale=0.005, size=(n, 3))], 1)
    c2w = _core.se3_compose(_core.se3_exp(jitter), _core.se3_exp(xi))
    return _core.se3_inverse(c2w)


def _perturb(poses_cw, n_fixed, rng, trans, rot):
    out = poses_cw.copy()
    k = len(out) - n_fixed
    if k > 0:
        d = np.concatenate([rng.normal(scale=trans, size=(k, 3)), rng.normal(scale=rot, size=(k, 3))], 1)
        out[n_fixed:] = _core.se3_compose(_core.se3_exp(d), out[n_fixed:])
    return out


def window_problem(
    n_frames: int = 10,
    points_per_frame: int = 96,
    *,
    n_fixed: int = 2,
    noise_px: float = 1.0,
    outlier_ratio: float = 0.0,
    pose_noise: tuple = (0.07, 0.025),
    depth_noise: float = 0.1,
    visible_only: bool = True,
    seed: int = 0,
) -> tuple[WindowProblem, WindowProblem]:
    """A VO window with anchored inverse depths: (ground truth, perturbed start).

    Every point is observed by every other frame of the window (DPVO's dense window) where
    it is visible: at least 0.5 m in front of the camera and inside the 640×480 image
    (``visible_only=False`` keeps every observation, behind the camera included).
    """
    rng = np.random.default_rng(seed)
    k = DEFAULT_INTRINSICS
    poses = trajectory_cw(n_frames, rng)
    m = n_frames * points_per_frame
    hosts = np.repeat(np.arange(n_frames), points_per_frame)
    uv = rng.uniform([40, 40], [IMAGE_SIZE[0] - 40, IMAGE_SIZE[1] - 40], size=(m, 2))
    inv = 1.0 / rng.uniform(3.0, 8.0, size=m)
    pts, frames = np.meshgrid(np.arange(m), np.arange(n_frames), indexing="ij")
    pts, frames = pts.ravel(), frames.ravel()
    keep = hosts[pts] != frames
    pts, frames = pts[keep], frames[keep]
    pix, depth = _core.project_inverse_depth(poses[hosts[pts]], poses[frames], k, k, uv[pts], inv[pts])[:2]
    if visible_only:
        vis = (depth > 0.5) & (pix[:, 0] >= 0) & (pix[:, 0] < IMAGE_SIZE[0]) & (pix[:, 1] >= 0) & (pix[:, 1] < IMAGE_SIZE[1])
        pts, frames, pix = pts[vis], frames[vis], pix[vis]
    targets = pix + rng.normal(scale=noise_px, size=pix.shape) if noise_px > 0 else pix.copy()
    outliers = rng.uniform(size=len(pts)) < outlier_ratio
    targets[outliers] += rng.normal(scale=30.0, size=(int(outliers.sum()), 2))
    intr = np.tile(k, (n_frames, 1))
    gt = WindowProblem(
        poses_cw=poses, intrinsics=intr, edge_points=pts.astype(np.int64), edge_frames=frames.astype(np.int64),
        targets=np.ascontiguousarray(targets), weights=np.ones_like(targets), n_fixed=n_fixed,
        inverse_depth=inv, point_hosts=hosts.astype(np.int64), host_pixels=uv,
        extras={"outliers": outliers, "exact_targets": pix},
    )
    start = replace(
        gt,
        poses_cw=_perturb(poses, n_fixed, rng, *pose_noise),
        inverse_depth=inv * (1.0 + depth_noise * rng.normal(size=m)),
    )
    return gt, start


def global_problem(
    n_frames: int = 200,
    n_points: int = 20000,
    *,
    track_length: int = 7,
    noise_px: float = 1.0,
    seed: int = 0,
) -> tuple[WindowProblem, WindowProblem]:
    """A long trajectory with 3-D world points seen by up to ``track_length`` nearby frames."""
    rng = np.random.default_rng(seed)
    k = DEFAULT_INTRINSICS
    poses = trajectory_cw(n_frames, rng)
    anchor = (np.arange(n_points) * n_frames) // n_points
    uv = rng.uniform([40, 40], [IMAGE_SIZE[0] - 40, IMAGE_SIZE[1] - 40], size=(n_points, 2))
    depth = rng.uniform(3.0, 8.0, size=n_points)
    bearing = np.stack([(uv[:, 0] - k[2]) / k[0], (uv[:, 1] - k[3]) / k[1], np.ones(n_points)], 1)
    xw = _core.se3_act(_core.se3_inverse(poses[anchor]), bearing * depth[:, None])
    half = track_length // 2
    pts, frames = [], []
    for off in range(-half, track_length - half):
        f = anchor + off
        ok = (f >= 0) & (f < n_frames)
        pts.append(np.nonzero(ok)[0])
        frames.append(f[ok])
    pts, frames = np.concatenate(pts), np.concatenate(frames)
    pix, z = _core.project_points(poses[frames], k, xw[pts])[:2]
    vis = (z > 0.5) & (pix[:, 0] > 0) & (pix[:, 0] < IMAGE_SIZE[0]) & (pix[:, 1] > 0) & (pix[:, 1] < IMAGE_SIZE[1])
    pts, frames, pix = pts[vis], frames[vis], pix[vis]
    targets = pix + rng.normal(scale=noise_px, size=pix.shape)
    gt = WindowProblem(
        poses_cw=poses, intrinsics=np.tile(k, (n_frames, 1)), edge_points=pts.astype(np.int64),
        edge_frames=frames.astype(np.int64), targets=np.ascontiguousarray(targets),
        weights=np.ones_like(targets), n_fixed=2, points=xw,
    )
    start = replace(gt, poses_cw=_perturb(poses, 2, rng, 0.02, 0.005),
                    points=xw + rng.normal(scale=0.05, size=xw.shape))
    return gt, start
