"""7-Scenes style folders: ``frame-NNNNNN.color.{png,jpg}``, ``frame-NNNNNN.pose.txt``,
``frame-NNNNNN.depth.png``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..eval.io import read_table
from ..eval.trajectory import Trajectory
from ..eval.transforms import orthonormalize
from .calibration import read_K
from .camera import Camera
from .sequence import SequenceReader, image_size

__all__ = ["SevenScenesSequence", "read_pose_matrix"]

_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def read_pose_matrix(path: Path) -> np.ndarray:
    """A 4x4 matrix file (4 rows of 4 numbers), rotation re-orthonormalised."""
    vals, lines = read_table(path, ncols=4, what="pose row")
    if vals.shape != (4, 4):
        raise ValueError(f"{path}: expected a 4x4 matrix, got {vals.shape[0]} rows")
    if np.max(np.abs(vals[3] - [0, 0, 0, 1])) > 1e-6:
        raise ValueError(f"{path}:{lines[3]}: last row must be 0 0 0 1")
    m = vals.copy()
    # 7-Scenes rotations are slightly non-orthonormal (|det - 1| up to 5e-4).
    m[:3, :3] = orthonormalize(m[:3, :3])
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


class SevenScenesSequence(SequenceReader):
    """A 7-Scenes style sequence folder (e.g. ``chess/seq-01``).

    Intrinsics come from ``camera-intrinsics.txt`` (3x3) beside the frames (or one folder
    up), or from the options; there is no silent default because the published 585 px
    focal length is the depth camera's. Depth PNGs are millimetres, 65535 = invalid.
    Frame indices serve as timestamps.
    """

    format = "7scenes"

    def __init__(self, path, **options):
        super().__init__(path, **options)
        root = self.path
        found = []
        for p in root.iterdir():
            m = _COLOR.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        if not found:
            raise ValueError(f"{root}: no frame-NNNNNN.color.png images")
        found.sort()
        nums = [n for n, _ in found]
        images = [p for _, p in found]
        stamps = np.array(nums, dtype=np.float64)
        pose_files = [root / f"frame-{n:06d}.pose.txt" for n in nums]
        gt = None
        if any(p.is_file() for p in pose_files):
            missing = [p for p in pose_files if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"{missing[0]}: pose file not found "
                                        f"({len(missing)} missing)")
            gt = Trajectory(np.stack([read_pose_matrix(p) for p in pose_files]), stamps,
                            str(root))
        depths = [root / f"frame-{n:06d}.depth.png" for n in nums]
        depths = [d if d.is_file() else None for d in depths]
        if not any(d is not None for d in depths):
            depths = None
        size = image_size(images[0])
        default = None
        for d in (root, root.parent):
            if (d / "camera-intrinsics.txt").is_file():
                default = Camera.from_K(read_K(d / "camera-intrinsics.txt"), size[0], size[1])
                break
        if default is None and not any(o is not None for o in (
                self._opt_intrinsics, self._opt_calibration, self._opt_camera)):
            raise ValueError(f"{root}: no camera-intrinsics.txt; pass intrinsics=[fx, fy, cx, "
                             "cy] (the published 585 px is the depth camera's focal length; "
                             "the colour camera is nearer 525-540 px)")
        camera = self._override_camera(default, size)
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    per_frame_gt=True, depths=depths,
                    depth_scale=1000.0)

    def _read_depth(self, path: Path) -> np.ndarray:
        import cv2

        if not path.is_file():
            raise FileNotFoundError(f"{path}: depth image not found")
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2:
            raise ValueError(f"{path}: unreadable depth image")
        out = d.astype(np.float32) / np.float32(1000.0)
        out[d == 65535] = 0.0
        return out
