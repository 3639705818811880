"""EuRoC MAV sequences: ``mav0/cam0/{data.csv,data/,sensor.yaml}`` and
``mav0/state_groundtruth_estimate0/data.csv``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..eval.io import read_euroc
from ..eval.trajectory import Trajectory
from .calibration import load_calibration, parse_yaml
from .sequence import SequenceReader, check_increasing, image_size, read_file_list

__all__ = ["EuRoCSequence", "euroc_root"]


def euroc_root(path: Path) -> Path:
    """The ``mav0`` folder of a sequence given as its parent or itself."""
    path = Path(path)
    if (path / "mav0").is_dir():
        return path / "mav0"
    return path


class EuRoCSequence(SequenceReader):
    """A EuRoC MAV sequence (``cam0`` by default, ``cam='cam1'`` for the right camera).

    ``T_BS`` (camera to body) from ``sensor.yaml`` is kept as :attr:`T_BS`; ground truth
    (body = IMU poses in ``state_groundtruth_estimate0``) is carried to the camera:
    ``T_WC = T_WB T_BS``.
    """

    format = "euroc"

    def __init__(self, path, *, cam: str = "cam0", **options):
        super().__init__(path, **options)
        root = euroc_root(self.path)
        cam_dir = root / cam
        if not cam_dir.is_dir():
            raise FileNotFoundError(f"{cam_dir}: camera folder not found")
        csv = cam_dir / "data.csv"
        rows = read_file_list(csv, delimiter=",", what="data.csv row")
        try:
            ns = np.array([int(r[1]) for r in rows], dtype=np.int64)
        except ValueError:
            raise ValueError(f"{csv}: timestamps must be integer nanoseconds") from None
        stamps = ns / 1e9
        check_increasing(csv, ns.astype(np.float64), [r[0] for r in rows])
        images = [cam_dir / "data" / r[2] for r in rows]
        sensor = cam_dir / "sensor.yaml"
        self.T_BS = np.eye(4)
        default = None
        if sensor.is_file():
            default = load_calibration(sensor)
            tbs = parse_yaml(sensor.read_text(encoding="utf-8-sig"), str(sensor)).get("T_BS")
            if tbs is not None:
                data = tbs.get("data") if isinstance(tbs, dict) else tbs
                try:
                    self.T_BS = np.array(data, dtype=np.float64).reshape(4, 4)
                except (TypeError, ValueError):
                    raise ValueError(f"{sensor}: T_BS must hold 16 numbers") from None
        size = image_size(images[0]) if self._opt_intrinsics is not None else None
        camera = self._override_camera(default, size)
        gt = None
        gt_csv = root / "state_groundtruth_estimate0" / "data.csv"
        if gt_csv.is_file():
            body = read_euroc(gt_csv)
            gt = Trajectory(body.matrices @ self.T_BS, body.timestamps, str(gt_csv))
        self._setup(images=images, timestamps=stamps, camera=camera, ground_truth=gt,
                    timestamp_source=str(csv))
