"""Running the odometry over a whole sequence: ``mambavo run`` and ``mambavo demo``.

:func:`run_sequence` reads any sequence :func:`mambavo.data.load_sequence` reads (or a
synthetic one), tracks every frame with a progress bar and live frames/s, skips frames
whose image cannot be read (with a warning naming the file; they are reported as not
placed), and returns a :class:`RunReport`; :func:`evaluate_run` computes ATE (Sim(3)) and
RPE when the sequence has ground truth. The command line (`mambavo.cli`) only parses
arguments and calls these.
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from .config import Config
from .odometry import Odometry, OdometryResult

__all__ = ["RunReport", "run_sequence", "evaluate_run", "Progress", "run_demo",
           "path_length"]


class Progress:
    """A progress bar with live frames/s: tqdm when installed, else a one-line fallback
    on stderr (refreshed at most 4 times a second; silent when ``enabled`` is False)."""

    def __init__(self, total: Optional[int], desc: str = "tracking", enabled: bool = True,
                 stream=None):
        self.total = total
        self.n = 0
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._postfix = ""
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(total=total, desc=desc, unit="frame", file=self.stream,
                                 dynamic_ncols=True)
        self.desc = desc

    @property
    def fps(self) -> float:
        dt = time.perf_counter() - self._t0
        return self.n / dt if dt > 0 else 0.0

    def update(self, n: int = 1, status: str = "") -> None:
        self.n += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            if status:
                self._bar.set_postfix_str(f"{self.fps:.1f} fps, {status}", refresh=False)
            return
        now = time.perf_counter()
        done = self.total is not None and self.n >= self.total
        tty = getattr(self.stream, "isatty", lambda: False)()
        if tty:
            if now - self._last < 0.25 and not done:
                return
        else:
            # Not a terminal (a log file): one line per tenth of the run.
            step = max(1, (self.total or 100) // 10)
            if self.n % step and not done:
                return
        self._last = now
        if self.total:
            frac = self.n / self.total
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            text = f"{self.desc} [{bar}] {self.n}/{self.total} {self.fps:6.1f} fps {status:12s}"
        else:
            text = f"{self.desc} {self.n} frames {self.fps:6.1f} fps {status:12s}"
        self.stream.write(("\r" + text) if tty else (text.rstrip() + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        elif getattr(self.stream, "isatty", lambda: False)():
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class RunReport:
    result: OdometryResult
    seconds: float
    frames: int
    skipped: List[str] = field(default_factory=list)
    ground_truth: Any = None
    metrics: Dict[str, Any] = field(default_factory=dict)
    #: the loop closer of a ``--loop-closure`` run (closed; its map can still be saved)
    loop_closer: Any = None

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def _warn(message: str) -> None:
    warnings.warn(message, UserWarning, stacklevel=3)


def run_sequence(seq, config: Optional[Config] = None, *, max_frames: Optional[int] = None,
                 progress: bool = True, viz: bool = False, use_depth: bool = False,
                 warn=_warn, **overrides) -> RunReport:
    """Tracks every frame of ``seq`` (a reader from ``load_sequence`` or a synthetic
    sequence). ``use_depth`` passes the sequence's depth maps to the tracker; ``warn``
    receives the message for each frame skipped (default: ``warnings.warn``)."""
    odo = Odometry(config, camera=seq.camera, **overrides)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    viewer = _Viewer() if viz else None
    bar = Progress(n, enabled=progress)
    skipped: List[str] = []
    t0 = time.perf_counter()
    for i in range(n):
        ts = float(seq.timestamps[i])
        try:
            _check_file(_frame_path(seq, i))
            frame = seq[i]
        except (OSError, ValueError) as exc:
            name = _frame_name(seq, i)
            warn(f"skipping frame {i} ({name}): {exc}")
            skipped.append(name)
            odo.skip_frame(ts, reason=f"unreadable image: {exc}")
            bar.update(1, "skipped")
            continue
        try:
            r = odo.track(frame.image, frame.timestamp,
                          depth=frame.depth if use_depth else None)
        except ValueError as exc:
            warn(f"frame {i} ({_frame_name(seq, i)}) rejected: {exc}")
            skipped.append(_frame_name(seq, i))
            bar.update(1, "rejected")
            continue
        if viewer is not None:
            viewer.log(odo, frame, r)
        bar.update(1, r.status)
    seconds = time.perf_counter() - t0
    bar.close()
    result = odo.finish()
    odo.close()
    return RunReport(result, seconds, n, skipped, getattr(seq, "ground_truth", None),
                     loop_closer=odo.loop_closer)


def _frame_path(seq, i: int) -> Optional[Path]:
    images = getattr(seq, "_images", None)
    if images is not None and i < len(images):
        return Path(images[i])
    return None


def _check_file(path: Optional[Path]) -> None:
    """Raises ValueError for a truncated JPEG or PNG file (OpenCV decodes those partially,
    with the rest grey, instead of failing)."""
    if path is None or not path.is_file():
        return
    suffix = path.suffix.lower()
    if suffix not in (".jpg", ".jpeg", ".png"):
        return
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 64))
        tail = f.read()
    if suffix == ".png" and b"IEND" not in tail:
        raise ValueError(f"{path}: truncated PNG file (no IEND chunk)")
    if suffix in (".jpg", ".jpeg") and b"\xff\xd9" not in tail:
        raise ValueError(f"{path}: truncated JPEG file (no end-of-image marker)")


def _frame_name(seq, i: int) -> str:
    images = getattr(seq, "_images", None)
    if images is not None and i < len(images):
        return str(images[i])
    return f"frame {i}"


def path_length(traj) -> float:
    p = traj.positions
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def evaluate_run(report: RunReport, *, rpe_delta: float = 1, rpe_unit: str = "frames"
                 ) -> Dict[str, Any]:
    """ATE (Sim(3), all frames) and RPE against the sequence's ground truth."""
    from .eval import ate, rpe

    gt = report.ground_truth
    if gt is None:
        return {}
    est = report.result.trajectory
    a = ate(gt, est, align="sim3")
    out: Dict[str, Any] = dict(ate=a, ate_rmse=a.rmse, ate_pairs=a.num_pairs,
                               scale=a.alignment.scale, path_length=path_length(gt))
    try:
        r = rpe(gt, est, delta=rpe_delta, delta_unit=rpe_unit, align="sim3")
        out.update(rpe=r, rpe_rmse=r.rmse)
    except ValueError as exc:
        out.update(rpe=None, rpe_error=str(exc))
    report.metrics = out
    return out


