"""Common machinery of the sequence readers: :class:`Frame`, :class:`SequenceReader`."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..eval.associate import match_timestamps
from ..eval.trajectory import Trajectory
from .calibration import load_calibration, read_K
from .camera import Camera, Undistorter

__all__ = ["Frame", "SequenceReader", "COLOR_MODES", "natural_key", "IMAGE_SUFFIXES",
           "read_image"]

PathLike = Union[str, "os.PathLike[str]"]
COLOR_MODES = ("rgb", "bgr", "gray")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


def natural_key(name: str):
    """Sort key that orders embedded numbers numerically (``img2`` before ``img10``)."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t.lower())
            for t in re.split(r"(\d+)", name) if t]


@dataclass
class Frame:
    """One frame of a sequence.

    ``image`` is H x W x 3 uint8 (RGB by default) or H x W for ``color='gray'``;
    ``depth`` is H x W float32 metres (0 where unknown) or None; ``pose`` the
    ground-truth ``[tx ty tz qx qy qz qw]`` camera-to-world, or None.
    """

    index: int
    timestamp: float
    image: np.ndarray
    depth: Optional[np.ndarray] = None
    pose: Optional[np.ndarray] = None
    path: Optional[str] = None


class SequenceReader:
    """Lazy random-access sequence of frames with a camera and optional ground truth.

    Subclasses find the files and call :meth:`_setup`. Common options, accepted by every
    reader (and by :func:`mambavo.data.load_sequence`):

    - ``intrinsics=[fx, fy, cx, cy]``, ``calibration=path`` or ``camera=Camera``:
      override the dataset's calibration;
    - ``undistort=True``: remap images to the pinhole camera (precomputed maps);
    - ``resize=(width, height)``: working resolution, intrinsics scaled to match;
    - ``color='rgb' | 'bgr' | 'gray'``;
    - ``start``, ``stop``, ``stride``: frame sub-range (like a slice).
    """

    format = "base"

    def __init__(self, path: PathLike, *, intrinsics: Optional[Sequence[float]] = None,
                 calibration: Optional[PathLike] = None, camera: Optional[Camera] = None,
                 undistort: bool = False, resize: Optional[Tuple[int, int]] = None,
                 color: str = "rgb", start: int = 0, stop: Optional[int] = None,
                 stride: int = 1):
        self.path = Path(path)
        if color not in COLOR_MODES:
            raise ValueError(f"color must be one of {COLOR_MODES}, got {color!r}")
        if stride < 1 or start < 0:
            raise ValueError(f"need start >= 0 and stride >= 1, got start={start}, "
                             f"stride={stride}")
        if sum(x is not None for x in (intrinsics, calibration, camera)) > 1:
            raise ValueError("give at most one of intrinsics, calibration and camera")
        if resize is not None:
            resize = (int(resize[0]), int(resize[1]))
            if resize[0] <= 0 or resize[1] <= 0:
                raise ValueError(f"resize must be a positive (width, height), got {resize}")
        self._opt_intrinsics = intrinsics
        self._opt_calibration = calibration
        self._opt_camera = camera
        self._undistort = bool(undistort)
        self._resize = resize
        self._color = color
        self._slice = slice(start, stop, stride)

    # --- for subclasses -------------------------------------------------------------------
    def _override_camera(self, default: Optional[Camera], size: Optional[Tuple[int, int]]
                         ) -> Camera:
        """The camera from the user's options, else ``default``; ``size`` (w, h) fills in
        the image size for bare intrinsics."""
        if self._opt_camera is not None:
            return self._opt_camera
        if self._opt_calibration is not None:
            return load_calibration(self._opt_calibration)
        if self._opt_intrinsics is not None:
            if size is None:
                raise ValueError(f"{self.path}: cannot tell the image size for the given "
                                 "intrinsics")
            return Camera(tuple(self._opt_intrinsics), size[0], size[1])
        if default is None:
            raise ValueError(f"{self.path}: no calibration found; pass intrinsics=[fx, fy, "
                             "cx, cy], calibration=FILE or camera=Camera(...)")
        return default

    def _setup(self, *, images: List[Path], timestamps: np.ndarray, camera: Camera,
               ground_truth: Optional[Trajectory] = None,
               frame_poses: Optional[np.ndarray] = None,
               depths: Optional[List[Optional[Path]]] = None, depth_scale: float = 1.0,
               check_files: bool = True, timestamp_source: str = "",
               per_frame_gt: bool = False) -> None:
        """Store the per-frame lists (then cut by start/stop/stride).

        ``per_frame_gt``: ``ground_truth`` has one pose per image (KITTI, TartanAir, ...):
        it gives the frame poses and follows the sub-range. Otherwise frames get the
        nearest ground-truth pose within 0.01 s (evo's association rule), or the given
        ``frame_poses`` (N, 7; NaN rows: unknown).
        """
        n = len(images)
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(ts) != n:
            raise ValueError(f"{timestamp_source or self.path}: {len(ts)} timestamps for "
                             f"{n} images")
        if n == 0:
            raise ValueError(f"{self.path}: no images found")
        bad = np.nonzero(np.diff(ts) <= 0)[0]
        if len(bad):
            i = int(bad[0]) + 1
            raise ValueError(f"{timestamp_source or self.path}: timestamps not increasing at "
                             f"frame {i} ({ts[i]!r} after {ts[i - 1]!r})")
        if check_files:
            for p in images:
                if not p.is_file():
                    raise FileNotFoundError(f"{p}: image not found")
        if per_frame_gt and ground_truth is not None:
            if len(ground_truth) != n:
                raise ValueError(f"{ground_truth.name or self.path}: {len(ground_truth)} "
                                 f"ground-truth poses for {n} images")
            frame_poses = ground_truth.poses
        elif frame_poses is None and ground_truth is not None and \
                ground_truth.timestamps is not None:
            frame_poses = np.full((n, 7), np.nan)
            i_f, i_g = match_timestamps(ts, ground_truth.timestamps, 0.01)
            frame_poses[i_f] = ground_truth.poses[i_g]
        if frame_poses is not None and len(frame_poses) != n:
            raise ValueError(f"{self.path}: {len(frame_poses)} ground-truth poses for "
                             f"{n} images")
        idx = np.arange(n)[self._slice]
        if len(idx) == 0:
            raise ValueError(f"{self.path}: start/stop/stride select no frames of {n}")
        self._images = [images[i] for i in idx]
        self._timestamps = ts[idx]
        self._timestamps.setflags(write=False)
        self._depths = None if depths is None else [depths[i] for i in idx]
        self._depth_scale = depth_scale
        self._frame_poses = None if frame_poses is None else np.asarray(frame_poses)[idx]
        if ground_truth is not None and (per_frame_gt or ground_truth.timestamps is None):
            # Per-frame ground truth follows the frames and takes their timestamps.
            ground_truth = Trajectory(ground_truth.matrices[idx], self._timestamps,
                                      ground_truth.name)
        self._ground_truth = ground_truth
        self.raw_camera = camera
        out = camera.pinhole() if self._undistort else camera
        if self._resize is not None:
            out = out.resized(*self._resize)
        self.camera = out
        self._undistorter: Optional[Undistorter] = None
        if self._undistort and camera.is_distorted:
            # One remap does undistortion and resizing together.
            self._undistorter = camera.undistorter(out)

    # --- public API ----------------------------------------------------------------------
    camera: Camera
    raw_camera: Camera

    @property
    def ground_truth(self) -> Optional[Trajectory]:
        """Ground-truth camera-to-world trajectory (its own timestamps), or None."""
        return self._ground_truth

    @property
    def frame_poses(self) -> Optional[np.ndarray]:
        """(N, 7) ground-truth pose per frame (NaN rows where none is known), or None."""
        return self._frame_poses

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) frame timestamps in seconds (frame index where the dataset has none)."""
        return self._timestamps

    @property
    def has_depth(self) -> bool:
        return self._depths is not None and any(d is not None for d in self._depths)

    def __len__(self) -> int:
        return len(self._images)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> Frame:
        if not isinstance(i, (int, np.integer)):
            raise TypeError("frames are indexed by integers; use start/stop/stride options "
                            "for sub-ranges")
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        image = self._convert(self._read_image(i), i)
        depth = None
        if self._depths is not None and self._depths[i] is not None:
            depth = self._geometry(self._read_depth(self._depths[i]), nearest=True)
        pose = None
        if self._frame_poses is not None and np.all(np.isfinite(self._frame_poses[i])):
            pose = np.array(self._frame_poses[i])
        return Frame(index=int(i), timestamp=float(self._timestamps[i]), image=image,
                     depth=depth, pose=pose, path=str(self._images[i]))

    def __repr__(self) -> str:
        c = getattr(self, "camera", None)
        if c is None:  # construction failed part-way
            return f"<{type(self).__name__} {str(self.path)!r}>"
        return (f"<{type(self).__name__} {str(self.path)!r}: {len(self)} frames, "
                f"{c.width}x{c.height}, gt={'yes' if self._ground_truth else 'no'}>")

    # --- image handling ------------------------------------------------------------------
    def _read_image(self, i: int) -> np.ndarray:
        return read_image(self._images[i])

    def _read_depth(self, path: Path) -> np.ndarray:
        import cv2

        if not path.is_file():
            raise FileNotFoundError(f"{path}: depth image not found")
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2:
            raise ValueError(f"{path}: unreadable depth image (expected a 16-bit "
                             "single-channel PNG)")
        return d.astype(np.float32) / np.float32(self._depth_scale)

    def _convert(self, img: np.ndarray, i: int) -> np.ndarray:
        import cv2

        raw = self.raw_camera
        if img.shape[:2] != (raw.height, raw.width):
            raise ValueError(f"{self._images[i]}: image is {img.shape[1]}x{img.shape[0]}, "
                             f"the camera {raw.width}x{raw.height}")
        if img.dtype != np.uint8:
            # 16-bit images: keep the top 8 bits, what the networks expect.
            img = (img >> 8).astype(np.uint8) if img.dtype == np.uint16 else \
                np.clip(img, 0, 255).astype(np.uint8)
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if self._color == "gray":
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        else:
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            if self._color == "rgb":
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return self._geometry(img, nearest=False)

    def _geometry(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        import cv2

        if self._undistorter is not None:
            return self._undistorter(img, nearest=nearest)
        if self._resize is not None and img.shape[1::-1] != tuple(self._resize):
            if nearest:
                # Pixel-centre aligned (plain INTER_NEAREST takes each output pixel's top-left
                # source pixel: depth shifted by up to half an output pixel).
                interp = cv2.INTER_NEAREST_EXACT
            elif self._resize[0] < img.shape[1]:
                interp = cv2.INTER_AREA  # anti-aliased downscaling
            else:
                interp = cv2.INTER_LINEAR
            return cv2.resize(img, self._resize, interpolation=interp)
        return img


def read_image(path: Path) -> np.ndarray:
    """``cv2.imread`` (unchanged depth/channels, BGR) with errors that name the file."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: unreadable or corrupt image")
    return img


