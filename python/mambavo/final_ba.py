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

With ``global_start`` the frames the tracker could not place (a late bootstrap) join the
problem, and it is solved a second time from a start that needs no tracker
(:mod:`mambavo.global_start`: averaged rotations, then the linear known-rotation centres):
on fast turns the tracker's bootstrap can be wrong and its start then ends in a minimum
twice the true one's cost. The better fit on the edges both solves keep wins.

With ``global_drift_deg`` there are more global starts, the averaged rotations turned by
a slow drift about their turning axis (their error on fast turns is mostly such a drift,
and 1 deg of it decides the minimum): each start against the tracker's is refined through
every stage below, and the lowest final cost wins (the first solves do not rank them).

With ``final_huber_px`` the winner is then refined under a tighter Huber kernel (0.3 px in
``anchored_ba``, near KLT's sub-pixel noise): graduated, since the wide kernel finds the
basin that the tight one, from the start, often misses.

Where the front end measured each observation's structure tensor M (``Observations.
structure``; KLT with ``frontend.structure_tensor``, on in ``anchored_ba``) every solve
weighs the observation by it: Lucas-Kanade's estimate has covariance proportional to
M^-1, so a window of low texture (a tile's plain interior) or on an edge counts less.

With ``track_cauchy_px`` the solution is then reweighed track by track, a few rounds of
iteratively reweighted least squares of a Cauchy kernel on each track's RMS residual: a
KLT track that goes wrong mostly jumps, a few observations after its anchor, to a place
about half a pixel off and stays there (consistent with itself, so no single residual is
large), and under Huber such a track still pulls with a constant force. Weighing the
whole track down as its residual grows makes its influence redescend to zero.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Deque, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .config import FinalBAConfig
from .frontends.base import Observations
from .solvers import bundle_adjust
from .global_start import (average_rotations, essential_rotations, known_rotation_centres,
                           turned_by_drift)
from .vo_geometry import (bearings, dlt_points, from_pose7, robust_rotation_only_fit,
                          rotation_angle_deg, to_pose7)

__all__ = ["TrackHistory", "FinalBAResult", "refine_poses", "inputs_to_arrays",
           "inputs_from_arrays", "read_inputs", "refined_trajectory"]

#: A refined frame may not turn by more than this against the tracker's estimate: the
#: tracker's rotations are good to a fraction of a degree, so a larger change means the
#: solve went to another minimum and its result is refused.
_MAX_ROTATION_CHANGE_DEG = 5.0
#: A solve that masks more than a fifth of the edges (points gone behind a camera) is
#: refused: its minimum is not the tracker's. Counted over the edges that can be active:
#: a point's observation in its own host frame never is (it carries no information).
_MIN_ACTIVE = 0.8
#: Fewer points than this do not hold a frame's six degrees of freedom well.
_MIN_POINTS_PER_FRAME = 12
#: Rounds of the per-track reweighting (``FinalBAConfig.track_cauchy_px``); measured on the
#: 2.2 rad/s preset, the poses move by little after the second.
_REWEIGHT_ROUNDS = 3


@dataclass
class _FrameTracks:
    ids: np.ndarray       # (N,) int64 track ids
    uv: np.ndarray        # (N, 2) float32 pixels
    appearance: np.ndarray  # (N,) float32, NaN: not measured
    structure: Optional[np.ndarray]  # (N, 3) float32 structure tensors, NaN: not
                                     # measured; None: none measured (no memory)

    def structure_or_unknown(self) -> np.ndarray:
        if self.structure is not None:
            return self.structure
        return np.full((len(self.ids), 3), np.nan, np.float32)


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
                   + (0 if f.structure is None else f.structure.nbytes)
                   for f in self._frames.values())

    def clear(self) -> None:
        self._order.clear()
        self._frames.clear()

    def add(self, index: int, obs: Observations) -> None:
        """Adds frame ``index``'s observations; a frame added again gets the tracks it
        did not have appended (a keyframe's new detections after its tracks)."""
        app = obs.appearance_or_unknown().astype(np.float32)
        st = None if obs.structure is None else np.asarray(obs.structure, np.float32)
        ids = np.asarray(obs.ids, np.int64)
        uv = np.asarray(obs.uv, np.float32)
        old = self._frames.get(index)
        if old is not None:
            new = ~np.isin(ids, old.ids)
            if st is not None or old.structure is not None:
                st_new = obs.structure_or_unknown().astype(np.float32)[new]
                st = np.concatenate([old.structure_or_unknown(), st_new])
            self._frames[index] = _FrameTracks(np.concatenate([old.ids, ids[new]]),
                                               np.concatenate([old.uv, uv[new]]),
                                               np.concatenate([old.appearance, app[new]]),
                                               st)
            return
        self._order.append(index)
        self._frames[index] = _FrameTracks(ids.copy(), uv.copy(), app.copy(),
                                           None if st is None else st.copy())
        while len(self._order) > self.max_frames:
            del self._frames[self._order.popleft()]

    def frames(self):
        """``(index, ids, uv, appearance, structure)`` per frame, oldest first (structure
        NaN where not measured)."""
        for i in self._order:
            f = self._frames[i]
            yield i, f.ids, f.uv, f.appearance, f.structure_or_unknown()

    def to_arrays(self) -> Dict[str, np.ndarray]:
        """The history as plain arrays (for ``np.savez``; :meth:`from_arrays` reads them
        back): the frames' indices and observation counts, then every observation's track
        id, pixel, appearance and structure, frame after frame."""
        rows = list(self.frames())
        cat = (lambda k, shape: np.concatenate([r[k] for r in rows]) if rows
               else np.zeros(shape, np.float32))
        return dict(max_frames=np.array(self.max_frames),
                    frame_index=np.array([r[0] for r in rows], np.int64),
                    counts=np.array([len(r[1]) for r in rows], np.int64),
                    ids=cat(1, (0,)).astype(np.int64), uv=cat(2, (0, 2)),
                    appearance=cat(3, (0,)), structure=cat(4, (0, 3)))

    @classmethod
    def from_arrays(cls, arrays) -> "TrackHistory":
        """The history :meth:`to_arrays` wrote (any mapping of those arrays)."""
        history = cls(int(arrays["max_frames"]))
        ends = np.cumsum(np.asarray(arrays["counts"], np.int64))
        if len(ends) and ends[-1] != len(arrays["ids"]):
            raise ValueError(f"arrays: counts sum to {ends[-1]}, "
                             f"but there are {len(arrays['ids'])} observations")
        for index, a, b in zip(arrays["frame_index"], ends - arrays["counts"], ends):
            st = np.asarray(arrays["structure"][a:b], np.float64)
            history.add(int(index), Observations(
                np.asarray(arrays["ids"][a:b], np.int64),
                np.asarray(arrays["uv"][a:b], np.float64), np.ones(b - a),
                appearance=np.asarray(arrays["appearance"][a:b], np.float64),
                structure=None if np.all(np.isnan(st)) else st))
        return history