def format_report(report: RunReport) -> str:
    res = report.result
    lines = [f"frames: {res.num_frames}, placed: {int(res.placed.sum())}, keyframes: "
             f"{len(res.keyframe_indices)}, points: {len(res.points)}, "
             f"{report.fps:.1f} frames/s ({report.seconds:.1f} s)"]
    if res.stats.get("reinitialisations"):
        lines.append(f"re-initialisations: {res.stats['reinitialisations']}")
    for fr in res.not_placed[:20]:
        lines.append(f"  not placed: frame {fr.index} (t={fr.timestamp:.6f}): {fr.reason}")
    if len(res.not_placed) > 20:
        lines.append(f"  ... and {len(res.not_placed) - 20} more frames not placed")
    m = report.metrics
    if m:
        pl = m["path_length"]
        pct = f" ({100 * m['ate_rmse'] / pl:.2f} % of the {pl:.2f} m path)" if pl > 0 else ""
        lines.append(f"ATE (Sim(3), {m['ate_pairs']} pairs): rmse {m['ate_rmse']:.4f} m"
                     f"{pct}, scale {m['scale']:.4f}")
        if m.get("rpe") is not None:
            r = m["rpe"]
            lines.append(f"RPE ({r.num_pairs} pairs, delta {r.delta} {r.delta_unit}): rmse "
                         f"{r.rmse:.4f} m")
    return "\n".join(lines)


def plot_run(report: RunReport, path) -> bool:
    """Writes the evaluation plot; False when there is no ground truth."""
    m = report.metrics
    if not m:
        return False
    from .eval.plot import plot_evaluation

    plot_evaluation(m["ate"], path, rpe_result=m.get("rpe"), title="mambavo")
    return True


def save_map(report: RunReport, folder) -> Path:
    """Writes ``points.ply``, ``keyframes.txt`` (TUM) and ``trajectory.txt`` (TUM); with
    loop closure also ``loop_map/`` (keyframes with ORB features and bag-of-words vectors,
    for :func:`mambavo.loop.load_map` and relocalisation)."""
    from .eval.io import write_trajectory

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    res = report.result
    res.save_ply(d / "points.ply")
    if res.keyframes is not None:
        write_trajectory(d / "keyframes.txt", res.keyframes, "tum")
    write_trajectory(d / "trajectory.txt", res.trajectory, "tum")
    if report.loop_closer is not None:
        report.loop_closer.save_map(d / "loop_map")
    return d


class _Viewer:
    """Streams poses, the image and the map to rerun (extra ``viz``)."""

    def __init__(self):
        try:
            import rerun as rr
        except ImportError as exc:
            raise ImportError("--viz needs rerun: pip install 'mambavo[viz]'") from exc
        self.rr = rr
        rr.init("mambavo", spawn=True)

    def log(self, odo: Odometry, frame, r) -> None:
        rr = self.rr
        rr.set_time("frame", sequence=int(r.index))
        rr.log("world/camera", rr.Transform3D(translation=r.pose[:3],
                                              quaternion=rr.Quaternion(xyzw=r.pose[3:])))
        rr.log("world/camera/image", rr.Image(frame.image))
        if r.is_keyframe:
            xyz, rgb = odo.point_cloud()
            rr.log("world/points", rr.Points3D(xyz, colors=rgb))


def run_demo(out_dir, *, frames: int = 150, seed: int = 3, preset: str = "default",
             frontend: Optional[str] = None, refine: Optional[str] = None,
             progress: bool = True) -> RunReport:
    """The demo: a synthetic room sequence generated on the fly, tracked and evaluated;
    writes ``demo_trajectory.txt`` and ``demo.png`` to ``out_dir``."""
    from .data.synthetic import make_sequence
    from .eval.io import write_trajectory

    seq = make_sequence(seed=seed, num_frames=frames, width=320, height=240, scene="boxes",
                        motion="slow", noise=1.0, blur=0.5)
    overrides = {} if frontend is None else dict(frontend=frontend)
    if refine is not None:
        overrides["refine"] = refine
    cfg = Config.from_preset(preset, **overrides)
    report = run_sequence(seq, cfg, progress=progress)
    evaluate_run(report)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_trajectory(out / "demo_trajectory.txt", report.result.trajectory, "tum")
    return report
