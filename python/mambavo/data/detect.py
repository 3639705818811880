"""``load_sequence``: open any supported sequence, detecting its format."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Dict, Type, Union

from .euroc import EuRoCSequence
from .folder import VIDEO_SUFFIXES, ImageFolderSequence, VideoSequence, image_files
from .kitti import KITTISequence
from .sequence import SequenceReader
from .seven_scenes import SevenScenesSequence
from .tartanair import TartanAirSequence
from .tum import TUMRGBDSequence

__all__ = ["load_sequence", "detect_format", "READERS"]

READERS: Dict[str, Type[SequenceReader]] = {
    "tum": TUMRGBDSequence,
    "euroc": EuRoCSequence,
    "kitti": KITTISequence,
    "tartanair": TartanAirSequence,
    "7scenes": SevenScenesSequence,
    "images": ImageFolderSequence,
    "video": VideoSequence,
}

_SEVEN = re.compile(r"^frame-\d+\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def detect_format(path: Union[str, "os.PathLike[str]"]) -> str:
    """The reader name for ``path`` (a key of :data:`READERS`)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() in VIDEO_SUFFIXES:
            return "video"
        raise ValueError(f"{p}: not a sequence folder or a video ({', '.join(VIDEO_SUFFIXES)})")
    if (p / "mav0").is_dir() or ((p / "cam0" / "data.csv").is_file()):
        return "euroc"
    if (p / "rgb.txt").is_file():
        return "tum"
    if (p / "sequences").is_dir() or any((p / f"image_{k}").is_dir() for k in range(4)):
        return "kitti"
    if (p / "image_left").is_dir() or (p / "pose_left.txt").is_file():
        return "tartanair"
    if any(_SEVEN.match(q.name) for q in p.iterdir()):
        return "7scenes"
    if image_files(p) or any((p / s).is_dir() and image_files(p / s)
                             for s in ("images", "image", "rgb", "imgs", "frames", "color")):
        return "images"
    raise ValueError(f"{p}: cannot detect the sequence format (expected TUM rgb.txt, EuRoC "
                     "mav0/, KITTI sequences/ or image_0/, TartanAir image_left/, 7-Scenes "
                     "frame-*.color.png, an image folder, or a video file)")


def load_sequence(path: Union[str, "os.PathLike[str]"], format: str = None,
                  **options) -> SequenceReader:
    """Open a sequence; ``format`` (a key of :data:`READERS`) skips detection.

    ``options`` go to the reader: the common ones (``intrinsics``, ``calibration``,
    ``camera``, ``undistort``, ``resize``, ``color``, ``start``, ``stop``, ``stride``) and
    the format's own (e.g. ``sequence``/``camera_id`` for KITTI, ``cam`` for EuRoC).
    """
    fmt = detect_format(path) if format is None else format
    if fmt not in READERS:
        raise ValueError(f"unknown sequence format {fmt!r}; expected one of {tuple(READERS)}")
    return READERS[fmt](path, **options)