def inputs_to_arrays(history: TrackHistory, T_cw: Dict[int, np.ndarray],
                     K) -> Dict[str, np.ndarray]:
    """:func:`refine_poses`'s inputs as plain arrays (for ``np.savez``; a solve can then be
    repeated offline, on another machine or under other settings):
    :meth:`TrackHistory.to_arrays` plus the poses by frame index and the intrinsics."""
    keys = np.array(sorted(T_cw), np.int64)
    return dict(history.to_arrays(), T_keys=keys,
                T_cw=np.array([T_cw[k] for k in keys]).reshape(len(keys), 4, 4),
                K=np.asarray(K, np.float64))


def inputs_from_arrays(arrays):
    """``(history, T_cw, K)`` from the arrays :func:`inputs_to_arrays` wrote (any mapping
    of them, e.g. an ``np.load`` of the file)."""
    T_cw = {int(k): np.asarray(T) for k, T in zip(arrays["T_keys"], arrays["T_cw"])}
    return TrackHistory.from_arrays(arrays), T_cw, np.asarray(arrays["K"], np.float64)


def read_inputs(path):
    """``(history, T_cw, K, ground truth)`` from an ``.npz`` of :func:`inputs_to_arrays`'s
    arrays (``benches/final_ba_inputs.py capture`` writes them with the ground truth as
    ``gt_T_wc`` / ``gt_timestamps``; ``None`` where they are absent). No pickles."""
    from .eval import Trajectory

    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    gt = (Trajectory(arrays["gt_T_wc"], arrays["gt_timestamps"])
          if "gt_T_wc" in arrays else None)
    return (*inputs_from_arrays(arrays), gt)


