"""Monocular visual odometry: ``Odometry().track(frame)`` end to end (paper §3-4).

Per frame (DESIGN §3): validate the input (and undistort); the front end matches the
frame against the newest keyframe (or tracks it frame to frame, KLT); PnP-RANSAC on the
map points gives the pose (a depth input, when given, makes points at once); while there
is no map, the two-view solver bootstraps one as soon as it reports enough parallax;
keyframes create points (triangulation or depth), run the window BA (Rust) and slide the
window (W = 10). A frame that is not a keyframe keeps only its pose relative to its
reference keyframe (and, with ``keyframe.place_between``, relative to the next keyframe's
tracking-time pose, the two blended by time), so :meth:`Odometry.finish` returns every
frame's pose after the keyframes were refined, as DPVO does.

Tracking loss (too few PnP inliers, repeated BA failures) is detected: after
``tracking.max_lost_frames`` frames without a pose the map is re-initialised and the
trajectory continues from the last pose (the new map's scale is matched to the recent
motion). No output is ever NaN; frames that could not be placed are reported.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .config import Config
from .data.camera import Camera
from .eval.trajectory import Trajectory
from .final_ba import TrackHistory, refine_poses
from .frontends import Observations, make_matcher
from .frontends.base import MotionHint
from .graph import PointFrameGraph, write_ply
from .multiview import multi_view_motion
from .vo_geometry import (TwoViewOutcome, apply_homography, from_pose7, interpolate_pose,
                          invert, orthonormalise, robust_rotation_only_fit,
                          rotation_angle_deg, rotation_flows, rotation_homography,
                          rotation_only_fit, sampson_distance, solve_pnp, solve_two_view,
                          solver_backend, to_pose7, triangulate_linear)
from .vo_geometry import project as project_points

__all__ = ["Odometry", "TrackResult", "OdometryResult", "FrameReport", "STATUSES"]

INITIALISING, TRACKING, LOST, RECOVERED = "initialising", "tracking", "lost", "recovered"
#: The tracking status of a frame.
STATUSES = (INITIALISING, TRACKING, LOST, RECOVERED)


@dataclass(frozen=True)
class TrackResult:
    """What :meth:`Odometry.track` returns for one frame.

    ``pose`` is ``T_wc`` as ``[tx ty tz qx qy qz qw]`` — always finite. When ``placed`` is
    False (status ``initialising`` or ``lost``) it is only a prediction (the last pose,
    or the constant-velocity extrapolation); frames of the bootstrap are placed later and
    :meth:`Odometry.finish` has their final poses.
    """

    index: int
    timestamp: float
    pose: np.ndarray
    is_keyframe: bool
    status: str
    num_inliers: int
    placed: bool
    message: str = ""


@dataclass(frozen=True)
class FrameReport:
    """A frame that was not placed (or was rejected), and why."""

    index: int
    timestamp: float
    reason: str


@dataclass
class OdometryResult:
    """The result of :meth:`Odometry.finish`.

    ``trajectory`` holds every accepted frame in input order (``T_wc``); a frame that
    could not be placed gets a pose interpolated between its placed neighbours and is
    listed in ``not_placed`` (``placed[i]`` False). ``rejected`` lists inputs refused by
    validation (bad timestamps), which have no place in a trajectory. ``stats``: counters
    (keyframes, BA runs and failures, re-initialisations, ...), the solver backend and, per
    monocular bootstrap, ``bootstraps`` entries ``{reference, frame, parallax_deg,
    pose_21}`` (the two-view motion the map started from, ``[t q]`` with ``|t| = 1``).
    """

    trajectory: Trajectory
    placed: np.ndarray
    statuses: List[str]
    keyframe_indices: np.ndarray
    keyframes: Optional[Trajectory]
    points: np.ndarray
    colors: np.ndarray
    not_placed: List[FrameReport]
    rejected: List[FrameReport]
    stats: Dict[str, Any]

    @property
    def num_frames(self) -> int:
        return len(self.placed)

    def placed_trajectory(self) -> Trajectory:
        """Only the frames that were placed."""
        m = self.trajectory.matrices[self.placed]
        ts = self.trajectory.timestamps[self.placed]
        return Trajectory(m, ts, name=self.trajectory.name)

    def save_ply(self, path) -> None:
        write_ply(path, self.points, self.colors)

    def write_trajectory(self, path, format: str = "tum") -> None:
        from .eval.io import write_trajectory

        write_trajectory(path, self.trajectory, format)


@dataclass
class _Frame:
    index: int
    timestamp: float
    kind: str = "unplaced"             # keyframe | relative | pending | unplaced
    ref: int = -1                      # reference keyframe (relative frames)
    T_rel: Optional[np.ndarray] = None # T_cw(frame) = T_rel @ T_cw(ref)
    next_ref: int = -1                 # the next keyframe (keyframe.place_between)
    T_rel_next: Optional[np.ndarray] = None  # T_cw(frame) ~ T_rel_next @ T_cw(next_ref)
    status: str = INITIALISING
    reason: str = ""
    obs: Optional[Observations] = None # kept while pending (placed after the bootstrap)
    T_guess: Optional[np.ndarray] = None


def _as_camera(camera, shape) -> Camera:
    if isinstance(camera, Camera):
        return camera
    if camera is None:
        raise ValueError("Odometry needs a camera: camera=Camera(...) or camera=[fx, fy, cx, "
                         "cy] (e.g. load_sequence(path).camera)")
    arr = np.asarray(camera, dtype=np.float64)
    if arr.shape == (3, 3):
        return Camera.from_K(arr, shape[1], shape[0])
    if arr.shape == (4,):
        return Camera(tuple(arr), shape[1], shape[0])
    raise ValueError(f"camera must be a Camera, [fx, fy, cx, cy] or a 3x3 K, got shape "
                     f"{arr.shape}")


class Odometry:
    """Monocular (optionally RGB-D) visual odometry.

    Args:
        config: a :class:`mambavo.config.Config`; default ``Config.from_preset(preset)``.
        preset: the preset name when ``config`` is None (``default``, ``fast``,
            ``accurate``).
        camera: a :class:`mambavo.data.Camera`, or intrinsics ``[fx, fy, cx, cy]`` / a 3x3
            K (the image size is then taken from the first frame). Distorted cameras are
            undistorted to their pinhole model.
        **overrides: config overrides (see :meth:`Config.from_preset`), e.g.
            ``frontend="orb"``, ``ba__iterations=4``.
    """

    def __init__(self, config: Optional[Config] = None, *, preset: str = "default",
                 camera: Union[Camera, Sequence[float], np.ndarray, None] = None,
                 **overrides: Any):
        if config is None:
            config = Config.from_preset(preset, **overrides)
        elif overrides:
            config = config.replace(**overrides)
        if not isinstance(config, Config):
            raise TypeError(f"config must be a mambavo.config.Config, got "
                            f"{type(config).__name__}")
        self.config = config
        self.matcher = make_matcher(config.frontend)
        # refine="gmm": the GMM refinement of each frame's observations (paper §3.2).
        self._refiner = None
        if config.refine == "gmm":
            from .refine import GMMRefiner

            self._refiner = GMMRefiner(config.frontend.weights or None,
                                       device=config.frontend.device)
        # Loop closure (MambaVO++): grey images of recent frames and of window keyframes
        # (the closer extracts ORB from a keyframe when it leaves the window).
        self._closer = None
        self._recent_gray: Dict[int, np.ndarray] = {}
        self._kf_gray: Dict[int, np.ndarray] = {}
        self._loop_sent: set = set()
        self.graph: Optional[PointFrameGraph] = None
        self._camera_arg = camera
        self.camera: Optional[Camera] = None
        if camera is not None and not (isinstance(camera, (list, tuple, np.ndarray))):
            self._set_camera(_as_camera(camera, None))
        elif isinstance(camera, (list, tuple, np.ndarray)):
            # Validate the numbers now; the size comes with the first frame.
            arr = np.asarray(camera, dtype=np.float64)
            if arr.shape == (4,):
                Camera(tuple(arr), 1, 1)
            elif arr.shape == (3, 3):
                Camera.from_K(arr, 1, 1)
            else:
                raise ValueError(f"camera must be a Camera, [fx, fy, cx, cy] or a 3x3 K, got "
                                 f"shape {arr.shape}")
        self._frames: List[_Frame] = []
        self._rejected: List[FrameReport] = []
        self._last_ts: Optional[float] = None
        self._channels: Optional[int] = None
        self._warned_channels = False
        self._state = INITIALISING
        self._init_ref: Optional[Dict[str, Any]] = None
        # While initialising: the last frame's tracks, and the last pair's image motion as
        # a rotation-only homography when it is large (the front end's constant-velocity
        # start before there is a pose to predict from; init.hint_flow_px).
        self._init_last: Optional[Observations] = None
        self._init_H: Optional[np.ndarray] = None
        self._init_flow = 0.0   # median image motion of the last pair while initialising
        # Frames that waited before the bootstrap's reference, with the keyframe they will
        # be placed relative to: placed once the window has refined the map around them.
        self._waiting_before: Optional[Tuple[List[_Frame], int]] = None
        self._lost_count = 0
        self._ba_failures = 0
        self._recovering = False
        # The reference frame of the current map's two-view bootstrap (None: no map yet,
        # or one started from depth).
        self._bootstrap_reference: Optional[int] = None
        self._anchor: Optional[np.ndarray] = None     # T_cw the next map starts from
        self._anchor_speed: Optional[float] = None    # per-frame motion before the loss
        self._last_placed: List[Tuple[int, np.ndarray]] = []  # (index, T_cw), newest last
        # Non-keyframes tracked since the last keyframe, with their tracking-time T_cw
        # (linked to the next keyframe by keyframe.place_between).
        self._since_keyframe: List[Tuple[_Frame, np.ndarray]] = []
        self._matcher_T: Optional[np.ndarray] = None  # T_cw of the matcher's last frame
        # Every recent frame's accepted observations, for the final BA (final_ba.frames).
        self._history: Optional[TrackHistory] = None
        if config.final_ba.frames > 0:
            self._history = TrackHistory(config.final_ba.frames)
        self._stats: Dict[str, Any] = dict(reinitialisations=0, ba_runs=0, ba_failures=0,
                                           keyframes=0, backend=solver_backend())

    # --- set-up -----------------------------------------------------------------------------
    def _set_camera(self, camera: Camera) -> None:
        self.camera = camera
        self._undistort = None
        if camera.is_distorted:
            pin = camera.pinhole()
            self._undistort = camera.undistorter(pin)
            self.K = np.array(pin.intrinsics, dtype=np.float64)
        else:
            self.K = np.array(camera.intrinsics, dtype=np.float64)
        if hasattr(self.matcher, "set_intrinsics"):
            self.matcher.set_intrinsics(self.K)
        kc = self.config.keyframe
        self.graph = PointFrameGraph(self.K, window=kc.window, parallax_px=kc.parallax_px,
                                     max_skipped=kc.max_skipped,
                                     min_tracked_ratio=kc.min_tracked_ratio,
                                     anchor_keyframes=self.config.ba.anchor_keyframes)
        if self.config.loop_closure:
            from .loop import CovisibilityIndex, LoopCloser

            self._closer = LoopCloser(self.K)
            self._covisibility = CovisibilityIndex()
            self.graph.on_evict = self._keyframe_to_loop_closer

    # --- input validation -------------------------------------------------------------------
    def _check_timestamp(self, timestamp) -> float:
        if timestamp is None:
            return 0.0 if self._last_ts is None else self._last_ts + 1.0
        if isinstance(timestamp, (bool, np.bool_)) or not isinstance(
                timestamp, (int, float, np.integer, np.floating)):
            raise TypeError(f"timestamp must be a number (seconds), got "
                            f"{type(timestamp).__name__}")
        ts = float(timestamp)
        if not math.isfinite(ts):
            raise ValueError(f"timestamp must be finite, got {ts!r}")
        if self._last_ts is not None and ts <= self._last_ts:
            what = "duplicate" if ts == self._last_ts else "decreasing"
            raise ValueError(f"{what} timestamp {ts!r}: frame {len(self._frames)} must come "
                             f"after the previous frame's {self._last_ts!r}")
        return ts

    def _check_image(self, image) -> Tuple[np.ndarray, np.ndarray]:
        """Returns (gray uint8 H x W, colour uint8 H x W x 3 RGB)."""
        import cv2

        if not isinstance(image, np.ndarray):
            raise TypeError(f"image must be a numpy array (H x W or H x W x 3), got "
                            f"{type(image).__name__}")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[..., 0]
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
            raise ValueError(f"image must be H x W (grey) or H x W x 3 (colour), got shape "
                             f"{image.shape}")
        if image.size == 0:
            raise ValueError("image is empty")
        if image.dtype == np.uint8:
            img = image
        elif image.dtype == np.uint16:
            img = (image >> 8).astype(np.uint8)
        elif np.issubdtype(image.dtype, np.floating):
            if not np.all(np.isfinite(image)):
                raise ValueError("image contains NaN or inf")
            scale = 255.0 if float(image.max(initial=0.0)) <= 1.0 else 1.0
            img = np.clip(image * scale, 0, 255).astype(np.uint8)
        else:
            raise TypeError(f"image must be uint8 (or uint16, or float in [0, 1]), got "
                            f"{image.dtype}")
        if img.ndim == 3 and img.shape[2] == 4:
            img = np.ascontiguousarray(img[..., :3])
        h, w = img.shape[:2]
        if self.camera is None:
            self._set_camera(_as_camera(self._camera_arg, (h, w)))
        cam = self.camera
        if (w, h) != (cam.width, cam.height):
            raise ValueError(f"frame {len(self._frames)} is {w}x{h} but the camera is "
                             f"{cam.width}x{cam.height}; every frame must have the "
                             "calibrated size")
        channels = 1 if img.ndim == 2 else 3
        if self._channels is None:
            self._channels = channels
        elif channels != self._channels and not self._warned_channels:
            self._warned_channels = True
            warnings.warn(f"frame {len(self._frames)} is {'grey' if channels == 1 else 'colour'}"
                          f" but the sequence started {'grey' if self._channels == 1 else 'colour'};"
                          " tracking continues on the grey image", UserWarning, stacklevel=3)
        if channels == 1:
            gray = np.ascontiguousarray(img)
            colour = None
        else:
            colour = np.ascontiguousarray(img)
            gray = cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY)
        if self._undistort is not None:
            gray = self._undistort(gray)
            colour = None if colour is None else self._undistort(colour)
        return gray, colour

    def _check_depth(self, depth, shape) -> Optional[np.ndarray]:
        if depth is None:
            return None
        if not isinstance(depth, np.ndarray):
            raise TypeError(f"depth must be a numpy array (H x W, metres), got "
                            f"{type(depth).__name__}")
        if depth.shape != tuple(shape):
            raise ValueError(f"depth must have the image's shape {tuple(shape)}, got "
                             f"{depth.shape}")
        d = depth.astype(np.float32, copy=False)
        if self._undistort is not None:
            d = self._undistort(d, nearest=True)
        mc = self.config.mapping
        valid = np.isfinite(d) & (d >= mc.min_depth) & (d <= mc.max_depth)
        if not valid.any():
            return None   # all NaN / zero: this frame has no usable depth
        return np.where(valid, d, np.nan).astype(np.float32)

    # --- public API ---------------------------------------------------------------------
    def track(self, image: np.ndarray, timestamp: Optional[float] = None,
              depth: Optional[np.ndarray] = None) -> TrackResult:
        """Processes one frame; see :class:`TrackResult`.

        Raises ``ValueError`` / ``TypeError`` for unusable input: a timestamp that does not
        increase (the frame is then ignored, listed in ``finish().rejected``), or an image
        of another size than the camera's or a malformed image or depth (the frame is then
        recorded as not placed). The tracker's state is unchanged by a refused frame.
        """
        try:
            ts = self._check_timestamp(timestamp)
        except (ValueError, TypeError) as exc:
            bad = timestamp if isinstance(timestamp, (int, float, np.integer, np.floating)) \
                else float("nan")
            self._rejected.append(FrameReport(-1, float(bad), f"rejected: {exc}"))
            raise
        index = len(self._frames)
        try:
            gray, colour = self._check_image(image)
            dmap = self._check_depth(depth, gray.shape)
        except (ValueError, TypeError) as exc:
            self._last_ts = ts
            rec = _Frame(index, ts, status=LOST if self._state != INITIALISING else
                         INITIALISING, reason=f"invalid input: {exc}")
            self._frames.append(rec)
            raise
        self._last_ts = ts
        rec = _Frame(index, ts)
        self._frames.append(rec)
        if float(gray.std()) < self.config.tracking.min_image_std:
            return self._unplaced(rec, "featureless image (all black, all white or uniform)",
                                  count=False)
        if self._closer is not None or self._refiner is not None:
            self._keep_gray(index, gray)
        if self._state == INITIALISING:
            result = self._initialise(rec, gray, colour, dmap)
        else:
            result = self._track(rec, gray, colour, dmap)
        if self._closer is not None or self._refiner is not None:
            self._keep_keyframe_grays()
        return result

    # --- loop closure -----------------------------------------------------------------------
    def _keep_gray(self, index: int, gray: np.ndarray) -> None:
        """Takes a published loop correction (if any) and keeps this frame's grey image
        while it may still become a keyframe (the bootstrap makes earlier frames ones)."""
        if self._closer is not None:
            corr = self._closer.poll()
            if corr is not None:
                self._apply_loop_correction(corr)
        self._recent_gray[index] = gray
        keep = self.config.init.max_frames + 2
        for old in [i for i in self._recent_gray if i <= index - keep]:
            del self._recent_gray[old]

    def _keep_keyframe_grays(self) -> None:
        """Grey images of the window keyframes (the GMM refiner's reference images, the
        loop closer's input when they leave the window)."""
        window = set(self.graph.window_frames) if self.graph is not None else set()
        for f in window:
            if f not in self._kf_gray and f in self._recent_gray:
                self._kf_gray[f] = self._recent_gray[f]
        if self._closer is None:      # nobody else takes them when they leave
            for f in [f for f in self._kf_gray if f not in window]:
                del self._kf_gray[f]

    def _refine_observations(self, obs: Observations, gray: np.ndarray) -> Observations:
        """refine="gmm": p_t + Δp_t and w_t (GMM, eq. 5-9) for the observations of the
        reference keyframe's tracks; the others are kept as they are."""
        ref = self.graph.reference
        gray_ref = self._kf_gray.get(ref.frame) if ref is not None else None
        if gray_ref is None or not len(obs):
            return obs
        jr = ref.lookup(obs.ids)
        sel = np.nonzero(jr >= 0)[0]
        if not len(sel):
            return obs
        uv_t, w = self._refiner.refine(gray_ref, gray, ref.uv[jr[sel]], obs.uv[sel],
                                       obs.ids[sel])
        uv = obs.uv.copy()
        weights = obs.weights.copy()
        uv[sel] = uv_t
        # Weight 0 = the GMM rejects the match; keep it positive (the BA's information).
        weights[sel] = weights[sel] * np.clip(w, 1e-3, 1.0)
        return Observations(obs.ids, uv, weights, obs.information, obs.appearance,
                            obs.structure)

    def _keyframe_to_loop_closer(self, kf, X: np.ndarray) -> None:
        """``graph.on_evict``: a keyframe left the window (its pose is final): queue it."""
        gray = self._kf_gray.pop(kf.frame, None)
        if gray is None or kf.frame in self._loop_sent:
            return
        self._loop_sent.add(kf.frame)
        ok = np.all(np.isfinite(X), axis=1)
        # Covisible = earlier keyframes sharing map points (ORB-SLAM's reference for the
        # place-recognition score); track ids are the map points' identities.
        ids = kf.ids[ok]
        covisible = self._covisibility.covisible(ids)
        self._covisibility.add(kf.frame, ids)
        self._closer.add_keyframe(kf.frame, kf.timestamp, gray, invert(kf.T_cw),
                                  points2d=kf.uv[ok], points3d=X[ok], covisible=covisible)

    def _apply_loop_correction(self, corr) -> None:
        """Maps the history, the window (its poses and inverse depths) and the relative
        frames into the corrected frame: keyframe i by its Sim(3) C_i, everything newer
        than the closer's graph (the window) by the tail correction."""
        g = self.graph
        sigma: Dict[int, float] = {}
        window = set(g.window_frames)
        for f, hrec in g.history.items():
            T_cw, sigma[f] = self._correct_T_cw(corr, hrec.T_cw, None if f in window else f)
            if f in window:
                g.set_pose(f, T_cw)
            else:
                hrec.T_cw = orthonormalise(T_cw)
        if window:
            g.scale_depths(float(corr.tail[7]))
        for f in self._frames:
            if f.kind == "relative" and f.T_rel is not None and f.ref in sigma:
                f.T_rel = f.T_rel.copy()
                f.T_rel[:3, 3] *= sigma[f.ref]
            if f.T_rel_next is not None and f.next_ref in sigma:
                f.T_rel_next = f.T_rel_next.copy()
                f.T_rel_next[:3, 3] *= sigma[f.next_ref]
        self._since_keyframe = [(f, self._correct_T_cw(corr, T)[0])
                                for f, T in self._since_keyframe]
        self._last_placed = [(i, self._correct_T_cw(corr, T)[0]) for i, T in self._last_placed]
        if self._matcher_T is not None:
            self._matcher_T = self._correct_T_cw(corr, self._matcher_T)[0]
        if self._anchor is not None:
            self._anchor = self._correct_T_cw(corr, self._anchor)[0]
        self._count("loop_corrections")
        self._stats["loops"] = len(corr.loops)

    @staticmethod
    def _correct_T_cw(corr, T_cw: np.ndarray, index: Optional[int] = None
                      ) -> Tuple[np.ndarray, float]:
        """(corrected T_cw, scale σ) under keyframe ``index``'s correction (None: the
        tail, for anything newer than the closer's graph)."""
        pose7, sigma = corr.apply_to_pose(invert(T_cw), index)
        return invert(from_pose7(pose7)), sigma

    @property
    def loop_closer(self):
        """The :class:`mambavo.loop.LoopCloser` (``loop_closure=True``), else None: its
        ``loops``, ``stats``, ``save_map(dir)`` and ``relocalise(image)``."""
        return self._closer

    def close(self) -> None:
        """Stops the loop closer's thread (if any); :meth:`finish` still works after."""
        if self._closer is not None:
            self._closer.close()

    def skip_frame(self, timestamp: Optional[float] = None, reason: str = "skipped") -> None:
        """Records a frame that could not even be read (e.g. a corrupt file): it is in the
        trajectory of :meth:`finish` as not placed, with ``reason``."""
        ts = self._check_timestamp(timestamp)
        self._last_ts = ts
        rec = _Frame(len(self._frames), ts, status=LOST if self._state != INITIALISING else
                     INITIALISING, reason=reason)
        self._frames.append(rec)

    @property
    def status(self) -> str:
        return self._state

    @property
    def num_frames(self) -> int:
        return len(self._frames)

    def keyframe_poses(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(frame indices, T_wc poses (K, 7))`` of every keyframe so far."""
        if self.graph is None or not self.graph.history:
            return np.zeros(0, np.int64), np.zeros((0, 7))
        frames = sorted(self.graph.history)
        poses = np.array([to_pose7(invert(self.graph.history[f].T_cw)) for f in frames])
        return np.asarray(frames, np.int64), poses

    def point_cloud(self) -> Tuple[np.ndarray, np.ndarray]:
        """Sparse map: world points (M, 3) and colours (M, 3) uint8."""
        if self.graph is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return self.graph.point_cloud()

    def save_ply(self, path) -> None:
        xyz, rgb = self.point_cloud()
        write_ply(path, xyz, rgb)

    def finish(self) -> OdometryResult:
        """The trajectory of every frame, keyframes, the point cloud and the reports.

        Can be called at any time (it does not stop the tracker). With loop closure, the
        window's keyframes are handed to the loop closer too, its queue is drained and the
        last correction is applied first. With ``final_ba.frames`` > 0 (preset
        ``anchored_ba``) and no loop closure, the poses of the recent frames are those of
        one bundle adjustment over all their tracks (``mambavo.final_ba``; the tracker's
        own state is not changed, ``stats["final_ba"]`` says what it did)."""
        if self._closer is not None and self.graph is not None:
            self.graph.notify_window()
            self._closer.flush()
            corr = self._closer.poll()
            if corr is not None:
                self._apply_loop_correction(corr)
        self._place_waiting_before()
        n = len(self._frames)
        T_cw = np.zeros((n, 4, 4))
        placed = np.zeros(n, bool)
        hist = self.graph.history if self.graph is not None else {}
        for i, f in enumerate(self._frames):
            if f.kind == "keyframe" and f.index in hist:
                T_cw[i] = hist[f.index].T_cw
                placed[i] = True
            elif f.kind == "relative" and f.ref in hist:
                T_cw[i] = self._relative_pose(f, hist)
                placed[i] = True
        placed &= np.all(np.isfinite(T_cw.reshape(n, -1)), axis=1)
        refined = self._final_ba(T_cw, placed)
        # With final_ba.global_start the final BA also places frames the tracker
        # could not (those that waited for a bootstrap); stats say how many.
        if refined:
            newly = [i for i in sorted(refined) if not placed[i]]
            self._stats["final_ba"]["placed_frames"] = len(newly)
            placed[newly] = True
        T_wc = np.zeros_like(T_cw)
        if placed.any():
            T_wc[placed] = invert(T_cw[placed])
        # Frames not placed: interpolate between placed neighbours (by time).
        idx = np.nonzero(placed)[0]
        ts = np.array([f.timestamp for f in self._frames])
        for i in np.nonzero(~placed)[0]:
            if len(idx) == 0:
                T_wc[i] = np.eye(4)
                continue
            k = np.searchsorted(idx, i)
            if k == 0:
                T_wc[i] = T_wc[idx[0]]
            elif k == len(idx):
                T_wc[i] = T_wc[idx[-1]]
            else:
                a, b = idx[k - 1], idx[k]
                s = (ts[i] - ts[a]) / max(ts[b] - ts[a], 1e-12)
                T_wc[i] = interpolate_pose(T_wc[a], T_wc[b], float(s))
        for i in range(n):
            T_wc[i] = orthonormalise(T_wc[i])
        not_placed = [FrameReport(f.index, f.timestamp, f.reason or f.status)
                      for f, p in zip(self._frames, placed) if not p]
        kf_idx, kf_poses = self.keyframe_poses()
        if refined:
            kf_poses = np.array([to_pose7(T_wc[k]) if k in refined else p
                                 for k, p in zip(kf_idx.tolist(), kf_poses)]).reshape(-1, 7)
        kf_ts = np.array([hist[f].timestamp for f in kf_idx]) if len(kf_idx) else None
        xyz, rgb = self.point_cloud()
        traj = Trajectory(T_wc if n else np.eye(4)[None], ts if n else np.zeros(1),
                          name="mambavo")
        stats = {k: (list(v) if isinstance(v, list) else v) for k, v in self._stats.items()}
        stats.update(frames=n, placed=int(placed.sum()), points=len(xyz),
                     keyframes=len(kf_idx))
        return OdometryResult(
            trajectory=traj, placed=placed, statuses=[f.status for f in self._frames],
            keyframe_indices=kf_idx,
            keyframes=Trajectory.from_poses(kf_poses, kf_ts, "keyframes") if len(kf_idx)
            else None,
            points=xyz, colors=rgb, not_placed=not_placed, rejected=list(self._rejected),
            stats=stats)

    # --- helpers --------------------------------------------------------------------------
    def _remember(self, index: int, obs: Observations) -> None:
        """Keeps frame ``index``'s accepted observations for the final BA."""
        if self._history is not None and len(obs):
            self._history.add(index, obs)

    def _final_ba(self, T_cw: np.ndarray, placed: np.ndarray) -> set:
        """Refines ``T_cw`` (one row per frame index) in place by the final BA over the
        history (``final_ba``); not with loop closure, whose corrections join frames that
        no track links. Returns the indices of the refined frames."""
        if self._history is None or self._closer is not None or len(self._history) < 3:
            return set()
        poses = {int(i): T_cw[i] for i in np.nonzero(placed)[0]}
        cfg = self.config.final_ba
        if cfg.global_start and not self._history_reaches_the_bootstrap():
            # The global starts guard against a wrong or late bootstrap; a history that
            # began after it (a long run) does not need their cost (tens of seconds for
            # 300 frames).
            cfg = replace(cfg, global_start=False)
        res = refine_poses(self._history, poses, self.K, cfg)
        for index, T in res.T_cw.items():
            T_cw[index] = T
        self._stats["final_ba"] = res.summary()
        return set(res.T_cw)

    def _history_reaches_the_bootstrap(self) -> bool:
        """Whether the final BA's history holds the frames of the current map's two-view
        bootstrap, or there is no map (nothing placed: the history alone can place it)."""
        if self.graph is None or not self.graph.keyframes:
            return True
        if self._bootstrap_reference is None:                  # a map started from depth
            return False
        first = next(iter(self._history.frames()), None)
        return first is not None and first[0] <= self._bootstrap_reference

    @staticmethod
    def _relative_pose(rec: _Frame, hist) -> np.ndarray:
        """T_cw of a relative frame: from its reference keyframe, and when it has one in
        the history, blended by time with the estimate from the next keyframe (slerp of
        the two camera-to-world poses; ``keyframe.place_between``)."""
        T_a = rec.T_rel @ hist[rec.ref].T_cw
        if rec.T_rel_next is None or rec.next_ref not in hist:
            return T_a
        T_b = rec.T_rel_next @ hist[rec.next_ref].T_cw
        t_a, t_b = hist[rec.ref].timestamp, hist[rec.next_ref].timestamp
        s = float(np.clip((rec.timestamp - t_a) / max(t_b - t_a, 1e-12), 0.0, 1.0))
        return invert(interpolate_pose(invert(T_a), invert(T_b), s))

    def _link_to_next_keyframe(self, kf_index: Optional[int],
                               T_cw_kf: Optional[np.ndarray] = None) -> None:
        """Gives the non-keyframes tracked since the last keyframe their pose relative to
        the new keyframe ``kf_index``, from both tracking-time poses (``T_cw_kf``: the new
        keyframe's before the window BA moves it; ``kf_index`` None: no link, the frames
        keep their one reference)."""
        if self.config.keyframe.place_between and kf_index is not None:
            T_kc = invert(T_cw_kf)
            for p, T_track in self._since_keyframe:
                p.next_ref, p.T_rel_next = kf_index, T_track @ T_kc
        self._since_keyframe = []

    def _predict(self, index: int) -> np.ndarray:
        """Constant-velocity T_cw prediction for frame ``index`` (identity: nothing yet)."""
        if not self._last_placed:
            return np.eye(4) if self._anchor is None else self._anchor
        if len(self._last_placed) < 2:
            return self._last_placed[-1][1]
        (ia, Ta), (ib, Tb) = self._last_placed[-2], self._last_placed[-1]
        gap = min(index - ib, 10)
        s = 1.0 + gap / max(ib - ia, 1)
        return invert(interpolate_pose(invert(Ta), invert(Tb), s))

    def _count(self, name: str) -> None:
        """One more of the event ``name`` in ``finish().stats``."""
        self._stats[name] = self._stats.get(name, 0) + 1

    def _result(self, rec: _Frame, T_cw: np.ndarray, is_kf: bool, status: str, inliers: int,
                placed: bool, message: str = "") -> TrackResult:
        pose = to_pose7(invert(T_cw))
        if not np.all(np.isfinite(pose)):
            pose = np.array([0, 0, 0, 0, 0, 0, 1.0])
        rec.status = status
        return TrackResult(rec.index, rec.timestamp, pose, bool(is_kf), status, int(inliers),
                           bool(placed), message)

    def _unplaced(self, rec: _Frame, reason: str, count: bool = True,
                  inliers: int = 0) -> TrackResult:
        rec.kind = "unplaced"
        rec.reason = reason
        status = INITIALISING if self._state == INITIALISING else LOST
        T = self._predict(rec.index)
        if status == LOST and count:
            self._lost_count += 1
            if self._lost_count >= self.config.tracking.max_lost_frames:
                self._reinitialise(rec.index)
        return self._result(rec, T, False, status, inliers, False, reason)

    def _mark_placed(self, rec: _Frame, T_cw: np.ndarray) -> None:
        self._last_placed.append((rec.index, T_cw.copy()))
        if len(self._last_placed) > 12:
            self._last_placed.pop(0)

    def _colours_at(self, colour: Optional[np.ndarray], gray: np.ndarray,
                    uv: np.ndarray) -> np.ndarray:
        h, w = gray.shape
        u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
        if colour is not None:
            return colour[v, u].astype(np.uint8)
        g = gray[v, u]
        return np.stack([g, g, g], 1).astype(np.uint8)

    @staticmethod
    def _depth_at(depth: Optional[np.ndarray], uv: np.ndarray) -> Optional[np.ndarray]:
        if depth is None:
            return None
        h, w = depth.shape
        u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
        return depth[v, u].astype(np.float64)

    def _hint(self, index: int) -> Optional[MotionHint]:
        """Predicted image motion for the front end (constant velocity)."""
        if self._matcher_T is None or len(self._last_placed) < 2:
            return None
        T_pred = self._predict(index)
        H = rotation_homography(T_pred[:3, :3] @ self._matcher_T[:3, :3].T, self.K)
        g = self.graph
        hp = np.nonzero(g.has_point)[0]
        if len(hp) == 0:
            return MotionHint(H)
        uv, z = project_points(T_pred, g.world_points()[hp], self.K)
        ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
        return MotionHint(H, g.track[hp[ok]], uv[ok])

    def _reinitialise(self, index: int) -> None:
        """Tracking is lost: start a new map from the last pose, keep the trajectory."""
        self._stats["reinitialisations"] += 1
        self._place_waiting_before()
        self._anchor = self._predict(index)
        speed = None
        if len(self._last_placed) >= 2:
            c = np.array([invert(T)[:3, 3] for _, T in self._last_placed])
            fr = np.array([i for i, _ in self._last_placed], dtype=np.float64)
            steps = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.maximum(np.diff(fr), 1)
            speed = float(np.median(steps)) if len(steps) else None
        self._anchor_speed = speed if speed and speed > 0 else None
        self.graph.reset()
        self.matcher.reset()
        if self._history is not None:
            # The new map's tracks never meet the old one's.
            self._history.clear()
        self._link_to_next_keyframe(None)
        if self._refiner is not None:
            self._refiner.reset()
        self._matcher_T = None
        self._init_ref = None
        self._bootstrap_reference = None
        self._state = INITIALISING
        self._recovering = True
        self._lost_count = 0
        self._ba_failures = 0

    # --- bootstrap ---------------------------------------------------------------------
    def _start_reference(self, rec: _Frame, gray, colour, dmap,
                         tracked: Optional[Observations] = None,
                         carry: Sequence[_Frame] = ()) -> TrackResult:
        """Makes ``rec`` the first keyframe candidate of a new map. ``tracked``: this
        frame's observations when the matcher keeps its tracks (a restarted bootstrap);
        ``carry``: earlier frames still waiting to be placed."""
        if tracked is None:
            self.matcher.reset()
            self._init_H = None
            tracked = self.matcher.track(gray)
        self.matcher.accept()
        obs = Observations.concat(tracked, self.matcher.make_keyframe())
        self._remember(rec.index, obs)
        self._init_last = obs
        if len(obs) < self.config.init.min_tracks:
            self.matcher.reset()
            for p in carry:
                p.kind, p.obs = "unplaced", None
                p.reason = p.reason or "not placed: no usable bootstrap"
            return self._unplaced(rec, f"too few features to initialise ({len(obs)})",
                                  count=False)
        T0 = self._anchor if self._anchor is not None else np.eye(4)
        if self._last_placed and self._anchor is None:
            T0 = self._predict(rec.index)
        cols = self._colours_at(colour, gray, obs.uv)
        depths = self._depth_at(dmap, obs.uv)
        if depths is not None and np.sum(np.isfinite(depths)) >= self.config.init.min_tracks:
            # RGB-D / depth prior: the map starts here, at metric scale.
            self.graph.add_keyframe(rec.index, rec.timestamp, T0, obs, cols, depths)
            self.graph.points_from_depth(rec.index, self.config.mapping.min_depth,
                                         self.config.mapping.max_depth)
            rec.kind = "keyframe"
            self._stats["keyframes"] += 1
            self._bootstrap_reference = None
            self._state = TRACKING
            status = RECOVERED if self._recovering else TRACKING
            self._recovering = False
            self._anchor = None
            self._mark_placed(rec, T0)
            self._matcher_T = T0
            return self._result(rec, T0, True, status, len(obs), True, "initialised from depth")
        rec.kind = "pending"
        rec.obs = obs
        pending = list(carry)
        limit = 3 * self.config.init.max_frames
        while len(pending) > limit:
            old = pending.pop(0)
            old.kind, old.obs = "unplaced", None
            old.reason = "not placed during the bootstrap"
        self._init_ref = dict(rec=rec, obs=obs, colours=cols, T0=T0, depths=depths,
                              pending=pending)
        return self._result(rec, T0, False, INITIALISING, 0, False, "reference frame")

    def _init_hint(self) -> Optional[MotionHint]:
        """The last pair's rotation-only image motion (constant angular velocity) as the
        front end's starting point while initialising, when that motion exceeds
        ``init.hint_flow_px``: Lucas-Kanade started from zero motion converges to wrong
        positions that still pass the forward-backward check once the image moves 25 px or
        more between frames (repetitive textures), and the two-view solver then bootstraps
        on them."""
        return MotionHint(self._init_H) if self._init_H is not None else None

    def _update_init_motion(self, obs: Observations) -> None:
        """Rotation-only fit of the last frame's tracks to ``obs`` (two passes, the second
        without the tracks the first leaves more than 3 px off, or 3x the median); kept as
        the next frame's hint when its median image motion exceeds ``init.hint_flow_px``."""
        last, self._init_last, self._init_H = self._init_last, obs, None
        self._init_flow = 0.0
        if last is None:
            return
        k = _index_of(last.ids, obs.ids)
        m = k >= 0
        need = self.config.tracking.min_inliers
        if m.sum() < need:
            return
        uv1 = last.uv[k[m]]
        R, good = robust_rotation_only_fit(uv1, obs.uv[m], self.K, need)
        if good.sum() < need:
            return
        H = rotation_homography(R, self.K)
        flow = np.linalg.norm(apply_homography(H, uv1) - uv1, axis=1)
        if np.all(np.isfinite(H)):
            self._init_flow = float(np.median(flow))
            if self._init_flow > self.config.init.hint_flow_px:
                self._init_H = H

    def _initialise(self, rec: _Frame, gray, colour, dmap) -> TrackResult:
        ic = self.config.init
        if self._init_ref is None:
            return self._start_reference(rec, gray, colour, dmap)
        ref = self._init_ref
        obs = self.matcher.track(gray, self._init_hint())
        self._update_init_motion(obs)
        ref_obs: Observations = ref["obs"]
        j = _index_of(ref_obs.ids, obs.ids)
        common = j >= 0
        age = rec.index - ref["rec"].index
        if common.sum() < ic.min_tracks or age > ic.max_frames:
            # The reference is not usable any more: restart from this frame, keeping the
            # tracks, so that the frames seen so far can still be placed afterwards.
            old = ref["rec"]
            old.kind, old.obs = "pending", ref_obs
            self._init_ref = None
            return self._start_reference(rec, gray, colour, dmap, tracked=obs,
                                         carry=ref["pending"] + [old])
        tv = solve_two_view(ref_obs.uv[j[common]], obs.uv[common], self.K,
                            threshold_px=ic.threshold_px, min_parallax_deg=ic.min_parallax_deg,
                            min_triangulated=ic.min_triangulated,
                            max_reprojection_px=2 * ic.threshold_px,
                            seed=self.config.seed)
        if tv.ok and ic.rotation_ratio > 0:
            flow_rot, flow_e = rotation_flows(ref_obs.uv[j[common]][tv.inliers],
                                               obs.uv[common][tv.inliers], tv.T_21[:3, :3],
                                               self.K)
            refused = ref.get("rotation_refusals", 0)
            if flow_e > ic.rotation_ratio * flow_rot + ic.rotation_slack_px and \
                    refused < ic.rotation_refusals:
                # A rotation alone explains the pair better than the two-view motion's own
                # rotation: its translation is standing in for rotation (the small-baseline
                # rotation-translation ambiguity), not measuring parallax. Wait, but not
                # for ever: a camera that keeps turning on the spot gives no better pair.
                ref["rotation_refusals"] = refused + 1
                self._count("rotation_refusals")
                tv = replace(tv, ok=False)
        if ic.consistency_deg > 0:
            tv = self._check_consistency(ref, tv)
        steady = ref.get("steady_ambiguous", 0) + 1 \
            if tv.ambiguous and tv.parallax_deg >= ic.min_parallax_deg else 0
        ref["steady_ambiguous"] = steady
        wide = not tv.ok and tv.ambiguous and tv.parallax_deg >= 2 * ic.min_parallax_deg
        if wide:
            # The planar two-fold ambiguity (a wall in view): a third view decides.
            tv = self._disambiguate(ref, obs, j, common, tv)
        # Where it cannot, the batch solve over the frames since the reference does; below
        # 2x the parallax threshold only for a steady pair (slow motion facing a wall can
        # stay there for the reference's whole life; one frame's peak is no evidence).
        if not tv.ok and (wide or steady >= ic.multi_view_steady_frames) and \
                0 < ic.multi_view_frames <= age + 1:
            tv = self._multi_view(ref, obs, j, common, tv)
        if not tv.ok:
            keep = np.ones(len(obs), bool)
            if tv.status == "success" and tv.inliers.any():
                keep[np.nonzero(common)[0][~tv.inliers]] = False
            self.matcher.accept(keep)
            rec.kind = "pending"
            rec.obs = obs.subset(keep)
            if self._init_flow > ic.top_up_flow_rad * self.K[0] and \
                    int(keep.sum()) < ic.top_up_tracks:
                # The image moves fast: the reference's tracks leave the view within a
                # few frames, so new ones keep consecutive frames linked for the final BA.
                rec.obs = Observations.concat(rec.obs, self.matcher.make_keyframe())
                self._count("top_ups")
            self._remember(rec.index, rec.obs)
            ref["pending"].append(rec)
            return self._result(rec, self._predict(rec.index), False, INITIALISING, 0, False,
                                f"waiting for parallax ({tv.parallax_deg:.2f} deg)")
        return self._bootstrap(rec, gray, colour, dmap, obs, j, common, tv)

    def _check_consistency(self, ref, tv: TwoViewOutcome) -> TwoViewOutcome:
        """Refuses an accepted two-view motion whose camera-centre direction disagrees by
        more than ``init.consistency_deg`` with the previous frame's two-view motion to the
        same reference (``init.consistency_refusals`` times at most per reference). The
        previous frame's motion counts whether or not it had the parallax to initialise."""
        ic = self.config.init
        centre = None
        if tv.status == "success" and tv.T_21 is not None and np.all(np.isfinite(tv.T_21)):
            c = -tv.T_21[:3, :3].T @ tv.T_21[:3, 3]
            n = float(np.linalg.norm(c))
            centre = c / n if n > 0 else None
        last, ref["last_centre"] = ref.get("last_centre"), centre
        if not tv.ok or centre is None:
            return tv
        refused = ref.get("consistency_refusals", 0)
        # The first frame after the reference has nothing to compare with: it reaches the
        # parallax threshold only under fast motion, where the pair is well conditioned.
        agree = last is None or float(np.degrees(np.arccos(
            np.clip(centre @ last, -1.0, 1.0)))) <= ic.consistency_deg
        if agree or refused >= ic.consistency_refusals:
            return tv
        ref["consistency_refusals"] = refused + 1
        self._count("consistency_refusals")
        return replace(tv, ok=False)

    def _disambiguate(self, ref, obs: Observations, j: np.ndarray, common: np.ndarray,
                      tv: TwoViewOutcome) -> TwoViewOutcome:
        """Chooses between the motions that explain the bootstrap pair equally well (the
        planar ambiguity) by how well each one's structure places the pending frames in
        between (PnP reprojection error): the wrong plane does not fit a third view. Returns
        an initialising outcome, or ``tv`` unchanged when no motion clearly wins."""
        from .vo_geometry import two_view_candidates

        ic, tc = self.config.init, self.config.tracking
        ref_obs: Observations = ref["obs"]
        ci = np.nonzero(common)[0]
        uv1, uv2 = ref_obs.uv[j[ci]], obs.uv[ci]
        cands = two_view_candidates(uv1, uv2, self.K, ic.threshold_px, 2 * ic.threshold_px)
        pend = self._frames_since_reference(ref)
        if len(cands) < 2 or len(pend) < 2:
            return tv
        probes = [pend[len(pend) // 3], pend[(2 * len(pend)) // 3]]
        ids = ref_obs.ids[j[ci]]
        scores = []
        for T, X, valid in cands:
            errs = []
            for p in probes:
                k = _index_of(ids, p.obs.ids)
                m = k >= 0
                m[m] &= valid[k[m]]
                if m.sum() < tc.min_inliers:
                    errs.append(np.inf)
                    continue
                pnp = solve_pnp(X[k[m]], p.obs.uv[m], self.K, tc.pnp_threshold_px,
                                min_inliers=tc.min_inliers, seed=self.config.seed)
                if not pnp.ok:
                    errs.append(np.inf)
                    continue
                uv_p, _ = project_points(pnp.T_cw, X[k[m]], self.K)
                e = np.linalg.norm(uv_p - p.obs.uv[m], axis=1)
                errs.append(float(np.mean(np.minimum(e, 2 * tc.pnp_threshold_px) ** 2)))
            scores.append(float(np.mean(errs)))
        order = np.argsort(scores)
        best, second = scores[order[0]], scores[order[1]]
        # Past ``init.planar_decision_deg`` of parallax the better candidate is taken even
        # when it does not clearly win: waiting longer loses the reference's tracks.
        decide = 0 < ic.planar_decision_deg <= tv.parallax_deg
        if decide and np.isfinite(best):
            # ...but only once the same motion (unit translation direction within 20 deg)
            # has won ``init.planar_decision_frames`` frames in a row: one frame's win is
            # often a glitch.
            t_dir = cands[order[0]][0][:3, 3]
            last_dir, last_streak = ref.get("planar_winner", (None, 0))
            same = last_dir is not None and float(t_dir @ last_dir) > np.cos(np.radians(20.0))
            streak = last_streak + 1 if same else 1
            ref["planar_winner"] = (t_dir, streak)
            decide = streak >= ic.planar_decision_frames
        clear = second > 2.0 * best + 1e-3
        if not np.isfinite(best) or not (clear or decide):
            return tv
        if not clear:
            # A decision forced by the parallax: the batch solve over every frame since the
            # reference checks it and wins where it disagrees. A clear win stands: with few
            # frames the batch solve sees no more than the probes do, and it can be the one
            # that is wrong (synthetic fast motion, 2x2 supersampled, 320x240 seed 3: at
            # frame 3 the probes preferred the right motion 5.7x, the 4-frame solve took
            # the other, 78 deg off, ATE 10.1 % of the path).
            won = self._candidate_by_multi_view(ref, pend, obs, cands)
            if won is not None and won != order[0]:
                self._count("multi_view_decisions")
                order = [won]
        T, X, valid = cands[order[0]]
        par = triangulate_linear(uv1, uv2, np.eye(4), T, self.K)[3]
        out = self._motion_outcome(T, X, valid, par)
        if out is None:
            return tv
        self._count("planar_disambiguations")
        return out

    def _candidate_by_multi_view(self, ref, pend: Sequence[_Frame], obs: Observations,
                                 cands) -> Optional[int]:
        """The two-view candidate whose translation direction is within
        ``init.multi_view_decision_deg`` of the batch solve's over the reference, ``pend``
        and this frame (the nearest), or ``None`` (no solve, or none near it)."""
        limit = self.config.init.multi_view_decision_deg
        if limit <= 0:
            return None
        mv = self._solve_multi_view(ref["obs"], pend, obs, min_active=0.5)
        if mv is None:
            return None
        t = mv.T_cw[-1][:3, 3]
        dirs = np.array([T[:3, 3] / max(float(np.linalg.norm(T[:3, 3])), 1e-12)
                         for T, _, _ in cands])
        angles = np.degrees(np.arccos(np.clip(dirs @ t, -1.0, 1.0)))
        best = int(np.argmin(angles))
        return best if angles[best] <= limit else None

    def _solve_multi_view(self, ref_obs: Observations, pend: Sequence[_Frame],
                          obs: Observations, min_active: float = 0.9):
        """:func:`mambavo.multiview.multi_view_motion` over the reference, ``pend`` and
        this frame; ``None`` when it gives no converged motion."""
        frames = [ref_obs] + [p.obs for p in pend] + [obs]
        mv = multi_view_motion([f.uv for f in frames], [f.ids for f in frames], self.K,
                               min_common=self.config.tracking.min_inliers,
                               min_points=self.config.init.min_triangulated,
                               huber_px=self.config.ba.huber_px, min_active=min_active)
        self._count("multi_view_solves")
        if mv is None or mv.status not in ("converged", "max_iterations"):
            return None
        return mv

    def _frames_since_reference(self, ref) -> List[_Frame]:
        """The pending frames after the bootstrap reference that still hold tracks."""
        return [p for p in ref["pending"] if p.obs is not None and p.index > ref["rec"].index]

    def _motion_outcome(self, T: np.ndarray, X: np.ndarray, valid: np.ndarray,
                        par: np.ndarray) -> Optional[TwoViewOutcome]:
        """An initialising outcome for the motion ``T`` chosen outside the two-view solver
        (points ``X`` in the reference camera, ``valid`` pairs, ``par`` their parallax in
        degrees), or ``None`` when too few points reach half the parallax threshold."""
        ic = self.config.init
        tri = valid & (par >= 0.5 * ic.min_parallax_deg)
        if tri.sum() < ic.min_triangulated:
            return None
        med = float(np.median(par[valid]))
        return TwoViewOutcome(True, T, valid, np.where(tri[:, None], X, np.nan), tri, med,
                              "success", False)

    def _multi_view(self, ref, obs: Observations, j: np.ndarray, common: np.ndarray,
                    tv: TwoViewOutcome) -> TwoViewOutcome:
        """The bootstrap motion from every frame since the reference (``init.multi_view_frames``):
        where the two-view candidates stay ambiguous, a batch bundle adjustment over the
        reference, the pending frames and this one, started from their chained
        rotation-only fits (:func:`mambavo.multiview.multi_view_motion`), gives the
        reference-to-this-frame motion; it is taken when its triangulation of the pair
        passes the two-view solver's own tests (parallax, point count). Returns ``tv``
        unchanged otherwise."""
        ic = self.config.init
        ref_obs: Observations = ref["obs"]
        mv = self._solve_multi_view(ref_obs, self._frames_since_reference(ref), obs)
        if mv is None:
            return tv
        T = mv.T_cw[-1]
        ci = np.nonzero(common)[0]
        uv1, uv2 = ref_obs.uv[j[ci]], obs.uv[ci]
        X, z1, z2, par, err = triangulate_linear(uv1, uv2, np.eye(4), T, self.K)
        valid = (z1 > 0) & (z2 > 0) & (err < 2 * ic.threshold_px)
        if valid.sum() < 0.9 * len(ci):
            return tv
        out = self._motion_outcome(T, X, valid, par)
        if out is None or out.parallax_deg < ic.min_parallax_deg:
            return tv
        self._count("multi_view_bootstraps")
        return out

    def _bootstrap(self, rec, gray, colour, dmap, obs, j, common, tv) -> TrackResult:
        ref = self._init_ref
        ref_rec: _Frame = ref["rec"]
        ref_obs: Observations = ref["obs"]
        T0 = ref["T0"]
        scale = 1.0
        if self._anchor_speed is not None:
            scale = self._anchor_speed * max(1, rec.index - ref_rec.index)
        T21 = tv.T_21.copy()
        T21[:3, 3] *= scale
        T1 = T21 @ T0
        # Keep the two-view inliers only.
        ci = np.nonzero(common)[0]
        keep = np.ones(len(obs), bool)
        keep[ci[~tv.inliers]] = False
        self.matcher.accept(keep)
        obs_k = obs.subset(keep)
        new = self.matcher.make_keyframe()
        obs1 = Observations.concat(obs_k, new)
        self._remember(rec.index, obs1)
        g = self.graph
        # Points of the two-view solution (world frame), hosted in the reference frame.
        tri = tv.triangulated & tv.inliers & np.isfinite(tv.points1[:, 2]) & \
            (tv.points1[:, 2] > 0)
        ref_idx = j[ci[tri]]
        X_ref = tv.points1[tri] * scale                       # reference camera frame
        T0_wc = invert(T0)
        X_w = X_ref @ T0_wc[:3, :3].T + T0_wc[:3, 3]
        # Frames between the two views become keyframes too (a multi-view bootstrap is
        # much better conditioned than the two views alone), placed by PnP on X_w.
        inter = self._bootstrap_keyframes(ref, ref_rec, rec, ref_obs.ids[ref_idx], X_w)
        g.add_keyframe(ref_rec.index, ref_rec.timestamp, T0, ref_obs, ref["colours"],
                       ref["depths"])
        g.add_points(ref_rec.index, ref_idx, 1.0 / X_ref[:, 2])
        for p, T_p in inter:
            g.add_keyframe(p.index, p.timestamp, T_p, p.obs)
        g.add_keyframe(rec.index, rec.timestamp, T1, obs1,
                       self._colours_at(colour, gray, obs1.uv), self._depth_at(dmap, obs1.uv))
        mc = self.config.mapping
        for p, _ in inter:
            g.triangulate(p.index, min_parallax_deg=mc.min_parallax_deg,
                          max_reprojection_px=mc.max_reprojection_px, immature=False)
        g.triangulate(rec.index, min_parallax_deg=mc.min_parallax_deg,
                      max_reprojection_px=mc.max_reprojection_px, immature=False)
        rep = g.bundle_adjust(iterations=max(15, self.config.ba.iterations),
                              huber_px=self.config.ba.huber_px, n_fixed=1,
                              outlier_px=self.config.ba.outlier_px, fixed_scale=False,
                              min_parallax_deg=mc.min_parallax_deg,
                              chord_threshold=self.config.ba.chord_threshold)
        self._stats["ba_runs"] += 1
        if not rep.ok or g.num_points < self.config.init.min_triangulated // 2:
            # Bootstrap failed: restart the initialisation from this frame.
            g.reset()
            self._pending_to_unplaced(ref, "not placed: the bootstrap failed")
            ref_rec.kind, ref_rec.reason = "unplaced", "not placed: the bootstrap failed"
            self._init_ref = None
            return self._start_reference(rec, gray, colour, dmap)
        # BA (one pose fixed) may change the scale: restore the chosen baseline.
        c0 = invert(g.keyframes[ref_rec.index].T_cw)[:3, 3]
        c1 = invert(g.keyframes[rec.index].T_cw)[:3, 3]
        base = float(np.linalg.norm(c1 - c0))
        if base > 1e-12:
            g.rescale(scale / base)
        ref_rec.kind, ref_rec.obs = "keyframe", None
        rec.kind = "keyframe"
        for p, _ in inter:
            p.kind, p.obs = "keyframe", None
        self._stats["keyframes"] += 2 + len(inter)
        # The two-view motion each map started from (unit baseline; for diagnostics).
        self._stats.setdefault("bootstraps", []).append(dict(
            reference=int(ref_rec.index), frame=int(rec.index),
            parallax_deg=float(tv.parallax_deg), pose_21=to_pose7(tv.T_21).tolist()))
        self._state = TRACKING
        self._bootstrap_reference = int(ref_rec.index)
        status = RECOVERED if self._recovering else TRACKING
        self._recovering = False
        self._anchor = None
        self._anchor_speed = None
        self._mark_placed(ref_rec, g.keyframes[ref_rec.index].T_cw)
        # The other frames seen so far: PnP on the new map, relative to the keyframe
        # before them.
        kfs = np.array(sorted(g.keyframes))
        earlier = []
        for p in ref["pending"]:
            if p.kind != "pending":
                continue
            if p.index < ref_rec.index:
                earlier.append(p)
                continue
            k = kfs[max(0, np.searchsorted(kfs, p.index) - 1)]
            self._place_pending(p, int(k))
        if earlier:
            self._waiting_before = (earlier, int(kfs[0]))
        self._init_ref = None
        T1 = g.keyframes[rec.index].T_cw
        self._mark_placed(rec, T1)
        self._matcher_T = T1
        return self._result(rec, T1, True, status, int(tv.inliers.sum()), True,
                            "initialised (two-view)")

    def _bootstrap_keyframes(self, ref, ref_rec: _Frame, rec: _Frame, ids: np.ndarray,
                             X_w: np.ndarray) -> List[Tuple[_Frame, np.ndarray]]:
        """Pending frames between the bootstrap pair to keep as keyframes, at most one in
        ``max_skipped + 1`` frames and ``window - 2`` in all, each with its PnP pose."""
        kc, tc = self.config.keyframe, self.config.tracking
        pend = sorted((p for p in ref["pending"] if p.obs is not None and
                       ref_rec.index < p.index < rec.index), key=lambda p: p.index)
        step = kc.max_skipped + 1
        chosen, last = [], ref_rec.index
        for p in pend:
            if p.index - last >= step and rec.index - p.index >= 2:
                chosen.append(p)
                last = p.index
        if len(chosen) > kc.window - 2:
            pick = np.linspace(0, len(chosen) - 1, kc.window - 2).round().astype(int)
            chosen = [chosen[i] for i in sorted(set(pick.tolist()))]
        out = []
        for p in chosen:
            k = _index_of(ids, p.obs.ids)
            m = k >= 0
            if m.sum() < tc.min_inliers:
                continue
            pnp = solve_pnp(X_w[k[m]], p.obs.uv[m], self.K, tc.pnp_threshold_px,
                            min_inliers=tc.min_inliers, seed=self.config.seed)
            if pnp.ok and pnp.num_inliers >= tc.min_inliers:
                out.append((p, orthonormalise(pnp.T_cw)))
        return out

    def _place_pending(self, p: _Frame, ref_frame: int) -> None:
        if p.obs is None:
            p.kind = "unplaced"
            return
        slots = self.graph.lookup(p.obs.ids)
        X = self.graph.world_points(slots)
        has = np.all(np.isfinite(X), axis=1)
        tc = self.config.tracking
        pnp = solve_pnp(X[has], p.obs.uv[has], self.K, tc.pnp_threshold_px,
                        min_inliers=tc.min_inliers, seed=self.config.seed)
        p.obs = None
        if pnp.ok and pnp.num_inliers >= tc.min_inliers:
            p.kind = "relative"
            p.ref = ref_frame
            p.T_rel = pnp.T_cw @ invert(self.graph.keyframes[ref_frame].T_cw)
        else:
            p.kind = "unplaced"
            p.reason = "not placed: too few map points in view after the bootstrap"

    def _place_waiting_before(self) -> None:
        """Places the frames that waited before the bootstrap's reference, just before the
        window lets go of the keyframes they hang on (on a map the window BA has refined:
        placed at the bootstrap, a later change of the map's scale would leave them off)."""
        if self._waiting_before is None:
            return
        frames, ref_frame = self._waiting_before
        self._waiting_before = None
        if self.graph is None or ref_frame not in self.graph.keyframes:
            for p in frames:
                p.kind, p.obs = "unplaced", None
                p.reason = "not placed: its keyframe left the map before it could be placed"
            return
        self._place_backwards(frames, ref_frame)

    def _place_backwards(self, frames: Sequence[_Frame], ref_frame: int) -> None:
        """Places the frames that waited before the bootstrap's reference (an earlier
        reference that never gave a usable pair, e.g. a wall seen while turning), going
        backwards from the new map: by PnP where a frame sees enough map points, else
        *turned* from the frame after it — the rotation of a rotation-only fit to their
        common tracks, the centre moved back at the map's first velocity — for at most
        ``init.max_frames`` frames before the map. Turning beats PnP on points
        triangulated for the purpose: their parallax is a fraction of a degree, and with
        a rotating camera a point's depth error becomes translation error in PnP
        (fr1/360-rate seed 0, affine KLT: 2.9 % of the path with points triangulated at
        0.2 deg of parallax, 5.0 % at 0.5 deg, 1.3 % turned)."""
        g, tc = self.graph, self.config.tracking
        kfs = sorted(g.keyframes)
        first = g.keyframes[kfs[0]]
        nearest = (kfs[0], first.T_cw, first.ids, first.uv)
        velocity = None   # world units per frame
        if len(kfs) >= 2:
            c0 = invert(first.T_cw)[:3, 3]
            c1 = invert(g.keyframes[kfs[1]].T_cw)[:3, 3]
            velocity = (c1 - c0) / (kfs[1] - kfs[0])
        for p in sorted(frames, key=lambda f: -f.index):
            if p.obs is None:
                p.kind = "unplaced"
                continue
            ids, uv = p.obs.ids, p.obs.uv
            p.obs = None
            X = g.world_points(g.lookup(ids))
            has = np.all(np.isfinite(X), axis=1)
            pnp = solve_pnp(X[has], uv[has], self.K, tc.pnp_threshold_px,
                            min_inliers=tc.min_inliers, seed=self.config.seed)
            if pnp.ok and pnp.num_inliers >= tc.min_inliers:
                T = orthonormalise(pnp.T_cw)
            else:
                T = None
                if kfs[0] - p.index <= self.config.init.max_frames:
                    T = self._turned_from(nearest, p.index, ids, uv, velocity)
                if T is None:
                    p.kind = "unplaced"
                    p.reason = "not placed: too few map points in view after the bootstrap"
                    continue
                self._count("turned_placements")
            nearest = (p.index, T, ids, uv)
            p.kind, p.ref = "relative", ref_frame
            p.T_rel = T @ invert(g.keyframes[ref_frame].T_cw)

    def _turned_from(self, nearest, index: int, ids: np.ndarray, uv: np.ndarray,
                     velocity: Optional[np.ndarray]) -> Optional[np.ndarray]:
        """T_cw of frame ``index``, before the placed view ``nearest`` (``(index, T_cw,
        ids, uv)``, at most 3 frames later): the rotation of a rotation-only fit to their
        common tracks (biased by about t / z: 0.1 deg over a frame's 7 mm at 4 m), the
        centre moved back by ``velocity`` per frame. None without ``tracking.min_inliers``
        common tracks or a velocity."""
        q, T_q, ids_q, uv_q = nearest
        if velocity is None or q - index > 3:
            return None
        k = _index_of(ids_q, ids)
        m = k >= 0
        if m.sum() < self.config.tracking.min_inliers:
            return None
        R = rotation_only_fit(uv_q[k[m]], uv[m], self.K) @ T_q[:3, :3]
        c = invert(T_q)[:3, 3] - velocity * (q - index)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        return orthonormalise(T)

    def _recover_two_view(self, rec: _Frame, obs: Observations, X: np.ndarray,
                          has: np.ndarray):
        """When PnP cannot place a frame (too few map points among its tracks) but the
        tracks to the reference keyframe are good: the relative pose from the two-view
        solver, its scale from the map points both views see (or the recent motion).
        Returns (T_cw, keep mask, inliers) or None."""
        g, tc, ic = self.graph, self.config.tracking, self.config.init
        ref = g.reference
        jr = ref.lookup(obs.ids)
        common = jr >= 0
        if common.sum() < ic.min_tracks // 2 or len(self._last_placed) < 2:
            return None
        ci = np.nonzero(common)[0]
        tv = solve_two_view(ref.uv[jr[ci]], obs.uv[ci], self.K,
                            threshold_px=ic.threshold_px, min_parallax_deg=0.5,
                            min_triangulated=8, max_reprojection_px=2 * ic.threshold_px,
                            seed=self.config.seed)
        if tv.status != "success" or tv.inliers.sum() < ic.min_tracks // 2:
            return None
        T_pred = self._predict(rec.index)
        T_rel_pred = T_pred @ invert(ref.T_cw)
        # The rotation must agree with the constant-velocity prediction, roughly.
        if rotation_angle_deg(tv.T_21[:3, :3], T_rel_pred[:3, :3]) > 20.0:
            return None
        # The baseline: the length that best explains the map points this frame sees
        # (a 1-D search over the scale), else the constant-velocity prediction's.
        s0 = float(np.linalg.norm(T_rel_pred[:3, 3]))
        if not (np.isfinite(s0) and s0 > 0):
            s0 = self._anchor_speed or 1.0
        scale = s0
        if has.sum() >= 8:
            Xh = X[has]
            best = None
            for cand in s0 * np.geomspace(0.1, 10.0, 61):
                T21 = tv.T_21.copy()
                T21[:3, 3] *= cand
                uv_p, z_p = project_points(T21 @ ref.T_cw, Xh, self.K)
                err = np.linalg.norm(uv_p - obs.uv[has], axis=1)
                err[~(z_p > 0)] = np.inf
                inl = int(np.sum(err < 2 * tc.pnp_threshold_px))
                key = (inl, -float(np.median(err)))
                if best is None or key > best[0]:
                    best = (key, cand)
            if best is not None and best[0][0] >= 8:
                scale = float(best[1])
        T21 = tv.T_21.copy()
        T21[:3, 3] *= scale
        T = orthonormalise(T21 @ ref.T_cw)
        keep = np.ones(len(obs), bool)
        keep[ci[~tv.inliers]] = False
        # Map points this frame sees must not contradict the pose.
        if has.any():
            uv_p, z_p = project_points(T, X[has], self.K)
            err = np.linalg.norm(uv_p - obs.uv[has], axis=1)
            good = (z_p > 0) & (err < 2 * tc.pnp_threshold_px)
            if has.sum() >= 20 and good.mean() < 0.3:
                return None
            keep[np.nonzero(has)[0][~good]] = False
        return T, keep, int(tv.inliers.sum())

    def _pending_to_unplaced(self, ref, reason: str) -> None:
        for p in ref["pending"]:
            p.kind, p.obs, p.reason = "unplaced", None, reason
        ref["pending"] = []

    # --- tracking -----------------------------------------------------------------------
    def _track(self, rec: _Frame, gray, colour, dmap) -> TrackResult:
        g = self.graph
        tc = self.config.tracking
        obs = self.matcher.track(gray, self._hint(rec.index))
        if self._refiner is not None:
            obs = self._refine_observations(obs, gray)
        slots = g.lookup(obs.ids)
        X = g.world_points(slots)
        has = np.all(np.isfinite(X), axis=1)
        # When the front end itself still tracks well, its state moves on to this frame
        # even if the frame cannot be placed: the next frame then has one frame of motion
        # to track, not two. (A frame that broke the tracks, e.g. blurred, is not kept.)
        keep_tracks = len(obs) >= 2 * tc.min_inliers
        T, keep, n_inl, why = None, None, 0, ""
        if has.sum() >= tc.min_inliers:
            # PnP on the points whose depth is observed (mature) when there are enough of
            # them; immature ones (if enabled) only help through turns on the spot.
            mature = has & g.mature[np.maximum(slots, 0)]
            use = mature if mature.sum() >= max(2 * tc.min_inliers, 40) else has
            pnp = solve_pnp(X[use], obs.uv[use], self.K, tc.pnp_threshold_px,
                            min_inliers=tc.min_inliers, seed=self.config.seed)
            n_inl = pnp.num_inliers
            if pnp.ok and pnp.num_inliers >= tc.min_inliers:
                T = orthonormalise(pnp.T_cw)
                keep = np.ones(len(obs), bool)
                keep[np.nonzero(use)[0][~pnp.inliers]] = False
                rest = has & ~use
                if rest.any():
                    uv_p, z_p = project_points(T, X[rest], self.K)
                    err = np.linalg.norm(uv_p - obs.uv[rest], axis=1)
                    bad = ~((z_p > 0) & (err < 2 * tc.pnp_threshold_px))
                    keep[np.nonzero(rest)[0][bad]] = False
            else:
                why = f"lost: PnP {pnp.status} ({pnp.num_inliers} inliers)"
        else:
            why = f"lost: {int(has.sum())} map points matched"
        forced = False
        if T is None and tc.two_view_recovery:
            out = self._recover_two_view(rec, obs, X, has)
            if out is not None:
                T, keep, n_inl = out
                forced = True
                self._count("two_view_recoveries")
        if T is None:
            if keep_tracks:
                self.matcher.accept()
                self._matcher_T = self._predict(rec.index)
            return self._unplaced(rec, why, inliers=n_inl)
        ref = g.reference
        jr = ref.lookup(obs.ids)
        common = jr >= 0
        # Tracks without a point: epipolar check against the reference keyframe.
        chk = common & ~has
        if chk.any():
            T_21 = T @ invert(ref.T_cw)
            d = sampson_distance(ref.uv[jr[chk]], obs.uv[chk], T_21, self.K)
            keep[np.nonzero(chk)[0][~(d < tc.epipolar_threshold_px)]] = False
        ok_common = common & keep
        if ok_common.any():
            uv_ref = ref.uv[jr[ok_common]]
            if self.config.keyframe.rotation_compensated:
                # Parallax proper: the displacement a pure rotation does not explain.
                R = T[:3, :3] @ ref.T_cw[:3, :3].T
                uv_ref = apply_homography(rotation_homography(R, self.K), uv_ref)
            parallax = float(np.median(np.linalg.norm(obs.uv[ok_common] - uv_ref, axis=1)))
        else:
            parallax = float("nan")
        ratio = float(ok_common.sum()) / max(1, len(ref.ids))
        is_kf, _reason = g.window.decide(parallax, ratio)
        is_kf = is_kf or forced
        self.matcher.accept(keep)
        self._matcher_T = T
        obs_k = obs.subset(keep)
        self._remember(rec.index, obs_k)
        status = RECOVERED if self._recovering else TRACKING
        if is_kf:
            # A forced keyframe's pose comes from the two-view recovery, whose error is
            # not the one PnP gave the frames before it: those keep their one reference.
            self._link_to_next_keyframe(None if forced else rec.index, T)
            if len(g.window_frames) >= self.config.keyframe.window:
                self._place_waiting_before()
            new = self.matcher.make_keyframe()
            self._remember(rec.index, new)
            allobs = Observations.concat(obs_k, new)
            g.add_keyframe(rec.index, rec.timestamp, T, allobs,
                           self._colours_at(colour, gray, allobs.uv),
                           self._depth_at(dmap, allobs.uv))
            mc = self.config.mapping
            bc = self.config.ba
            ba_args = dict(iterations=bc.iterations, huber_px=bc.huber_px,
                           n_fixed=bc.n_fixed, outlier_px=bc.outlier_px,
                           min_parallax_deg=mc.min_parallax_deg,
                           immature_weight=mc.immature_weight,
                           depth_sigma=mc.depth_sigma,
                           chord_threshold=bc.chord_threshold,
                           n_fixed_anchored=bc.n_fixed_anchored)
            g.points_from_depth(rec.index, mc.min_depth, mc.max_depth)
            if bc.refine_before_triangulation:
                # Refine the new keyframe's pose with the window first, so that the new
                # points are triangulated from a refined pose.
                g.bundle_adjust(**dict(ba_args, iterations=max(2, bc.iterations // 2)))
                self._stats["ba_runs"] += 1
            g.triangulate(rec.index, min_parallax_deg=mc.min_parallax_deg,
                          max_reprojection_px=mc.max_reprojection_px,
                          immature=mc.immature_points)
            rep = g.bundle_adjust(**ba_args)
            self._stats["ba_runs"] += 1
            self._stats["keyframes"] += 1
            rec.kind = "keyframe"
            if not rep.ok and rep.status != "no_edges":
                self._stats["ba_failures"] += 1
                self._ba_failures += 1
                if self._ba_failures >= 2:
                    self._mark_placed(rec, g.keyframes[rec.index].T_cw)
                    self._reinitialise(rec.index + 1)
                    return self._result(rec, T, True, LOST, n_inl, True,
                                        f"bundle adjustment failed: {rep.message}")
            else:
                self._ba_failures = 0
            T = g.keyframes[rec.index].T_cw
        else:
            g.push_frame(rec.index)
            rec.kind = "relative"
            rec.ref = ref.frame
            rec.T_rel = T @ invert(ref.T_cw)
            self._since_keyframe.append((rec, T.copy()))
        self._recovering = False
        self._lost_count = 0
        self._state = TRACKING
        self._mark_placed(rec, T)
        return self._result(rec, T, is_kf, status, n_inl, True,
                            "two-view recovery" if forced else "")


def _index_of(ids_ref: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Index in ``ids_ref`` of each of ``ids`` (-1: absent)."""
    out = np.full(len(ids), -1, np.int64)
    if len(ids_ref) == 0 or len(ids) == 0:
        return out
    order = np.argsort(ids_ref, kind="stable")
    s = ids_ref[order]
    pos = np.clip(np.searchsorted(s, ids), 0, len(s) - 1)
    hit = s[pos] == ids
    out[hit] = order[pos[hit]]
    return out
