"""Final bundle adjustment: every recent frame's tracks, solved together when the
trajectory is read (``Odometry.finish``).

The window BA (paper eq. 8) sees the W keyframes of the sliding window; a non-keyframe is
placed relative to them. On rotation-dominant motion each frame adds little translation,
so most of the constraints on the camera centres lie in the frames between keyframes, and
the window has long forgotten the early ones. This solve takes every frame of a bounded
history with all the observations the tracker accepted, starts from the tracker's poses,
and returns refined poses for the trajectory (DROID-SLAM likewise ends with a global BA
and fills in the other frames; here every frame is in the problem, since a keyframes-only
solve measured worse: docs/odometry.md, known limitations, item 14).

Observations whose patch no longer looks like its anchor's are left out (the front end's
``Observations.appearance``, relative to the frame's median): a corner formed by an
occluding edge over the background behind it is no point of the scene. It slides along
the edge as the camera moves, coherently over many frames, a structured error that the BA
fits instead of averaging out.

The history keeps the ``frames`` latest frames (bounded memory); the first of them keeps
its pose (the gauge), and the scale is set back to the tracker's so that the refined frames
join the rest of the trajectory.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Deque, Dict, Optional

import numpy as np

from .config import FinalBAConfig
from .frontends.base import Observations
from .solvers import bundle_adjust
from .vo_geometry import bearings, dlt_points, from_pose7, to_pose7

__all__ = ["TrackHistory", "FinalBAResult", "refine_poses"]

#: A refined frame may not turn by more than this against the tracker's estimate: the
#: tracker's rotations are good to a fraction of a degree, so a larger change means the
#: solve went to another minimum and its result is refused.
_MAX_ROTATION_CHANGE_DEG = 5.0
#: A solve that masks more than a fifth of the edges (points gone behind a camera) is
#: refused: its minimum is not the tracker's.
_MIN_ACTIVE = 0.8
#: Fewer points than this do not hold a frame's six degrees of freedom well.
_MIN_POINTS_PER_FRAME = 12


@dataclass
class _FrameTracks:
    ids: np.ndarray       # (N,) int64 track ids
    uv: np.ndarray        # (N, 2) float32 pixels
    appearance: np.ndarray  # (N,) float32, NaN: not measured


class TrackHistory:
    """The accepted observations of the latest ``max_frames`` frames, by frame index."""

    def __init__(self, max_frames: int):
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        self.max_frames = int(max_frames)
        self._order: Deque[int] = deque()
        self._frames: Dict[int, _FrameTracks] = {}

    def __len__(self) -> int:
        return len(self._order)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays."""
        return sum(f.ids.nbytes + f.uv.nbytes + f.appearance.nbytes
                   for f in self._frames.values())

    def clear(self) -> None:
        self._order.clear()
        self._frames.clear()

    def add(self, index: int, obs: Observations) -> None:
        """Adds frame ``index``'s observations; a frame added again gets the tracks it
        did not have appended (a keyframe's new detections after its tracks)."""
        app = obs.appearance_or_unknown().astype(np.float32)
        ids = np.asarray(obs.ids, np.int64)
        uv = np.asarray(obs.uv, np.float32)
        old = self._frames.get(index)
        if old is not None:
            new = ~np.isin(ids, old.ids)
            self._frames[index] = _FrameTracks(np.concatenate([old.ids, ids[new]]),
                                               np.concatenate([old.uv, uv[new]]),
                                               np.concatenate([old.appearance, app[new]]))
            return
        self._order.append(index)
        self._frames[index] = _FrameTracks(ids.copy(), uv.copy(), app.copy())
        while len(self._order) > self.max_frames:
            del self._frames[self._order.popleft()]

    def frames(self):
        """``(index, ids, uv, appearance)`` per frame, oldest first."""
        for i in self._order:
            f = self._frames[i]
            yield i, f.ids, f.uv, f.appearance


