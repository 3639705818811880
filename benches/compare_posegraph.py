"""Side-by-side pose-graph benchmark: mambavo vs GTSAM and g2o (PyPI `gtsam`, `g2opy`) on
sphere2500, parking-garage and torus3D, single thread, all in one run.

Every solver's result is scored on one common objective, computed here from its optimised
poses with `mambavo.solvers.pose_graph_cost`:

    F = ½ Σ eᵀ Ω e,   e = log(Z⁻¹ T_i⁻¹ T_j) ∈ se(3) = [ρ, φ],

with the g2o file's information (its [t, q] order read as [ρ, φ]). This is GTSAM's own
objective for a g2o file (`readG2o` + `BetweenFactor<Pose3>`, Logmap chart); g2o optimises a
different one, Σ eᵀΩe with e = [t, q_xyz] of the same relative pose, which is reported too
("g2o χ²", computed here with numpy) for reference.

Usage: .venv/bin/python benches/compare_posegraph.py [--data DIR] [--out FILE] [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

# Single thread for every library: set before numpy / gtsam / g2o load their runtimes, and pin
# the process to one core (TBB and OpenMP pools then have one CPU to run on).
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS", "TBB_NUM_THREADS"):
    os.environ[var] = "1"
try:
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
except (AttributeError, OSError):
    pass

import numpy as np  # noqa: E402

from mambavo.solvers import optimize_pose_graph, pose_graph_cost, read_g2o  # noqa: E402

DATASETS = ("sphere2500", "parking-garage", "torus3D")
DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "solvers" / "g2o"


# ---------------------------------------------------------------- g2o's own χ² (numpy)
def _qmul(a, b):
    x1, y1, z1, w1 = np.moveaxis(a, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        -1,
    )


def _qconj(q):
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def _qrot(q, v):
    u, w = q[..., :3], q[..., 3:]
    c = np.cross(u, v)
    return v + 2.0 * (w * c + np.cross(u, c))


def g2o_chi2(poses, edges, z, info):
    """Σ eᵀΩe with g2o's EDGE_SE3:QUAT error e = [t, q_xyz] (q_w ≥ 0) of Z⁻¹ T_i⁻¹ T_j."""
    pi, pj = poses[edges[:, 0]], poses[edges[:, 1]]
    qi = pi[:, 3:] / np.linalg.norm(pi[:, 3:], axis=1, keepdims=True)
    qj = pj[:, 3:] / np.linalg.norm(pj[:, 3:], axis=1, keepdims=True)
    qz = z[:, 3:] / np.linalg.norm(z[:, 3:], axis=1, keepdims=True)
    q_rel = _qmul(_qconj(qi), qj)
    t_rel = _qrot(_qconj(qi), pj[:, :3] - pi[:, :3])
    q = _qmul(_qconj(qz), q_rel)
    t = _qrot(_qconj(qz), t_rel - z[:, :3])
    q = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    e = np.concatenate([t, q[:, :3]], axis=1)
    return float(np.einsum("ni,nij,nj->", e, info, e))


