"""`LoopCloser`: place recognition, loop verification and Sim(3) pose-graph correction in a
background thread.

The tracker hands over each keyframe (`add_keyframe`, non-blocking: inputs are checked and
copied in the caller's thread, the work happens in the worker thread). Per keyframe the
worker extracts ORB features, computes its BoW vector, adds an odometry edge to the
previous keyframe, asks the `LoopDetector` for temporally consistent candidates, verifies
them (`verify_loop`), and on a verified loop optimises the Sim(3) pose graph of all
keyframes (sequential odometry edges + loop edges; Rust LM, GIL released) with the first
keyframe fixed. The result is published as a `LoopCorrection` that the tracker takes with
`poll()` (or is notified of through ``on_correction``).

Frames of reference ("epochs"): correction e maps the world of epoch e − 1 to that of epoch
e. `poll()` returns the composition of all corrections the caller has not taken yet and
records that the caller now works in the newest epoch; poses given to `add_keyframe`
afterwards are taken to be in that epoch. Poses given before it are mapped forward by the
corrections' ``tail`` (the correction of the newest optimised keyframe), which is what the
tracker applies to keyframes the optimisation did not see.

An exception in the worker is never swallowed: it is kept and raised, as
`LoopClosureError` chained to the original, by the next `add_keyframe`, `poll`, `flush` or
`close` (the worker stops processing after it).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from mambavo.loop._util import (
    as_gray_image, as_intrinsics, as_pose, as_real_array, check_int, check_real, matrix_to_sim3,
    sim3_inverse_matrix, sim3_to_matrix,
)
from mambavo.loop.map import KeyframeMap, make_keyframe
from mambavo.loop.verify import LoopConstraint, VerifyConfig, verify_loop
from mambavo.loop.vocabulary import LoopDetector, Vocabulary, _check_covisible, default_vocabulary

__all__ = ["LoopCloser", "LoopClosureConfig", "LoopCorrection", "LoopClosureError", "optimize_keyframe_graph"]


class LoopClosureError(RuntimeError):
    """The loop-closure worker failed; ``__cause__`` is the original exception."""


@dataclass(frozen=True)
class LoopClosureConfig:
    """Settings of `LoopCloser` (place recognition, verification, pose graph)."""

    n_features: int = 1000
    min_keyframe_gap: int = 15
    min_time_gap: float = 0.0
    min_score: float = 0.01
    min_normalized_score: float = 0.6
    min_reference_score: float = 0.005
    reference_keyframes: int = 1
    consistency: int = 3
    consistency_window: int = 3
    max_candidates: int = 5
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    #: information of an odometry edge: w · I₇ (tangent [ρ, φ, σ]).
    odometry_weight: float = 1.0
    #: information of a loop edge: w · I₇.
    loop_weight: float = 1.0
    #: robust kernel of the pose graph (None, "huber", "cauchy").
    robust: Optional[str] = None
    max_iterations: int = 50

    def __post_init__(self):
        check_int(self.n_features, "n_features", 1)
        check_real(self.odometry_weight, "odometry_weight", 0.0, strict=True)
        check_real(self.loop_weight, "loop_weight", 0.0, strict=True)
        check_int(self.max_iterations, "max_iterations", 1)
        if self.robust not in (None, "huber", "cauchy"):
            raise ValueError(f"robust must be None, 'huber' or 'cauchy', got {self.robust!r}")
        if not isinstance(self.verify, VerifyConfig):
            raise TypeError(f"verify must be a VerifyConfig, got {type(self.verify).__name__}")


@dataclass(frozen=True, eq=False)
class LoopCorrection:
    """A published correction, from the caller's frame (epoch ``from_epoch``) to epoch ``epoch``.

    ``keyframe_indices`` (N,): the keyframes of the optimised graph, in order; ``poses``
    (N, 7): their corrected SE(3) camera-to-world poses ``[t q]``; ``scales`` (N,): their
    Sim(3) scales (a keyframe's depths are ``scale`` × world units); ``corrections`` (N, 8):
    per keyframe the world-to-world Sim(3) ``C_i = [t q s]`` from the caller's frame to the new
    one; ``tail`` (8,): the correction for anything newer than the graph (the last
    keyframe's); ``loops``: the accepted loop constraints so far.

    To apply it: a keyframe pose ``T`` (and its points ``X``) becomes ``C_i · T`` (``C_i · X``);
    the rotation/translation of ``C_i · [T, 1]`` is the new pose and its scale ``σ_i``
    multiplies the keyframe's depths (divides inverse depths). `apply_to_pose` does that.
    """

    epoch: int
    from_epoch: int
    keyframe_indices: np.ndarray
    poses: np.ndarray
    scales: np.ndarray
    corrections: np.ndarray
    tail: np.ndarray
    loops: Tuple[LoopConstraint, ...]

    def correction_for(self, index: Optional[int] = None) -> np.ndarray:
        """4×4 Sim(3) correction of keyframe ``index`` (the ``tail`` when None or unknown)."""
        if index is not None:
            hit = np.nonzero(self.keyframe_indices == index)[0]
            if len(hit):
                return sim3_to_matrix(self.corrections[hit[0]])
        return sim3_to_matrix(self.tail)

    def apply_to_pose(self, pose, index: Optional[int] = None) -> Tuple[np.ndarray, float]:
        """``(corrected [t q], σ)`` of a camera-to-world ``pose`` (4×4 or 7) attached to
        keyframe ``index`` (the tail correction when None)."""
        m = self.correction_for(index) @ sim3_to_matrix(as_pose(pose))
        s = matrix_to_sim3(m)
        return s[:7], float(s[7])

    def apply_to_points(self, points, index: Optional[int] = None) -> np.ndarray:
        """(M, 3) world points attached to keyframe ``index`` mapped by its correction."""
        x = as_real_array(points, "points", (None, 3))
        m = self.correction_for(index)
        return x @ m[:3, :3].T + m[:3, 3]


def optimize_keyframe_graph(poses_sim3: np.ndarray, edges: List[Tuple[int, int, np.ndarray, float]], *,
                            robust: Optional[str] = None, max_iterations: int = 50):
    """Sim(3) pose graph over keyframes (slot 0 fixed): ``edges`` are ``(i, j, Z_ij [t q s],
    weight)`` with ``Z_ij ≈ T_i⁻¹ T_j``. Returns the `PoseGraphResult`."""
    from mambavo.solvers import optimize_pose_graph

    ij = np.array([(e[0], e[1]) for e in edges], np.int64).reshape(-1, 2)
    z = np.array([e[2] for e in edges], np.float64).reshape(-1, 8)
    info = np.array([np.eye(7) * e[3] for e in edges]).reshape(-1, 7, 7)
    return optimize_pose_graph(poses_sim3, ij, z, info, kind="sim3", fixed=(0,), robust=robust,
                               max_iterations=max_iterations)


_STOP = object()


class LoopCloser:
    """Loop closure over a stream of keyframes, in a background thread.

    Args:
        intrinsics: ``[fx fy cx cy]`` of the (undistorted) keyframe images.
        vocabulary: a `Vocabulary` (default: the shipped one).
        config: a `LoopClosureConfig`.
        on_correction: called in the worker thread with each new `LoopCorrection` (relative
            to the previous epoch); a notification only — take corrections with `poll()`.
            An exception it raises is surfaced like any worker error.
        threaded: False runs everything inside `add_keyframe` (deterministic, for tests and
            offline use).
    """

    def __init__(self, intrinsics, *, vocabulary: Optional[Vocabulary] = None,
                 config: Optional[LoopClosureConfig] = None,
                 on_correction: Optional[Callable[[LoopCorrection], None]] = None, threaded: bool = True):
        self.intrinsics = as_intrinsics(intrinsics)
        if vocabulary is not None and not isinstance(vocabulary, Vocabulary):
            raise TypeError(f"vocabulary must be a Vocabulary, got {type(vocabulary).__name__}")
        self.vocabulary = default_vocabulary() if vocabulary is None else vocabulary
        if config is None:
            config = LoopClosureConfig()
        if not isinstance(config, LoopClosureConfig):
            raise TypeError(f"config must be a LoopClosureConfig, got {type(config).__name__}")
        if on_correction is not None and not callable(on_correction):
            raise TypeError("on_correction must be callable")
        if not isinstance(threaded, bool):
            raise TypeError(f"threaded must be a bool, got {type(threaded).__name__}")
        self.config = config
        self._callback = on_correction
        self.map = KeyframeMap(self.intrinsics, self.vocabulary)
        c = config
        self.detector = LoopDetector(
            self.vocabulary, min_keyframe_gap=c.min_keyframe_gap, min_time_gap=c.min_time_gap,
            min_score=c.min_score, min_normalized_score=c.min_normalized_score,
            min_reference_score=c.min_reference_score, reference_keyframes=c.reference_keyframes,
            consistency=c.consistency, consistency_window=c.consistency_window, max_candidates=c.max_candidates)
        # Worker state (guarded by _lock).
        self._lock = threading.RLock()
        self._edges: List[Tuple[int, int, np.ndarray, float]] = []  # slots, Z, weight
        self._loops: List[LoopConstraint] = []
        self._epoch = 0
        self._epoch_corr: List[Tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (indices, (N,4,4), tail 4×4)
        self._consumed = 0
        self._last_index: Optional[int] = None
        self.stats: Dict[str, object] = {"keyframes": 0, "candidates": 0, "accepted_candidates": 0,
                                         "verified": 0, "rejected": {}, "optimisations": 0,
                                         "time_keyframe_s": [], "time_query_s": [], "time_verify_s": [],
                                         "time_optimise_s": []}
        # Thread machinery.
        self._error: Optional[BaseException] = None
        self._closed = False
        self._pending = 0
        self._cv = threading.Condition()
        self._threaded = threaded
        self._queue: "queue.Queue" = queue.Queue()
        self._thread: Optional[threading.Thread] = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="mambavo-loop-closer", daemon=True)
            self._thread.start()

    # --- caller API ---------------------------------------------------------------------------
    def add_keyframe(self, index: int, timestamp: float, image: np.ndarray, pose, *, points2d=None, depths=None,
                     points3d=None, depth_map=None, covisible=None) -> None:
        """Queues a keyframe.

        Args:
            index: keyframe (or frame) index, strictly increasing.
            timestamp: seconds.
            image: H×W grey or H×W×3 RGB uint8 (undistorted, at the intrinsics' resolution).
            pose: camera-to-world, 4×4 or ``[tx ty tz qx qy qz qw]``, in the frame of the
                newest correction taken by `poll()` (or the original frame).
            points2d: (M, 2) the tracker's keypoints in this keyframe, with ``depths`` (M,)
                (z in this keyframe's camera; NaN = unknown) or ``points3d`` (M, 3) world points.
            depth_map: H×W depths (RGB-D, depth prior, synthetic), ≤ 0 / NaN = unknown.
            covisible: the ``index`` values of earlier keyframes that share map points with
                this one (ORB-SLAM's covisible keyframes). Place recognition normalises a
                candidate's score by the best score to those of them already added, and
                never proposes them as loop candidates. None (or none of them known): the
                previous ``config.reference_keyframes`` keyframes are the reference.
        Raises ``ValueError`` / ``TypeError`` naming the bad argument, or `LoopClosureError`
        when the worker has failed.
        """
        self._raise_if_failed()
        if self._closed:
            raise RuntimeError("the LoopCloser is closed")
        index = check_int(index, "index", 0)
        timestamp = check_real(timestamp, "timestamp")
        gray = as_gray_image(image)
        pose = as_pose(pose)
        msg = {"index": index, "timestamp": timestamp, "image": np.array(image, copy=True), "pose": pose}
        if covisible is not None:
            msg["covisible"] = tuple(sorted(_check_covisible(covisible)))
        if points2d is not None:
            msg["points2d"] = as_real_array(points2d, "points2d", (None, 2))
            m = len(msg["points2d"])
            if depths is not None and points3d is not None:
                raise ValueError("give depths or points3d, not both")
            if depths is not None:
                msg["depths"] = as_real_array(depths, "depths", (m,), allow_nan=True)
            elif points3d is not None:
                msg["points3d"] = as_real_array(points3d, "points3d", (m, 3), allow_nan=True)
            else:
                raise ValueError("points2d needs depths (M,) or points3d (M, 3)")
        elif depths is not None or points3d is not None:
            raise ValueError("depths / points3d need points2d (the pixels they belong to)")
        if depth_map is not None:
            dm = as_real_array(depth_map, "depth_map", allow_nan=True)
            if dm.shape != gray.shape:
                raise ValueError(f"depth_map must have the image's shape {gray.shape}, got {dm.shape}")
            msg["depth_map"] = dm
        with self._lock:
            last = self._last_index
            if last is not None and index <= last:
                raise ValueError(f"index must increase: got {index} after {last}")
            self._last_index = index
            msg["epoch"] = self._consumed
        if not self._threaded:
            self._process(msg)
            return
        with self._cv:
            self._pending += 1
        self._queue.put(msg)

    def poll(self) -> Optional[LoopCorrection]:
        """The correction from the caller's current frame to the newest one, or None when
        there is nothing new. Afterwards the caller is taken to be in the newest frame."""
        self._raise_if_failed()
        with self._lock:
            if self._consumed >= self._epoch:
                return None
            corr = self._compose(self._consumed, self._epoch)
            self._consumed = self._epoch
            return corr

    def flush(self, timeout: Optional[float] = None) -> None:
        """Waits until every queued keyframe is processed (``TimeoutError`` after ``timeout``
        seconds); raises `LoopClosureError` if the worker failed."""
        if timeout is not None:
            timeout = check_real(timeout, "timeout", 0.0)
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._pending > 0 and self._error is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"{self._pending} keyframes still queued after {timeout} s")
                self._cv.wait(left)
        self._raise_if_failed()

    def close(self, timeout: Optional[float] = None) -> None:
        """Processes what is queued, stops and joins the worker; raises a pending worker error."""
        if not self._closed:
            self._closed = True
            if self._thread is not None:
                self._queue.put(_STOP)
                self._thread.join(timeout)
                if self._thread.is_alive():
                    raise TimeoutError(f"the loop-closure thread did not stop within {timeout} s")
        self._raise_if_failed()

    def __enter__(self) -> "LoopCloser":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # do not mask the caller's exception
            self._closed = True
            if self._thread is not None:
                self._queue.put(_STOP)
                self._thread.join()

    @property
    def loops(self) -> List[LoopConstraint]:
        """The accepted loop constraints so far."""
        with self._lock:
            return list(self._loops)

    @property
    def epoch(self) -> int:
        with self._lock:
            return self._epoch

    def keyframe_poses(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(indices (N,), poses (N, 7), scales (N,))`` of the map, in the newest frame."""
        with self._lock:
            return self.map.indices, self.map.poses, np.array([kf.scale for kf in self.map.keyframes])

    def save_map(self, directory) -> None:
        """Writes the map (`mambavo.loop.map` format) after the queued keyframes are processed."""
        self.flush()
        with self._lock:
            self.map.save(directory)

    def relocalise(self, image, **kwargs):
        """`KeyframeMap.relocalise` against this run's map."""
        self.flush()
        with self._lock:
            return self.map.relocalise(image, **kwargs)

    # --- worker --------------------------------------------------------------------------------
    def _raise_if_failed(self) -> None:
        err = self._error
        if err is not None:
            raise LoopClosureError(f"loop-closure worker failed: {type(err).__name__}: {err}") from err

    def _run(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                return
            try:
                if self._error is None:
                    self._process(msg)
            except Exception as exc:  # surfaced to the caller by _raise_if_failed
                self._error = exc
            finally:
                with self._cv:
                    self._pending -= 1
                    self._cv.notify_all()

    def _process(self, msg: dict) -> None:
        t0 = time.perf_counter()
        kf = make_keyframe(msg["index"], msg["timestamp"], msg["image"], msg["pose"], self.intrinsics,
                           self.vocabulary, points2d=msg.get("points2d"), depths=msg.get("depths"),
                           points3d=msg.get("points3d"), depth_map=msg.get("depth_map"),
                           n_features=self.config.n_features)
        with self._lock:
            # Bring the pose into the newest frame.
            m = sim3_to_matrix(kf.pose)
            for e in range(msg["epoch"], self._epoch):
                m = self._epoch_corr[e][2] @ m
            s = matrix_to_sim3(m)
            kf.pose, kf.scale = s[:7], float(s[7])
            if len(self.map):
                prev = self.map.keyframes[-1]
                z = sim3_inverse_matrix(sim3_to_matrix(prev.sim3)) @ sim3_to_matrix(kf.sim3)
                self._edges.append((len(self.map) - 1, len(self.map), matrix_to_sim3(z), self.config.odometry_weight))
        t1 = time.perf_counter()
        det = self.detector.detect(kf.index, kf.timestamp, kf.bow, covisible=msg.get("covisible"))
        with self._lock:
            self.map.add(kf)
        t2 = time.perf_counter()
        self.stats["keyframes"] += 1
        self.stats["time_keyframe_s"].append(t1 - t0)
        self.stats["time_query_s"].append(t2 - t1)
        self.stats["candidates"] += len(det.candidates)
        self.stats["accepted_candidates"] += len(det.accepted)
        constraint = None
        for cand in det.accepted:
            tv = time.perf_counter()
            res = verify_loop(kf, self.map[cand.match_key], self.intrinsics, self.config.verify)
            self.stats["time_verify_s"].append(time.perf_counter() - tv)
            if res.success:
                constraint = res
                break
            rej = self.stats["rejected"]
            rej[res.status] = rej.get(res.status, 0) + 1
        if constraint is None:
            return
        self.stats["verified"] += 1
        self._close_loop(constraint)

    def _close_loop(self, c: LoopConstraint) -> None:
        to = time.perf_counter()
        with self._lock:
            sq, sc = self.map.slot(c.query_index), self.map.slot(c.match_index)
            z_cq = matrix_to_sim3(sim3_inverse_matrix(sim3_to_matrix(c.sim3_qc)))
            edges = self._edges + [(sc, sq, z_cq, self.config.loop_weight)]
            before = np.array([kf.sim3 for kf in self.map.keyframes])
        res = optimize_keyframe_graph(before, edges, robust=self.config.robust, max_iterations=self.config.max_iterations)
        after = res.poses
        m_before, m_after = sim3_to_matrix(before), sim3_to_matrix(after)
        corr = m_after @ sim3_inverse_matrix(m_before)
        with self._lock:
            self._edges = edges
            self._loops.append(c)
            for kf, p in zip(self.map.keyframes, after):
                kf.pose, kf.scale = p[:7].copy(), float(p[7])
            self._epoch_corr.append((self.map.indices, corr, corr[-1]))
            self._epoch += 1
            new = self._compose(self._epoch - 1, self._epoch)
        self.stats["optimisations"] += 1
        self.stats["time_optimise_s"].append(time.perf_counter() - to)
        if self._callback is not None:
            self._callback(new)

    def _compose(self, start: int, end: int) -> LoopCorrection:
        """Correction from epoch ``start`` to ``end`` (caller holds the lock)."""
        idx_end = self._epoch_corr[end - 1][0]
        total = np.broadcast_to(np.eye(4), (len(idx_end), 4, 4)).copy()
        tail = np.eye(4)
        for e in range(start, end):
            idx, c, t = self._epoch_corr[e]
            pos = {int(k): n for n, k in enumerate(idx)}
            step = np.array([c[pos[int(k)]] if int(k) in pos else t for k in idx_end]).reshape(-1, 4, 4)
            total = step @ total
            tail = t @ tail
        kfs = [self.map[int(k)] for k in idx_end]
        return LoopCorrection(
            epoch=end, from_epoch=start, keyframe_indices=idx_end.copy(),
            poses=np.array([kf.pose for kf in kfs]).reshape(-1, 7), scales=np.array([kf.scale for kf in kfs]),
            corrections=matrix_to_sim3(total).reshape(-1, 8), tail=matrix_to_sim3(tail), loops=tuple(self._loops))
