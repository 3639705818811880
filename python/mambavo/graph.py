"""The Point-Frame Graph: the sliding-window state of the odometry (paper §3, DESIGN §3).

- **Keyframes** in the window (W = 10, oldest first): frame index, timestamp, pose
  ``T_cw`` (4x4), and their observations (track id, pixel, weight, and the point slot
  the track maps to). When a keyframe slides out of the window its observations are
  dropped, but its pose stays in :attr:`PointFrameGraph.history` for the trajectory and
  for loop closure.
- **Points** are anchored inverse depths, as DPVO: a host keyframe, the host pixel and
  ρ = 1/z in the host. A point has an edge to every window keyframe that observes its
  track (besides the host). Each track first gets a *candidate* slot (host pixel, no
  depth); it becomes a point when it is triangulated against a later keyframe, or at once
  when a depth input gives its depth. When the host slides out, the point is re-anchored
  in the oldest window keyframe that observes it (exactly: the host pixel is the
  projection); a point no window keyframe observes is retired into the exported cloud.
- **Window bookkeeping** (which frames are keyframes, which slides out) is the Rust
  `mambavo._core.KeyframeWindow` (rust/keyframe.rs).

``bundle_adjust()`` builds the window problem for the Rust solver
(`mambavo.solvers.bundle_adjust`), the two oldest keyframes fixed (monocular gauge: pose
and scale), and writes the result back, pruning outlier edges and bad points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from . import _core
from .frontends.base import Observations, isotropic_information
from .vo_geometry import from_pose7, invert, orthonormalise, project, to_pose7

__all__ = ["Keyframe", "KeyframeRecord", "PointFrameGraph", "BAReport", "write_ply",
           "read_ply"]


@dataclass
class Keyframe:
    """A keyframe in the window with its observations."""

    frame: int
    timestamp: float
    T_cw: np.ndarray
    ids: np.ndarray            # (N,) track ids
    uv: np.ndarray             # (N, 2) pixels
    weights: np.ndarray        # (N,)
    slots: np.ndarray          # (N,) point slot per observation (-1: dropped outlier)
    depth: Optional[np.ndarray] = None   # (N,) depth input at the observations (NaN: none)
    #: (N, 3) ``[i_xx, i_yy, i_xy]``: shape of each observation's 2x2 information (None:
    #: isotropic); ``Observations.information``.
    information: Optional[np.ndarray] = None

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Index in this keyframe's observations of each id (-1: not observed)."""
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full(len(ids), -1, np.int64)
        if len(self.ids) == 0 or len(ids) == 0:
            return out
        order = np.argsort(self.ids, kind="stable")
        sorted_ids = self.ids[order]
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
        found = sorted_ids[pos] == ids
        out[found] = order[pos[found]]
        return out


@dataclass
class KeyframeRecord:
    """A keyframe of the history: its pose is final once it left the window."""

    frame: int
    timestamp: float
    T_cw: np.ndarray
    in_window: bool = True
    segment: int = 0           # map segment (incremented by each re-initialisation)


@dataclass
class BAReport:
    ok: bool
    status: str
    num_edges: int = 0
    num_points: int = 0
    iterations: int = 0
    initial_cost: float = 0.0
    final_cost: float = 0.0
    removed_edges: int = 0
    removed_points: int = 0
    message: str = ""


