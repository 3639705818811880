"""How accurate can monocular VO be on the synthetic sequences? A floor from batch BA.

    python benches/monocular_floor.py                       # seeds 0 1 2, markdown table
    python benches/monocular_floor.py --seeds 2 --sigmas 0.1 0.5 --json out.json

For each synthetic sequence (320x240, 90 frames, room with boxes, the test suite's
settings) this measures two things:

1. **The KLT front end's tracking error** against ground truth: the default KLT matcher
   tracks the sequence (a keyframe every 3 frames, motion hints from the ground-truth
   rotation); every observation is compared with the projection of its track's first pixel,
   back-projected with the ground-truth depth (pixels at depth edges and occluded
   re-observations are left out). Reported: the per-axis RMS error (σ) and the median
   error norm, over all observations that are not the track's first, and the robust σ
   (median norm / √(2 ln 2)) that the floor is computed at.
2. **The estimation floor**: ideal tracks (ground-truth projections of points sampled
   uniformly in each frame, followed while they stay visible and unoccluded, as a tracker
   would) with Gaussian pixel noise σ, solved by **batch** bundle adjustment over all
   frames at once (world points, started at the ground truth, the first two poses fixed).
   That is the maximum-likelihood estimate with perfect data association, every
   observation of every frame and no drift from windowing: a causal sliding-window tracker
   fed with the same observations does not do better. Reported: ATE after Sim(3)
   alignment as % of the path length.

The floor at the measured KLT σ says what the ATE bound of the odometry issue asks of the
tracker on each motion (docs/odometry.md, "Known limitations").
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from typing import Dict, List

import cv2
import numpy as np

from mambavo.config import Config
from mambavo.data.synthetic import make_sequence
from mambavo.eval import ate
from mambavo.eval.trajectory import Trajectory
from mambavo.frontends import make_matcher
from mambavo.frontends.base import MotionHint
from mambavo.solvers import bundle_adjust
from mambavo.vo_geometry import from_pose7, invert, project, to_pose7

MOTIONS = ["slow", "fast", "rotation"]
BORDER = 8
AGES = (1, 5, 12, 20)   # track ages (frames since detection) of the drift columns


def synthetic(seed: int, motion: str, rates=None, size=(320, 240)):
    seq = make_sequence(seed=seed, num_frames=90, width=size[0], height=size[1], motion=motion,
                        scene="boxes", noise=1.0, rates=rates if motion == "rotation" else None)
    return seq, [seq[i] for i in range(len(seq))]


def _depth_at(depth: np.ndarray, uv: np.ndarray):
    """Bilinear depth at ``uv`` and whether the 2x2 neighbourhood is smooth (within 2 %)."""
    h, w = depth.shape
    x0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 2)
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    q = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]])
    z = (q[0] * (1 - fx) * (1 - fy) + q[1] * fx * (1 - fy) + q[2] * (1 - fx) * fy
         + q[3] * fx * fy)
    smooth = np.all(np.isfinite(q), 0) & (q.max(0) < 1.02 * q.min(0)) & (q.min(0) > 0)
    return z, smooth


def _world_points(camera, T_wc: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points of pixels ``uv`` at z-depths ``z`` in the camera ``T_wc``."""
    return camera.unproject(uv, z) @ T_wc[:3, :3].T + T_wc[:3, 3]


def _visible(frame, K, T_cw, X, shape):
    uv, z = project(T_cw, X, np.asarray(K))
    h, w = shape
    inside = (z > 0.05) & (uv[:, 0] >= 2) & (uv[:, 0] < w - 2) & (uv[:, 1] >= 2) & \
        (uv[:, 1] < h - 2)
    ok = inside.copy()
    if inside.any():
        zd, _ = _depth_at(frame.depth, np.where(inside[:, None], uv, 0.0))
        ok &= np.abs(zd - z) < 0.02 * z
    return uv, ok


