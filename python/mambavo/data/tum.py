"""TUM RGB-D sequences: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..eval.associate import match_timestamps
from ..eval.io import read_tum
from .camera import Camera
from .sequence import (SequenceReader, check_increasing, find_calibration, image_size,
                       read_file_list)

__all__ = ["TUMRGBDSequence", "TUM_CAMERAS"]

# Colour-camera calibrations published with the dataset (fr3 images are undistorted).
TUM_CAMERAS = {
    "fr1": Camera((517.306408, 516.469215, 318.643040, 255.313989), 640, 480, "radtan",
                  (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": Camera((520.908620, 521.007327, 325.141442, 249.701764), 640, 480, "radtan",
                  (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": Camera((535.4, 539.2, 320.1, 247.6), 640, 480),
}
# The dataset's "ROS default" intrinsics, used when the sequence is not recognised.
TUM_DEFAULT = (525.0, 525.0, 319.5, 239.5)
TUM_DEPTH_SCALE = 5000.0


def tum_camera_for(path: Path) -> Optional[Camera]:
    """The published calibration for a ``..._freiburgN_...`` / ``frN`` folder name."""
    m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", path.resolve().name.lower())
    return TUM_CAMERAS.get(f"fr{m.group(1)}") if m else None


class TUMRGBDSequence(SequenceReader):
    """A TUM RGB-D folder. Depth frames are matched to colour frames by nearest
    timestamp within ``depth_max_diff`` seconds (0.02, as TUM's ``associate.py``).

    Calibration: the user's options, else a calibration file in the folder
    (``calibration.yaml``...), else the published fr1/fr2/fr3 calibration recognised from
    the folder name, else TUM's default ``525 525 319.5 239.5``.
    """

    format = "tum"

    def __init__(self, path, *, depth_max_diff: float = 0.02, **options):
        super().__init__(path, **options)
        root = self.path
        rgb_list = root / "rgb.txt"
        rows = read_file_list(rgb_list, what="rgb.txt line")
        stamps = np.array([float(r[1]) for r in rows])
        check_increasing(rgb_list, stamps, [r[0] for r in rows])
        images = [root / r[2] for r in rows]
        depths = None
        depth_list = root / "depth.txt"
        if depth_list.is_file():
            drows = read_file_list(depth_list, what="depth.txt line")
            dstamps = np.array([float(r[1]) for r in drows])
            check_increasing(depth_list, dstamps, [r[0] for r in drows])
            i_rgb, i_d = match_timestamps(stamps, dstamps, depth_max_diff)
            depths = [None] * len(images)
            for a, b in zip(i_rgb, i_d):
                depths[a] = root / drows[b][2]
        gt = None
        if (root / "groundtruth.txt").is_file():
            gt = read_tum(root / "groundtruth.txt")
        size = image_size(images[0])
        default = find_calibration([root], size=size) or tum_camera_for(root) or \
            Camera(TUM_DEFAULT, size[0], size[1])
        camera = self._override_camera(default, size)
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    depths=depths, depth_scale=TUM_DEPTH_SCALE, timestamp_source=str(rgb_list))