def refined_trajectory(result: "FinalBAResult", timestamps):
    """The refined poses of frames ``0 .. len(timestamps) - 1`` as a T_wc trajectory
    (``mambavo.eval.Trajectory``), ``None`` unless the result refined every one of them."""
    from .eval import Trajectory

    n = len(timestamps)
    if any(i not in result.T_cw for i in range(n)):
        return None
    return Trajectory(np.linalg.inv(np.array([result.T_cw[i] for i in range(n)])),
                      np.asarray(timestamps))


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
    initial_cost: float = float("nan")  # the winning solve's, at its start (huber_px)
    final_cost: float = float("nan")    # at its end (final_huber_px, track weights: the
                                        # last stage's)
    iterations: int = 0                 # the winner's, its further iterations included
    reweighted: int = 0                 # rounds of track reweighting accepted
    hypotheses: int = 0                 # starts refined to the end (the lowest cost won)

    def summary(self) -> Dict[str, object]:
        return dict(status=self.status, frames=self.frames, points=self.points,
                    edges=self.edges, left_out=self.left_out, iterations=self.iterations,
                    initial_cost=self.initial_cost, final_cost=self.final_cost,
                    reweighted=self.reweighted, hypotheses=self.hypotheses)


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


def _chain_rotations(rows, K, min_common: int) -> Optional[np.ndarray]:
    """(F, 3, 3) rotations ``R_k`` with ``R_cw,k = R_k R_cw,0``: the chained robust
    rotation-only fits of consecutive rows' common tracks; ``None`` where two consecutive
    rows share fewer than ``min_common`` tracks."""
    R = [np.eye(3)]
    for (_, ids_a, uv_a, *_), (_, ids_b, uv_b, *_) in zip(rows[:-1], rows[1:]):
        _, a, b = np.intersect1d(ids_a, ids_b, return_indices=True)
        if len(a) < max(min_common, 3):
            return None
        Rk, _ = robust_rotation_only_fit(uv_a[a].astype(np.float64),
                                         uv_b[b].astype(np.float64), K, min_common)
        R.append(Rk @ R[-1])
    return np.array(R)


def _edges(rows, cfg: FinalBAConfig, out: FinalBAResult):
    """The problem's edges ``(rows, frame, track, pix, structure)`` after the appearance,
    view-count, points-per-frame and linkage filters (``rows`` renumbered), or ``None``
    (``out.status`` says why)."""
    frame = np.concatenate([np.full(len(r[1]), k, np.int64) for k, r in enumerate(rows)])
    track = np.concatenate([r[1] for r in rows])
    pix = np.concatenate([r[2] for r in rows]).astype(np.float64)
    app = np.concatenate([r[3] for r in rows])
    st = np.concatenate([r[4] for r in rows]).astype(np.float64)
    keep = np.ones(len(track), bool)
    if cfg.appearance_ratio > 0:
        keep = ~(app > cfg.appearance_ratio)        # NaN (not measured) is kept
        # The whole track: a corner on an occluding edge is biased before its residual
        # grows (the background has not moved much yet).
        keep &= ~np.isin(track, np.unique(track[~keep]))
    out.left_out = int(np.sum(~keep))
    frame, track, pix, st = frame[keep], track[keep], pix[keep], st[keep]
    keep = _seen_enough(track, cfg.min_views)
    frame, track, pix, st = frame[keep], track[keep], pix[keep], st[keep]
    if len(track) == 0:
        out.status = "too_few_points"
        return None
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
    frame, track, pix, st = frame[keep], track[keep], pix[keep], st[keep]
    keep = _seen_enough(track, cfg.min_views)
    frame, track, pix, st = frame[keep], track[keep], pix[keep], st[keep]
    kept_rows = np.unique(frame)
    if len(kept_rows) < 3:
        out.status = "too_few_frames"
        return None
    return [rows[k] for k in kept_rows], np.searchsorted(kept_rows, frame), track, pix, st


def _window_information(structure: np.ndarray) -> Optional[np.ndarray]:
    """(E, 3) ``[i_xx, i_yy, i_xy]`` per edge from its tracking window's structure tensor
    (Lucas-Kanade's inverse covariance up to the noise), relative to the median window's
    (the Huber threshold then stays in pixels of a median window), with a floor of 1 % of
    it on the diagonal (positive definite); edges not measured (NaN) get the median's.
    ``None`` when none is measured."""
    ok = np.all(np.isfinite(structure), axis=1)
    if not ok.any():
        return None
    scale = float(np.median(0.5 * (structure[ok, 0] + structure[ok, 1])))
    if not scale > 0:
        return None
    info = np.tile(np.array([1.0, 1.0, 0.0]), (len(structure), 1))
    info[ok] = structure[ok] / scale
    info[ok, :2] += 0.01
    return info