def klt_error(seq, frames) -> Dict:
    """The default KLT matcher's error against the ground-truth projections."""
    K = seq.camera.intrinsics
    T_wc = seq.ground_truth.matrices
    T_cw = invert(T_wc)
    kx = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    matcher = make_matcher(Config.from_preset("default").frontend)
    world: Dict[int, np.ndarray] = {}
    born: Dict[int, int] = {}
    errors: List[np.ndarray] = []
    ages: List[np.ndarray] = []
    for j, f in enumerate(frames):
        # The tracker's conversion (Odometry converts RGB input the same way).
        gray = f.image if f.image.ndim == 2 else cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY)
        hint = None
        if j > 0:
            R = T_cw[j][:3, :3] @ T_wc[j - 1][:3, :3]
            hint = MotionHint(homography=kx @ R @ np.linalg.inv(kx))
        obs = matcher.track(gray, hint)
        matcher.accept()
        if len(obs):
            known = np.array([i in world for i in obs.ids.tolist()], bool)
            if known.any():
                X = np.array([world[i] for i in obs.ids[known].tolist()])
                uv_gt, vis = _visible(f, K, T_cw[j], X, gray.shape)
                errors.append((obs.uv[known] - uv_gt)[vis])
                ages.append(j - np.array([born[i] for i in obs.ids[known].tolist()])[vis])
        if j % 3 == 0:
            new = matcher.make_keyframe()
            z, smooth = _depth_at(f.depth, new.uv)
            Xw = _world_points(seq.camera, T_wc[j], new.uv, z)
            for i, x, s in zip(new.ids.tolist(), Xw, smooth):
                if s:
                    world[i] = x
                    born[i] = j
    e = np.concatenate(errors) if errors else np.zeros((0, 2))
    age = np.concatenate(ages) if ages else np.zeros(0, int)
    norm = np.linalg.norm(e, axis=1)
    # Chained frame-to-frame tracking drifts: the error grows with the track's age.
    by_age = {int(a): float(np.median(norm[age == a])) for a in AGES if np.any(age == a)}
    # The errors are heavy-tailed (a few slipped tracks): σ from the median norm too
    # (for a 2-D Gaussian, median ‖e‖ = σ √(2 ln 2)).
    return {"observations": int(len(e)), "sigma_px": float(np.sqrt(np.mean(e ** 2))),
            "median_px": float(np.median(norm)),
            "robust_sigma_px": float(np.median(norm) / np.sqrt(2 * np.log(2))),
            "within_1px": float(np.mean(norm < 1.0)), "median_px_by_age": by_age}


def ideal_tracks(seq, frames, per_frame: int, rng: np.random.Generator):
    """Points sampled in each frame, followed forward while visible (a tracker's tracks)."""
    K = seq.camera.intrinsics
    T_wc = seq.ground_truth.matrices
    T_cw = invert(T_wc)
    h, w = frames[0].depth.shape
    points, obs = [], []
    for k, f in enumerate(frames):
        uv = np.stack([rng.uniform(BORDER, w - BORDER, per_frame),
                       rng.uniform(BORDER, h - BORDER, per_frame)], 1)
        z, smooth = _depth_at(f.depth, uv)
        uv, z = uv[smooth], z[smooth]
        X = _world_points(seq.camera, T_wc[k], uv, z)
        alive = np.ones(len(X), bool)
        tracks: List[List] = [[] for _ in range(len(X))]
        for j in range(k, len(frames)):
            uvj, vis = _visible(frames[j], K, T_cw[j], X, (h, w))
            alive &= vis
            if not alive.any():
                break
            for i in np.nonzero(alive)[0]:
                tracks[i].append((j, uvj[i]))
        for x, t in zip(X, tracks):
            if len(t) >= 2:
                pid = len(points)
                points.append(x)
                obs.extend((pid, j, u[0], u[1]) for j, u in t)
    return np.array(points), np.array(obs)