@dataclass
class FinalBAResult:
    """``T_cw`` by frame index (only the refined frames) and what the solve did;
    ``status`` is the solver's, or why nothing was refined."""

    T_cw: Dict[int, np.ndarray] = field(default_factory=dict)
    status: str = "off"
    frames: int = 0
    points: int = 0
    edges: int = 0
    left_out: int = 0          # observations left out for their appearance
    initial_cost: float = float("nan")
    final_cost: float = float("nan")
    iterations: int = 0

    def summary(self) -> Dict[str, object]:
        return dict(status=self.status, frames=self.frames, points=self.points,
                    edges=self.edges, left_out=self.left_out, iterations=self.iterations,
                    initial_cost=self.initial_cost, final_cost=self.final_cost)


def _host_depth(b_host: np.ndarray, b_other: np.ndarray, T_host: np.ndarray,
                T_other: np.ndarray) -> np.ndarray:
    """Depth in the host camera of the DLT point of each pair of bearings (M, 3) seen
    from the per-pair poses ``T_cw`` (M, 4, 4); NaN where it is not in front of both."""
    X = dlt_points(b_host, b_other, T_host[:, :3], T_other[:, :3])
    with np.errstate(invalid="ignore"):
        z1 = np.einsum("mj,mj->m", T_host[:, 2, :3], X) + T_host[:, 2, 3]
        z2 = np.einsum("mj,mj->m", T_other[:, 2, :3], X) + T_other[:, 2, 3]
    good = np.all(np.isfinite(X), axis=1) & (z1 > 0) & (z2 > 0)
    return np.where(good, z1, np.nan)


def _seen_enough(track: np.ndarray, min_views: int) -> np.ndarray:
    """(E,) bool: the edges of tracks with at least ``min_views`` edges."""
    _, point, views = np.unique(track, return_inverse=True, return_counts=True)
    return views[point] >= min_views


def _component_of_last(frame: np.ndarray, point: np.ndarray, n_frames: int) -> np.ndarray:
    """(n_frames,) bool: the frames linked to the last one through shared points (edges
    ``frame``/``point``). A bootstrap that restarted leaves earlier frames whose tracks
    never meet the map's: solved together, their part would float free of the gauge."""
    label = np.arange(n_frames)
    order = np.argsort(point, kind="stable")
    f_sorted, p_sorted = frame[order], point[order]
    starts = np.r_[0, np.nonzero(np.diff(p_sorted))[0] + 1]
    counts = np.diff(np.r_[starts, len(p_sorted)])
    while True:
        per_point = np.minimum.reduceat(label[f_sorted], starts)
        new = label.copy()
        np.minimum.at(new, f_sorted, np.repeat(per_point, counts))
        if np.array_equal(new, label):
            break
        label = new
    return label == label[n_frames - 1]