def _whitened_squares(r, info: Optional[np.ndarray]) -> np.ndarray:
    """r^T I r per edge of solve ``r`` (I: ``info``'s 2x2 information; None: identity)."""
    e = np.asarray(r.residuals, np.float64)
    if info is None:
        return np.sum(e ** 2, axis=1)
    return info[:, 0] * e[:, 0] ** 2 + info[:, 1] * e[:, 1] ** 2 \
        + 2.0 * info[:, 2] * e[:, 0] * e[:, 1]


def _track_weights(r, info: Optional[np.ndarray], point: np.ndarray, n_points: int,
                   cauchy_px: float) -> Optional[np.ndarray]:
    """Per edge, its track's Cauchy weight ``1 / (1 + s / c^2)`` at solve ``r``, ``s`` the
    mean whitened squared residual of the track's active edges and ``c`` = ``cauchy_px``
    (the IRLS weight of the Cauchy loss on the track's RMS residual), relative to the
    median active edge's (the Huber threshold stays in pixels of a typical track).
    ``None`` when no edge is active or a weight is not finite."""
    active = np.asarray(r.active, bool)
    if not active.any():
        return None
    sq = np.where(active, _whitened_squares(r, info), 0.0)
    n = np.bincount(point, weights=active.astype(np.float64), minlength=n_points)
    mean_sq = np.bincount(point, weights=sq, minlength=n_points) / np.maximum(n, 1.0)
    w = (1.0 / (1.0 + mean_sq / cauchy_px ** 2))[point]
    w /= float(np.median(w[active]))
    return w if np.all(np.isfinite(w)) else None


class _Refined(NamedTuple):
    """A solve after every stage: its result, which start it came from, and the first
    solve's initial cost, the iterations in all and the reweighting rounds accepted."""
    res: object
    start: str
    initial_cost: float
    iterations: int
    reweighted: int


def _cost_or_inf(r: _Refined) -> float:
    cost = float(r.res.final_cost)
    return cost if np.isfinite(cost) else float("inf")


class _Edges(NamedTuple):
    """One solve's problem: per edge its row, point, pixel and information (``info``
    None: identity); per point its host row and host pixel."""
    frame: np.ndarray
    point: np.ndarray
    pix: np.ndarray
    info: Optional[np.ndarray]
    host: np.ndarray
    host_pixels: np.ndarray
    n_points: int


def _active_fraction(r, p: _Edges) -> float:
    """The fraction of ``p``'s edges that can be active (not a point's own host
    observation) that solve ``r`` kept."""
    informative = p.frame != p.host[p.point]
    return float(np.sum(np.asarray(r.active, bool) & informative) / max(np.sum(informative), 1))


def _edge_problem(frame: np.ndarray, track: np.ndarray, pix: np.ndarray,
                  structure: np.ndarray):
    """``(_Edges, first edge, last edge)`` per point; points are the sorted track ids
    and the host is the first row that sees one (edges are in row order)."""
    _, first_edge, point = np.unique(track, return_index=True, return_inverse=True)
    # The last view: the first occurrence in the reversed edges (same sorted track order).
    last_edge = len(track) - 1 - np.unique(track[::-1], return_index=True)[1]
    return (_Edges(frame, point, pix, _window_information(structure), frame[first_edge],
                   pix[first_edge], len(first_edge)), first_edge, last_edge)


def _start_from_poses(p: _Edges, last_edge: np.ndarray, T: np.ndarray, K) -> np.ndarray:
    """Starting inverse depths of ``p``'s points: the DLT of each point's host and last
    views with the poses ``T`` (:func:`_start_inverse_depths` where that fails)."""
    depth = _host_depth(bearings(p.host_pixels, K), bearings(p.pix[last_edge], K),
                        T[p.host], T[p.frame[last_edge]])
    return _start_inverse_depths(depth)


