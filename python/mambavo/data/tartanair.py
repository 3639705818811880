"""TartanAir trajectories: ``image_left/NNNNNN_left.{png,jpg}``, ``pose_left.txt``,
``depth_left/NNNNNN_left_depth.npy``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..eval.io import read_table
from ..eval.trajectory import Trajectory
from ..eval.transforms import poses_to_matrices
from .camera import Camera
from .sequence import SequenceReader, image_size, natural_key, IMAGE_SUFFIXES

__all__ = ["TartanAirSequence", "ned_to_camera", "TARTANAIR_INTRINSICS"]

TARTANAIR_INTRINSICS = (320.0, 320.0, 320.0, 240.0)

# Axis permutation from TartanAir's NED body/world axes (x forward, y right, z down) to
# the optical frame (x right, y down, z forward): x_cam = y_ned, y_cam = z_ned, z_cam = x_ned.
_NED_TO_CAM = np.array([[0.0, 1.0, 0.0, 0.0],
                        [0.0, 0.0, 1.0, 0.0],
                        [1.0, 0.0, 0.0, 0.0],
                        [0.0, 0.0, 0.0, 1.0]])


def ned_to_camera(matrices_ned: np.ndarray) -> np.ndarray:
    """``T ⋅ M ⋅ T⁻¹`` per pose, TartanAir tools' ``ned2cam``: both the world and the body
    axes become optical-frame axes."""
    return _NED_TO_CAM @ np.asarray(matrices_ned, dtype=np.float64) @ _NED_TO_CAM.T


class TartanAirSequence(SequenceReader):
    """A TartanAir trajectory folder (``side='left'`` or ``'right'``).

    Poses are converted from NED to the camera convention as TartanAir's tools do; there
    are no timestamps, so frame indices are used. Intrinsics default to TartanAir's
    ``320 320 320 240``. Depth (``.npy``, metres) is read when present.
    """

    format = "tartanair"

    def __init__(self, path, *, side: str = "left", **options):
        super().__init__(path, **options)
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        root = self.path
        img_dir = root / f"image_{side}"
        if not img_dir.is_dir():
            raise FileNotFoundError(f"{img_dir}: image folder not found")
        images = sorted((p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                        key=lambda p: natural_key(p.name))
        if not images:
            raise ValueError(f"{img_dir}: no images")
        stamps = np.arange(len(images), dtype=np.float64)
        gt = None
        pose_file = root / f"pose_{side}.txt"
        if pose_file.is_file():
            data, lines = read_table(pose_file, ncols=7, what="TartanAir pose line")
            norms = np.linalg.norm(data[:, 3:], axis=1)
            if np.any(norms < 1e-8):
                bad = int(np.nonzero(norms < 1e-8)[0][0])
                raise ValueError(f"{pose_file}:{lines[bad]}: malformed pose line: zero "
                                 "quaternion")
            if len(data) != len(images):
                raise ValueError(f"{pose_file}: {len(data)} poses for {len(images)} images "
                                 f"in {img_dir}")
            gt = Trajectory(ned_to_camera(poses_to_matrices(data)), stamps, str(pose_file))
        depth_dir = root / f"depth_{side}"
        depths = None
        if depth_dir.is_dir():
            depths = []
            for p in images:
                stem = p.stem  # NNNNNN_left
                cand = depth_dir / f"{stem}_depth.npy"
                depths.append(cand if cand.is_file() else None)
        size = image_size(images[0])
        camera = self._override_camera(Camera(TARTANAIR_INTRINSICS, size[0], size[1]), size)
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    per_frame_gt=True, depths=depths)

    def _read_depth(self, path: Path) -> np.ndarray:
        try:
            d = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: unreadable depth file: {exc}") from None
        if d.ndim != 2:
            raise ValueError(f"{path}: depth must be a 2-D array, got shape {d.shape}")
        d = d.astype(np.float32)
        d[~np.isfinite(d)] = 0.0
        return d
