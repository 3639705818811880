"""Two builds of the Rust core side by side in one process: the same calls on fixed inputs,
the builds taking turns, and whether their outputs agree bit for bit.

    git worktree add /tmp/base HEAD~1 && (cd /tmp/base && maturin build --release -o /tmp/w)
    unzip -o /tmp/w/*.whl 'mambavo/_core*' -d /tmp/base_core
    python benches/ab_core.py /tmp/base_core/mambavo/_core.abi3.so python/mambavo/_core.abi3.so

Why: on the shared 2-core box the frame rate of one run moves by ±15 % from run to run
(other tenants), more than most single optimisations change it, and criterion's runs of
the two builds happen minutes apart. Here both builds are loaded as separate extension
modules (``_core`` under two package names), every call alternates between them (ABBA
order), and the medians of CPU time and wall time per call are compared. Each kernel's
outputs are compared first: a change meant to keep results identical shows it here.

Kernels: the anchor refinement of the ``anchored`` preset (1,000 tracks at 640x480),
the two-view solver on the learned front end's bootstrap pairs (1,000 matches, 82 %
outliers), PnP-RANSAC on a tracker-sized problem (300 points, 30 % outliers) and a
bundle adjustment (60 poses, 3,000 inverse-depth points).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from typing import Callable, Dict, List, Tuple

import numpy as np


def load_core(label: str, path: str):
    """The extension module at ``path``, loaded as ``<label>._core`` (its init symbol is
    ``PyInit__core`` whatever the package)."""
    spec = importlib.util.spec_from_file_location(f"{label}._core", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"not a loadable extension module: {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _same(a, b) -> bool:
    """Bit-for-bit equality of two kernel outputs (dicts, tuples, arrays, scalars)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    return repr(a) == repr(b)


def _texture(shift: Tuple[float, float], w: int = 640, h: int = 480) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    xx, yy = x - shift[0], y - shift[1]
    v = 128 + 50 * np.sin(0.21 * xx + 0.05 * yy) + 40 * np.cos(0.17 * yy - 0.03 * xx) \
        + 20 * np.sin(0.05 * (xx + yy))
    return np.clip(v, 0, 255).astype(np.uint8)


