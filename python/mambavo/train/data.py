"""Training windows: W consecutive frames (with a stride) of a sequence, with everything the
losses need.

:class:`WindowSampler` draws windows from synthetic sequences
(:mod:`mambavo.data.synthetic`, exact correspondences) or from TartanAir trajectories read by
:func:`mambavo.data.load_sequence` (correspondences from the depth maps and poses, with a
depth-consistency occlusion test: :func:`correspondences_from_depth`). A window is a pure
function of (seed, rank, step), so training resumes exactly.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from mambavo.eval.transforms import matrices_to_poses

__all__ = ["Window", "WindowSampler", "correspondences_from_depth", "image_tensor",
           "make_validation_sequences", "window_from_frames"]


@dataclass
class Window:
    """One training sample (frame 0 is the host/reference frame of every point).

    ``images`` (W, 3, H, W) float32 in [0, 1]; ``poses_wc`` (W, 7) float64 ground truth
    ``T_wc``; ``depth`` (H, W) float32 depth prior of frame 0 (0: unknown);
    ``intrinsics`` (4,) float64; ``corr_coords`` (W−1, H, W, 2) float32 pixel in frame τ of
    each pixel of frame 0 (τ = 1 … W−1), ``corr_valid`` (W−1, H, W) bool; ``frames``: the
    frame indices in the sequence; ``sequence``: its index in the pool."""

    images: Tensor
    poses_wc: Tensor
    depth: Tensor
    intrinsics: Tensor
    corr_coords: Tensor
    corr_valid: Tensor
    frames: Tuple[int, ...]
    sequence: int

    @property
    def size(self) -> int:
        return int(self.images.shape[0])

    def to(self, device) -> "Window":
        return Window(self.images.to(device), self.poses_wc.to(device), self.depth.to(device),
                      self.intrinsics.to(device), self.corr_coords.to(device),
                      self.corr_valid.to(device), self.frames, self.sequence)


def image_tensor(image: np.ndarray) -> Tensor:
    """(H, W, 3) or (H, W) uint8 -> (3, H, W) float32 in [0, 1]."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"expected an (H, W, 3) or (H, W) image, got shape {a.shape}")
    return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float() / 255.0


