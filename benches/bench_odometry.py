"""Benchmark of the odometry: frames/s end to end at 640x480, and memory on a long run.

    python benches/bench_odometry.py                       # everything
    python benches/bench_odometry.py --frontends klt orb   # some front ends
    python benches/bench_odometry.py --skip-memory --json out.json
    python benches/bench_odometry.py --preset anchored --frontends klt

1. **Speed.** For each classical front end, `Odometry.track` on
   - a synthetic 640x480 sequence (room with boxes, slow motion; frames rendered before the
     clock starts), and
   - the real TartanAir sequence in ../shared/data (640x480 JPEG) when it is present, once
     with the images decoded beforehand and once reading each JPEG from disk inside the
     timed loop (``load_sequence`` frame access: decode + colour conversion).
   Frames/s = frames / wall time of the whole loop (bootstrap, PnP, keyframes, BA: all of
   it), default configuration. Threads: whatever OpenCV and the Rust core use by default
   on this machine (all its cores).
2. **Memory.** A 1,000-frame synthetic sequence rendered on the fly (nothing kept), with
   the resident set size (VmRSS) read after frames 200, 500 and 1,000, as it is and after
   ``malloc_trim`` (which returns freed heap pages, i.e. separates what is allocated from
   allocator fragmentation); the growth is compared with the size of the per-frame
   trajectory records and of the exported point cloud, which must grow.

Numbers depend on the machine and on its load; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from _paths import shared_data


def rss_mib() -> float:
    """Resident set size of this process (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def trim_heap() -> None:
    """Return freed heap pages to the system (glibc ``malloc_trim``), so that RSS shows
    what is still allocated rather than allocator fragmentation; a no-op elsewhere."""
    import ctypes
    import ctypes.util
    import gc

    gc.collect()
    name = ctypes.util.find_library("c")
    if name and sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(name).malloc_trim(0)
        except (OSError, AttributeError):
            pass




def time_tracking(camera, frames, frontend: str, warmup: int = 0, preset: str = "default"):
    """(frames/s, result) of tracking ``frames`` (a list of Frame or a callable i -> Frame)."""
    from mambavo.odometry import Odometry

    odo = Odometry(camera=camera, preset=preset, frontend=frontend)
    n = len(frames) if not callable(frames) else warmup
    get = frames if callable(frames) else frames.__getitem__
    t0 = time.perf_counter()
    for i in range(n):
        f = get(i)
        odo.track(f.image, f.timestamp)
    dt = time.perf_counter() - t0
    return n / dt, odo.finish()


def bench_speed(frontends, n_frames: int, out: dict, preset: str = "default") -> None:
    from mambavo.data.synthetic import make_sequence
    from mambavo.eval import ate

    seq = make_sequence(seed=3, num_frames=n_frames, width=640, height=480, motion="slow",
                        scene="boxes", noise=1.0)
    frames = [seq[i] for i in range(len(seq))]
    path = float(np.sum(np.linalg.norm(np.diff(seq.ground_truth.positions, axis=0), axis=1)))
    rows = out.setdefault("speed", [])
    for fe in frontends:
        fps, res = time_tracking(seq.camera, frames, fe, preset=preset)
        try:
            rel = 100 * ate(seq.ground_truth, res.trajectory, align="sim3").rmse / path
        except ValueError:   # nothing placed: no alignment
            rel = float("nan")
        rows.append(dict(sequence=f"synthetic 640x480 ({n_frames} frames)", frontend=fe,
                         fps=fps, placed=int(res.placed.sum()), frames=len(frames),
                         ate_percent=rel))
        print(f"synthetic 640x480  {fe:7s} {fps:6.1f} frames/s  placed {res.placed.sum()}/"
              f"{len(frames)}  ATE {rel:.2f} % of the path", flush=True)
    tart = shared_data() / "sequences" / "tartanair_189"
    if not tart.is_dir():
        print(f"(TartanAir not found at {tart}: skipped)")
        return
    from mambavo.data import load_sequence

    tseq = load_sequence(tart)
    tframes = [tseq[i] for i in range(len(tseq))]
    for fe in frontends:
        fps, res = time_tracking(tseq.camera, tframes, fe, preset=preset)
        fps_io, _ = time_tracking(tseq.camera, tseq.__getitem__, fe, warmup=len(tseq),
                                  preset=preset)
        try:
            a_m = ate(tseq.ground_truth, res.trajectory, align="sim3").rmse
        except ValueError:
            a_m = float("nan")
        rows.append(dict(sequence="tartanair_189 640x480", frontend=fe, fps=fps,
                         fps_with_decode=fps_io, placed=int(res.placed.sum()),
                         frames=len(tframes), ate_m=a_m))
        print(f"tartanair_189      {fe:7s} {fps:6.1f} frames/s ({fps_io:.1f} with JPEG "
              f"decode)  placed {res.placed.sum()}/{len(tframes)}  ATE {a_m:.3f} m",
              flush=True)


def bench_memory(n_frames: int, out: dict, width: int = 640, height: int = 480,
                 preset: str = "default") -> None:
    from mambavo.data.synthetic import make_sequence
    from mambavo.odometry import Odometry

    seq = make_sequence(seed=3, num_frames=n_frames, width=width, height=height,
                        motion="slow", scene="boxes", noise=1.0)
    odo = Odometry(camera=seq.camera, preset=preset)
    marks, trimmed = {}, {}
    checkpoints = sorted({200, n_frames // 2, n_frames})
    for i in range(n_frames):
        f = seq[i]
        odo.track(f.image, f.timestamp)
        if i + 1 in checkpoints:
            marks[i + 1] = rss_mib()
            trim_heap()
            trimmed[i + 1] = rss_mib()
            print(f"  after frame {i + 1:5d}: RSS {marks[i + 1]:8.1f} MiB "
                  f"({trimmed[i + 1]:.1f} after malloc_trim), "
                  f"{odo.graph.num_points} live points, {len(odo.graph.keyframes)} window "
                  f"keyframes, {len(odo.graph.history)} keyframes in the history", flush=True)
    hist = getattr(odo, "_history", None)
    hist_mib = hist.nbytes / 2**20 if hist is not None else 0.0
    t0 = time.perf_counter()
    res = odo.finish()
    finish_s = time.perf_counter() - t0
    # Per-frame records: a small object and a 4x4 relative pose each.
    per_frame = sys.getsizeof(odo._frames[-1]) + 4 * 4 * 8 + 112
    traj_mib = (n_frames - 200) * per_frame / 2**20
    growth = marks[n_frames] - marks[200]
    growth_t = trimmed[n_frames] - trimmed[200]
    out["memory"] = dict(frames=n_frames, size=f"{width}x{height}", rss_mib=marks,
                         rss_trimmed_mib=trimmed, growth_trimmed_mib=growth_t,
                         growth_mib=growth, growth_percent=100 * growth / marks[200],
                         trajectory_records_mib=traj_mib, placed=int(res.placed.sum()),
                         points_in_cloud=len(res.points), finish_seconds=finish_s,
                         final_ba_history_mib=hist_mib,
                         final_ba=res.stats.get("final_ba"))
    print(f"memory: RSS {marks[200]:.1f} MiB after frame 200, {marks[n_frames]:.1f} MiB after "
          f"frame {n_frames}: {growth:+.1f} MiB ({100 * growth / marks[200]:+.1f} %; "
          f"{growth_t:+.1f} MiB, {100 * growth_t / trimmed[200]:+.1f} % after malloc_trim); the "
          f"trajectory records account for about {traj_mib:.2f} MiB, the exported point cloud "
          f"holds {len(res.points)} points ({len(res.points) * 27 / 2**20:.2f} MiB); finish() "
          f"took {finish_s:.2f} s" + (f" (final BA over a history of {hist_mib:.1f} MiB: "
                                     f"{res.stats['final_ba']})"
                                     if "final_ba" in res.stats else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frontends", nargs="+", default=["klt", "orb", "sift"])
    p.add_argument("--preset", default="default", help="configuration preset, e.g. anchored")
    p.add_argument("--frames", type=int, default=150, help="synthetic speed run length")
    p.add_argument("--memory-frames", type=int, default=1000)
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--json", default=None, help="write the numbers to this JSON file")
    p.add_argument("--torch-threads", type=int, default=None,
                   help="torch intra-op threads for the learned front end (default: torch's)")
    args = p.parse_args(argv)
    import cv2

    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)

    print(f"cores: {os.cpu_count()}, OpenCV threads: {cv2.getNumThreads()}, "
          f"load average: {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "")
    out: dict = {}
    if not args.skip_speed:
        bench_speed(args.frontends, args.frames, out, preset=args.preset)
    if not args.skip_memory:
        bench_memory(args.memory_frames, out, preset=args.preset)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