def kernels(seed: int = 11) -> Dict[str, Tuple[Callable, int]]:
    """name -> (call(core) on fixed inputs, repetitions)."""
    rng = np.random.default_rng(seed)
    K = np.array([500.0, 500.0, 320.0, 240.0])

    anchor, current = _texture((0.0, 0.0)), _texture((1.3, -0.6))
    tracks = np.stack([20 + 600 * rng.random(1000), 20 + 440 * rng.random(1000)], 1)
    guess = tracks + [1.7, -0.9]

    def klt(core):
        return core._klt_refine_affine([anchor], current, np.zeros(len(tracks), np.int64),
                                       tracks, guess, neighbours=8, win=21, homographies=None)

    def scene(n, depth=(3.0, 8.0)):
        return np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n),
                         rng.uniform(*depth, n)], 1)

    def project(P):
        return np.stack([K[0] * P[:, 0] / P[:, 2] + K[2], K[1] * P[:, 1] / P[:, 2] + K[3]], 1)

    def with_outliers(uv, fraction):
        out = rng.random(len(uv)) < fraction
        uv = uv.copy()
        uv[out] = np.stack([rng.uniform(0, 640, out.sum()), rng.uniform(0, 480, out.sum())], 1)
        return uv

    c, s = np.cos(0.05), np.sin(0.05)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    X = scene(1000)
    p1 = project(X) + rng.normal(0, 0.5, (1000, 2))
    p2 = with_outliers(project(X @ R.T + [0.3, 0.02, 0.05]) + rng.normal(0, 0.5, (1000, 2)), 0.82)

    def two_view(core):
        return core._relative_pose(p1, p2, K, None, 2.0, 0.9999, 10000, 0, None, 0, True,
                                   0.45, 1.0, 0.5, 50, None)

    Xp = scene(300, (2.0, 8.0))
    uv_p = with_outliers(project(Xp) + rng.normal(0, 0.7, (300, 2)), 0.3)
    pts_w = np.ascontiguousarray((Xp - [0.1, 0.2, 0.3]) @ R)

    def pnp(core):
        return core._pnp_ransac(pts_w, uv_p, K, 2.0, 0.9999, 10000, 0, None, 0, True)

    # A bundle adjustment: 60 poses along a line, 3,000 points hosted in every 6th frame.
    n_frames, n_points = 60, 3000
    centres = np.stack([np.linspace(0, 1.2, n_frames), np.zeros(n_frames), np.zeros(n_frames)], 1)
    Xb = scene(n_points, (3.0, 9.0)) + [0.6, 0.0, 0.0]
    host = rng.integers(0, n_frames // 6, n_points) * 6
    frames, points, targets = [], [], []
    for p in range(n_points):
        for f in range(max(0, host[p] - 6), min(n_frames, host[p] + 7)):
            q = Xb[p] - centres[f]
            if q[2] > 0.5:
                frames.append(f)
                points.append(p)
                targets.append([K[0] * q[0] / q[2] + K[2], K[1] * q[1] / q[2] + K[3]])
    targets = np.asarray(targets) + rng.normal(0, 0.5, (len(targets), 2))
    poses = np.zeros((n_frames, 7))
    poses[:, :3] = -centres + rng.normal(0, 0.01, (n_frames, 3))
    poses[:, 6] = 1.0
    q_host = Xb - centres[host]
    host_pixels = np.stack([K[0] * q_host[:, 0] / q_host[:, 2] + K[2],
                            K[1] * q_host[:, 1] / q_host[:, 2] + K[3]], 1)
    inv_depth = 1.0 / q_host[:, 2] * rng.uniform(0.8, 1.2, n_points)
    edges = (np.asarray(points, np.int64), np.asarray(frames, np.int64),
             np.ascontiguousarray(targets), np.ones_like(targets))
    intrinsics = np.ascontiguousarray(np.broadcast_to(K, (n_frames, 4)))

    def ba(core):
        return core.bundle_adjust(poses, intrinsics, 1, *edges, np.full(len(targets), 1.5),
                                  inverse_depth=inv_depth, point_hosts=host.astype(np.int64),
                                  host_pixels=host_pixels, max_iterations=10)

    return {"klt_refine_affine (1,000 tracks)": (klt, 40),
            "relative_pose (1,000 matches, 82 % outliers)": (two_view, 6),
            "pnp_ransac (300 points, 30 % outliers)": (pnp, 200),
            f"bundle_adjust ({n_frames} poses, {n_points} points, 10 iterations)": (ba, 10)}


def compare(base, new, only: List[str]) -> None:
    for name, (call, reps) in kernels().items():
        if only and not any(o in name for o in only):
            continue
        identical = _same(call(base), call(new))
        times = {"base": ([], []), "new": ([], [])}
        for i in range(reps):
            order = (("base", base), ("new", new)) if i % 2 == 0 else (("new", new), ("base", base))
            for label, core in order:
                c0, w0 = time.process_time(), time.perf_counter()
                call(core)
                times[label][0].append(time.process_time() - c0)
                times[label][1].append(time.perf_counter() - w0)
        cpu = [float(np.median(times[k][0])) for k in ("base", "new")]
        wall = [float(np.median(times[k][1])) for k in ("base", "new")]
        print(f"{name}: CPU {1e3 * cpu[0]:.2f} -> {1e3 * cpu[1]:.2f} ms ({cpu[1] / cpu[0]:.3f}x), "
              f"wall {1e3 * wall[0]:.2f} -> {1e3 * wall[1]:.2f} ms ({wall[1] / wall[0]:.3f}x); "
              f"outputs {'identical' if identical else 'DIFFER'}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", help="the baseline build's _core extension module (a file path)")
    p.add_argument("new", help="the build to compare with it")
    p.add_argument("--only", nargs="*", default=[], help="kernels whose name contains one of these")
    args = p.parse_args()
    compare(load_core("ab_base", args.base), load_core("ab_new", args.new), args.only)


if __name__ == "__main__":
    main()
