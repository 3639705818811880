"""``orb`` and ``sift``: OpenCV keypoints and descriptors matched against the newest keyframe.

Each frame's features are matched to the reference keyframe's with a k-nearest-neighbour
search, Lowe's ratio test and a mutual (cross) check, so every reference feature is matched
at most once. Detection is spread over the image: about twice the wanted number of
keypoints is detected and the strongest ones are kept per grid cell. A matched feature
carries the reference feature's track id; when the frame becomes a keyframe, its unmatched
features get fresh ids and the frame becomes the new reference. Weights come from the
detection scale (features found at coarse pyramid levels are less precise).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..config import FrontendConfig
from .base import MotionHint, Observations, corner_subpixel, in_bounds

__all__ = ["DescriptorMatcher", "ORBMatcher", "SIFTMatcher"]


class DescriptorMatcher:
    name = "descriptor"
    #: Refine keypoints with cv2.cornerSubPix (FAST corners: yes; SIFT blobs: no).
    _refine_corners = False

    def __init__(self, config: Optional[FrontendConfig] = None):
        import cv2

        self.cfg = config or FrontendConfig(name=self.name)
        self._cv2 = cv2
        self._detector = self._make_detector()
        self._bf = cv2.BFMatcher(self._norm_type(), crossCheck=False)
        self._next_id = 0
        self.reset()

    # --- subclass hooks -------------------------------------------------------------------
    def _make_detector(self):
        raise NotImplementedError

    def _norm_type(self):
        raise NotImplementedError

    def _scale(self, kps) -> np.ndarray:
        """Detection scale of each keypoint (1 = full resolution)."""
        raise NotImplementedError

    # --- protocol -------------------------------------------------------------------------
    def reset(self) -> None:
        self._ref_ids = np.zeros(0, np.int64)
        self._ref_desc = None
        self._cur = None      # (uv, desc, weights, ref index or -1) of the last track()
        self._accepted = None

    def track(self, gray: np.ndarray, hint: Optional[MotionHint] = None) -> Observations:
        uv, desc, w = self._detect(gray)
        ref_idx = np.full(len(uv), -1, np.int64)
        if self._ref_desc is not None and len(uv) and len(self._ref_desc) >= 2:
            ref_idx = self._match(desc)
        self._cur = (uv, desc, w, ref_idx)
        m = ref_idx >= 0
        return Observations(self._ref_ids[ref_idx[m]], uv[m], w[m])

    def accept(self, keep: Optional[np.ndarray] = None) -> None:
        if self._cur is None:
            raise RuntimeError("accept() without a preceding track()")
        uv, desc, w, ref_idx = self._cur
        if keep is not None:
            keep = np.asarray(keep, dtype=bool)
            matched = np.nonzero(ref_idx >= 0)[0]
            if keep.shape != matched.shape:
                raise ValueError(f"keep must have shape {matched.shape}, got {keep.shape}")
            ref_idx = ref_idx.copy()
            ref_idx[matched[~keep]] = -1
        self._accepted = (uv, desc, w, ref_idx)
        self._cur = None

    def make_keyframe(self) -> Observations:
        if self._accepted is None:
            raise RuntimeError("make_keyframe() before any accepted frame")
        uv, desc, w, ref_idx = self._accepted
        ids = np.empty(len(uv), np.int64)
        m = ref_idx >= 0
        ids[m] = self._ref_ids[ref_idx[m]]
        new = ~m
        ids[new] = np.arange(self._next_id, self._next_id + int(new.sum()))
        self._next_id += int(new.sum())
        self._ref_ids, self._ref_desc = ids, desc
        # The accepted frame is now the reference: its matches are identities.
        self._accepted = (uv, desc, w, np.arange(len(uv)))
        return Observations(ids[new], uv[new], w[new])

    # --- helpers --------------------------------------------------------------------------
    def _detect(self, gray: np.ndarray):
        cfg = self.cfg
        kps = self._detector.detect(gray, None)
        if not kps:
            return np.zeros((0, 2)), None, np.zeros(0)
        kps = self._spread(kps, gray.shape, cfg.max_features)
        kps, desc = self._detector.compute(gray, kps)
        if desc is None or not kps:
            return np.zeros((0, 2)), None, np.zeros(0)
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        if cfg.subpixel and self._refine_corners:
            # Keypoints detected on pyramid levels sit on that level's pixel grid: refine
            # them to the corner on the full-resolution image.
            ref = corner_subpixel(gray, uv.astype(np.float32).reshape(-1, 1, 2))
            ref = ref.reshape(-1, 2).astype(np.float64)
            close = np.linalg.norm(ref - uv, axis=1) < 2.0
            uv[close] = ref[close]
        ok = in_bounds(uv, gray.shape, cfg.border)
        scale = self._scale(kps)
        w = np.clip(1.0 / scale ** 2, 0.05, 1.0)
        return uv[ok], desc[ok], w[ok]

    def _spread(self, kps, shape, n):
        """At most ``n`` keypoints: round-robin over grid cells, strongest first, so that
        textured areas do not take every feature."""
        if len(kps) <= n:
            return list(kps)
        h, w = shape
        side = max(8.0, float(np.sqrt(h * w / max(1.0, n / 4.0))))  # ~4 features per cell
        cols = int(np.ceil(w / side))
        resp = np.array([k.response for k in kps])
        pts = np.array([k.pt for k in kps])
        cell = (pts[:, 1] // side).astype(np.int64) * cols + (pts[:, 0] // side).astype(np.int64)
        order = np.lexsort((-resp, cell))
        sorted_cells = cell[order]
        start = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank = np.empty(len(kps), np.int64)
        rank[order] = np.arange(len(order)) - start
        sel = np.lexsort((-resp, rank))[:n]
        return [kps[i] for i in sel]

    def _match(self, desc: np.ndarray) -> np.ndarray:
        """Reference index per current feature (-1: none), ratio test + mutual check."""
        knn = self._bf.knnMatch(desc, self._ref_desc, k=2)
        n = len(desc)
        best = np.full(n, -1, np.int64)
        dist = np.full(n, np.inf)
        for q, pair in enumerate(knn):
            if len(pair) == 2 and pair[0].distance < self.cfg.ratio * pair[1].distance:
                best[q] = pair[0].trainIdx
                dist[q] = pair[0].distance
            elif len(pair) == 1:
                best[q] = pair[0].trainIdx
                dist[q] = pair[0].distance
        # Mutual: keep, per reference feature, only its closest query.
        m = np.nonzero(best >= 0)[0]
        if len(m):
            order = m[np.lexsort((dist[m], best[m]))]
            first = np.ones(len(order), bool)
            first[1:] = best[order][1:] != best[order][:-1]
            drop = order[~first]
            best[drop] = -1
        return best


class ORBMatcher(DescriptorMatcher):
    name = "orb"
    _refine_corners = True

    def _make_detector(self):
        return self._cv2.ORB_create(nfeatures=2 * self.cfg.max_features, scaleFactor=1.2,
                                    nlevels=8, edgeThreshold=max(19, self.cfg.border),
                                    fastThreshold=5)

    def _norm_type(self):
        return self._cv2.NORM_HAMMING

    def _scale(self, kps) -> np.ndarray:
        return 1.2 ** np.array([k.octave for k in kps], dtype=np.float64)


class SIFTMatcher(DescriptorMatcher):
    name = "sift"

    def _make_detector(self):
        return self._cv2.SIFT_create(nfeatures=2 * self.cfg.max_features,
                                     contrastThreshold=0.01)

    def _norm_type(self):
        return self._cv2.NORM_L2

    def _scale(self, kps) -> np.ndarray:
        # OpenCV packs the octave in the low byte (signed; -1 = the upsampled image).
        octave = np.array([k.octave & 255 for k in kps], dtype=np.int64)
        octave = np.where(octave >= 128, octave - 256, octave)
        return 2.0 ** np.clip(octave, 0, None).astype(np.float64)