def floor(seq, frames, sigma: float, per_frame: int, seed: int) -> Dict:
    rng = np.random.default_rng([seed, per_frame, 17])
    points, obs = ideal_tracks(seq, frames, per_frame, rng)
    targets = obs[:, 2:4] + rng.normal(0.0, sigma, (len(obs), 2))
    T_wc = seq.ground_truth.matrices
    t0 = time.perf_counter()
    r = bundle_adjust(to_pose7(invert(T_wc)), np.asarray(seq.camera.intrinsics),
                      obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64), targets,
                      n_fixed=2, points=points, max_iterations=2000)
    est = Trajectory(invert(from_pose7(np.asarray(r.poses_cw))), seq.ground_truth.timestamps)
    a = ate(seq.ground_truth, est, align="sim3")
    lengths = np.bincount(obs[:, 0].astype(int))
    per_frame_visible = np.bincount(obs[:, 1].astype(int), minlength=len(frames))
    return {"sigma_px": sigma, "new_points_per_frame": per_frame,
            "points": int(len(points)), "observations": int(len(obs)),
            "mean_track_length": float(lengths.mean()),
            "visible_per_frame": float(per_frame_visible.mean()),
            "ate_percent": float(100 * a.rmse / seq.ground_truth.path_length),
            "ba_status": r.status, "ba_iterations": int(r.iterations),
            "ba_seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--motions", nargs="+", default=MOTIONS, choices=MOTIONS)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 0.25])
    ap.add_argument("--densities", type=int, nargs="+", default=[20, 60],
                    help="new ideal points sampled per frame")
    ap.add_argument("--rotation-rates", type=float, nargs=3, default=None,
                    metavar=("M_PER_S", "YAW_RAD_PER_S", "TILT_RAD"),
                    help="rates of the rotation-heavy walk instead of the preset's, e.g. "
                         "0.21 0.73 0.3 (TUM fr1/360's)")
    ap.add_argument("--size", type=int, nargs=2, default=[320, 240],
                    metavar=("WIDTH", "HEIGHT"),
                    help="image size (same 70-degree field of view; default: the tests' 320 240)")
    ap.add_argument("--json", help="also write the rows as JSON here")
    args = ap.parse_args()
    rows = []
    print("# Monocular accuracy floor (`benches/monocular_floor.py`)\n")
    print(f"Machine: {platform.machine()}, Python {platform.python_version()}. Synthetic "
          f"{args.size[0]}x{args.size[1]}, 90 frames, room with boxes, noise 1 (the test suite's sequences). KLT "
          "columns: the default KLT matcher against ground truth (RMS per axis, median "
          "norm, robust σ = median / √(2 ln 2)). Floor: batch BA over all frames on ideal "
          "tracks with Gaussian noise σ ('σ used': the listed values and KLT's robust σ), "
          "started at the ground truth, first two poses fixed; ATE after Sim(3) alignment. "
          "See the script's docstring.\n")
    print("| motion | seed | path (m) | KLT RMS (px) | KLT median (px) | KLT robust σ | "
          "KLT median at age " + " / ".join(str(a) for a in AGES) + " (px) | σ used (px) | "
          "points / frame | visible / frame | mean track | floor ATE (% of path) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for motion in args.motions:
        for seed in args.seeds:
            seq, frames = synthetic(seed, motion, args.rotation_rates, tuple(args.size))
            klt = klt_error(seq, frames)
            drift = " / ".join(f"{klt['median_px_by_age'][a]:.2f}"
                               if a in klt["median_px_by_age"] else "–" for a in AGES)
            path = seq.ground_truth.path_length
            for sigma in sorted(set(args.sigmas) | {round(klt["robust_sigma_px"], 2)}):
                for n in args.densities:
                    f = floor(seq, frames, sigma, n, seed)
                    rows.append({"motion": motion, "seed": seed, "path_m": path,
                                 "klt": klt, **f})
                    print(f"| {motion} | {seed} | {path:.3f} | {klt['sigma_px']:.2f} | "
                          f"{klt['median_px']:.2f} | {klt['robust_sigma_px']:.2f} | "
                          f"{drift} | {sigma:g} | {n} | "
                          f"{f['visible_per_frame']:.0f} | {f['mean_track_length']:.1f} | "
                          f"{f['ate_percent']:.2f} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
