"""Throughput of the synthetic renderer (mambavo.data.synthetic) on one CPU core.

    PYTHONPATH=python python benches/bench_synthetic.py [--frames 300] [--json]

Pins the process to one core where the OS allows it and limits numpy/BLAS/OpenCV to one
thread, then reports frames per second for rendering (image + exact depth), rendering
with noise/blur/exposure, and dense correspondences between frame pairs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def _single_core() -> str:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per measurement")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=3, help="runs per case (median kept)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args()
    pin = _single_core()

    # Imported after the thread limits are set (they are read at import time).
    import cv2
    import numpy as np

    from mambavo.data.synthetic import SyntheticSequence, make_sequence

    cv2.setNumThreads(1)
    rows = []

    def measure(name, seq, fn, count):
        fn(0)  # warm-up: caches of camera rays
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for k in range(count):
                fn(k % len(seq))
            times.append(time.perf_counter() - t0)
        dt = statistics.median(times)
        rows.append({"case": name, "per_second": count / dt, "ms": 1e3 * dt / count})

    for scene, motion in (("room", "slow"), ("corridor", "fast"), ("boxes", "rotation")):
        seq = make_sequence(seed=1, num_frames=min(args.frames, 300), width=args.width,
                            height=args.height, scene=scene, motion=motion)
        label = f"{scene}/{motion} ({len(seq.scene.boxes)} boxes)"
        measure(f"render {label}", seq, lambda k, s=seq: s.render(k, effects=False),
                args.frames)
        if scene == "room":
            fx = SyntheticSequence(seq.scene, seq.camera, seq.matrices, seq.timestamps,
                                   seed=1, noise=2.0, blur=0.7, exposure=0.2)
            measure(f"render + noise/blur/exposure {label}", fx, fx.render, args.frames)
            measure(f"correspondences i -> i+3 {label}", seq,
                    lambda k, s=seq: s.correspondences(k, min(k + 3, len(s) - 1)),
                    max(20, args.frames // 10))

    info = {"resolution": f"{args.width}x{args.height}", "cpu": platform.processor() or
            platform.machine(), "affinity": pin, "numpy": np.__version__,
            "opencv": cv2.__version__, "results": rows}
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"synthetic renderer, {info['resolution']}, one core ({pin}), "
              f"numpy {np.__version__}, OpenCV {cv2.__version__}")
        for r in rows:
            print(f"  {r['case']:<58} {r['per_second']:8.1f} /s  {r['ms']:7.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
