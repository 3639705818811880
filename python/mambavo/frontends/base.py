"""The :class:`Matcher` protocol every front end implements, and its data type.

A front end turns each new grey image into **observations**: pixels with a persistent
integer *track id* per physical feature, so that the same id in two frames is a
correspondence. The odometry drives it as follows, once per input frame::

    obs = matcher.track(gray, hint)  # correspondences of this frame (ids seen before);
                                     # hint: optional predicted image motion
    ...                              # the odometry estimates the pose with them
    matcher.accept(keep)             # the frame was placed; drop the tracks marked False
    new = matcher.make_keyframe()    # (keyframes only) new features with fresh ids

A frame that is not accepted leaves the matcher's state untouched, so the next frame is
matched against the last accepted one (a black frame or a blurred one does not break the
tracks). ``reset()`` forgets everything (re-initialisation).

``track`` matches against the newest keyframe (descriptor and learned front ends) or tracks
frame to frame from the last accepted frame (KLT, where chaining is what keeps tracks
alive); either way the ids returned were issued at some keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import numpy as np

__all__ = ["Observations", "Matcher", "MotionHint", "empty_observations", "spread_mask"]


@dataclass(frozen=True)
class Observations:
    """Features of one frame: ``ids`` (N,) int64 track ids, ``uv`` (N, 2) float64 pixels,
    ``weights`` (N,) float64 confidence (> 0; the BA information per pixel)."""

    ids: np.ndarray
    uv: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ids)
        if self.uv.shape != (n, 2) or self.weights.shape != (n,):
            raise ValueError(f"observations: {n} ids, uv {self.uv.shape}, "
                             f"weights {self.weights.shape}")

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, mask: np.ndarray) -> "Observations":
        return Observations(self.ids[mask], self.uv[mask], self.weights[mask])

    @staticmethod
    def concat(a: "Observations", b: "Observations") -> "Observations":
        return Observations(np.concatenate([a.ids, b.ids]), np.concatenate([a.uv, b.uv]),
                            np.concatenate([a.weights, b.weights]))


@dataclass(frozen=True)
class MotionHint:
    """A prediction of the image motion since the last accepted frame, from the
    tracker's constant-velocity pose: ``homography`` (3x3, the rotation-only image motion
    ``K R K^-1``) and the predicted pixels ``uv`` of the map points' track ``ids``. Front
    ends may use it as the starting point of their search (KLT does) or ignore it."""

    homography: Optional[np.ndarray] = None
    ids: Optional[np.ndarray] = None
    uv: Optional[np.ndarray] = None


def empty_observations() -> Observations:
    return Observations(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))


@runtime_checkable
class Matcher(Protocol):
    """What the odometry needs from a front end (see the module docstring)."""

    #: Registry name: ``klt``, ``orb``, ``sift``, ``learned``.
    name: str

    def track(self, gray: np.ndarray, hint: Optional[MotionHint] = None) -> Observations:
        """Correspondences of a new H x W uint8 image with the tracked features; ``hint``
        (optional) predicts the image motion."""
        ...

    def accept(self, keep: Optional[np.ndarray] = None) -> None:
        """Commit the last :meth:`track`; ``keep`` (bool per observation) drops outliers."""
        ...

    def make_keyframe(self) -> Observations:
        """The accepted frame becomes the reference keyframe; returns the new features
        detected in it (fresh ids), to be added to the keyframe's observations."""
        ...

    def reset(self) -> None:
        """Forget every feature (re-initialisation)."""
        ...


def spread_mask(shape, uv: np.ndarray, radius: int, border: int) -> np.ndarray:
    """uint8 mask (255 = free) excluding the image border and discs around ``uv``."""
    import cv2

    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    b = int(border)
    mask[b:h - b, b:w - b] = 255
    r = max(1, int(radius))
    for u, v in np.asarray(uv, dtype=np.float64).reshape(-1, 2):
        if np.isfinite(u) and np.isfinite(v):
            cv2.circle(mask, (int(round(u)), int(round(v))), r, 0, -1)
    return mask


def in_bounds(uv: np.ndarray, shape, border: float) -> np.ndarray:
    h, w = shape
    return ((uv[:, 0] >= border) & (uv[:, 0] <= w - 1 - border) &
            (uv[:, 1] >= border) & (uv[:, 1] <= h - 1 - border))
