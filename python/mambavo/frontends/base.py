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

__all__ = ["Observations", "Matcher", "MotionHint", "empty_observations", "spread_mask",
           "structure_information", "structure_tensor", "isotropic_information",
           "corner_subpixel"]


@dataclass(frozen=True)
class Observations:
    """Features of one frame: ``ids`` (N,) int64 track ids, ``uv`` (N, 2) float64 pixels,
    ``weights`` (N,) float64 confidence (> 0; the BA information per pixel) and optionally
    ``information`` (N, 3) float64 ``[i_xx, i_yy, i_xy]``: the shape of each observation's
    2x2 information, scaled by its weight (None: isotropic, ``[1, 1, 0]``); see
    :func:`structure_information`; optionally ``appearance`` (N,) float64: how much each
    patch differs from its anchor's, relative to the frame's median (KLT's anchor
    refinement; 0 for a new detection, NaN where not measured, None: no front end's
    measure); optionally ``structure`` (N, 3) float64 ``[m_xx, m_yy, m_xy]``: the
    structure tensor of each observation's tracking window (:func:`structure_tensor`,
    Lucas-Kanade's inverse covariance up to the image noise; KLT with
    ``frontend.structure_tensor``; NaN where not measured), which the final BA weighs
    by."""

    ids: np.ndarray
    uv: np.ndarray
    weights: np.ndarray
    information: Optional[np.ndarray] = None
    appearance: Optional[np.ndarray] = None
    structure: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        n = len(self.ids)
        if self.uv.shape != (n, 2) or self.weights.shape != (n,):
            raise ValueError(f"observations: {n} ids, uv {self.uv.shape}, "
                             f"weights {self.weights.shape}")
        if self.information is not None and self.information.shape != (n, 3):
            raise ValueError(f"observations: {n} ids, information {self.information.shape}")
        if self.appearance is not None and self.appearance.shape != (n,):
            raise ValueError(f"observations: {n} ids, appearance {self.appearance.shape}")
        if self.structure is not None and self.structure.shape != (n, 3):
            raise ValueError(f"observations: {n} ids, structure {self.structure.shape}")

    def __len__(self) -> int:
        return len(self.ids)

    def information_or_isotropic(self) -> np.ndarray:
        """``information``, or ``[1, 1, 0]`` rows when there is none."""
        if self.information is not None:
            return self.information
        return isotropic_information(len(self.ids))

    def subset(self, mask: np.ndarray) -> "Observations":
        info = None if self.information is None else self.information[mask]
        app = None if self.appearance is None else self.appearance[mask]
        st = None if self.structure is None else self.structure[mask]
        return Observations(self.ids[mask], self.uv[mask], self.weights[mask], info, app, st)

    def appearance_or_unknown(self) -> np.ndarray:
        """``appearance``, or NaN (not measured) rows when there is none."""
        if self.appearance is not None:
            return self.appearance
        return np.full(len(self.ids), np.nan)

    def structure_or_unknown(self) -> np.ndarray:
        """``structure``, or NaN (not measured) rows when there is none."""
        if self.structure is not None:
            return self.structure
        return np.full((len(self.ids), 3), np.nan)

    @staticmethod
    def concat(a: "Observations", b: "Observations") -> "Observations":
        info = None
        if a.information is not None or b.information is not None:
            info = np.concatenate([a.information_or_isotropic(), b.information_or_isotropic()])
        app = None
        if a.appearance is not None or b.appearance is not None:
            app = np.concatenate([a.appearance_or_unknown(), b.appearance_or_unknown()])
        st = None
        if a.structure is not None or b.structure is not None:
            st = np.concatenate([a.structure_or_unknown(), b.structure_or_unknown()])
        return Observations(np.concatenate([a.ids, b.ids]), np.concatenate([a.uv, b.uv]),
                            np.concatenate([a.weights, b.weights]), info, app, st)


_MIN_WEAK = 1e-2


def isotropic_information(n: int) -> np.ndarray:
    """(n, 3) rows ``[1, 1, 0]``: the identity information of :class:`Observations`."""
    return np.tile(np.array([1.0, 1.0, 0.0]), (int(n), 1))


