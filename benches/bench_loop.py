"""Timings of the loop-closure subsystem (mambavo.loop) on this machine, one thread.

    OMP_NUM_THREADS=1 python benches/bench_loop.py [--repeat 20]

Reports the median of ``--repeat`` runs of: ORB extraction (320×240 synthetic frame, 1000
features), BoW transform (shipped k=8, L=5 vocabulary), database query against 60 and 2000
entries, loop verification (match + PnP-RANSAC + scale) of a true loop pair, the Sim(3) pose
graph of the 59-keyframe loop scenario and of a 1000-keyframe chain with 100 loop edges, and
the end-to-end closer on the drifted loop scenario with its ATE before and after.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np


def median_time(fn, repeat):
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return float(np.median(out))


def main(argv=None) -> int:
    import cv2

    from mambavo.eval.metrics import ate
    from mambavo.eval.trajectory import Trajectory
    from mambavo.eval.transforms import poses_to_matrices
    from mambavo.loop import (
        BowDatabase, LoopCloser, default_vocabulary, extract_orb, make_keyframe, optimize_keyframe_graph, verify_loop,
    )
    from mambavo.loop.scenario import inject_drift, loop_scenario

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    r = args.repeat
    voc = default_vocabulary()
    sc = loop_scenario(1.3)
    frames = [sc.render(k) for k in range(len(sc))]
    print(f"machine: {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}, "
          f"opencv {cv2.__version__}, one thread; vocabulary {voc!r}")
    img = frames[47][0]
    feats = extract_orb(img, 1000)
    print(f"ORB extraction (320x240, {len(feats)} features): {1e3 * median_time(lambda: extract_orb(img, 1000), r):.2f} ms")
    print(f"BoW transform: {1e3 * median_time(lambda: voc.transform(feats.descriptors), r):.2f} ms")
    bows = [voc.transform(extract_orb(f[0], 1000).descriptors) for f in frames]
    for n in (60, 2000):
        db = BowDatabase(voc)
        for k in range(n):
            db.add(k, bows[k % len(bows)], float(k))
        q = bows[47]
        print(f"database query, {n} entries: {1e3 * median_time(lambda: db.query(q, max_results=5), r):.2f} ms")
    kq = make_keyframe(47, 0.0, frames[47][0], sc.matrices[47], sc.intrinsics, voc, depth_map=frames[47][1])
    kc = make_keyframe(2, 0.0, frames[2][0], sc.matrices[2], sc.intrinsics, voc, depth_map=frames[2][1])
    res = verify_loop(kq, kc, sc.intrinsics)
    print(f"verification (true pair, {res.num_matches} matches, {res.num_inliers} inliers): "
          f"{1e3 * median_time(lambda: verify_loop(kq, kc, sc.intrinsics), r):.2f} ms")
    # Pose graphs.
    drift, scales = inject_drift(sc.matrices)
    cl = LoopCloser(sc.intrinsics, threaded=False)
    t0 = time.perf_counter()
    for k, (im, d) in enumerate(frames):
        cl.add_keyframe(k, float(k), im, drift[k], depth_map=d * scales[k])
    total = time.perf_counter() - t0
    corr = cl.poll()
    st = cl.stats
    before = ate(Trajectory(sc.matrices, sc.timestamps), Trajectory(drift, sc.timestamps)).stats.rmse
    after = ate(Trajectory(sc.matrices, sc.timestamps), Trajectory(poses_to_matrices(corr.poses), sc.timestamps)).stats.rmse
    print(f"closer end-to-end, {len(frames)} keyframes: {1e3 * total / len(frames):.1f} ms per keyframe "
          f"(keyframe build {1e3 * np.median(st['time_keyframe_s']):.1f} ms, query {1e3 * np.median(st['time_query_s']):.2f} ms, "
          f"verify {1e3 * np.median(st['time_verify_s']):.1f} ms, optimise {1e3 * np.median(st['time_optimise_s']):.1f} ms); "
          f"{len(cl.loops)} loops, ATE {before:.4f} m -> {after:.4f} m (sim3-aligned RMSE)")
    rng = np.random.default_rng(0)
    n = 1000
    ang = np.linspace(0, 4 * np.pi, n)
    poses = np.zeros((n, 8))
    poses[:, 0], poses[:, 1] = 5 * np.cos(ang), 5 * np.sin(ang)
    poses[:, 5], poses[:, 6] = np.sin(ang / 2), np.cos(ang / 2)
    poses[:, 7] = 1.0
    from mambavo.loop._util import matrix_to_sim3, sim3_inverse_matrix, sim3_to_matrix

    m = sim3_to_matrix(poses)
    edges = [(i, i + 1, matrix_to_sim3(sim3_inverse_matrix(m[i]) @ m[i + 1]), 1.0) for i in range(n - 1)]
    for _ in range(100):
        i = int(rng.integers(0, n // 2))
        edges.append((i, i + n // 2, matrix_to_sim3(sim3_inverse_matrix(m[i]) @ m[i + n // 2]), 1.0))
    noisy = poses.copy()
    noisy[:, :3] += 0.05 * rng.standard_normal((n, 3))
    noisy[0] = poses[0]
    t = median_time(lambda: optimize_keyframe_graph(noisy, edges), max(3, r // 5))
    print(f"Sim(3) pose graph, {n} keyframes, {len(edges)} edges: {1e3 * t:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