def _left_out_problem(rows, cfg: FinalBAConfig):
    """``(edges, first edge, last edge)`` of the problem over the same rows with the
    tracks the appearance filter left out back in (:func:`_edge_problem`); ``None`` when
    the rows would change."""
    full = _edges(rows, replace(cfg, appearance_ratio=0.0), FinalBAResult())
    if full is None or [r[0] for r in full[0]] != [r[0] for r in rows]:
        return None
    _, frame, track, pix, structure = full
    edges, first, last = _edge_problem(frame, track, pix, structure)
    return edges, track[first], last


def _left_out_start(grown, T: np.ndarray, solved: _Edges, solved_ids: np.ndarray,
                    inverse_depth: np.ndarray, K) -> np.ndarray:
    """Starting inverse depths of the problem :func:`_left_out_problem` built: a solved
    point keeps its own, a returning one is triangulated (first and last view) with the
    poses ``T``."""
    edges, ids, last = grown
    inv = _start_from_poses(edges, last, T, K)
    k = np.clip(np.searchsorted(solved_ids, ids), 0, len(solved_ids) - 1)
    same = (solved_ids[k] == ids) & (solved.host[k] == edges.host)
    inv[same] = inverse_depth[k[same]]
    return inv


def _start_inverse_depths(z: np.ndarray) -> np.ndarray:
    """Starting inverse depths from depths ``z`` (NaN or <= 0 where not triangulated):
    little parallax triangulates poorly, so depths missing or more than 20x off the
    median start at the median."""
    good = np.isfinite(z) & (z > 0)
    med = float(np.median(z[good])) if good.any() else 1.0
    return 1.0 / np.where(good & (z > med / 20) & (z < 20 * med), z, med)


def _centres(T: np.ndarray) -> np.ndarray:
    return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])