def image_size(path: Path) -> Tuple[int, int]:
    """``(width, height)`` of an image file."""
    img = read_image(path)
    return img.shape[1], img.shape[0]


def read_file_list(path: Path, *, delimiter: Optional[str] = None, what: str = "line"
                   ) -> List[Tuple[int, str, str]]:
    """``(line number, timestamp text, file name)`` rows of ``rgb.txt``-style lists.

    The timestamp stays text so callers can parse nanoseconds exactly.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    rows = []
    with open(path, "r", encoding="utf-8-sig") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = [p.strip() for p in line.split(delimiter)]
            if len(parts) < 2 or not parts[1]:
                raise ValueError(f"{path}:{lineno}: malformed {what}: expected 'timestamp "
                                 f"filename', got {line[:80]!r}")
            try:
                float(parts[0])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: malformed {what}: bad timestamp "
                                 f"{parts[0]!r}") from None
            rows.append((lineno, parts[0], parts[1]))
    if not rows:
        raise ValueError(f"{path}: no entries")
    return rows


def check_increasing(path: Path, stamps: np.ndarray, lines: Sequence[int]) -> None:
    """Raise naming ``path`` and the line of the first non-increasing timestamp."""
    bad = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(bad):
        i = int(bad[0]) + 1
        raise ValueError(f"{path}:{lines[i]}: timestamps not increasing ({stamps[i]!r} after "
                         f"{stamps[i - 1]!r})")


def find_calibration(dirs: Sequence[Path], names: Sequence[str] = (
        "calibration.yaml", "calibration.yml", "calibration.json", "camera.yaml",
        "camera.yml", "camera.json", "calib.yaml", "intrinsics.yaml", "intrinsics.json"),
        K_names: Sequence[str] = ("K.txt",), size: Optional[Tuple[int, int]] = None
        ) -> Optional[Camera]:
    """The first calibration file found in ``dirs`` (YAML/JSON first, then ``K.txt``)."""
    for d in dirs:
        for name in names:
            if (d / name).is_file():
                return load_calibration(d / name)
    for d in dirs:
        for name in K_names:
            if (d / name).is_file():
                if size is None:
                    raise ValueError(f"{d / name}: cannot tell the image size")
                try:
                    return Camera.from_K(read_K(d / name), size[0], size[1])
                except ValueError as exc:
                    raise ValueError(f"{d / name}: {exc}") from None
    return None