def correspondences_from_depth(depth_i: np.ndarray, depth_j: Optional[np.ndarray],
                               T_wc_i: np.ndarray, T_wc_j: np.ndarray,
                               intrinsics, rel_tol: float = 0.05
                               ) -> Tuple[np.ndarray, np.ndarray]:
    """Dense matches from frame i to frame j of a pinhole camera: back-project each pixel of
    i with ``depth_i`` (z-depth, 0/inf: unknown), move it with the poses (4×4 ``T_wc``),
    project into j. ``valid``: known depth, in front of j, inside the image and, when
    ``depth_j`` is given, within ``rel_tol`` of j's depth at the nearest pixel (occlusion)."""
    d = np.asarray(depth_i, dtype=np.float64)
    h, w = d.shape
    fx, fy, cx, cy = [float(v) for v in intrinsics]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    dd = np.where(ok, d, 1.0)
    X = np.stack([(u - cx) / fx * dd, (v - cy) / fy * dd, dd], -1)
    T = np.linalg.inv(np.asarray(T_wc_j, dtype=np.float64)) @ np.asarray(T_wc_i, np.float64)
    Y = X @ T[:3, :3].T + T[:3, 3]
    z = Y[..., 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    uj = fx * Y[..., 0] / zs + cx
    vj = fy * Y[..., 1] / zs + cy
    ok &= front & (uj >= -0.5) & (uj < w - 0.5) & (vj >= -0.5) & (vj < h - 0.5)
    if depth_j is not None:
        dj = np.asarray(depth_j, dtype=np.float64)
        ui = np.clip(np.rint(uj), 0, w - 1).astype(np.int64)
        vi = np.clip(np.rint(vj), 0, h - 1).astype(np.int64)
        zj = dj[vi, ui]
        ok &= np.isfinite(zj) & (zj > 0) & (np.abs(zj - z) <= rel_tol * z)
    coords = np.stack([uj, vj], -1)
    coords[~ok] = 0.0
    return coords, ok


def make_validation_sequences(cfg, seed: int = 0) -> list:
    """The held-out synthetic sequences of a :class:`~mambavo.train.config.DataConfig`
    (seeds ``seed + 1000 + v``: disjoint from the training seeds ``seed + s``)."""
    from mambavo.data.synthetic import make_sequence

    return [make_sequence(seed=seed + 1000 + v, num_frames=cfg.val_frames, width=cfg.width,
                          height=cfg.height, motion=cfg.motion, scene=cfg.scene,
                          noise=cfg.noise)
            for v in range(cfg.val_sequences)]


class WindowSampler:
    """Draws :class:`Window` samples. ``data``: a
    :class:`~mambavo.train.config.DataConfig`; ``seed``/``rank``: the stream; frames are
    cached (``data.cache_frames`` LRU)."""

    def __init__(self, data, seed: int = 0, rank: int = 0):
        self.cfg = data
        self.seed = int(seed)
        self.rank = int(rank)
        self._cache: "OrderedDict[tuple, tuple]" = OrderedDict()
        if data.source == "synthetic":
            from mambavo.data.synthetic import make_sequence

            self.sequences = [make_sequence(seed=self.seed + s, num_frames=data.frames,
                                            width=data.width, height=data.height,
                                            motion=data.motion, scene=data.scene,
                                            noise=data.noise)
                              for s in range(data.train_sequences)]
        else:
            self.sequences = self._tartanair(Path(data.tartanair_root))
        need = (data.window - 1) * 1 + 1
        self.sequences = [s for s in self.sequences if len(s) >= need]
        if not self.sequences:
            raise ValueError("no training sequence is long enough for one window")

    def _tartanair(self, root: Path) -> list:
        from mambavo.data import load_sequence

        if not root.is_dir():
            raise FileNotFoundError(f"{root}: TartanAir folder not found")
        dirs = sorted({p.parent for p in root.rglob("image_left")})
        seqs = []
        for d in dirs:
            s = load_sequence(d, format="tartanair", resize=(self.cfg.width, self.cfg.height))
            if s.ground_truth is None:
                continue
            seqs.append(s)
        if not seqs:
            raise ValueError(f"{root}: no TartanAir trajectory with poses (pose_left.txt)")
        return seqs

    # --- frames ----------------------------------------------------------------------------
    def _frame(self, s: int, i: int) -> Tuple[np.ndarray, np.ndarray]:
        key = ("f", s, i)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        seq = self.sequences[s]
        if hasattr(seq, "render"):
            value = seq.render(i)
        else:
            fr = seq[i]
            if fr.depth is None:
                raise ValueError(f"{seq.path}: training needs depth maps (depth_left)")
            value = (fr.image, fr.depth)
        self._cache[key] = value
        while len(self._cache) > self.cfg.cache_frames:
            self._cache.popitem(last=False)
        return value

    def _matrices(self, s: int) -> np.ndarray:
        seq = self.sequences[s]
        return seq.matrices if hasattr(seq, "matrices") else seq.ground_truth.matrices

    def _intrinsics(self, s: int) -> np.ndarray:
        c = self.sequences[s].camera
        return np.array([c.fx, c.fy, c.cx, c.cy], dtype=np.float64)

    def _correspondences(self, s: int, i: int, j: int) -> Tuple[np.ndarray, np.ndarray]:
        seq = self.sequences[s]
        if hasattr(seq, "correspondences"):
            c = seq.correspondences(i, j)
            coords = np.nan_to_num(c.coords, nan=0.0, posinf=0.0, neginf=0.0)
            return coords, c.valid & np.isfinite(c.coords).all(-1)
        m = self._matrices(s)
        return correspondences_from_depth(self._frame(s, i)[1], self._frame(s, j)[1], m[i],
                                          m[j], self._intrinsics(s))

    # --- windows ---------------------------------------------------------------------------
    def window(self, s: int, start: int, stride: int, rng: Optional[np.random.Generator] = None
               ) -> Window:
        """The window of sequence ``s`` from frame ``start`` with ``stride``; ``rng`` draws
        the depth-prior noise (None: exact depth)."""
        W = self.cfg.window
        idx = [start + k * stride for k in range(W)]
        if idx[-1] >= len(self.sequences[s]):
            raise ValueError(f"window {idx} is out of sequence {s} ({len(self.sequences[s])} "
                             "frames)")
        frames = [self._frame(s, i) for i in idx]
        images = torch.stack([image_tensor(f[0]) for f in frames])
        depth = np.array(frames[0][1], dtype=np.float32)
        depth[~np.isfinite(depth) | (depth > 1e6)] = 0.0
        if rng is not None and self.cfg.depth_noise > 0:
            depth = depth * np.exp(rng.normal(0.0, self.cfg.depth_noise, depth.shape)
                                   ).astype(np.float32)
        corr = [self._correspondences(s, idx[0], j) for j in idx[1:]]
        coords = torch.from_numpy(np.stack([c[0] for c in corr]).astype(np.float32))
        valid = torch.from_numpy(np.stack([c[1] for c in corr]))
        poses = torch.from_numpy(matrices_to_poses(self._matrices(s)[idx]))
        return Window(images, poses, torch.from_numpy(depth),
                      torch.from_numpy(self._intrinsics(s)), coords, valid, tuple(idx), s)

    def sample(self, step: int) -> Window:
        """The window of training step ``step`` (deterministic in seed, rank and step)."""
        rng = np.random.default_rng([self.seed, self.rank, int(step)])
        s = int(rng.integers(len(self.sequences)))
        n = len(self.sequences[s])
        W = self.cfg.window
        max_stride = max(1, min(self.cfg.max_stride, (n - 1) // (W - 1)))
        stride = int(rng.integers(1, max_stride + 1))
        start = int(rng.integers(0, n - (W - 1) * stride))
        return self.window(s, start, stride, rng)


def window_from_frames(images: List[np.ndarray], depth0: np.ndarray, intrinsics
                       ) -> Window:
    """A window without ground truth (inference): images (H, W, 3) uint8 and the depth
    prior of the first frame."""
    imgs = torch.stack([image_tensor(im) for im in images])
    n, _, h, w = imgs.shape
    d = np.array(depth0, dtype=np.float32)
    d[~np.isfinite(d)] = 0.0
    return Window(imgs, torch.zeros(n, 7, dtype=torch.float64), torch.from_numpy(d),
                  torch.as_tensor(np.asarray(intrinsics, np.float64)),
                  torch.zeros(n - 1, h, w, 2), torch.zeros(n - 1, h, w, dtype=torch.bool),
                  tuple(range(n)), -1)
