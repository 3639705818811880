"""``learned``: the GIM semi-dense matcher (paper §3.1) behind the :class:`Matcher` protocol.

Every frame is matched against the **reference keyframe** (the paper's "nearest keyframe")
by :class:`mambavo.nets.matcher.SemiDenseMatcher`; the keyframe's backbone features are
computed once and reused. The semi-dense matches {[p_r^i, p_t^i]} sit on the integer pixel
grid of the keyframe, while the odometry needs persistent track ids. So each keyframe owns
a set of **anchor pixels** (its features):

* the features it inherited (tracked from the previous keyframe, with their ids), and
* at :meth:`make_keyframe`, new anchors at the centres of the coarse cells (8 px grid)
  not already covered by an inherited one (fresh ids).

A new frame's observation of an anchor is the match whose p_r is nearest to the anchor
(within ``SNAP_PX``), shifted by the anchor's offset from p_r (the flow is locally a
translation); its weight is the match confidence. One match serves at most one anchor.

The network runs at the preset's working resolution (``nets.image_size`` scaled to the
input's aspect, multiples of 8); pixels are scaled back to the input image. Weights: the
``frontend.weights`` path (a checkpoint written by ``mambavo train``, loaded with
``torch.load(..., weights_only=True)``), else the shipped default in ``mambavo/weights``
when it exists; without either the network is **untrained** (a warning says so) and the
tracker falls back on its loss handling, since untrained matches are noise.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..config import FrontendConfig
from .base import MotionHint, Observations

__all__ = ["LearnedMatcher", "load_gim", "default_weights_path", "SNAP_PX"]

#: Largest distance (working-resolution pixels) between an anchor and the match serving it
#: (a match sits anywhere in its 8 px coarse cell; anchors are at the cell centres).
SNAP_PX = 6.0


def default_weights_path() -> Optional[Path]:
    """The shipped default checkpoint (``mambavo/weights/default.pt``), if installed."""
    from ..train.trainer import default_weights_path as shipped

    p = shipped()
    return p if p.is_file() else None


def load_gim(weights: Optional[str], preset: str = "default", device: str = "cpu",
             match_threshold: Optional[float] = None):
    """(GIM module in eval mode, whether trained weights were loaded): the GIM of a
    ``mambavo train`` checkpoint (:func:`mambavo.train.trainer.load_model`), else an
    untrained one of ``preset``; ``match_threshold`` replaces the matcher's coarse
    confidence threshold."""
    from dataclasses import replace

    import torch

    from ..nets.config import get_config
    from ..nets.gim import GIM
    from ..train.trainer import load_model

    if weights and not Path(weights).is_file():
        raise ValueError(f"frontend.weights: no such file {weights!r}")
    path = Path(weights) if weights else default_weights_path()
    if path is not None:
        gim, trained = load_model(path, "cpu").gim, True
    else:
        torch.manual_seed(0)  # deterministic untrained weights
        gim, trained = GIM(get_config(preset)), False
    if match_threshold is not None:
        m = gim.matcher
        m.cfg = replace(m.cfg, threshold=float(match_threshold))
    gim.eval().to(device)
    return gim, trained


class LearnedMatcher:
    name = "learned"

    def __init__(self, config: Optional[FrontendConfig] = None):
        import torch

        self.cfg = config or FrontendConfig(name="learned")
        self._torch = torch
        self.device = self.cfg.device
        self.gim, self.trained = load_gim(self.cfg.weights or None, self.cfg.net_preset,
                                          self.device, self.cfg.match_threshold)
        if not self.trained:
            warnings.warn("frontend 'learned': no trained weights found (frontend.weights "
                          "and mambavo/weights/default.pt); the matcher is untrained and "
                          "its matches are noise", UserWarning, stacklevel=3)
        import cv2

        self._nearest = cv2.BFMatcher(cv2.NORM_L2)
        self._next_id = 0
        self._work_hw: Optional[Tuple[int, int]] = None
        self.reset()

    # --- protocol -------------------------------------------------------------------------
    def reset(self) -> None:
        self._ref_img = None          # working-resolution tensor of the reference keyframe
        self._ref_feats = None        # its backbone features
        self._ref_ids = np.zeros(0, np.int64)
        self._ref_uv = np.zeros((0, 2))   # anchors, input pixels
        self._cur = None              # (image tensor, ids, uv, weights) of the last track()
        self._accepted = None

    def track(self, gray: np.ndarray, hint: Optional[MotionHint] = None) -> Observations:
        img = self._tensor(gray)
        if self._ref_img is None or not len(self._ref_ids):
            self._cur = (img, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
            return Observations(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
        p_r, p_t, conf = self._match(img)
        ids, uv, w = self._snap(p_r, p_t, conf)
        self._cur = (img, ids, uv, w)
        return Observations(ids, uv, w)

    def accept(self, keep: Optional[np.ndarray] = None) -> None:
        if self._cur is None:
            raise RuntimeError("accept() without a preceding track()")
        img, ids, uv, w = self._cur
        if keep is not None:
            keep = np.asarray(keep, dtype=bool)
            if keep.shape != ids.shape:
                raise ValueError(f"keep must have shape {ids.shape}, got {keep.shape}")
            ids, uv, w = ids[keep], uv[keep], w[keep]
        self._accepted = (img, ids, uv, w)
        self._cur = None

    def make_keyframe(self) -> Observations:
        if self._accepted is None:
            raise RuntimeError("make_keyframe() before any accepted frame")
        img, ids, uv, w = self._accepted
        h, wd = img.shape[-2:]
        sx, sy = self._scale
        # New anchors: coarse-cell centres (working resolution) far from inherited ones.
        gy, gx = np.mgrid[4:h - 3:8, 4:wd - 3:8]
        grid = np.c_[gx.ravel() * sx, gy.ravel() * sy].astype(np.float64)
        if len(uv):
            cell = 8.0 * max(sx, sy) / 2.0
            d2 = ((grid[:, None, :] - uv[None, :, :]) ** 2).sum(-1)
            grid = grid[d2.min(1) > cell ** 2]
        border = self.cfg.border
        H, W = h * sy, wd * sx
        ok = ((grid[:, 0] >= border) & (grid[:, 0] <= W - 1 - border) &
              (grid[:, 1] >= border) & (grid[:, 1] <= H - 1 - border))
        grid = grid[ok]
        room = max(0, self.cfg.max_features - len(uv))
        if len(grid) > room:
            grid = grid[np.linspace(0, len(grid) - 1, room).astype(np.int64)]
        new_ids = np.arange(self._next_id, self._next_id + len(grid), dtype=np.int64)
        self._next_id += len(grid)
        self._ref_img = img
        with self._torch.no_grad():
            self._ref_feats = self.gim.matcher.extract(img)
        self._ref_ids = np.concatenate([ids, new_ids])
        self._ref_uv = np.concatenate([uv, grid])
        self._accepted = (img, self._ref_ids, self._ref_uv,
                          np.ones(len(self._ref_ids)))
        return Observations(new_ids, grid, np.ones(len(grid)))

    # --- helpers --------------------------------------------------------------------------
    def _working_size(self, shape) -> Tuple[int, int]:
        h, w = shape
        th, tw = self.gim.cfg.image_size
        s = min(1.0, float(np.sqrt(th * tw / float(h * w))))
        return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)

    def _tensor(self, gray: np.ndarray):
        import cv2

        if self._work_hw is None:
            self._work_hw = self._working_size(gray.shape)
            hh, ww = self._work_hw
            self._scale = (gray.shape[1] / ww, gray.shape[0] / hh)
        hh, ww = self._work_hw
        small = gray if gray.shape == (hh, ww) else cv2.resize(
            gray, (ww, hh), interpolation=cv2.INTER_AREA)
        t = self._torch.from_numpy(np.ascontiguousarray(small, np.float32) / 255.0)
        return t[None, None].to(self.device)

    def _match(self, img):
        with self._torch.no_grad():
            out = self.gim.matcher(self._ref_img, img, feats0=self._ref_feats)
        m = out.matches
        keep = m.mask[0]
        p_r = m.p_r[0][keep].double().cpu().numpy()
        p_t = m.p_t[0][keep].double().cpu().numpy()
        conf = m.conf[0][keep].double().cpu().numpy()
        s = np.array(self._scale)
        return p_r * s, p_t * s, conf

    def _snap(self, p_r, p_t, conf):
        """Observations of the reference anchors from the matches (see the module doc)."""
        empty = (np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
        if not len(p_r):
            return empty
        s = max(self._scale)
        radius = SNAP_PX * s
        # Nearest match per anchor: cv2's brute-force matcher is exact and fast enough for
        # ~1e3 anchors x ~1e3 matches.
        nn = self._nearest.match(self._ref_uv.astype(np.float32), p_r.astype(np.float32))
        a = np.array([x.queryIdx for x in nn], np.int64)
        b = np.array([x.trainIdx for x in nn], np.int64)
        d = np.array([x.distance for x in nn])
        ok = d <= radius
        a, b, d = a[ok], b[ok], d[ok]
        if not len(a):
            return empty
        # One match serves one anchor: the closest.
        order = np.lexsort((d, b))
        first = np.ones(len(order), bool)
        first[1:] = b[order][1:] != b[order][:-1]
        a, b = a[order][first], b[order][first]
        uv = p_t[b] + (self._ref_uv[a] - p_r[b])
        w = np.clip(conf[b] / max(float(conf.max()), 1e-9), 0.05, 1.0)
        return self._ref_ids[a], uv, w