def _rotation_change_deg(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    R = np.einsum("nij,nkj->nik", Ta[:, :3, :3], Tb[:, :3, :3])
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def refine_poses(history: TrackHistory, T_cw: Dict[int, np.ndarray], K,
                 cfg: FinalBAConfig) -> FinalBAResult:
    """Refines the poses ``T_cw`` (by frame index; frames of ``history`` without one are
    left out) by one bundle adjustment over the history's tracks.

    Points are anchored inverse depths in the first frame that sees them (as in the
    window BA), started from the DLT of their first and last views with the tracker's
    poses (the median depth where that fails). The first frame is held fixed; the scale
    about it is then set back to the tracker's (least squares over the camera centres'
    offsets from the first). Returns an empty result (the tracker's poses stand) when the
    problem is too small, the solve fails, or a frame would turn by more than 5 degrees."""
    K = np.asarray(K, np.float64)
    out = FinalBAResult(status="too_few_frames")
    rows = [(i, ids, uv, app) for i, ids, uv, app in history.frames()
            if i in T_cw and np.all(np.isfinite(T_cw[i])) and len(ids)]
    if len(rows) < 3:
        return out
    frame = np.concatenate([np.full(len(r[1]), k, np.int64) for k, r in enumerate(rows)])
    track = np.concatenate([r[1] for r in rows])
    pix = np.concatenate([r[2] for r in rows]).astype(np.float64)
    app = np.concatenate([r[3] for r in rows])
    keep = np.ones(len(track), bool)
    if cfg.appearance_ratio > 0:
        keep = ~(app > cfg.appearance_ratio)        # NaN (not measured) is kept
        # The whole track: a corner on an occluding edge is biased before its residual
        # grows (the background has not moved much yet).
        keep &= ~np.isin(track, np.unique(track[~keep]))
    out.left_out = int(np.sum(~keep))
    frame, track, pix = frame[keep], track[keep], pix[keep]
    keep = _seen_enough(track, cfg.min_views)
    frame, track, pix = frame[keep], track[keep], pix[keep]
    if len(track) == 0:
        out.status = "too_few_points"
        return out
    # Frames with too few points to hold a pose are left out, then those not linked to
    # the latest frame; rows and tracks are renumbered.
    used = np.bincount(frame, minlength=len(rows)) >= _MIN_POINTS_PER_FRAME
    if used.any():
        sel = used[frame]
        _, point_u = np.unique(track[sel], return_inverse=True)
        linked = _component_of_last(np.searchsorted(np.nonzero(used)[0], frame[sel]),
                                    point_u, int(used.sum()))
        used[np.nonzero(used)[0][~linked]] = False
    keep = used[frame]
    frame, track, pix = frame[keep], track[keep], pix[keep]
    keep = _seen_enough(track, cfg.min_views)
    frame, track, pix = frame[keep], track[keep], pix[keep]
    kept_rows = np.unique(frame)
    if len(kept_rows) < 3:
        out.status = "too_few_frames"
        return out
    frame = np.searchsorted(kept_rows, frame)
    rows = [rows[k] for k in kept_rows]
    # Host: the first frame that sees the point (edges are in frame order).
    _, first_edge, point = np.unique(track, return_index=True, return_inverse=True)
    # The last view: the first occurrence in the reversed edges (same sorted track order).
    last_edge = len(track) - 1 - np.unique(track[::-1], return_index=True)[1]
    n_points = len(first_edge)
    if n_points < 10:
        out.status = "too_few_points"
        return out
    T0 = np.array([T_cw[r[0]] for r in rows])
    host = frame[first_edge]
    depth = _host_depth(bearings(pix[first_edge], K), bearings(pix[last_edge], K),
                         T0[host], T0[frame[last_edge]])
    med = np.nanmedian(depth) if np.any(np.isfinite(depth)) else 1.0
    # Little parallax triangulates poorly: such points start at the median depth.
    bad = ~np.isfinite(depth) | (depth > 20 * med) | (depth < med / 20)
    depth[bad] = med
    res = bundle_adjust(np.array([to_pose7(T) for T in T0]), K, point.astype(np.int64),
                        frame, pix, n_fixed=1, huber=float(cfg.huber_px),
                        inverse_depth=1.0 / depth, point_hosts=host.astype(np.int64),
                        host_pixels=pix[first_edge], max_iterations=int(cfg.iterations))
    out.frames, out.points, out.edges = len(rows), n_points, len(track)
    out.initial_cost, out.final_cost = float(res.initial_cost), float(res.final_cost)
    out.iterations = int(res.iterations)
    out.status = str(res.status)
    if not (np.isfinite(res.final_cost) and res.final_cost <= res.initial_cost) or \
            out.status in ("degenerate", "no_progress") or \
            np.sum(res.active) < _MIN_ACTIVE * len(track):
        out.status = f"refused ({out.status}, {np.mean(res.active):.2f} active)"
        return out
    T1 = from_pose7(np.asarray(res.poses_cw))
    if not np.all(np.isfinite(T1)) or \
            np.max(_rotation_change_deg(T1, T0)) > _MAX_ROTATION_CHANGE_DEG:
        out.status = "refused (turned)"
        return out
    # Scale about the first (fixed) camera centre back to the tracker's.
    c0 = -np.einsum("nji,nj->ni", T0[:, :3, :3], T0[:, :3, 3])
    c1 = -np.einsum("nji,nj->ni", T1[:, :3, :3], T1[:, :3, 3])
    d0, d1 = c0 - c0[0], c1 - c1[0]
    den = float(np.sum(d1 * d1))
    s = float(np.sum(d0 * d1)) / den if den > 1e-18 else 1.0
    if not (np.isfinite(s) and s > 0):
        out.status = "refused (scale)"
        return out
    c = c1[0] + s * d1
    T1[:, :3, 3] = -np.einsum("nij,nj->ni", T1[:, :3, :3], c)
    out.T_cw = {r[0]: T1[k] for k, r in enumerate(rows)}
    return out