# ---------------------------------------------------------------- solvers
def timed(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def run_ours(g, initialization, repeats, **kwargs):
    def go():
        return optimize_pose_graph(
            g.poses, g.edges_ij, g.measurements, g.information, fixed=(0,), initialization=initialization, **kwargs
        )

    t, res = timed(go, repeats)
    return dict(time=t, poses=res.poses, iterations=f"{res.iterations}", status=res.status)


def run_gtsam(path, g, repeats, chordal):
    import gtsam

    def go():
        graph, initial = gtsam.readG2o(str(path), True)
        # The gauge: a prior on vertex 0 (GTSAM has no constant variables; the prior stays exactly
        # satisfied, the gauge being free, and a tighter one makes InitializePose3 fail).
        graph.add(gtsam.PriorFactorPose3(int(g.ids[0]), initial.atPose3(int(g.ids[0])), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        t0 = time.perf_counter()
        if chordal:
            initial = gtsam.InitializePose3.initialize(graph)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
        result = opt.optimize()
        return time.perf_counter() - t0, result, opt.iterations()

    best, out = float("inf"), None
    for _ in range(repeats):
        t, result, iters = go()
        if t < best:
            best, out = t, (result, iters)
    result, iters = out
    poses = np.empty((len(g.ids), 7))
    for k, key in enumerate(g.ids):
        p = result.atPose3(int(key))
        q = p.rotation().toQuaternion()
        poses[k, :3] = p.translation()
        poses[k, 3:] = [q.x(), q.y(), q.z(), q.w()]
    return dict(time=best, poses=poses, iterations=f"{iters}", status="")


def run_g2o(path, g, max_iterations):
    import g2opy as g2o

    opt = g2o.SparseOptimizer()
    opt.set_algorithm(g2o.OptimizationAlgorithmLevenberg(g2o.BlockSolverSE3(g2o.LinearSolverEigenSE3())))
    if not opt.load(str(path)):
        raise RuntimeError(f"g2o could not load {path}")
    opt.vertex(int(g.ids[0])).set_fixed(True)
    opt.initialize_optimization()
    t0 = time.perf_counter()
    iters = opt.optimize(max_iterations)
    t = time.perf_counter() - t0
    poses = np.empty((len(g.ids), 7))
    for k, key in enumerate(g.ids):
        iso = opt.vertex(int(key)).estimate()
        q = iso.rotation()
        poses[k, :3] = iso.translation()
        poses[k, 3:] = [q.x(), q.y(), q.z(), q.w()]
    return dict(time=t, poses=poses, iterations=f"{iters} (cap {max_iterations})", status="")


# ---------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "compare_posegraph.md")
    ap.add_argument("--datasets", nargs="*", default=list(DATASETS))
    ap.add_argument("--repeats", type=int, default=3, help="runs per fast solver (the minimum time is kept)")
    ap.add_argument("--g2o-iterations", type=int, default=100, help="g2o's iteration cap")
    ap.add_argument("--no-g2o", action="store_true")
    args = ap.parse_args(argv)

    rows = []
    failed = {}
    for name in args.datasets:
        path = args.data / f"{name}.g2o"
        if not path.is_file():
            print(f"skipping {name}: {path} not found", file=sys.stderr)
            continue
        g = read_g2o(path)
        slow = name == "torus3D"

        def score(poses):
            poses = poses.copy()
            poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
            return pose_graph_cost(poses, g.edges_ij, g.measurements, g.information)[0]

        results = {}
        results["mambavo (given start)"] = run_ours(g, "given", args.repeats)
        results["mambavo (chordal start)"] = run_ours(g, "chordal", args.repeats)
        results["mambavo (given start, 1e-5 stop)"] = run_ours(g, "given", args.repeats, function_tolerance=1e-5)
        results["GTSAM LM"] = run_gtsam(path, g, 1 if slow else args.repeats, chordal=False)
        try:
            results["GTSAM InitializePose3 + LM"] = run_gtsam(path, g, 1 if slow else args.repeats, chordal=True)
        except RuntimeError as exc:
            failed[(name, "GTSAM InitializePose3 + LM")] = str(exc).strip().splitlines()[0]
        if not args.no_g2o:
            results["g2o LM (Eigen)"] = run_g2o(path, g, args.g2o_iterations)
        for solver, r in results.items():
            r["cost"] = score(r["poses"])
            r["g2o_chi2"] = g2o_chi2(r["poses"], g.edges_ij, g.measurements, g.information)
            print(f"{name:15s} {solver:28s} {r['time']:9.3f} s  cost {r['cost']:.10g}  it {r['iterations']}", flush=True)
        rows.append((name, g, results))

    lines = [
        "# Pose-graph benchmark: mambavo vs GTSAM vs g2o",
        "",
        f"One run of `benches/compare_posegraph.py` on {platform.machine()} ({os.cpu_count()} cores, "
        "shared with other jobs), pinned to one core, one thread per library. Times are the solve only "
        f"(file reading excluded), the minimum of {args.repeats} runs for the fast solvers "
        "(torus3D: one run for the peers).",
        "",
        "**Objective** (all columns *cost*): F = ½ Σ eᵀΩe with e = log(Z⁻¹ T_i⁻¹ T_j) ∈ se(3) and the "
        "file's information, recomputed here from each solver's optimised poses (GTSAM's own objective). "
        "*g2o χ²* is g2o's objective, Σ eᵀΩe with e = [t, q_xyz], for reference. "
        "*Δcost* is (cost − best peer cost) / best peer cost, the best peer being the lowest-cost GTSAM / g2o row.",
        "",
        "Each solver counts iterations its own way: ours = linear solves, GTSAM = outer LM iterations, "
        f"g2o = LM iterations (capped at {args.g2o_iterations}). Defaults everywhere: ours stops on a relative "
        "decrease below 1e-10, GTSAM below 1e-5; the row *mambavo (given start, 1e-5 stop)* uses GTSAM's rule.",
        "",
    ]
    summary = [
        "## Summary (ratios from this run)",
        "",
        "Given start = the file's initial estimate; chordal = our `initialization=\"chordal\"`, "
        "compared with GTSAM's `InitializePose3` (the same idea). Δ = (ours − best peer) / best peer on F.",
        "",
        "| dataset | best peer on F | ours chordal: Δ | ours given: Δ vs best given-start peer | "
        "time ours given / GTSAM LM | time ours chordal / GTSAM LM | time ours chordal / GTSAM InitializePose3 + LM |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    details = []
    for name, g, results in rows:
        peers = {k: v for k, v in results.items() if not k.startswith("mambavo")}
        best_name = min(peers, key=lambda k: peers[k]["cost"])
        best_peer = peers[best_name]
        given_peers = {k: v for k, v in peers.items() if "InitializePose3" not in k}
        best_given = min(given_peers, key=lambda k: given_peers[k]["cost"])
        ours_g, ours_c = results["mambavo (given start)"], results["mambavo (chordal start)"]
        t_gtsam = results["GTSAM LM"]["time"]
        t_init = results.get("GTSAM InitializePose3 + LM", {}).get("time")
        rel = lambda a, b: (a - b) / b  # noqa: E731
        summary.append(
            f"| {name} | {best_name} ({best_peer['cost']:.10g}) | {rel(ours_c['cost'], best_peer['cost']):+.2e} | "
            f"{rel(ours_g['cost'], given_peers[best_given]['cost']):+.2e} ({best_given}) | "
            f"{ours_g['time'] / t_gtsam:.3f} | {ours_c['time'] / t_gtsam:.3f} | "
            + (f"{ours_c['time'] / t_init:.3f} |" if t_init else "— |")
        )
        details += [
            f"## {name} ({len(g.ids)} vertices, {len(g.edges_ij)} edges)",
            "",
            "| solver | time (s) | time / GTSAM LM | iterations | cost F | Δcost vs best peer | g2o χ² |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for solver, r in results.items():
            d = rel(r["cost"], best_peer["cost"])
            details.append(
                f"| {solver} | {r['time']:.3f} | {r['time'] / t_gtsam:.3f} | {r['iterations']} | "
                f"{r['cost']:.10g} | {d:+.3e} | {r['g2o_chi2']:.6g} |"
            )
        details += ["", f"Best peer on F: {best_name}."]
        for (ds, solver), why in failed.items():
            if ds == name:
                details.append(f"{solver} failed: {why}")
        details.append("")
    lines += summary + [""] + details
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
