"""Captures what the final BA (``mambavo.final_ba.refine_poses``) gets from a run, and
solves it again under other settings, offline.

    python benches/final_ba_inputs.py capture --seed 9 --out tests/data/final_ba_turns_seed9.npz
    python benches/final_ba_inputs.py solve tests/data/final_ba_turns_seed9.npz \\
        --set track_cauchy_px=0 --set reweigh_left_out=false

``capture`` runs the ``anchored_ba`` preset on a synthetic sequence of the generator
(default: the 2.2 rad/s rotation preset, 90 frames at 640x480, the test suite's
settings) and writes the tracker's history (:meth:`TrackHistory.to_arrays`), its poses
``T_cw``, the intrinsics and the ground truth to one ``.npz`` (no pickles). ``solve``
reads such a file and prints the final BA's status and ATE (Sim(3), % of the path) for
each ``--set`` of ``final_ba`` options, next to the preset's.

Why offline: the tracker's output on the rotation presets depends on the CPU. OpenCV's
IPP kernels (``cv2.ipp``) take another code path per instruction set, and a last-bit
difference in one of the calls of the KLT front end grows, over 90 frames of turning, into
other tracks. The final BA on a fixed set of tracks is ours (bit-identical across CPUs in Rust,
numpy's linear algebra around it) and repeatable, so its tests read captured inputs.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Dict, List

import numpy as np

import mambavo.odometry as odometry_module
from mambavo import Odometry
from mambavo.config import Config
from mambavo.data.synthetic import make_sequence
from mambavo.eval import Trajectory, ate
from mambavo.final_ba import TrackHistory, refine_poses


def capture(seed: int, width: int, height: int, motion: str, frames: int) -> Dict[str, np.ndarray]:
    """The final BA's inputs of one ``anchored_ba`` run, as arrays."""
    seq = make_sequence(seed, frames, width=width, height=height, motion=motion,
                        scene="boxes", noise=1.0)
    seen: List[tuple] = []
    real = odometry_module.refine_poses

    def spy(history, T_cw, K, cfg):
        seen.append((history.to_arrays(), {k: v.copy() for k, v in T_cw.items()},
                     np.asarray(K, np.float64)))
        return real(history, T_cw, K, cfg)

    odometry_module.refine_poses = spy
    try:
        odo = Odometry(camera=seq.camera, preset="anchored_ba")
        for f in seq:
            odo.track(f.image, f.timestamp)
        res = odo.finish()
    finally:
        odometry_module.refine_poses = real
    if not seen:
        raise RuntimeError("the run did not reach the final BA")
    arrays, T_cw, K = seen[-1]
    gt = seq.ground_truth
    keys = np.array(sorted(T_cw), np.int64)
    arrays.update(T_keys=keys, T_cw=np.array([T_cw[k] for k in keys]), K=K,
                  gt_T_wc=gt.matrices, gt_timestamps=gt.timestamps,
                  run_ate=np.array(ate(gt, res.trajectory).rmse / gt.path_length))
    return arrays


def load(path: str):
    """``(history, T_cw, K, ground truth)`` of a file :func:`capture` wrote."""
    with np.load(path, allow_pickle=False) as f:
        a = {k: f[k] for k in f.files}
    T_cw = {int(k): T for k, T in zip(a["T_keys"], a["T_cw"])}
    return (TrackHistory.from_arrays(a), T_cw, a["K"],
            Trajectory(a["gt_T_wc"], a["gt_timestamps"]))


def ate_of(result, gt: Trajectory) -> float:
    """ATE (Sim(3)) of a refine_poses result over every frame, relative to the path;
    NaN when it did not refine them all."""
    if len(result.T_cw) != len(gt):
        return float("nan")
    T_wc = np.linalg.inv(np.array([result.T_cw[i] for i in range(len(gt))]))
    return ate(gt, Trajectory(T_wc, gt.timestamps)).rmse / gt.path_length


def _parse_set(items: List[str]) -> Dict[str, object]:
    out: Dict[str, object] = {}
    for item in items:
        name, _, value = item.partition("=")
        low = value.lower()
        out[name] = (low == "true") if low in ("true", "false") else float(value) \
            if any(c in value for c in ".e") else int(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("--seed", type=int, default=9)
    c.add_argument("--width", type=int, default=640)
    c.add_argument("--height", type=int, default=480)
    c.add_argument("--motion", default="rotation")
    c.add_argument("--frames", type=int, default=90)
    c.add_argument("--out", required=True)
    s = sub.add_parser("solve")
    s.add_argument("path")
    s.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="final_ba options for one more solve (repeat for several)")
    args = ap.parse_args()
    if args.cmd == "capture":
        arrays = capture(args.seed, args.width, args.height, args.motion, args.frames)
        np.savez_compressed(args.out, **arrays)
        print(f"{args.out}: {len(arrays['frame_index'])} frames, {len(arrays['ids'])} "
              f"observations; the run's ATE {100 * float(arrays['run_ate']):.2f} % of the path")
        return
    history, T_cw, K, gt = load(args.path)
    cfg = Config.from_preset("anchored_ba").final_ba
    for label, over in [("anchored_ba", {})] + [(item, _parse_set([item])) for item in args.set]:
        r = refine_poses(history, T_cw, K, replace(cfg, **over))
        print(f"{label:40s} {r.status:28s} ATE {100 * ate_of(r, gt):.2f} % of the path")


if __name__ == "__main__":
    main()
