"""How far is the tracker from the best its own observations allow? (synthetic sequences)

    python benches/tracker_floor.py                               # fr1/360 rates, seeds 0-4
    python benches/tracker_floor.py --motions slow fast --seeds 0 1 --json out.json
    python benches/tracker_floor.py --preset anchored --seeds 0 1 2 3 4 5 6 7 8 9

For each synthetic sequence (320x240, 90 frames, room with boxes, noise 1; rotation-heavy
motion at TUM fr1/360's rates by default) the monocular tracker runs with every keyframe
kept in its window (``keyframe__window=90``, otherwise the default configuration). Then:

- **tracker**: ATE of all frames and of the keyframes (Sim(3) alignment, % of the path);
- **data floor**: the tracker's final graph — its keyframes, observations and points, as
  they are — reset to the ground-truth poses and depths (each point's depth read from the
  clean render at its host pixel) and bundle-adjusted to convergence (the tracker's own
  Huber and outlier settings). The keyframe ATE it ends at is what the observations the
  tracker kept allow, with a perfect initialisation: a gap between it and the tracker is
  the estimator's (bootstrap, windowing, local minima), the floor itself the front end's;
- **bootstrap**: for each monocular bootstrap (``OdometryResult.stats['bootstraps']``) the
  two-view motion's rotation error and translation-direction error against the ground truth.

Results of session 7 are in docs/odometry.md ("Known limitations").
"""

from __future__ import annotations

import argparse
import json
import platform
from typing import Dict, List

import numpy as np

from mambavo.data.synthetic import make_sequence
from mambavo.eval import ate
from mambavo.eval.trajectory import Trajectory
from mambavo.eval.transforms import rotation_angle
from mambavo.odometry import Odometry
from mambavo.vo_geometry import from_pose7, invert
from _overrides import add_override_argument, parse_overrides

MOTIONS = ["slow", "fast", "rotation"]
FR360 = (0.21, 0.73, 0.3)


def _keyframe_ate(graph, ground_truth: Trajectory) -> float:
    """ATE (Sim(3), % of the whole path) of the window keyframes."""
    frames = graph.window_frames
    est = Trajectory(np.array([invert(graph.keyframes[f].T_cw) for f in frames]),
                     ground_truth.timestamps[frames])
    return 100.0 * ate(ground_truth, est, align="sim3").rmse / ground_truth.path_length


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(R)))


def _bootstrap_errors(stats: Dict, T_wc_gt: np.ndarray) -> List[Dict]:
    out = []
    for b in stats.get("bootstraps", []):
        T = from_pose7(np.asarray(b["pose_21"]))
        G = invert(T_wc_gt[b["frame"]]) @ T_wc_gt[b["reference"]]
        t, tg = T[:3, 3], G[:3, 3]
        cos = float(t @ tg / (np.linalg.norm(t) * np.linalg.norm(tg)))
        out.append({"reference": b["reference"], "frame": b["frame"],
                    "parallax_deg": b["parallax_deg"],
                    "rotation_error_deg": _angle_deg(T[:3, :3] @ G[:3, :3].T),
                    "translation_direction_error_deg":
                        float(np.degrees(np.arccos(np.clip(cos, -1, 1)))),
                    "true_rotation_deg": _angle_deg(G[:3, :3]),
                    "true_baseline_m": float(np.linalg.norm(tg))})
    return out


def data_floor(odo: Odometry, seq, iterations: int = 200) -> float:
    """Keyframe ATE (% of the path) after resetting the graph to the ground truth and
    bundle-adjusting it to convergence."""
    g, ba = odo.graph, odo.config.ba
    T_wc = seq.ground_truth.matrices
    for f in g.window_frames:
        g.set_pose(f, invert(T_wc[f]))
    depth = {}
    for s in np.nonzero(g.has_point)[0]:
        h = int(g.host[s])
        if h not in depth:
            depth[h] = seq.render(h, effects=False)[1]
        u, v = np.rint(g.host_uv[s]).astype(int)
        hh, ww = depth[h].shape
        z = depth[h][min(max(v, 0), hh - 1), min(max(u, 0), ww - 1)]
        g.inv_depth[s] = 1.0 / z if np.isfinite(z) and z > 0 else g.inv_depth[s]
    g._world_dirty = True
    done = 0
    while done < iterations:
        rep = g.bundle_adjust(iterations=50, huber_px=ba.huber_px, n_fixed=ba.n_fixed,
                              outlier_px=ba.outlier_px, min_parallax_deg=None)
        done += 50
        if not rep.ok or rep.status == "converged":
            break
    return _keyframe_ate(g, seq.ground_truth)


def run(seed: int, motion: str, rates, overrides: Dict) -> Dict:
    seq = make_sequence(seed=seed, num_frames=90, width=320, height=240, motion=motion,
                        scene="boxes", noise=1.0, rates=rates if motion == "rotation" else None)
    odo = Odometry(camera=seq.camera, **overrides)
    for i in range(len(seq)):
        f = seq[i]
        odo.track(f.image, f.timestamp)
    res = odo.finish()
    path = seq.ground_truth.path_length
    row = {"motion": motion, "seed": seed, "path_m": path, "placed": int(res.placed.sum()),
           "frames": len(seq),
           "ate_percent": 100.0 * ate(seq.ground_truth, res.trajectory, align="sim3").rmse / path,
           "keyframes_in_window": len(odo.graph.window_frames),
           "bootstraps": _bootstrap_errors(res.stats, seq.ground_truth.matrices)}
    row["keyframe_ate_percent"] = _keyframe_ate(odo.graph, seq.ground_truth)
    row["floor_keyframe_ate_percent"] = data_floor(odo, seq)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--motions", nargs="+", default=["rotation"], choices=MOTIONS)
    ap.add_argument("--rotation-rates", type=float, nargs=3, default=FR360,
                    metavar=("M_PER_S", "YAW_RAD_PER_S", "TILT_RAD"),
                    help="rates of the rotation-heavy walk (default: TUM fr1/360's)")
    ap.add_argument("--preset", default="default", help="configuration preset, e.g. anchored")
    add_override_argument(ap, "ba__anchor_keyframes=4")
    ap.add_argument("--json", help="also write the rows as JSON here")
    args = ap.parse_args()
    overrides = {"preset": args.preset, "keyframe__window": 90,
                 **parse_overrides(args.override, ap)}
    print("# Tracker vs. the floor of its own observations (`benches/tracker_floor.py`)\n")
    print(f"Machine: {platform.machine()}, Python {platform.python_version()}. Overrides: "
          f"`{overrides}`; rotation rates {tuple(args.rotation_rates)}. See the docstring.\n")
    print("| motion | seed | path (m) | placed | ATE all frames (%) | keyframe ATE (%) | "
          "data floor, keyframes (%) | bootstrap: frames, parallax, R err, t-dir err |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for motion in args.motions:
        for seed in args.seeds:
            r = run(seed, motion, tuple(args.rotation_rates), overrides)
            rows.append(r)
            boot = "; ".join(f"{b['reference']}→{b['frame']}, {b['parallax_deg']:.1f}°, "
                             f"{b['rotation_error_deg']:.2f}°, "
                             f"{b['translation_direction_error_deg']:.0f}°"
                             for b in r["bootstraps"]) or "–"
            print(f"| {motion} | {seed} | {r['path_m']:.3f} | {r['placed']}/{r['frames']} | "
                  f"{r['ate_percent']:.2f} | {r['keyframe_ate_percent']:.2f} | "
                  f"{r['floor_keyframe_ate_percent']:.2f} | {boot} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
