"""KITTI odometry: ``sequences/XX/{image_0,image_2,calib.txt,times.txt}``, ``poses/XX.txt``."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from ..eval.io import read_kitti, read_table
from ..eval.trajectory import Trajectory
from .camera import Camera
from .sequence import (IMAGE_SUFFIXES, SequenceReader, check_increasing, image_size,
                       natural_key)

__all__ = ["KITTISequence", "read_kitti_calib", "kitti_sequence_dir"]

_CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")


def read_kitti_calib(path: Path) -> Dict[str, np.ndarray]:
    """Projection matrices of ``calib.txt``: ``{'P0': 3x4, ..., 'Tr': 3x4}``.

    Lines are ``P0: 12 numbers``; unlabelled lines (as some copies ship) are taken as
    P0, P1, P2, P3, Tr in order.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    out: Dict[str, np.ndarray] = {}
    unlabelled = 0
    with open(path, "r", encoding="utf-8-sig") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            if ":" in line:
                key, rest = line.split(":", 1)
                key = key.strip()
            else:
                if unlabelled >= len(_CALIB_KEYS):
                    raise ValueError(f"{path}:{lineno}: too many unlabelled matrices")
                key, rest = _CALIB_KEYS[unlabelled], line
                unlabelled += 1
            try:
                vals = [float(v) for v in rest.split()]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: malformed calibration line "
                                 f"{line[:60]!r}") from None
            if len(vals) != 12:
                raise ValueError(f"{path}:{lineno}: {key} must have 12 values, got {len(vals)}")
            out[key] = np.array(vals).reshape(3, 4)
    return out


def kitti_sequence_dir(path: Path, sequence: Optional[str]) -> Path:
    """The ``sequences/XX`` folder for a dataset root (with ``sequence`` or a single
    sequence) or for the folder itself."""
    path = Path(path)
    if (path / "sequences").is_dir():
        seqs = sorted(p.name for p in (path / "sequences").iterdir() if p.is_dir())
        if sequence is None:
            if len(seqs) != 1:
                raise ValueError(f"{path}: holds sequences {seqs}; choose one with "
                                 "sequence='XX'")
            sequence = seqs[0]
        d = path / "sequences" / f"{int(sequence):02d}" if str(sequence).isdigit() \
            else path / "sequences" / str(sequence)
        if not d.is_dir():
            raise FileNotFoundError(f"{d}: sequence folder not found")
        return d
    return path


class KITTISequence(SequenceReader):
    """A KITTI odometry sequence. ``camera_id`` 0 (left grey, default when present) or 2
    (left colour); 1 and 3 are the right cameras.

    Ground truth ``poses/XX.txt`` is the left grey camera (cam0) camera-to-world; for
    another camera it is carried over by the rectified baseline read from ``P{id}``
    (``T_w,ci = T_w,c0 [I | -K⁻¹ P_i[:, 3]]``).
    """

    format = "kitti"

    def __init__(self, path, *, sequence: Optional[str] = None,
                 camera_id: Optional[int] = None, poses: Optional[str] = None, **options):
        super().__init__(path, **options)
        seq = kitti_sequence_dir(self.path, sequence)
        if camera_id is None:
            camera_id = 0 if (seq / "image_0").is_dir() else 2
        if camera_id not in (0, 1, 2, 3):
            raise ValueError(f"camera_id must be 0, 1, 2 or 3, got {camera_id}")
        img_dir = seq / f"image_{camera_id}"
        if not img_dir.is_dir():
            raise FileNotFoundError(f"{img_dir}: image folder not found")
        images = sorted((p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                        key=lambda p: natural_key(p.name))
        if not images:
            raise ValueError(f"{img_dir}: no images")
        times = seq / "times.txt"
        if times.is_file():
            t, lines = read_table(times, ncols=1, what="times.txt line")
            stamps = t[:, 0]
            check_increasing(times, stamps, lines)
            if len(stamps) != len(images):
                raise ValueError(f"{times}: {len(stamps)} timestamps for {len(images)} images "
                                 f"in {img_dir}")
        else:
            stamps = np.arange(len(images), dtype=np.float64) * 0.1  # KITTI runs at 10 Hz
        calib_path = seq / "calib.txt"
        calib = read_kitti_calib(calib_path) if calib_path.is_file() else {}
        key = f"P{camera_id}"
        size = image_size(images[0])
        default = None
        if key in calib:
            P = calib[key]
            default = Camera.from_K(P[:, :3], size[0], size[1])
        camera = self._override_camera(default, size)
        gt = None
        pose_file = Path(poses) if poses is not None else \
            seq.parent.parent / "poses" / f"{seq.name}.txt"
        if pose_file.is_file():
            gt = read_kitti(pose_file)
            if len(gt) != len(images):
                raise ValueError(f"{pose_file}: {len(gt)} poses for {len(images)} images in "
                                 f"{img_dir}")
            if camera_id != 0 and key in calib:
                P = calib[key]
                offset = np.eye(4)
                offset[:3, 3] = -np.linalg.solve(P[:, :3], P[:, 3])
                gt = Trajectory(gt.matrices @ offset, None, gt.name)
        elif poses is not None:
            raise FileNotFoundError(f"{pose_file}: pose file not found")
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    per_frame_gt=True,
                    timestamp_source=str(times) if times.is_file() else "")