def _with_centres(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = -np.einsum("nij,nj->ni", R, c)
    return T


def _tracker_start(rows, T_cw: Dict[int, np.ndarray], R_chain: Optional[np.ndarray]
                   ) -> Optional[np.ndarray]:
    """The tracker's poses of ``rows``; a row without one takes the nearest placed row's
    centre, turned from it by the chained rotations. ``None``: no row is placed, or one is
    not and there is no chain."""
    placed = np.array([r[0] in T_cw for r in rows])
    if not placed.any() or (not placed.all() and R_chain is None):
        return None
    T = np.zeros((len(rows), 4, 4))
    idx = np.nonzero(placed)[0]
    for k, r in enumerate(rows):
        if placed[k]:
            T[k] = T_cw[r[0]]
            continue
        j = int(idx[np.argmin(np.abs(idx - k))])
        Tj = T_cw[rows[j][0]]
        R = R_chain[k] @ R_chain[j].T @ Tj[:3, :3]
        T[k] = _with_centres(R[None], _centres(Tj[None]))[0]
    return T


def _gauge_to_tracker(T1: np.ndarray, rows, T_cw: Dict[int, np.ndarray],
                      first_fixed: bool) -> Optional[np.ndarray]:
    """``T1`` with its scale (and, when the first row was not held at the tracker's pose,
    its whole similarity) set to the tracker's over the rows it placed; ``None`` when that
    fails. With fewer than three placed rows the solve's own gauge stands."""
    placed = np.array([r[0] in T_cw for r in rows])
    c1 = _centres(T1)
    if first_fixed:
        # Scale about the first (fixed) camera centre back to the tracker's.
        c0 = _centres(np.array([T_cw[rows[k][0]] for k in np.nonzero(placed)[0]]))
        d0, d1 = c0 - c0[0], c1[placed] - c1[0]
        den = float(np.sum(d1 * d1))
        s = float(np.sum(d0 * d1)) / den if den > 1e-18 else 1.0
        if not (np.isfinite(s) and s > 0):
            return None
        return _with_centres(T1[:, :3, :3], c1[0] + s * (c1 - c1[0]))
    if placed.sum() < 3:
        return T1
    T_tr = np.array([T_cw[rows[k][0]] for k in np.nonzero(placed)[0]])
    # The rotation from the frames' orientations (the chordal mean of R_wc,tracker
    # R_cw,solve): the centres alone leave it free about a straight path.
    M = np.einsum("nji,njk->ik", T_tr[:, :3, :3], T1[placed, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    Rs = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt  # tracker <- solve
    P, Q = _centres(T_tr), c1[placed]
    mp, mq = P.mean(0), Q.mean(0)
    den = float(np.sum((Q - mq) ** 2))
    s = float(np.sum((P - mp) * ((Q - mq) @ Rs.T))) / den if den > 1e-18 else 0.0
    if not (np.isfinite(s) and s > 0):
        return None
    c = s * (c1 - mq) @ Rs.T + mp
    return _with_centres(np.einsum("nij,kj->nik", T1[:, :3, :3], Rs), c)


def _linear_starts(rows, frame: np.ndarray, point: np.ndarray, pix: np.ndarray, K,
                   R_chain: np.ndarray, base: np.ndarray, host: np.ndarray,
                   drifts_deg: Sequence[float]) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``(T_cw, inverse depths)`` for each drift of ``drifts_deg``: the averaged rotations
    (the chain and the essential matrices of frames 5-15 apart) turned by that drift
    (:func:`mambavo.global_start.turned_by_drift`; 0: as averaged), and the centres and
    points they make linear (:mod:`mambavo.global_start`), in the gauge of ``base`` (the
    first frame's start). A drift whose problem is degenerate is left out."""
    pairs = essential_rotations([r[1] for r in rows], [r[2] for r in rows], K)
    averaged = average_rotations(R_chain, pairs)
    b = bearings(pix, K)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    c_base = _centres(base[None])[0]
    starts = []
    for drift in drifts_deg:
        R = np.einsum("nij,jk->nik", turned_by_drift(averaged, drift), base[:3, :3])
        cx = known_rotation_centres(R, frame, point, b)
        if cx is None:
            continue
        c, X = cx[0] + c_base, cx[1] + c_base
        z = np.einsum("pj,pj->p", R[host, 2], X - c[host])
        if np.sum(np.isfinite(z) & (z > 0)) >= 10:
            starts.append((_with_centres(R, c), _start_inverse_depths(z)))
    return starts


def refine_poses(history: TrackHistory, T_cw: Dict[int, np.ndarray], K,
                 cfg: FinalBAConfig) -> FinalBAResult:
    """Refines the poses ``T_cw`` (by frame index) by one bundle adjustment over the
    history's tracks.

    Points are anchored inverse depths in the first frame that sees them (as in the
    window BA), started from the DLT of their first and last views with the tracker's
    poses (the median depth where that fails). The first frame is held fixed; the scale
    about it is then set back to the tracker's (least squares over the camera centres'
    offsets from the first).

    With ``cfg.global_start`` the frames of the history that the tracker did not place
    join the problem (turned from the nearest placed frame by the chained rotation-only
    fits), and the same problem is also solved from a global start: averaged rotations
    and the centres and points they make linear (:mod:`mambavo.global_start`), and from
    each drift of ``cfg.global_drift_deg`` added to those rotations. Each global start
    meets the tracker's: the one with the lower cost on the edges both keep (the solver
    masks those of points behind a camera) goes on for ``cfg.final_iterations``, under
    ``cfg.final_huber_px`` when that is set, otherwise only when it stopped at
    ``cfg.iterations``; then, with ``cfg.track_cauchy_px``, for a few rounds with each
    track reweighed by its residual (a round whose solve would be refused ends them).
    Of those refined solves the lowest final cost wins. The global solve's gauge is set
    to the tracker's: the first frame held at its pose and the scale set back, or (the
    first frame not placed by the tracker) a similarity onto the placed frames.

    Returns an empty result (the tracker's poses stand) when the problem is too small,
    the solve fails, or (from the tracker's start) a frame would turn by more than 5
    degrees."""
    K = np.asarray(K, np.float64)
    out = FinalBAResult(status="too_few_frames")
    placed_ok = {i: T for i, T in T_cw.items() if np.all(np.isfinite(T))}
    rows = [r for r in history.frames() if len(r[1]) and (cfg.global_start or r[0] in placed_ok)]
    if len(rows) < 3:
        return out
    R_chain = None
    problem = _edges(rows, cfg, out)
    if problem is not None and cfg.global_start:
        R_chain = _chain_rotations(problem[0], K, _MIN_POINTS_PER_FRAME)
        if R_chain is None and not all(r[0] in placed_ok for r in problem[0]):
            # No chain to start the unplaced frames from: the tracker's frames only.
            rows = [r for r in rows if r[0] in placed_ok]
            problem = _edges(rows, cfg, out) if len(rows) >= 3 else None
    if problem is None:
        return out
    rows, frame, track, pix, structure = problem
    solved, first_edge, last_edge = _edge_problem(frame, track, pix, structure)
    info, point, host, n_points = solved.info, solved.point, solved.host, solved.n_points
    if n_points < 10:
        out.status = "too_few_points"
        return out
    out.frames, out.points, out.edges = len(rows), n_points, len(track)

    def solve(T_start: np.ndarray, inv_depth: np.ndarray, iterations: int = cfg.iterations,
              huber: float = cfg.huber_px, track_weights: Optional[np.ndarray] = None,
              p: _Edges = solved, n_fixed: int = 1):
        """One solve of ``p``; ``track_weights`` (per edge) scale the edges' information,
        the first ``n_fixed`` rows are held."""
        weights = {}
        if p.info is not None or track_weights is not None:
            m = np.tile(np.array([1.0, 1.0, 0.0]), (len(p.point), 1)) if p.info is None \
                else p.info
            m = m if track_weights is None else m * track_weights[:, None]
            weights = dict(weights=np.ascontiguousarray(m[:, :2]),
                           weights_xy=np.ascontiguousarray(m[:, 2]))
        return bundle_adjust(np.array([to_pose7(T) for T in T_start]), K,
                             p.point.astype(np.int64), p.frame, p.pix, n_fixed=n_fixed,
                             **weights, huber=float(huber), inverse_depth=inv_depth,
                             point_hosts=p.host.astype(np.int64), host_pixels=p.host_pixels,
                             max_iterations=int(iterations))

    def poses(r) -> np.ndarray:
        """A solve's poses T_cw (F, 4, 4)."""
        return from_pose7(np.asarray(r.poses_cw))

    T0 = _tracker_start(rows, placed_ok, R_chain)
    solves = []          # (result, start poses, which start)
    if T0 is not None:
        solves.append((solve(T0, _start_from_poses(solved, last_edge, T0, K)), T0, "tracker"))
    if R_chain is not None:
        first = rows[0][0]
        base = placed_ok[first] if first in placed_ok else np.eye(4)
        drifts = (0.0,) + tuple(float(d) for d in cfg.global_drift_deg)
        for lin in _linear_starts(rows, frame, point, pix, K, R_chain, base, host, drifts):
            solves.append((solve(*lin), lin[0], "global"))
    k2 = float(cfg.huber_px) ** 2

    def edge_costs(r) -> np.ndarray:
        """0.5 rho(r^T I r) per edge (Huber on the whitened residual, as the solver's)."""
        sq = _whitened_squares(r, info)
        return 0.5 * np.where(sq <= k2, sq, 2.0 * np.sqrt(k2 * sq) - k2)

    def better(a, b) -> bool:
        """Whether solve ``a`` fits better than ``b`` on the edges both keep, without
        masking more than 1 % of the edges beyond ``b``'s. The solver leaves out the edges
        of points behind a camera, on little parallax thousands of them (13 % on the 2.2
        rad/s preset), so neither the totals nor a fixed price per left-out edge compare
        fairly; and a solve that drops many more of them can fit the rest a little better
        (synthetic fr1/360-rate seed 2 at 320x240: 8 % more masked, 0.4 % lower, 25 % of
        the path off)."""
        a_on, b_on = np.asarray(a.active, bool), np.asarray(b.active, bool)
        if np.sum(~a_on) > np.sum(~b_on) + 0.01 * len(track):
            return False
        both = a_on & b_on
        return float(np.sum(edge_costs(a)[both])) < float(np.sum(edge_costs(b)[both]))

    def why_not(r, T_start: np.ndarray, start: str, p: _Edges = solved) -> Optional[str]:
        """Why a solve of ``p`` is no candidate (None: it is one)."""
        if not np.isfinite(r.final_cost) or str(r.status) in ("degenerate", "no_progress"):
            return str(r.status)
        active = _active_fraction(r, p)
        if active < _MIN_ACTIVE:
            return f"{active:.2f} active"
        T = poses(r)
        if not np.all(np.isfinite(T)):
            return "not finite"
        if start != "tracker":
            return None
        if not r.final_cost <= r.initial_cost:
            return "cost rose"
        if np.max(rotation_angle_deg(T[:, :3, :3], T_start[:, :3, :3])) > \
                _MAX_ROTATION_CHANGE_DEG:
            return "turned"
        return None

    reasons = [why_not(*s) for s in solves]
    ok = [s for s, why in zip(solves, reasons) if why is None]
    if not ok:
        out.status = f"refused ({', '.join(sorted(set(reasons)))})"
        return out
    final_huber = float(cfg.final_huber_px or cfg.huber_px)
    retuned = final_huber != cfg.huber_px

    # The problem with the left-out tracks back in depends on the rows only: built once
    # for every hypothesis.
    grown = _left_out_problem(rows, cfg) if (cfg.track_cauchy_px > 0 and cfg.reweigh_left_out
                                             and out.left_out) else None

    def refined(res, T_start: np.ndarray, start: str) -> "_Refined":
        """The stages after the first solve, from ``res``."""
        res_initial, iterations, reweighted = float(res.initial_cost), int(res.iterations), 0
        if cfg.final_iterations > 0 and (retuned or str(res.status) == "max_iterations"):
            # On from where it stopped (its poses and inverse depths), under the tighter
            # kernel when one is set; costs under another kernel do not compare, so then
            # only the solve's own checks decide.
            more = solve(poses(res), np.asarray(res.inverse_depth), cfg.final_iterations,
                         huber=final_huber)
            if why_not(more, T_start, start) is None and (retuned or not better(res, more)):
                res, iterations = more, iterations + int(more.iterations)
        if cfg.track_cauchy_px <= 0:
            return _Refined(res, start, res_initial, iterations, reweighted)
        p = solved
        if grown is not None:
            # The tracks the appearance filter left out come back, triangulated with the
            # poses held: the filter keeps the starts' choice steady, the weights then
            # keep a bad track from pulling.
            T_res = poses(res)
            inv = _left_out_start(grown, T_res, solved, track[first_edge],
                                  np.asarray(res.inverse_depth), K)
            tri = solve(T_res, inv, cfg.iterations, huber=final_huber, p=grown[0],
                        n_fixed=len(rows))
            if np.isfinite(tri.final_cost) and np.all(np.isfinite(tri.inverse_depth)):
                p, res = grown[0], tri
                iterations += int(tri.iterations)
        for _ in range(_REWEIGHT_ROUNDS):
            # Each round from the unweighted information and the latest residuals (IRLS);
            # costs under other weights do not compare, so the solve's own checks decide.
            w = _track_weights(res, p.info, p.point, p.n_points, float(cfg.track_cauchy_px))
            if w is None:
                break
            more = solve(poses(res), np.asarray(res.inverse_depth),
                         cfg.final_iterations or cfg.iterations, huber=final_huber,
                         track_weights=w, p=p)
            if why_not(more, T_start, start, p) is not None:
                break
            res, iterations = more, iterations + int(more.iterations)
            reweighted += 1
        return _Refined(res, start, res_initial, iterations, reweighted)

    # Each global start is one hypothesis against the tracker's start: the better first
    # solve of the two (on the edges both keep) is refined. Those refinements then
    # compare by their final cost: the same problem under weights normalised to the
    # median edge, though each hypothesis's own (the first solves do not rank the
    # hypotheses: one that the later stages take to the right minimum can mask many more
    # edges at first; synthetic 2.2 rad/s seed 5: 17 % at the first solve, 0.42 % of the
    # path in the end against 4.49 %).
    tracker = [s for s in ok if s[2] == "tracker"]
    contests = [tracker + [s] for s in ok if s[2] != "tracker"] or [tracker]
    winners = []
    for contest in contests:
        winner = contest[0]
        for cand in contest[1:]:
            if better(cand[0], winner[0]):
                winner = cand
        if not any(winner is w for w in winners):      # the tracker's is refined once
            winners.append(winner)
    best = min((refined(*w) for w in winners), key=_cost_or_inf)   # ties: the first
    res, start = best.res, best.start
    out.reweighted = best.reweighted
    out.initial_cost, out.final_cost = best.initial_cost, float(res.final_cost)
    out.iterations = best.iterations
    out.hypotheses = len(winners)
    out.status = str(res.status) if start == "tracker" else f"{res.status} ({start} start)"
    T1 = _gauge_to_tracker(poses(res), rows, placed_ok, first_fixed=rows[0][0] in placed_ok)
    if T1 is None:
        out.status = "refused (scale)"
        return out
    out.T_cw = {r[0]: T1[k] for k, r in enumerate(rows)}
    return out
