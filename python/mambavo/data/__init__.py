"""Sequences, cameras and synthetic scenes.

- :class:`Camera`: pinhole intrinsics ``[fx fy cx cy]``, size, distortion (none, radtan,
  equidistant); undistortion maps and resizing.
- :func:`load_sequence`: lazy readers for TUM RGB-D, EuRoC MAV, KITTI odometry,
  TartanAir, 7-Scenes, image folders and videos, yielding :class:`Frame` objects.
- :mod:`mambavo.data.synthetic`: procedural scenes with exact depth and correspondences.
"""

from .calibration import load_calibration, read_K, save_calibration
from .camera import DISTORTION_MODELS, Camera, Undistorter
from .detect import READERS, detect_format, load_sequence
from .euroc import EuRoCSequence
from .folder import ImageFolderSequence, VideoSequence
from .kitti import KITTISequence
from .sequence import Frame, SequenceReader
from .seven_scenes import SevenScenesSequence
from .tartanair import TartanAirSequence, ned_to_camera
from .tum import TUMRGBDSequence

__all__ = [
    "Camera", "Undistorter", "DISTORTION_MODELS", "load_calibration", "save_calibration",
    "read_K", "Frame", "SequenceReader", "load_sequence", "detect_format", "READERS",
    "TUMRGBDSequence", "EuRoCSequence", "KITTISequence", "TartanAirSequence",
    "SevenScenesSequence", "ImageFolderSequence", "VideoSequence", "ned_to_camera",
]