class PointFrameGraph:
    """Sliding-window keyframes and anchored inverse-depth points (see the module doc)."""

    def __init__(self, intrinsics, *, window: int = 10, parallax_px: float = 30.0,
                 max_skipped: int = 3, min_tracked_ratio: float = 0.0,
                 anchor_keyframes: int = 0):
        self.K = np.asarray(intrinsics, dtype=np.float64).reshape(4)
        #: How many slid-out keyframes stay in the BA as fixed anchors (see :meth:`_evict`).
        self.anchor_keyframes = int(anchor_keyframes)
        #: Slid-out keyframes kept (oldest first) with their observations; their poses are
        #: the history's (loop corrections move them there).
        self.anchors: Dict[int, Keyframe] = {}
        self.window = _core.KeyframeWindow(window, parallax_px, max_skipped,
                                           min_tracked_ratio)
        self.keyframes: Dict[int, Keyframe] = {}
        self.history: Dict[int, KeyframeRecord] = {}
        self.segment = 0
        self._cap = 0
        self._n = 0
        self._grow(1024)
        self._slot_of: Dict[int, int] = {}
        self._free: List[int] = []
        self._retired_xyz: List[np.ndarray] = []
        self._retired_rgb: List[np.ndarray] = []
        self._index_dirty = True
        self._world_dirty = True
        self._sorted_ids = np.zeros(0, np.int64)
        self._sorted_slots = np.zeros(0, np.int64)
        self._X = np.zeros((0, 3))
        #: Called as ``on_evict(keyframe, X)`` when a keyframe leaves the window (slid out,
        #: or dropped by :meth:`reset`), with its observations' world points (loop closure).
        self.on_evict: Optional[Callable[[Keyframe, np.ndarray], None]] = None

    # --- point table ------------------------------------------------------------------------
    def _grow(self, cap: int) -> None:
        def g(a, shape, fill, dtype):
            new = np.full((cap,) + shape, fill, dtype)
            if a is not None:
                new[:len(a)] = a
            return new

        old = self._cap > 0
        self.track = g(self.track if old else None, (), -1, np.int64)
        self.alive = g(self.alive if old else None, (), False, bool)
        self.first = g(self.first if old else None, (), -1, np.int64)      # frame of 1st obs
        self.first_uv = g(self.first_uv if old else None, (2,), np.nan, np.float64)
        self.host = g(self.host if old else None, (), -1, np.int64)        # frame; -1: no point
        self.host_uv = g(self.host_uv if old else None, (2,), np.nan, np.float64)
        self.inv_depth = g(self.inv_depth if old else None, (), np.nan, np.float64)
        # A depth input's inverse depth at the host pixel (NaN: none): the BA prior.
        self.depth_prior = g(self.depth_prior if old else None, (), np.nan, np.float64)
        self.colour = g(self.colour if old else None, (3,), 0, np.uint8)
        self.bad = g(self.bad if old else None, (), 0, np.int32)           # outlier count
        self.mature = g(self.mature if old else None, (), False, bool)     # depth observed
        self._cap = cap

    def _alloc(self, n: int) -> np.ndarray:
        out = []
        while self._free and len(out) < n:
            out.append(self._free.pop())
        k = n - len(out)
        if k:
            if self._n + k > self._cap:
                self._grow(max(2 * self._cap, self._n + k))
            out.extend(range(self._n, self._n + k))
            self._n += k
        return np.asarray(out, dtype=np.int64)

    def _release(self, slots: np.ndarray) -> None:
        for s in slots.tolist():
            t = int(self.track[s])
            if self._slot_of.get(t) == s:
                del self._slot_of[t]
            self._free.append(s)
        self.alive[slots] = False
        self.track[slots] = -1
        self.host[slots] = -1
        self.first[slots] = -1
        self.inv_depth[slots] = np.nan
        self.depth_prior[slots] = np.nan
        self.bad[slots] = 0
        self.mature[slots] = False
        self._index_dirty = True
        self._world_dirty = True

    @property
    def has_point(self) -> np.ndarray:
        n = self._n
        return self.alive[:n] & (self.host[:n] >= 0) & np.isfinite(self.inv_depth[:n])

    @property
    def num_points(self) -> int:
        return int(self.has_point.sum())

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Slot of each track id (-1: unknown)."""
        if self._index_dirty:
            if self._slot_of:
                ks = np.fromiter(self._slot_of.keys(), np.int64, len(self._slot_of))
                vs = np.fromiter(self._slot_of.values(), np.int64, len(self._slot_of))
                o = np.argsort(ks)
                self._sorted_ids, self._sorted_slots = ks[o], vs[o]
            else:
                self._sorted_ids = np.zeros(0, np.int64)
                self._sorted_slots = np.zeros(0, np.int64)
            self._index_dirty = False
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full(len(ids), -1, np.int64)
        if len(self._sorted_ids) == 0 or len(ids) == 0:
            return out
        pos = np.clip(np.searchsorted(self._sorted_ids, ids), 0, len(self._sorted_ids) - 1)
        hit = self._sorted_ids[pos] == ids
        out[hit] = self._sorted_slots[pos[hit]]
        return out

    def world_points(self, slots: Optional[np.ndarray] = None) -> np.ndarray:
        """World coordinates (N, 3) of the points at ``slots`` (NaN: no point)."""
        if self._world_dirty:
            self._X = self._compute_world(np.arange(self._n))
            self._world_dirty = False
        if slots is None:
            return self._X
        slots = np.asarray(slots, dtype=np.int64)
        out = np.full((len(slots), 3), np.nan)
        ok = slots >= 0
        out[ok] = self._X[slots[ok]]
        return out

    def _compute_world(self, slots: np.ndarray, inv_depth: Optional[np.ndarray] = None
                       ) -> np.ndarray:
        """World points of ``slots`` from their host ray at ``inv_depth`` (default: the
        estimate; :attr:`depth_prior` gives the depth input's point)."""
        inv = self.inv_depth if inv_depth is None else inv_depth
        slots = np.asarray(slots, dtype=np.int64)
        out = np.full((len(slots), 3), np.nan)
        if len(slots) == 0:
            return out
        hp = self.alive[slots] & (self.host[slots] >= 0) & np.isfinite(inv[slots])
        pos = np.nonzero(hp)[0]
        hosts = self.host[slots[pos]]
        fx, fy, cx, cy = self.K
        for h in np.unique(hosts).tolist():
            p = pos[hosts == h]
            sel = slots[p]
            T_wh = invert(self._pose_of(int(h)))
            b = np.stack([(self.host_uv[sel, 0] - cx) / fx, (self.host_uv[sel, 1] - cy) / fy,
                          np.ones(len(sel))], 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                Xh = b / inv[sel][:, None]
            out[p] = Xh @ T_wh[:3, :3].T + T_wh[:3, 3]
        return out

    def _keyframe_or_anchor(self, frame: int) -> Keyframe:
        return self.keyframes[frame] if frame in self.keyframes else self.anchors[frame]

    def _pose_of(self, frame: int) -> np.ndarray:
        kf = self.keyframes.get(frame)
        return kf.T_cw if kf is not None else self.history[frame].T_cw

    # --- keyframes --------------------------------------------------------------------------
    @property
    def window_frames(self) -> List[int]:
        return list(self.window.keyframes)

    @property
    def reference(self) -> Optional[Keyframe]:
        r = self.window.reference
        return None if r is None else self.keyframes[r]

    def add_keyframe(self, frame: int, timestamp: float, T_cw: np.ndarray, obs: Observations,
                     colours: Optional[np.ndarray] = None,
                     depths: Optional[np.ndarray] = None) -> Optional[int]:
        """Adds a keyframe with its observations; returns the evicted keyframe's frame."""
        slots = self.lookup(obs.ids)
        new = slots < 0
        if new.any():
            s_new = self._alloc(int(new.sum()))
            slots[new] = s_new
            self.track[s_new] = obs.ids[new]
            self.alive[s_new] = True
            self.first[s_new] = frame
            self.first_uv[s_new] = obs.uv[new]
            self.host[s_new] = -1
            self.inv_depth[s_new] = np.nan
            self.depth_prior[s_new] = np.nan
            self.bad[s_new] = 0
            self.mature[s_new] = False
            if colours is not None:
                self.colour[s_new] = colours[new]
            for t, s in zip(obs.ids[new].tolist(), s_new.tolist()):
                self._slot_of[t] = s
            self._index_dirty = True
        kf = Keyframe(frame, float(timestamp), orthonormalise(T_cw), obs.ids.copy(),
                      obs.uv.copy(), obs.weights.copy(), slots,
                      None if depths is None else np.asarray(depths, np.float64),
                      None if obs.information is None else obs.information.copy())
        self.keyframes[frame] = kf
        self.history[frame] = KeyframeRecord(frame, float(timestamp), kf.T_cw, True,
                                             self.segment)
        evicted = self.window.push(frame, True)
        if evicted is not None:
            self._evict(int(evicted))
        return evicted

    def push_frame(self, frame: int) -> None:
        """Records a tracked frame that is not a keyframe (for the keyframe policy)."""
        self.window.push(frame, False)

    def set_pose(self, frame: int, T_cw: np.ndarray) -> None:
        T = orthonormalise(T_cw)
        self.keyframes[frame].T_cw = T
        self.history[frame].T_cw = T
        self._world_dirty = True

    def _evict(self, frame: int) -> None:
        """The oldest keyframe leaves the window: re-anchor its points in the oldest
        window keyframe that sees them; retire (points) or release (candidates) the slots
        no window keyframe references any more."""
        kf = self.keyframes.pop(frame)
        if self.on_evict is not None:
            self._notify_evict(kf)
        self.history[frame].in_window = False
        self.history[frame].T_cw = kf.T_cw.copy()
        if self.anchor_keyframes > 0:
            self.anchors[frame] = kf
            while len(self.anchors) > self.anchor_keyframes:
                del self.anchors[next(iter(self.anchors))]
        n = self._n
        frames = self.window_frames
        referenced = np.zeros(n, bool)
        for f in frames:
            sl = self.keyframes[f].slots
            referenced[sl[sl >= 0]] = True
        in_use = self.track[:n] >= 0
        hosted = self.alive[:n] & (self.host[:n] == frame) & np.isfinite(self.inv_depth[:n])
        # World positions of everything anchored in the evicted frame, before re-anchoring.
        X_all = np.full((n, 3), np.nan)
        hs = np.nonzero(hosted)[0]
        X_all[hs] = self._compute_world(hs)
        # ... and of their depth-input measurements, which move with them as priors.
        X_prior = np.full((n, 3), np.nan)
        X_prior[hs] = self._compute_world(hs, self.depth_prior)
        need_h = hosted & referenced
        need_c = self.alive[:n] & (self.host[:n] < 0) & (self.first[:n] == frame) & referenced
        for f in frames:                           # oldest first
            if not (need_h.any() or need_c.any()):
                break
            k = self.keyframes[f]
            j = np.nonzero(k.slots >= 0)[0]
            sj = k.slots[j]
            mh = need_h[sj]
            if mh.any():
                s_h = sj[mh]
                uv, z = project(k.T_cw, X_all[s_h], self.K)
                good = (z > 1e-9) & np.all(np.isfinite(uv), axis=1)
                g, b = s_h[good], s_h[~good]
                self.host[g] = f
                self.host_uv[g] = uv[good]
                self.inv_depth[g] = 1.0 / z[good]
                self.host[b] = -1
                self.inv_depth[b] = np.nan
                # The measured point's inverse depth in the new host (NaN: no measurement).
                _, zp = project(k.T_cw, X_prior[g], self.K)
                with np.errstate(divide="ignore", invalid="ignore"):
                    self.depth_prior[g] = np.where(zp > 1e-9, 1.0 / zp, np.nan)
                self.depth_prior[b] = np.nan
                self.first[b] = f
                self.first_uv[b] = k.uv[j[mh][~good]]
                need_h[s_h] = False
            mc = need_c[sj]
            if mc.any():
                s_c = sj[mc]
                self.first[s_c] = f
                self.first_uv[s_c] = k.uv[j[mc]]
                need_c[s_c] = False
        gone = np.nonzero(in_use & ~referenced)[0]
        if len(gone):
            X = X_all[gone]
            other = ~np.all(np.isfinite(X), axis=1)
            X[other] = self._compute_world(gone[other])
            ok = np.all(np.isfinite(X), axis=1) & self.alive[gone]
            if ok.any():
                self._retired_xyz.append(X[ok])
                self._retired_rgb.append(self.colour[gone[ok]].copy())
            self._release(gone)
            for a in self.anchors.values():        # released slots get reused
                a.slots[np.isin(a.slots, gone)] = -1
        self._world_dirty = True

    # --- point creation -------------------------------------------------------------------
    def _median_inverse_depth(self, frame: Optional[int] = None) -> float:
        n = self._n
        ref = self.has_point & self.mature[:n]
        if frame is not None and (ref & (self.host[:n] == frame)).sum() >= 8:
            ref = ref & (self.host[:n] == frame)
        if not ref.any():
            ref = self.has_point
        return float(np.median(self.inv_depth[:n][ref])) if ref.any() else float("nan")

    def _inverse_depth_fit(self, host_frames: np.ndarray, target_frames: np.ndarray,
                           host_uv: np.ndarray, target_uv: np.ndarray):
        """Per observation: the least-squares inverse depth of the host ray that explains
        the target pixel, its residual (pixels) and its *sensitivity* ‖d uv / d ρ‖ / fx
        (normalised image units per unit inverse depth), which depends only on the poses
        and the rays, so choosing points by it does not bias their depths the way
        choosing them by their own (noisy) parallax does."""
        fx, fy, cx, cy = self.K
        b = np.stack([(host_uv[:, 0] - cx) / fx, (host_uv[:, 1] - cy) / fy,
                      np.ones(len(host_uv))], 1)
        un = (target_uv[:, 0] - cx) / fx
        vn = (target_uv[:, 1] - cy) / fy
        R = np.empty((len(b), 3, 3))
        t = np.empty((len(b), 3))
        for h in np.unique(host_frames).tolist():
            for f in np.unique(target_frames[host_frames == h]).tolist():
                m = (host_frames == h) & (target_frames == f)
                T = self._pose_of(f) @ invert(self._pose_of(h))
                R[m] = T[:3, :3]
                t[m] = T[:3, 3]
        Rb = np.einsum("nij,nj->ni", R, b)
        a = np.stack([un * Rb[:, 2] - Rb[:, 0], vn * Rb[:, 2] - Rb[:, 1]], 1)
        c = np.stack([un * t[:, 2] - t[:, 0], vn * t[:, 2] - t[:, 1]], 1)
        cc = np.sum(c * c, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = -np.sum(a * c, 1) / cc
            P = Rb + rho[:, None] * t
            res = np.hypot(fx * (P[:, 0] / P[:, 2] - un), fy * (P[:, 1] / P[:, 2] - vn))
            sens = np.sqrt(cc) / np.abs(Rb[:, 2])
        return rho, res, sens, P[:, 2]

    def triangulate(self, frame: int, *, min_parallax_deg: float, max_reprojection_px: float,
                    immature: bool = True) -> int:
        """Candidates seen by keyframe ``frame`` become points hosted at their first window
        observation, with the least-squares inverse depth along the host ray.

        A point is *mature* when the two views constrain its depth: the target pixel would
        move by ``fx tan(min_parallax_deg)`` or more between infinity and the median depth
        of the map (a criterion on the geometry, not on the point's own noisy estimate).
        Other candidates (``immature``) start at the host's median inverse depth for the
        window BA to refine, as DPVO initialises its patches. Returns the number created."""
        kf = self.keyframes[frame]
        s = kf.slots
        ok = s >= 0
        ok[ok] &= self.alive[s[ok]] & (self.host[s[ok]] < 0) & (self.first[s[ok]] != frame)
        ok[ok] &= np.isin(self.first[s[ok]], self.window_frames)
        if not ok.any():
            return 0
        j = np.nonzero(ok)[0]
        ss = s[j]
        hosts = self.first[ss]
        rho, res, sens, z = self._inverse_depth_fit(hosts, np.full(len(ss), frame),
                                                     self.first_uv[ss], kf.uv[j])
        created = 0
        need = np.tan(np.radians(min_parallax_deg))
        for h in np.unique(hosts).tolist():
            m = hosts == h
            rho_med = self._median_inverse_depth(h)
            if not np.isfinite(rho_med) or rho_med <= 0:
                continue
            informative = sens[m] * rho_med >= need
            good = informative & (rho[m] > 0.05 * rho_med) & (rho[m] < 20 * rho_med) & \
                (res[m] < max_reprojection_px) & (z[m] > 0)
            gs = ss[m][good]
            self.host[gs] = h
            self.host_uv[gs] = self.first_uv[gs]
            self.inv_depth[gs] = rho[m][good]
            self.depth_prior[gs] = np.nan
            self.mature[gs] = True
            created += int(good.sum())
            if immature:
                low = ~informative
                ls = ss[m][low]
                self.host[ls] = h
                self.host_uv[ls] = self.first_uv[ls]
                self.inv_depth[ls] = rho_med
                self.depth_prior[ls] = np.nan
                self.mature[ls] = False
                created += int(low.sum())
        if created:
            self._world_dirty = True
        return created

    def points_from_depth(self, frame: int, min_depth: float, max_depth: float) -> int:
        """Candidates with a depth input at keyframe ``frame`` become points hosted there."""
        kf = self.keyframes[frame]
        if kf.depth is None:
            return 0
        s = kf.slots
        d = kf.depth
        ok = (s >= 0) & np.isfinite(d) & (d >= min_depth) & (d <= max_depth)
        ok[ok] &= self.alive[s[ok]] & (self.host[s[ok]] < 0)
        ss = s[ok]
        self.host[ss] = frame
        self.host_uv[ss] = kf.uv[ok]
        self.inv_depth[ss] = 1.0 / d[ok]
        self.depth_prior[ss] = 1.0 / d[ok]
        self.first[ss] = frame
        self.first_uv[ss] = kf.uv[ok]
        self.mature[ss] = True
        if len(ss):
            self._world_dirty = True
        return int(len(ss))

    def add_points(self, frame: int, obs_index: np.ndarray, inv_depth: np.ndarray) -> None:
        """Makes the observations ``obs_index`` of keyframe ``frame`` points hosted there."""
        kf = self.keyframes[frame]
        ss = kf.slots[obs_index]
        ok = ss >= 0
        ss, obs_index, inv_depth = ss[ok], obs_index[ok], inv_depth[ok]
        self.host[ss] = frame
        self.host_uv[ss] = kf.uv[obs_index]
        self.first[ss] = frame
        self.first_uv[ss] = kf.uv[obs_index]
        self.inv_depth[ss] = inv_depth
        self.depth_prior[ss] = np.nan
        self.mature[ss] = True
        self._world_dirty = True

    def drop_observations(self, frame: int, mask: np.ndarray) -> None:
        """Removes observations of keyframe ``frame`` (bool mask over its observations)."""
        kf = self.keyframes[frame]
        kf.slots = np.where(mask, -1, kf.slots)

    # --- bundle adjustment ----------------------------------------------------------------
    def _gauge_order(self, n_fixed: int) -> List[int]:
        """Window frames in BA order: the fixed ones first. With two fixed keyframes the
        second is, among the older half of the window, the one farthest from the oldest:
        two nearly coincident fixed keyframes (the camera at rest) would leave the scale
        free."""
        frames = self.window_frames
        if n_fixed < 2 or len(frames) < 4:
            return frames
        c0 = invert(self.keyframes[frames[0]].T_cw)[:3, 3]
        older = frames[1:max(2, len(frames) // 2 + 1)]
        d = [np.linalg.norm(invert(self.keyframes[f].T_cw)[:3, 3] - c0) for f in older]
        second = older[int(np.argmax(d))]
        return [frames[0], second] + [f for f in frames[1:] if f != second]

    def _problem(self, frames: Optional[List[int]] = None, anchors: bool = False):
        """The window problem over ``frames`` (BA order), preceded by the anchors that
        observe one of its points when ``anchors`` is set (``dict['n_anchors']``)."""
        frames = self.window_frames if frames is None else frames
        n = self._n
        hp = self.has_point
        host_in = np.zeros(n, bool)
        host_in[hp] = np.isin(self.host[:n][hp], frames)
        use = hp & host_in
        per_frame = []
        for f in (list(self.anchors) if anchors else []) + list(frames):
            kf = self._keyframe_or_anchor(f)
            s = kf.slots
            v = s >= 0
            v[v] &= use[s[v]]
            v[v] &= self.host[s[v]] != f
            j = np.nonzero(v)[0]
            if f in self.keyframes or len(j):
                per_frame.append((f, kf, j))
        frames = [f for f, _, _ in per_frame]
        n_anchors = sum(1 for f in frames if f not in self.keyframes)
        fidx = {f: i for i, f in enumerate(frames)}
        e_pt, e_fr, e_uv, e_w, e_kf, e_obs, e_info = [], [], [], [], [], [], []
        for f, kf, j in per_frame:
            e_pt.append(kf.slots[j])
            e_fr.append(np.full(len(j), fidx[f], np.int64))
            e_uv.append(kf.uv[j])
            e_w.append(kf.weights[j])
            e_info.append(isotropic_information(len(j)) if kf.information is None
                          else kf.information[j])
            e_kf.append(np.full(len(j), f, np.int64))
            e_obs.append(j)
        e_pt = np.concatenate(e_pt) if e_pt else np.zeros(0, np.int64)
        if len(e_pt) == 0:
            return None
        e_fr, e_uv, e_w = np.concatenate(e_fr), np.concatenate(e_uv), np.concatenate(e_w)
        e_kf, e_obs = np.concatenate(e_kf), np.concatenate(e_obs)
        e_info = np.concatenate(e_info)
        pts = np.unique(e_pt)
        pidx = np.full(n, -1, np.int64)
        pidx[pts] = np.arange(len(pts))
        return dict(frames=frames, fidx=fidx, pts=pts, e_pt=pidx[e_pt], e_slot=e_pt,
                    e_fr=e_fr, e_uv=e_uv, e_w=e_w, e_kf=e_kf, e_obs=e_obs, e_info=e_info,
                    n_anchors=n_anchors)

    def bundle_adjust(self, *, iterations: int = 6, huber_px: float = 1.5, n_fixed: int = 2,
                      outlier_px: float = 3.0, fixed_scale: bool = True,
                      min_parallax_deg: Optional[float] = 1.0,
                      immature_weight: float = 1.0,
                      depth_sigma: float = 0.0, chord_threshold: float = 0.0,
                      n_fixed_anchored: int = 1) -> BAReport:
        """Window BA (Rust); writes back poses and inverse depths, prunes outliers.

        ``depth_sigma``: relative standard deviation of a depth input; points created from
        depth then keep a prior ``½ (ρ − ρ₀)² / (σ ρ₀)²`` on their inverse depth (in the
        units of a 1-px observation), so the window cannot trade the sensor's metric depth
        for a better fit of low-parallax noise. 0: depth only initialises points.
        ``chord_threshold``: the solver's chord steps (0: full steps only)."""
        from .solvers import bundle_adjust

        nfix_req = n_fixed if fixed_scale else 1
        prob = self._problem(self._gauge_order(nfix_req), anchors=fixed_scale)
        if prob is None:
            return BAReport(False, "no_edges", message="no point has an edge in the window")
        frames = prob["frames"]
        na = prob["n_anchors"]
        nfix = n_fixed_anchored if na else (n_fixed if fixed_scale else 1)
        nfix = na + max(1 if na == 0 else 0, min(nfix, len(frames) - na - 1))
        poses = np.array([to_pose7(self._pose_of(f)) for f in frames])
        pts = prob["pts"]
        srt = np.argsort(np.asarray(frames, np.int64))
        sorted_frames = np.asarray(frames, np.int64)[srt]
        hosts = srt[np.searchsorted(sorted_frames, self.host[pts])].astype(np.int64)
        ew = prob["e_w"].copy()
        if immature_weight != 1.0:
            ew[~self.mature[prob["e_slot"]]] *= immature_weight
        info = prob["e_info"]
        w = ew[:, None] * info[:, :2]
        full = {}
        if np.any(info[:, 2] != 0):
            full = dict(weights_xy=ew * info[:, 2])
        prior = {}
        if depth_sigma > 0:
            rho0 = self.depth_prior[pts]
            has = np.isfinite(rho0) & (rho0 > 0)
            if has.any():
                wp = np.zeros(len(pts))
                wp[has] = 1.0 / (depth_sigma * rho0[has]) ** 2
                prior = dict(depth_prior=rho0, depth_prior_weight=wp)  # NaN where w = 0
        try:
            res = bundle_adjust(poses, self.K, prob["e_pt"], prob["e_fr"], prob["e_uv"], w,
                                n_fixed=nfix, huber=float(huber_px),
                                inverse_depth=self.inv_depth[pts], point_hosts=hosts,
                                host_pixels=self.host_uv[pts], **prior, **full,
                                max_iterations=int(iterations),
                                min_depth=1e-6, max_residual=64.0,
                                chord_threshold=float(chord_threshold))
        except ValueError as exc:
            return BAReport(False, "error", message=str(exc))
        if res.status == "degenerate" or not np.all(np.isfinite(res.poses_cw)) or \
                not np.all(np.isfinite(res.inverse_depth)) or not np.isfinite(res.final_cost):
            return BAReport(False, res.status, len(prob["e_pt"]), len(pts), res.iterations,
                            res.initial_cost, res.final_cost, message="BA diverged")
        for i, f in enumerate(frames[na:], start=na):
            self.set_pose(f, from_pose7(res.poses_cw[i]))
        self.inv_depth[pts] = res.inverse_depth
        self._world_dirty = True
        if min_parallax_deg is not None:
            self._update_maturity(prob, pts, min_parallax_deg)
        # Prune: edges with large residuals (in the information's metric: a track that slid
        # along an edge is not an outlier), points behind their host or never seen again.
        rx, ry = res.residuals[:, 0], res.residuals[:, 1]
        r = np.sqrt(np.maximum(info[:, 0] * rx * rx + info[:, 1] * ry * ry
                               + 2.0 * info[:, 2] * rx * ry, 0.0))
        bad_edge = ~(r <= outlier_px) | ~res.active.astype(bool)
        removed_edges = int(bad_edge.sum())
        if removed_edges:
            for f in np.unique(prob["e_kf"][bad_edge]).tolist():
                sel = bad_edge & (prob["e_kf"] == f)
                kf = self._keyframe_or_anchor(f)
                kf.slots[prob["e_obs"][sel]] = -1
            np.add.at(self.bad, prob["e_slot"][bad_edge], 1)
        edges_left = np.bincount(prob["e_pt"][~bad_edge], minlength=len(pts))
        bad_pt = ~(res.inverse_depth > 1e-6) | (edges_left == 0) | (self.bad[pts] >= 3)
        removed_points = int(bad_pt.sum())
        if removed_points:
            bp = pts[bad_pt]
            # Back to a candidate anchored at its host observation: it may be
            # triangulated again later, unless it was an outlier too often.
            worst = bp[self.bad[bp] >= 3]
            soft = bp[self.bad[bp] < 3]
            self.first[soft] = self.host[soft]
            self.first_uv[soft] = self.host_uv[soft]
            self.host[soft] = -1
            self.inv_depth[soft] = np.nan
            self.depth_prior[bp] = np.nan
            self.mature[bp] = False
            self.alive[worst] = False
            self.host[worst] = -1
            self.inv_depth[worst] = np.nan
        self._world_dirty = True
        return BAReport(True, res.status, len(prob["e_pt"]), len(pts), res.iterations,
                        res.initial_cost, res.final_cost, removed_edges, removed_points)

    def _update_maturity(self, prob, pts: np.ndarray, min_parallax_deg: float) -> None:
        """An immature point becomes mature once one of its observations constrains its
        depth (the sensitivity criterion of :meth:`triangulate`)."""
        imm = ~self.mature[pts]
        if not imm.any():
            return
        e = prob["e_pt"]
        sel = imm[e]
        if not sel.any():
            return
        ps = pts[e[sel]]
        _, _, sens, _ = self._inverse_depth_fit(self.host[ps], prob["e_kf"][sel],
                                                self.host_uv[ps], prob["e_uv"][sel])
        rho_med = self._median_inverse_depth()
        if not np.isfinite(rho_med):
            return
        best = np.zeros(len(pts))
        np.maximum.at(best, e[sel], np.nan_to_num(sens, nan=0.0))
        self.mature[pts[imm & (best * rho_med >= np.tan(np.radians(min_parallax_deg)))]] = True

    # --- gauge ------------------------------------------------------------------------------
    def rescale(self, scale: float, about: Optional[np.ndarray] = None) -> None:
        """Scales the map (window poses and points) by ``scale`` about the camera centre
        of ``about`` (a T_cw; default the oldest window keyframe). The anchors are dropped:
        their poses keep the old scale."""
        self.anchors.clear()
        frames = self.window_frames
        if not frames:
            return
        T0 = self.keyframes[frames[0]].T_cw if about is None else about
        c0 = invert(T0)[:3, 3]
        for f in frames:
            T = self.keyframes[f].T_cw.copy()
            c = invert(T)[:3, 3]
            c_new = c0 + scale * (c - c0)
            T[:3, 3] = -T[:3, :3] @ c_new
            self.set_pose(f, T)
        n = self._n
        self.inv_depth[:n] = self.inv_depth[:n] / scale
        self.depth_prior[:n] = self.depth_prior[:n] / scale
        self._world_dirty = True

    # --- re-initialisation, export ----------------------------------------------------------
    def _notify_evict(self, kf: Keyframe) -> None:
        """Calls ``on_evict(keyframe, X)`` with the world points ``X`` (N, 3) of the
        keyframe's observations (NaN where an observation has no point)."""
        X = np.full((len(kf.slots), 3), np.nan)
        ok = kf.slots >= 0
        if ok.any():
            X[ok] = self.world_points(kf.slots[ok])
        self.on_evict(kf, X)

    def notify_window(self) -> None:
        """Calls ``on_evict`` for every window keyframe (oldest first) without evicting it:
        hands the live window to the loop closer at the end of a run."""
        if self.on_evict is not None:
            for f in self.window_frames:
                self._notify_evict(self.keyframes[f])

    def scale_depths(self, scale: float) -> None:
        """Multiplies every point's depth by ``scale`` (inverse depths divided): the depth
        part of a Sim(3) correction of the window."""
        n = self._n
        self.inv_depth[:n] = self.inv_depth[:n] / float(scale)
        self.depth_prior[:n] = self.depth_prior[:n] / float(scale)
        self._world_dirty = True

    def reset(self) -> None:
        """Drops the window for a re-initialisation (history and exported points kept)."""
        self.notify_window()
        n = self._n
        live = np.arange(n)[self.has_point]
        if len(live):
            X = self._compute_world(live)
            ok = np.all(np.isfinite(X), axis=1)
            self._retired_xyz.append(X[ok])
            self._retired_rgb.append(self.colour[live[ok]].copy())
        for f in list(self.keyframes):
            self.history[f].in_window = False
        self.keyframes.clear()
        self.anchors.clear()
        self.window.reset()
        self._n = 0
        self._free.clear()
        self._slot_of.clear()
        self.alive[:] = False
        self.host[:] = -1
        self.first[:] = -1
        self.inv_depth[:] = np.nan
        self.depth_prior[:] = np.nan
        self.bad[:] = 0
        self._index_dirty = True
        self._world_dirty = True
        self.segment += 1

    def point_cloud(self) -> Tuple[np.ndarray, np.ndarray]:
        """World points (M, 3) and colours (M, 3) uint8: retired and live points."""
        n = self._n
        live = np.arange(n)[self.has_point]
        X = self.world_points()[live] if len(live) else np.zeros((0, 3))
        ok = np.all(np.isfinite(X), axis=1)
        xyz = self._retired_xyz + [X[ok]]
        rgb = self._retired_rgb + [self.colour[live[ok]]]
        return (np.concatenate(xyz) if xyz else np.zeros((0, 3)),
                np.concatenate(rgb) if rgb else np.zeros((0, 3), np.uint8))


def write_ply(path, points: np.ndarray, colours: Optional[np.ndarray] = None) -> None:
    """Binary little-endian PLY with ``x y z`` (float32) and ``red green blue`` (uint8)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    if colours is None:
        colours = np.full((n, 3), 255, np.uint8)
    colours = np.asarray(colours, dtype=np.uint8).reshape(-1, 3)
    if len(colours) != n:
        raise ValueError(f"{n} points but {len(colours)} colours")
    header = ("ply\nformat binary_little_endian 1.0\ncomment mambavo sparse map\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"),
                             ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def read_ply(path) -> Tuple[np.ndarray, np.ndarray]:
    """Reads what :func:`write_ply` writes: ``(points (N, 3), colours (N, 3))``."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY files written by mambavo "
                         "are read")
    n = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    rec = np.frombuffer(data[end + len(b"end_header\n"):], count=n,
                        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"),
                               ("g", "u1"), ("b", "u1")])
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    col = np.stack([rec["r"], rec["g"], rec["b"]], 1)
    return pts, col