def structure_tensor(gray: np.ndarray, uv: np.ndarray, win: int) -> np.ndarray:
    """(N, 3) ``[m_xx, m_yy, m_xy]``: the mean of ``grad I grad I^T`` (central differences,
    grey levels per pixel) over the ``win`` x ``win`` window at each pixel ``uv`` (rounded;
    the image's border replicated). Lucas-Kanade's estimate of a window's shift has
    covariance ``sigma^2 / win^2 M^-1`` for image noise ``sigma``: low texture and edges
    are unsure. Only the windows are read (about as fast as whole-image Scharr and box
    filters for 600 windows at 640x480, measured on a loaded box)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 3))
    g = np.asarray(gray, np.float32)
    h, w = g.shape
    r = int(win) // 2 + 1                      # one more pixel for the differences
    j = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    i = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    d = np.arange(-r, r + 1)
    rows = np.clip(i[:, None] + d, 0, h - 1)
    cols = np.clip(j[:, None] + d, 0, w - 1)
    p = g[rows[:, :, None], cols[:, None, :]]           # (N, 2r+1, 2r+1)
    gx = (p[:, 1:-1, 2:] - p[:, 1:-1, :-2]).reshape(len(uv), -1)
    gy = (p[:, 2:, 1:-1] - p[:, :-2, 1:-1]).reshape(len(uv), -1)
    n = 4.0 * gx.shape[1]                      # the mean, and the differences' 1/2
    return np.stack([np.einsum("nk,nk->n", gx, gx), np.einsum("nk,nk->n", gy, gy),
                     np.einsum("nk,nk->n", gx, gy)], axis=1).astype(np.float64) / n


def structure_information(gray: np.ndarray, uv: np.ndarray, win: int,
                          ratio: float) -> np.ndarray:
    """(N, 3) ``[i_xx, i_yy, i_xy]``: the shape of each pixel's 2x2 information, from the
    structure tensor ``M = sum grad I grad I^T`` over the ``win`` x ``win`` window at ``uv``.

    Lucas-Kanade's estimate has covariance ``sigma^2 M^-1``: on an edge (one large
    eigenvalue) the match is sure across the edge and unsure along it, and a track slides
    along the edge as the view changes. The information keeps M's axes; its strong axis
    gets 1 and its weak axis ``min(1, ratio * lambda_min / lambda_max)`` (at least 0.01,
    so the information stays positive definite), so patches whose eigenvalues lie within
    ``ratio`` of each other stay isotropic. Flat patches (M = 0) get ``[1, 1, 0]``."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    out = isotropic_information(len(uv))
    if len(uv) == 0:
        return out
    a, b, c = structure_tensor(gray, uv, win).T
    half_tr = 0.5 * (a + b)
    disc = np.sqrt(np.maximum(0.25 * (a - b) ** 2 + c * c, 0.0))
    hi, lo = half_tr + disc, half_tr - disc
    ok = hi > 1e-12
    weak = np.ones(len(uv))
    weak[ok] = np.clip(float(ratio) * np.maximum(lo[ok], 0.0) / hi[ok], _MIN_WEAK, 1.0)
    # Unit eigenvector of the strong axis: angle of M's principal direction.
    theta = 0.5 * np.arctan2(2.0 * c, a - b)
    cs, sn = np.cos(theta), np.sin(theta)
    # I = n n^T + weak t t^T with n = (cs, sn), t = (-sn, cs).
    out[ok, 0] = cs[ok] ** 2 + weak[ok] * sn[ok] ** 2
    out[ok, 1] = sn[ok] ** 2 + weak[ok] * cs[ok] ** 2
    out[ok, 2] = (1.0 - weak[ok]) * cs[ok] * sn[ok]
    return out


@dataclass(frozen=True)
class MotionHint:
    """A prediction of the image motion since the last accepted frame, from the
    tracker's constant-velocity pose: ``homography`` (3x3, the rotation-only image motion
    ``K R K^-1``) and the predicted pixels ``uv`` of the map points' track ``ids``. Front
    ends may use it as the starting point of their search (KLT does) or ignore it."""

    homography: Optional[np.ndarray] = None
    ids: Optional[np.ndarray] = None
    uv: Optional[np.ndarray] = None


def corner_subpixel(gray: np.ndarray, pts: np.ndarray, win: int = 3,
                    iterations: int = 10, epsilon: float = 0.03) -> np.ndarray:
    """``cv2.cornerSubPix`` of ``pts`` (N, 1, 2) float32 over a (2 win + 1)² window, with
    OpenCV's IPP kernels off for the call. cornerSubPix is the one call of the front ends
    whose IPP path differs from OpenCV's own (by up to 3e-5 px), and IPP picks its code
    by instruction set (AVX2, AVX-512): on fast turns such a last-bit difference grows
    into other tracks, so the same frames gave other trajectories on other CPUs (2.2
    rad/s seed 9: 0.30 and 0.88 %; docs/odometry.md, item 17 (h)). Off, the tracks are
    the same under every dispatch level tried. The setting is per thread
    (``cv2.ipp.setUseIPP``) and is restored; it costs under 0.3 ms per call."""
    import cv2

    before = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)
    try:
        return cv2.cornerSubPix(gray, pts, (win, win), (-1, -1),
                                (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                                 int(iterations), float(epsilon)))
    finally:
        cv2.ipp.setUseIPP(before)


def empty_observations() -> Observations:
    return Observations(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))


@runtime_checkable
class Matcher(Protocol):
    """What the odometry needs from a front end (see the module docstring). A front end
    may also define ``set_intrinsics(K)`` (pinhole ``[fx fy cx cy]``); the odometry calls
    it once it knows the camera (the KLT front end's ``anchor_rotation`` needs it)."""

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
