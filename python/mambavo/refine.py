"""GMM match refinement for the tracker (paper §3.2): ``refine="gmm"``.

:class:`GMMRefiner` wraps the trained GIM + GMM of a ``mambavo train`` checkpoint (default:
the shipped ``mambavo/weights/default.pt``) and refines one frame's observations at a
time::

    refiner = GMMRefiner()                       # once per tracker
    uv_ref_t, w = refiner.refine(gray_kf, gray_t, uv_kf, uv_t, track_ids)   # every frame
    refiner.reset()                              # when the tracker re-initialises

For frame t and its reference keyframe r:

1. the pair maps of GIM (:meth:`~mambavo.nets.gim.GIM.pair_features`; the keyframe's
   backbone features and context map are cached while the keyframe stays the same);
2. tokens F_t^i at the observations p_t^i (:meth:`~mambavo.nets.gim.GIM.tokens_at`, eq. 4)
   and, when the checkpoint's GMM has one, the local correlation cue
   (:meth:`~mambavo.nets.gim.GIM.correlation_at`);
3. per track id, the GMM state carried across frames: the history token H (eq. 9, GRU)
   and the refined matching tokens M of its last ``window`` frames. A track seen for the
   first time starts as in training: H = init_history(F_r) at its keyframe pixel, then one
   GMM step on the keyframe token;
4. one GMM step (eq. 5–9) for all tracks together; the returned observation is
   p_t + Δp_t (the current frame's column) and its weight the mean of w_t's two entries.

Observations that are not finite or lie outside the image are *masked*: they are returned
unchanged with weight 0, never reach the networks and leave their track's state as it was
(the GMM's masking guarantees they cannot change the other outputs). The state of a track
not observed for ``max_age`` frames is dropped, so memory is bounded by the tracks of the
last ``max_age`` frames.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np

__all__ = ["GMMRefiner"]

PathLike = Union[str, "os.PathLike[str]"]


def _gray(a, name: str) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(a).__name__}")
    if a.ndim != 2 or min(a.shape) < 8:
        raise ValueError(f"{name} must be a grayscale (H, W) image with H, W >= 8, got "
                         f"shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite values")
        return a.astype(np.float32)
    raise TypeError(f"{name} must be uint8 (0-255) or floating (0-1), got {a.dtype}")


def _points(a, n: Optional[int], name: str) -> np.ndarray:
    try:
        p = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an (N, 2) array of numbers") from exc
    if p.ndim != 2 or p.shape[1] != 2 or (n is not None and p.shape[0] != n):
        want = "(N, 2)" if n is None else f"({n}, 2)"
        raise ValueError(f"{name} must have shape {want}, got {p.shape}")
    return p


class GMMRefiner:
    """Per-frame GMM refinement of tracked observations (see the module docstring).

    Args:
        weights: a ``mambavo train`` checkpoint (``model.pt``/``last.pt``; ``model`` dict
            with ``gim.``/``gmm.`` keys, read with ``torch.load(weights_only=True)``).
            None: the shipped ``mambavo/weights/default.pt``.
        device: torch device of the networks (``'cpu'``, ``'cuda'``, ...).
        window: past matching tokens kept per track (default: the training window, W − 1
            of the checkpoint's ``data.window``, the sequence length the GMM was trained
            on).
        max_age: frames after which the state of an unobserved track is dropped
            (default: ``window``).
        max_delta_px: bound on |Δp| per axis in input-image pixels (None: no bound).
        work_size: (H, W) the networks run at (multiples of 8; default: the net preset's
            ``image_size`` scaled to the input's aspect, as the learned front end does).
    """

    def __init__(self, weights: Optional[PathLike] = None, *, device: str = "cpu",
                 window: Optional[int] = None, max_age: Optional[int] = None,
                 max_delta_px: Optional[float] = 8.0,
                 work_size: Optional[Tuple[int, int]] = None):
        import torch

        from mambavo.train.config import TrainConfig
        from mambavo.train.trainer import default_weights_path, load_model

        self._torch = torch
        path = Path(weights) if weights is not None else default_weights_path()
        if not path.is_file():
            raise ValueError(f"weights: no such checkpoint {str(path)!r}")
        if not isinstance(device, (str, torch.device)):
            raise TypeError(f"device must be a str or torch.device, got "
                            f"{type(device).__name__}")
        model = load_model(path, device)
        ck_cfg = torch.load(path, map_location="cpu", weights_only=True)["config"]
        train_window = TrainConfig.from_dict(ck_cfg).data.window
        self.path = path
        self.device = torch.device(device)
        self.gim = model.gim.eval()
        self.gmm = model.gmm.eval()
        gw = self.gmm.cfg.window
        if window is None:
            window = min(train_window - 1, gw) if gw else 0
        if not isinstance(window, int) or isinstance(window, bool) or window < 0:
            raise ValueError(f"window must be an integer >= 0, got {window!r}")
        self.window = int(window)
        if max_age is None:
            max_age = max(self.window, 1)
        if not isinstance(max_age, int) or isinstance(max_age, bool) or max_age < 1:
            raise ValueError(f"max_age must be an integer >= 1, got {max_age!r}")
        self.max_age = int(max_age)
        if max_delta_px is not None and not (float(max_delta_px) > 0):
            raise ValueError(f"max_delta_px must be > 0 or None, got {max_delta_px!r}")
        self.max_delta_px = None if max_delta_px is None else float(max_delta_px)
        if work_size is not None:
            h, w = (int(v) for v in work_size)
            if h < 8 or w < 8 or h % 8 or w % 8:
                raise ValueError(f"work_size must be (H, W) multiples of 8, got {work_size!r}")
            work_size = (h, w)
        self.work_size = work_size
        self.reset()

    # --- state -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every track's state, the cached keyframe and the frame count."""
        self._state: Dict[int, Tuple[object, object, int]] = {}   # id -> (H, M, last frame)
        self._ref_key = None
        self._ref = None          # (image tensor, backbone features, context map)
        self.frame = 0

    @property
    def num_tracks(self) -> int:
        """Tracks whose state is held."""
        return len(self._state)

    def track_ids(self) -> np.ndarray:
        """Ids of the tracks whose state is held (sorted)."""
        return np.array(sorted(self._state), dtype=np.int64)

    # --- helpers ---------------------------------------------------------------------------
    def _work_hw(self, shape) -> Tuple[int, int]:
        if self.work_size is not None:
            return self.work_size
        h, w = shape
        th, tw = self.gim.cfg.image_size
        s = min(1.0, float(np.sqrt(th * tw / float(h * w))))
        return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)

    def _tensor(self, img: np.ndarray, hw: Tuple[int, int]):
        import cv2

        hh, ww = hw
        small = img if img.shape == (hh, ww) else cv2.resize(
            img, (ww, hh), interpolation=cv2.INTER_AREA)
        t = self._torch.from_numpy(np.ascontiguousarray(small, np.float32))
        return t[None, None].to(self.device)

    def _reference(self, gray_ref: np.ndarray, img: np.ndarray, hw):
        key = (gray_ref.shape, hw, hashlib.blake2b(np.ascontiguousarray(gray_ref).tobytes(),
                                                   digest_size=16).digest())
        if key != self._ref_key:
            t = self._tensor(img, hw)
            feats = self.gim.matcher.extract(t)
            self._ref = (t, feats, self.gim.context(t))
            self._ref_key = key
        return self._ref

    # --- the call --------------------------------------------------------------------------
    def refine(self, gray_ref: np.ndarray, gray_t: np.ndarray, uv_ref, uv_t, track_ids
               ) -> Tuple[np.ndarray, np.ndarray]:
        """Refine frame t's observations of the reference keyframe's tracks.

        Args:
            gray_ref: (H, W) the reference keyframe (uint8, or float in [0, 1]).
            gray_t: (H, W) the current frame, same size.
            uv_ref: (N, 2) the tracks' pixels in the keyframe (input pixels).
            uv_t: (N, 2) their observations in frame t.
            track_ids: (N,) unique integer track ids (the state is keyed by them).

        Returns:
            ``(uv_t_refined (N, 2) float64, weights (N,) float64 in [0, 1])``; masked
            observations (non-finite or outside the image) come back unchanged with
            weight 0. Call once per frame: every call advances the frame count.
        """
        torch = self._torch
        ref = _gray(gray_ref, "gray_ref")
        cur = _gray(gray_t, "gray_t")
        if ref.shape != cur.shape:
            raise ValueError(f"gray_ref and gray_t must have the same shape, got "
                             f"{ref.shape} and {cur.shape}")
        ids = np.asarray(track_ids)
        if ids.ndim != 1:
            raise ValueError(f"track_ids must be a 1-D array, got shape {ids.shape}")
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise TypeError(f"track_ids must be integers, got dtype {ids.dtype}")
        ids = ids.astype(np.int64)
        n = ids.shape[0]
        if len(np.unique(ids)) != n:
            raise ValueError("track_ids must be unique")
        pr = _points(uv_ref, n, "uv_ref")
        pt = _points(uv_t, n, "uv_t")
        h, w = cur.shape
        self.frame += 1
        frame = self.frame
        out_uv = pt.copy()
        out_w = np.zeros(n, np.float64)
        valid = np.ones(n, bool)
        for p in (pr, pt):
            with np.errstate(invalid="ignore"):
                valid &= (np.isfinite(p).all(1) & (p[:, 0] >= 0) & (p[:, 0] <= w - 1)
                          & (p[:, 1] >= 0) & (p[:, 1] <= h - 1))
        if valid.any():
            hw = self._work_hw((h, w))
            sx, sy = w / hw[1], h / hw[0]
            scale = np.array([sx, sy])
            with torch.no_grad():
                delta, wt = self._step(ref, cur, hw, pr[valid] / scale, pt[valid] / scale,
                                       ids[valid], frame)
            d = delta * scale
            if self.max_delta_px is not None:
                d = np.clip(d, -self.max_delta_px, self.max_delta_px)
            out_uv[valid] = pt[valid] + d
            out_w[valid] = wt
        self._evict(frame)
        return out_uv, out_w

    def _step(self, ref, cur, hw, pr, pt, ids, frame):
        torch = self._torch
        from mambavo.nets.common import FeatureMap
        from mambavo.nets.gim import PairFeatures

        gim, gmm = self.gim, self.gmm
        dev = self.device
        img_r, feats_r, ctx_r = self._reference(ref, ref, hw)
        img_t = self._tensor(cur, hw)
        pair = gim.pair_features(img_r, img_t, feats_r=feats_r)
        p_r = torch.as_tensor(pr, dtype=torch.float32, device=dev)[None]
        p_t = torch.as_tensor(pt, dtype=torch.float32, device=dev)[None]
        n = p_t.shape[1]
        # new tracks: H from their keyframe token, then one GMM step on it (as in training)
        new = [i for i, t in enumerate(ids.tolist()) if t not in self._state]
        if new:
            sel = torch.as_tensor(new, dtype=torch.long, device=dev)
            host = PairFeatures(pair.fine_r, pair.fine_r, FeatureMap(ctx_r.data, ctx_r.stride))
            _, _, F0 = gim.tokens_at(host, p_r[:, sel])
            H0 = gmm.init_history(F0)
            o0 = gmm(F0, H0, None)
            for j, i in enumerate(new):
                self._state[int(ids[i])] = (o0.history[0, j], o0.tokens[0, j], frame)
        # the frame-t step for every valid track, past tokens left-padded
        states = [self._state[int(t)] for t in ids.tolist()]
        wp = max(min(s[1].shape[0], self.window) for s in states) if self.window else 0
        d = gmm.cfg.dim
        H = torch.stack([s[0] for s in states])[None]                      # (1, N, D)
        past = torch.zeros(1, n, wp, d, device=dev)
        em = torch.zeros(1, n, wp + 1, dtype=torch.bool, device=dev)
        em[..., -1] = True
        for i, s in enumerate(states):
            m = s[1][-wp:] if wp else s[1][:0]
            k = m.shape[0]
            if k:
                past[0, i, wp - k:] = m
                em[0, i, wp - k:wp] = True
        _, _, F_t = gim.tokens_at(pair, p_t)
        corr = None
        if gmm.cfg.corr_radius > 0:
            corr = gim.correlation_at(pair, p_r, p_t, gmm.cfg.corr_radius,
                                      gmm.cfg.corr_spacing)
        out = gmm(F_t, H, past, edge_mask=em, corr=corr)
        for i, t in enumerate(ids.tolist()):
            tok = out.tokens[0, i][em[0, i]]
            self._state[int(t)] = (out.history[0, i], tok[-max(self.window, 1):], frame)
        delta = out.delta[0, :, -1].double().cpu().numpy()
        weight = out.weight[0, :, -1].double().mean(-1).cpu().numpy()
        return delta, weight

    def _evict(self, frame: int) -> None:
        old = [t for t, s in self._state.items() if frame - s[2] >= self.max_age]
        for t in old:
            del self._state[t]
