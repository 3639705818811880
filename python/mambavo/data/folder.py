"""Plain image folders and video files, with a calibration file or ``K.txt`` and an
optional ``poses.txt`` (one row-major 4x4 camera-to-world per image)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np

from ..eval.io import read_table
from ..eval.trajectory import Trajectory
from ..eval.transforms import orthonormalize
from .sequence import (IMAGE_SUFFIXES, SequenceReader, check_increasing, find_calibration,
                       image_size, natural_key)

__all__ = ["ImageFolderSequence", "VideoSequence", "read_pose_rows", "VIDEO_SUFFIXES",
           "image_files"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
_IMAGE_SUBDIRS = ("images", "image", "rgb", "imgs", "frames", "color")
_K_NAMES = ("K.txt", "k.txt", "intrinsics.txt", "camera-intrinsics.txt")
_POSE_NAMES = ("poses.txt", "pose.txt")
_TIME_NAMES = ("times.txt", "timestamps.txt")


def image_files(folder: Path) -> List[Path]:
    """Image files of ``folder`` in natural file-name order."""
    return sorted((p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                  key=lambda p: natural_key(p.name))


def read_pose_rows(path: Path) -> Trajectory:
    """``poses.txt``: one camera-to-world matrix per line, 16 numbers (row-major 4x4) or
    12 (its first three rows); rotations re-orthonormalised."""
    vals, lines = read_table(path, ncols=(12, 16), what="pose line")
    if vals.shape[1] == 16:
        m = vals.reshape(-1, 4, 4).copy()
        bad = np.nonzero(np.max(np.abs(m[:, 3] - [0, 0, 0, 1]), axis=1) > 1e-6)[0]
        if len(bad):
            raise ValueError(f"{path}:{lines[bad[0]]}: malformed pose line: last matrix row "
                             "must be 0 0 0 1")
    else:
        m = np.zeros((len(vals), 4, 4))
        m[:, :3] = vals.reshape(-1, 3, 4)
    m[:, 3] = [0.0, 0.0, 0.0, 1.0]
    det = np.linalg.det(m[:, :3, :3])
    bad = np.nonzero(np.abs(det - 1.0) > 0.05)[0]
    if len(bad):
        raise ValueError(f"{path}:{lines[bad[0]]}: malformed pose line: rotation block is not "
                         f"a rotation (det {det[bad[0]]:.4g})")
    m[:, :3, :3] = orthonormalize(m[:, :3, :3])
    return Trajectory(m, None, str(path))


def _first(dirs: List[Path], names) -> Optional[Path]:
    for d in dirs:
        for n in names:
            if (d / n).is_file():
                return d / n
    return None


def _unique(dirs: List[Path]) -> List[Path]:
    out: List[Path] = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def _timestamps(path: Optional[Path], n: int, fps: Optional[float], source: str) -> np.ndarray:
    if path is not None:
        t, lines = read_table(path, ncols=1, what="timestamp line")
        check_increasing(path, t[:, 0], lines)
        if len(t) != n:
            raise ValueError(f"{path}: {len(t)} timestamps for {n} frames in {source}")
        return t[:, 0]
    if fps is not None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        return np.arange(n, dtype=np.float64) / fps
    return np.arange(n, dtype=np.float64)


class ImageFolderSequence(SequenceReader):
    """Images in a folder (or its ``images/`` sub-folder), in natural file-name order.

    Calibration: the options, else ``calibration.yaml``/``.json`` or ``K.txt`` beside the
    images or in the folder above. Ground truth: ``poses.txt`` (or ``poses=FILE``), one
    camera-to-world matrix per image. Timestamps: ``times.txt`` (one per image), else
    ``index / fps``, else the frame index.
    """

    format = "images"

    def __init__(self, path, *, poses=None, fps: Optional[float] = None, **options):
        super().__init__(path, **options)
        root = self.path
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: folder not found")
        img_dir = root
        images = image_files(root)
        if not images:
            for sub in _IMAGE_SUBDIRS:
                if (root / sub).is_dir() and image_files(root / sub):
                    img_dir = root / sub
                    images = image_files(img_dir)
                    break
        if not images:
            raise ValueError(f"{root}: no images (looked for {', '.join(IMAGE_SUFFIXES)} here "
                             f"and in {', '.join(_IMAGE_SUBDIRS)}/)")
        self.image_dir = img_dir
        dirs = _unique([img_dir, root, img_dir.parent])
        size = image_size(images[0])
        default = find_calibration(dirs, K_names=_K_NAMES, size=size)
        camera = self._override_camera(default, size)
        stamps = _timestamps(_first(dirs, _TIME_NAMES), len(images), fps, str(img_dir))
        pose_file = Path(poses) if poses is not None else _first(dirs, _POSE_NAMES)
        gt = None
        if pose_file is not None:
            if not pose_file.is_file():
                raise FileNotFoundError(f"{pose_file}: pose file not found")
            gt = read_pose_rows(pose_file)
            if len(gt) != len(images):
                raise ValueError(f"{pose_file}: {len(gt)} poses for {len(images)} images in "
                                 f"{img_dir}")
            gt = Trajectory(gt.matrices, stamps, gt.name)
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    per_frame_gt=True)


class VideoSequence(SequenceReader):
    """Frames of a video file (OpenCV). Timestamps are ``index / fps`` (the container's
    rate unless ``fps`` is given). Calibration: the options, else ``<name>.yaml``/``.json``,
    ``calibration.yaml`` or ``K.txt`` beside the video. Ground truth: ``poses=FILE`` or
    ``<name>_poses.txt``/``poses.txt`` beside it, one 4x4 per frame."""

    format = "video"

    def __init__(self, path, *, poses=None, fps: Optional[float] = None, **options):
        import cv2

        super().__init__(path, **options)
        video = self.path
        if not video.is_file():
            raise FileNotFoundError(f"{video}: video file not found")
        cap = cv2.VideoCapture(str(video))
        if not cap.isOpened():
            raise ValueError(f"{video}: cannot open video")
        self._cap = cap
        self._next = 0
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:  # some containers do not store a count: count by grabbing
            n = 0
            while cap.grab():
                n += 1
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        if n == 0:
            raise ValueError(f"{video}: no frames")
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        rate = fps if fps is not None else cap.get(cv2.CAP_PROP_FPS)
        if not rate or rate <= 0 or not np.isfinite(rate):
            rate = None
        d = video.parent
        stem = video.stem
        default = find_calibration(
            [d], names=(f"{stem}.yaml", f"{stem}.yml", f"{stem}.json", "calibration.yaml",
                        "calibration.yml", "calibration.json", "camera.yaml", "camera.json"),
            K_names=_K_NAMES, size=(w, h))
        camera = self._override_camera(default, (w, h))
        stamps = _timestamps(None, n, rate, str(video))
        pose_file = Path(poses) if poses is not None else _first([d], (f"{stem}_poses.txt",
                                                                        "poses.txt"))
        gt = None
        if pose_file is not None:
            if not pose_file.is_file():
                raise FileNotFoundError(f"{pose_file}: pose file not found")
            gt = read_pose_rows(pose_file)
            if len(gt) != n:
                raise ValueError(f"{pose_file}: {len(gt)} poses for {n} frames in {video}")
            gt = Trajectory(gt.matrices, stamps, gt.name)
        self._frame_ids = np.arange(n)[self._slice]
        self._setup(images=[video] * n, timestamps=stamps, camera=camera, ground_truth=gt,
                    per_frame_gt=True, check_files=False)

    def _read_image(self, i: int) -> np.ndarray:
        import cv2

        k = int(self._frame_ids[i])
        if k != self._next:  # random access: seek (sequential reads need none)
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, img = self._cap.read()
        if not ok or img is None:
            self._next = -1
            raise ValueError(f"{self.path}: cannot decode frame {k}")
        self._next = k + 1
        return img

    def close(self) -> None:
        """Release the video file."""
        self._cap.release()

    def __enter__(self) -> "VideoSequence":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
