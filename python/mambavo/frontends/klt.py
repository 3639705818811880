"""``klt``: Shi-Tomasi corners tracked frame to frame by pyramidal Lucas-Kanade.

Each tracked point is checked forward-backward (track to the new frame and back; the round
trip must land within ``fb_threshold`` pixels). Chained frame-to-frame tracking drifts
(about 0.2 px per frame under fast turns), so each track is then refined against its
*anchor*, the keyframe image where it was detected, starting from the chained estimate
(``anchor_refine``); a refinement that disagrees with the chained estimate by more than
``fb_threshold`` pixels drops the track. New corners are detected only at keyframes, away
from the surviving tracks, so each track is observed by at least two keyframes before it can
become a map point. Anchor images are kept only while one of their tracks lives.

When most tracks fail, two fallbacks run: Lucas-Kanade on both images normalised to a
common mean and contrast (an auto-exposure change breaks brightness constancy), then a
global homography from ORB matches as the starting point (a sudden turn).
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from ..config import FrontendConfig
from .base import (MotionHint, Observations, corner_subpixel, empty_observations,
                   in_bounds, spread_mask, structure_information, structure_tensor)

__all__ = ["KLTMatcher"]


class KLTMatcher:
    name = "klt"

    def __init__(self, config: Optional[FrontendConfig] = None):
        import cv2

        self.cfg = config or FrontendConfig(name="klt")
        self._cv2 = cv2
        self._win = (self.cfg.win_size, self.cfg.win_size)
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        self._next_id = 0
        self._next_anchor = 0
        self._orb = None
        self._bf = None
        self._K: Optional[np.ndarray] = None
        self.reset()

    def set_intrinsics(self, K) -> None:
        """The pinhole ``[fx fy cx cy]`` of the images (``anchor_rotation`` needs it)."""
        K = np.asarray(K, np.float64).reshape(-1)
        if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
            raise ValueError(f"K must be a finite [fx fy cx cy] with fx, fy > 0, got {K}")
        self._K = K

    # --- protocol -------------------------------------------------------------------------
    def reset(self) -> None:
        self._gray: Optional[np.ndarray] = None
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float32)
        self._anchor = np.zeros(0, np.int64)            # anchor image of each track
        self._anchor_uv = np.zeros((0, 2), np.float32)  # its pixel there
        self._anchors: Dict[int, np.ndarray] = {}
        self._pending = None

    def track(self, gray: np.ndarray, hint: Optional[MotionHint] = None) -> Observations:
        n = len(self._ids)
        if self._gray is None or n == 0:
            self._pending = (gray, np.zeros(0, bool), self._uv[:0])
            return empty_observations()
        guess, shift = self._predict(hint)
        p1, ok = self._lk(self._gray, gray, guess, shift)
        if self.cfg.normalise and ok.sum() < max(30, 0.5 * n):
            # Maybe an exposure change: Lucas-Kanade assumes constant brightness, so try
            # again on both images normalised to a common mean and contrast.
            p1b, okb = self._lk(self._normalise(self._gray), self._normalise(gray), guess,
                                shift)
            if okb.sum() > ok.sum():
                p1, ok = p1b, okb
        if ok.sum() < max(30, 0.3 * n):
            # Tracks collapsed (a sudden turn, blur): find the global image motion with
            # ORB matches and a homography, and track again from there.
            H = self._global_motion(self._gray, gray)
            if H is not None:
                g2, s2 = self._predict(MotionHint(homography=H))
                p1b, okb = self._lk(self._gray, gray, g2, s2)
                if okb.sum() > ok.sum():
                    p1, ok = p1b, okb
        uv = p1.reshape(-1, 2).astype(np.float32)
        ok &= np.all(np.isfinite(uv), axis=1)
        self._appearance = None
        if self.cfg.anchor_refine and ok.any():
            refine = self._refine_affine if self.cfg.anchor_warp == "affine" else self._refine
            uv, ok = refine(gray, uv, ok)
        ok &= in_bounds(uv, gray.shape, self.cfg.border)
        self._pending = (gray, ok, uv)
        app = None if self._appearance is None else self._appearance[ok]
        return self._observations(gray, self._ids[ok].copy(), uv[ok].astype(np.float64), app)

    def accept(self, keep: Optional[np.ndarray] = None) -> None:
        if self._pending is None:
            raise RuntimeError("accept() without a preceding track()")
        gray, ok, uv = self._pending
        sel = np.nonzero(ok)[0]
        if keep is not None:
            keep = np.asarray(keep, dtype=bool)
            if keep.shape != sel.shape:
                raise ValueError(f"keep must have shape {sel.shape}, got {keep.shape}")
            sel = sel[keep]
        self._gray = gray
        self._ids, self._uv = self._ids[sel], uv[sel]
        self._anchor, self._anchor_uv = self._anchor[sel], self._anchor_uv[sel]
        live = set(np.unique(self._anchor).tolist())
        for a in [a for a in self._anchors if a not in live]:
            del self._anchors[a]
        self._pending = None

    def make_keyframe(self) -> Observations:
        if self._gray is None:
            raise RuntimeError("make_keyframe() before any accepted frame")
        cv2 = self._cv2
        want = self.cfg.max_features - len(self._ids)
        if want <= 0:
            return empty_observations()
        mask = spread_mask(self._gray.shape, self._uv, self.cfg.min_distance,
                           self.cfg.border)
        pts = cv2.goodFeaturesToTrack(self._gray, maxCorners=int(want),
                                      qualityLevel=self.cfg.quality,
                                      minDistance=self.cfg.min_distance, mask=mask,
                                      blockSize=3)
        if pts is None or len(pts) == 0:
            return empty_observations()
        if self.cfg.subpixel:
            pts = corner_subpixel(self._gray, pts.astype(np.float32))
        uv = pts.reshape(-1, 2).astype(np.float32)
        uv = uv[in_bounds(uv, self._gray.shape, self.cfg.border)]
        ids = np.arange(self._next_id, self._next_id + len(uv), dtype=np.int64)
        self._next_id += len(uv)
        a = self._next_anchor
        self._next_anchor += 1
        self._anchors[a] = self._gray
        self._ids = np.concatenate([self._ids, ids])
        self._uv = np.concatenate([self._uv, uv])
        self._anchor = np.concatenate([self._anchor, np.full(len(uv), a, np.int64)])
        self._anchor_uv = np.concatenate([self._anchor_uv, uv])
        app = np.zeros(len(ids)) if self.cfg.anchor_warp == "affine" else None
        return self._observations(self._gray, ids.copy(), uv.astype(np.float64), app)

    # --- helpers --------------------------------------------------------------------------
    def _observations(self, gray: np.ndarray, ids: np.ndarray, uv: np.ndarray,
                      appearance: Optional[np.ndarray] = None) -> Observations:
        info = None
        if self.cfg.structure_ratio > 0:
            info = structure_information(gray, uv, self.cfg.win_size, self.cfg.structure_ratio)
        st = structure_tensor(gray, uv, self.cfg.win_size) if self.cfg.structure_tensor \
            else None
        return Observations(ids, uv, np.ones(len(ids)), info, appearance, st)

    def _normalise(self, gray: np.ndarray) -> np.ndarray:
        """Global gain and offset normalisation (mean 128, std 48): Lucas-Kanade assumes
        constant brightness, auto-exposure does not keep it."""
        cv2 = self._cv2
        mean, std = cv2.meanStdDev(gray)
        m, sd = float(mean[0, 0]), max(float(std[0, 0]), 1e-3)
        alpha = 48.0 / sd
        return cv2.addWeighted(gray, alpha, gray, 0.0, 128.0 - alpha * m)

    def _lk(self, prev: np.ndarray, gray: np.ndarray, guess, shift):
        """Forward LK from ``prev`` (the last accepted image) to ``gray``, from ``guess``
        when given, and the forward-backward check."""
        cv2 = self._cv2
        lk = dict(winSize=self._win, maxLevel=self.cfg.pyramid_levels, criteria=self._criteria)
        p0 = self._uv.reshape(-1, 1, 2)
        if guess is None:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, **lk)
        else:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, guess.copy(),
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        ok = st.reshape(-1).astype(bool)
        if ok.any():
            if shift is None:
                p0r, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1[ok], None, **lk)
            else:
                # The backward search starts where the forward prediction came from.
                g0 = (p1[ok].reshape(-1, 2) - shift[ok]).reshape(-1, 1, 2).astype(np.float32)
                p0r, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1[ok], g0,
                                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                        **lk)
            fb = np.linalg.norm((p0r - p0[ok]).reshape(-1, 2), axis=1)
            good = st_b.reshape(-1).astype(bool) & (fb < self.cfg.fb_threshold)
            ok[np.nonzero(ok)[0][~good]] = False
        return p1, ok

    def _global_motion(self, a: np.ndarray, b: np.ndarray) -> Optional[np.ndarray]:
        """Homography from image ``a`` to ``b`` by ORB matches and RANSAC (None: none)."""
        cv2 = self._cv2
        if self._orb is None:
            self._orb = cv2.ORB_create(nfeatures=1500, fastThreshold=10)
            self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        ka, da = self._orb.detectAndCompute(a, None)
        kb, db = self._orb.detectAndCompute(b, None)
        if da is None or db is None or len(ka) < 20 or len(kb) < 20:
            return None
        pairs = self._bf.knnMatch(da, db, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
        if len(good) < 20:
            return None
        pa = np.float32([ka[m.queryIdx].pt for m in good])
        pb = np.float32([kb[m.trainIdx].pt for m in good])
        H, mask = cv2.findHomography(pa, pb, cv2.RANSAC, 8.0)
        if H is None or mask is None or mask.sum() < 15:
            return None
        return H

    def _predict(self, hint: Optional[MotionHint]):
        """Initial positions for Lucas-Kanade from the hint (None: no hint), and the map
        back for the backward check."""
        if hint is None or (hint.homography is None and hint.ids is None):
            return None, None
        uv = self._uv.astype(np.float64)
        H = hint.homography
        if H is not None:
            q = np.c_[uv, np.ones(len(uv))] @ np.asarray(H, np.float64).T
            with np.errstate(divide="ignore", invalid="ignore"):
                guess = q[:, :2] / q[:, 2:3]
            bad = ~np.all(np.isfinite(guess), axis=1) | (q[:, 2] <= 0)
            guess[bad] = uv[bad]
        else:
            guess = uv.copy()
        if hint.ids is not None and hint.uv is not None and len(hint.ids):
            order = np.argsort(hint.ids)
            hid = np.asarray(hint.ids)[order]
            pos = np.clip(np.searchsorted(hid, self._ids), 0, len(hid) - 1)
            hit = hid[pos] == self._ids
            huv = np.asarray(hint.uv, np.float64)[order][pos[hit]]
            fin = np.all(np.isfinite(huv), axis=1)
            idx = np.nonzero(hit)[0][fin]
            guess[idx] = huv[fin]
        h, w = self._gray.shape
        guess[:, 0] = np.clip(guess[:, 0], 0, w - 1)
        guess[:, 1] = np.clip(guess[:, 1], 0, h - 1)
        return guess.reshape(-1, 1, 2).astype(np.float32), guess - uv

    def _refine(self, gray: np.ndarray, uv: np.ndarray, ok: np.ndarray):
        """Lucas-Kanade from each track's anchor image, started at the chained estimate."""
        cv2 = self._cv2
        out = uv.copy()
        for a in np.unique(self._anchor[ok]).tolist():
            img = self._anchors.get(a)
            if img is None:
                continue
            sel = np.nonzero(ok & (self._anchor == a))[0]
            guess = uv[sel].reshape(-1, 1, 2).copy()
            ref, st, _ = cv2.calcOpticalFlowPyrLK(
                img, gray, self._anchor_uv[sel].reshape(-1, 1, 2), guess,
                winSize=self._win, maxLevel=1, criteria=self._criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            ref = ref.reshape(-1, 2)
            d = np.linalg.norm(ref - uv[sel], axis=1)
            good = st.reshape(-1).astype(bool) & np.all(np.isfinite(ref), axis=1) & \
                (d < self.cfg.fb_threshold)
            out[sel[good]] = ref[good]
            ok[sel[~good]] = False
        return out, ok

    def _anchor_rotations(self, anchor_of: np.ndarray, anchor_uv: np.ndarray,
                          uv: np.ndarray, count: int) -> np.ndarray:
        """Per anchor image, the homography ``K R^T K^-1`` from this frame's pixels to the
        anchor's, ``R`` the rotation-only fit of its tracks (two passes: the second without
        the tracks the first leaves more than 3 px, or 3x the median, off); the identity
        where an anchor has fewer than 8 tracks or the fit is not finite."""
        from ..vo_geometry import robust_rotation_only_fit, rotation_homography

        out = np.tile(np.eye(3), (count, 1, 1))
        a_uv, c_uv = anchor_uv.astype(np.float64), uv.astype(np.float64)
        for a in range(count):
            sel = np.nonzero(anchor_of == a)[0]
            if len(sel) < 8:
                continue
            R, _ = robust_rotation_only_fit(a_uv[sel], c_uv[sel], self._K, 8)
            H = rotation_homography(R.T, self._K)
            if np.all(np.isfinite(H)):
                out[a] = H
        return out

    def _refine_affine(self, gray: np.ndarray, uv: np.ndarray, ok: np.ndarray):
        """Lucas-Kanade of each track against its anchor patch warped by the local affine
        motion of its ``anchor_neighbours`` nearest tracks of the same anchor image, on
        patches normalised to a common mean and contrast (exposure), from the chained
        estimate (the Rust core's ``_klt_refine_affine``; ``rust/klt.rs`` has the method).
        A refinement that fails, or that disagrees with the chained estimate by more than
        ``anchor_tolerance_px``, keeps the chained estimate."""
        from .. import _core

        out = uv.copy()
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            return out, ok
        # Every live track's anchor image is kept (accept() drops only unused ones).
        keys, anchor_of = np.unique(self._anchor[idx], return_inverse=True)
        homographies = None
        if self.cfg.anchor_rotation:
            if self._K is None:
                raise ValueError("frontend.anchor_rotation needs the camera intrinsics: call "
                                 "set_intrinsics([fx, fy, cx, cy]) first (Odometry does)")
            homographies = self._anchor_rotations(anchor_of, self._anchor_uv[idx], uv[idx],
                                                  len(keys))
        res, good, _zncc, resid = _core._klt_refine_affine(
            [self._anchors[int(k)] for k in keys], np.ascontiguousarray(gray),
            anchor_of.astype(np.int64), self._anchor_uv[idx].astype(np.float64),
            uv[idx].astype(np.float64), neighbours=self.cfg.anchor_neighbours,
            win=self.cfg.win_size, homographies=homographies)
        # The appearance residual relative to the frame's median: image noise, blur and
        # low contrast move every patch's residual (and correlation) alike.
        ratio = np.full(len(idx), np.nan)
        if good.any():
            ratio[good] = resid[good] / max(float(np.median(resid[good])), 1e-6)
        d = np.linalg.norm(res - uv[idx], axis=1)
        good &= d < self.cfg.anchor_tolerance_px
        self._appearance = np.full(len(uv), np.nan)
        self._appearance[idx] = ratio
        out[idx[good]] = res[good].astype(np.float32)
        return out, ok
