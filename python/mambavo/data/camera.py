"""The :class:`Camera` type: pinhole intrinsics, image size and lens distortion.

Distortion models (coefficients act on normalised image coordinates, as in OpenCV):

- ``none``: pinhole.
- ``radtan``: radial-tangential (OpenCV ``plumb_bob``; EuRoC ``radial-tangential``),
  ``[k1, k2, p1, p2]`` or ``[k1, k2, p1, p2, k3]``.
- ``equidistant``: Kannala-Brandt fisheye (OpenCV ``cv2.fisheye``; EuRoC
  ``equidistant``), ``[k1, k2, k3, k4]``.

Pixel centres are at integer coordinates; ``(0, 0)`` is the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

__all__ = ["Camera", "Undistorter", "DISTORTION_MODELS"]

DISTORTION_MODELS = ("none", "radtan", "equidistant")
_ALIASES = {
    "none": "none", "pinhole": "none", "": "none",
    "radtan": "radtan", "radial-tangential": "radtan", "radial_tangential": "radtan",
    "plumb_bob": "radtan", "plumb-bob": "radtan", "brown": "radtan", "opencv": "radtan",
    "equidistant": "equidistant", "fisheye": "equidistant", "kannala-brandt": "equidistant",
    "kannala_brandt": "equidistant", "kb4": "equidistant",
}
_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: ``intrinsics = (fx, fy, cx, cy)`` in pixels at ``width`` x
    ``height``, plus a distortion model and its coefficients."""

    intrinsics: Tuple[float, float, float, float]
    width: int
    height: int
    distortion_model: str = "none"
    distortion: Tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        k = tuple(float(v) for v in np.asarray(self.intrinsics, dtype=np.float64).reshape(-1))
        if len(k) != 4:
            raise ValueError(f"intrinsics must be [fx, fy, cx, cy], got {len(k)} values")
        if not all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
            raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {k}")
        if int(self.width) != self.width or int(self.height) != self.height \
                or self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive integers, got "
                             f"{self.width}x{self.height}")
        model = _ALIASES.get(str(self.distortion_model).lower())
        if model is None:
            raise ValueError(f"unknown distortion model {self.distortion_model!r}; expected "
                             f"one of {DISTORTION_MODELS}")
        d = tuple(float(v) for v in np.asarray(self.distortion, dtype=np.float64).reshape(-1))
        if model != "none" and not any(d) and len(d) in _N_COEFFS[model]:
            model, d = "none", ()  # all-zero coefficients: a pinhole camera
        if model == "none" and any(d):
            raise ValueError("distortion coefficients given with distortion model 'none'")
        if model == "none":
            d = ()
        if len(d) not in _N_COEFFS[model]:
            raise ValueError(f"distortion model {model!r} takes "
                             f"{' or '.join(map(str, _N_COEFFS[model]))} coefficients, "
                             f"got {len(d)}")
        if not all(np.isfinite(d)):
            raise ValueError(f"distortion coefficients must be finite, got {d}")
        object.__setattr__(self, "intrinsics", k)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion_model", model)
        object.__setattr__(self, "distortion", d)

    # --- construction -----------------------------------------------------------------
    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, distortion_model: str = "none",
               distortion: Sequence[float] = ()) -> "Camera":
        """From a 3x3 calibration matrix (skew must be zero)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) \
                or abs(K[1, 0]) > 1e-12:
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls((K[0, 0], K[1, 1], K[0, 2], K[1, 2]), width, height, distortion_model,
                   tuple(distortion))

    @classmethod
    def from_dict(cls, d: Dict) -> "Camera":
        """Inverse of :meth:`to_dict` (see :mod:`mambavo.data.calibration` for file keys)."""
        from .calibration import camera_from_mapping

        return camera_from_mapping(d)

    def to_dict(self) -> Dict:
        """Plain mapping in the calibration-file layout."""
        return {"width": self.width, "height": self.height, "intrinsics": list(self.intrinsics),
                "distortion_model": self.distortion_model, "distortion": list(self.distortion)}

    # --- accessors ----------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return self.intrinsics[0]

    @property
    def fy(self) -> float:
        return self.intrinsics[1]

    @property
    def cx(self) -> float:
        return self.intrinsics[2]

    @property
    def cy(self) -> float:
        return self.intrinsics[3]

    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix."""
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> Tuple[int, int]:
        """``(width, height)``."""
        return self.width, self.height

    @property
    def is_distorted(self) -> bool:
        return self.distortion_model != "none"

    # --- derived cameras ----------------------------------------------------------------
    def resized(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (what ``cv2.resize`` produces).

        With pixel centres at integer coordinates, ``c' = (c + 0.5) s - 0.5`` and
        ``f' = f s`` per axis; distortion coefficients (normalised coordinates) are kept.
        """
        sx, sy = width / self.width, height / self.height
        fx, fy, cx, cy = self.intrinsics
        return Camera((fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5),
                      width, height, self.distortion_model, self.distortion)

    def pinhole(self) -> "Camera":
        """The same intrinsics and size without distortion (the undistorted camera)."""
        return Camera(self.intrinsics, self.width, self.height)

    # --- projection ---------------------------------------------------------------------
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply the lens model to (N, 2) normalised coordinates ``(X/Z, Y/Z)``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        d = self.distortion
        if self.distortion_model == "none":
            return xy.copy()
        if self.distortion_model == "radtan":
            k1, k2, p1, p2 = d[:4]
            k3 = d[4] if len(d) > 4 else 0.0
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], 1)
        k1, k2, k3, k4 = d
        r = np.sqrt(x * x + y * y)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 1e-12, theta_d / r, 1.0)
        return xy * scale[:, None]

    def undistort(self, xy_distorted: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Invert :meth:`distort` for (N, 2) distorted normalised coordinates (Newton's
        method, to ~1e-12 within the model's invertible range)."""
        xd = np.asarray(xy_distorted, dtype=np.float64).reshape(-1, 2)
        if self.distortion_model == "none":
            return xd.copy()
        d = self.distortion
        if self.distortion_model == "equidistant":
            k1, k2, k3, k4 = d
            theta_d = np.linalg.norm(xd, axis=1)
            th = theta_d.copy()
            for _ in range(iterations):
                t2 = th * th
                f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
                df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                step = f / df
                th = th - step
                if np.max(np.abs(step), initial=0.0) < 1e-15:
                    break
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(theta_d > 1e-12, np.tan(th) / theta_d, 1.0)
            return xd * scale[:, None]
        k1, k2, p1, p2 = d[:4]
        k3 = d[4] if len(d) > 4 else 0.0
        xy = xd.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dr = k1 + r2 * (2 * k2 + r2 * 3 * k3)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd[:, 0]
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xd[:, 1]
            a = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
            c = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
            det = a * c - b * b
            sx = (c * fx - b * fy) / det
            sy = (a * fy - b * fx) / det
            xy[:, 0] -= sx
            xy[:, 1] -= sy
            if max(np.max(np.abs(sx), initial=0.0), np.max(np.abs(sy), initial=0.0)) < 1e-15:
                break
        return xy

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3) (``Z > 0``), with distortion."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        xy = self.distort(p[:, :2] / p[:, 2:3])
        fx, fy, cx, cy = self.intrinsics
        return np.stack([fx * xy[:, 0] + cx, fy * xy[:, 1] + cy], 1)

    def unproject(self, pixels: np.ndarray, depth: Optional[np.ndarray] = None) -> np.ndarray:
        """Camera-frame points (N, 3) at z-``depth`` (rays with ``Z = 1`` if None)."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        fx, fy, cx, cy = self.intrinsics
        xy = self.undistort(np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], 1))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        if depth is None:
            return rays
        return rays * np.asarray(depth, dtype=np.float64).reshape(-1, 1)

    def undistorter(self, target: Optional["Camera"] = None) -> "Undistorter":
        """Precomputed remapping from this camera's images to ``target`` (default: the
        pinhole camera with the same intrinsics and size)."""
        return Undistorter(self, self.pinhole() if target is None else target)


class Undistorter:
    """Remaps images of ``source`` (distorted) to the pinhole camera ``target``.

    The maps are computed once (``cv2.initUndistortRectifyMap`` or its fisheye version),
    and ``target`` may have another resolution, so undistortion and resizing are a
    single ``cv2.remap``.
    """

    def __init__(self, source: Camera, target: Camera):
        import cv2

        if target.is_distorted:
            raise ValueError("the target camera of an undistortion must be a pinhole camera")
        self.source = source
        self.target = target
        size = (target.width, target.height)
        if source.distortion_model == "equidistant":
            self.map_x, self.map_y = cv2.fisheye.initUndistortRectifyMap(
                source.K, np.array(source.distortion), np.eye(3), target.K, size,
                cv2.CV_32FC1)
        else:
            coeffs = np.array(source.distortion) if source.is_distorted else np.zeros(5)
            self.map_x, self.map_y = cv2.initUndistortRectifyMap(
                source.K, coeffs, np.eye(3), target.K, size, cv2.CV_32FC1)

    def __call__(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Remap an image (``nearest=True`` for depth maps: no blending across edges)."""
        import cv2

        if image.shape[:2] != (self.source.height, self.source.width):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, the camera "
                             f"{self.source.width}x{self.source.height}")
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, self.map_x, self.map_y, interp, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
