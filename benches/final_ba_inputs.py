"""Captures what the final BA (``mambavo.final_ba.refine_poses``) gets from a run, and
solves it again under other settings, offline.

    python benches/final_ba_inputs.py capture --seed 9 --out tests/data/final_ba_turns_seed9.npz
    python benches/final_ba_inputs.py capture --seed 2 --width 320 --height 240 \\
        --rates 0.21 0.73 0.3 --out fr1_360_seed2.npz
    python benches/final_ba_inputs.py solve tests/data/final_ba_turns_seed9.npz \\
        --set track_cauchy_px=0 --set reweigh_left_out=false --set 'global_drift_deg=[]'

``capture`` runs the ``anchored_ba`` preset on a synthetic sequence of the generator
(default: the 2.2 rad/s rotation preset, 90 frames at 640x480, the test suite's
settings) and writes the final BA's inputs (:func:`mambavo.final_ba.inputs_to_arrays`:
the tracker's history, its poses ``T_cw``, the intrinsics) and the ground truth to one
``.npz`` (no pickles). ``solve``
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
import dataclasses
import json
from typing import Dict, List, Optional, Sequence

import numpy as np

import mambavo.odometry as odometry_module
from mambavo import Odometry
from mambavo.config import Config
from mambavo.data.synthetic import make_sequence
from mambavo.eval import Trajectory, ate
from mambavo.final_ba import inputs_to_arrays, read_inputs, refine_poses, refined_trajectory
from _overrides import add_override_argument, parse_overrides


def capture(seed: int, width: int, height: int, motion: str, frames: int,
            rates: Optional[Sequence[float]] = None,
            supersample: int = 1,
            overrides: Optional[Dict[str, object]] = None) -> Dict[str, np.ndarray]:
    """The final BA's inputs of one ``anchored_ba`` run, as arrays (``rates``: the
    generator's (translation m/s, yaw rad/s, pitch/roll rad) instead of the motion's;
    ``supersample``: the generator's rays per pixel side; ``overrides``: configuration
    overrides on top of the preset, e.g. ``{"frontend__max_features": 2000}``)."""
    seq = make_sequence(seed, frames, width=width, height=height, motion=motion,
                        scene="boxes", noise=1.0, rates=rates, supersample=supersample)
    seen: List[Dict[str, np.ndarray]] = []
    real = odometry_module.refine_poses

    def spy(history, T_cw, K, cfg):
        seen.append(inputs_to_arrays(history, T_cw, K))     # copies: finish() writes T_cw
        return real(history, T_cw, K, cfg)

    odometry_module.refine_poses = spy
    try:
        odo = Odometry(camera=seq.camera, preset="anchored_ba", **(overrides or {}))
        for f in seq:
            odo.track(f.image, f.timestamp)
        res = odo.finish()
    finally:
        odometry_module.refine_poses = real
    if not seen:
        raise RuntimeError("the run did not reach the final BA")
    gt = seq.ground_truth
    return dict(seen[-1], gt_T_wc=gt.matrices, gt_timestamps=gt.timestamps,
                run_ate=np.array(ate(gt, res.trajectory).rmse / gt.path_length))


def truth_poses(gt: Trajectory) -> Dict[int, np.ndarray]:
    """The ground truth's ``T_cw`` by frame index (the final BA keeps its start's scale,
    and the ATE aligns by a similarity, so the tracker's scale does not matter)."""
    return dict(enumerate(np.linalg.inv(np.asarray(gt.matrices, np.float64))))


def ate_of(result, gt: Trajectory) -> float:
    """ATE (Sim(3)) of a refine_poses result over every frame, relative to the path;
    NaN when it did not refine them all."""
    trajectory = refined_trajectory(result, gt.timestamps)
    if trajectory is None:
        return float("nan")
    return ate(gt, trajectory).rmse / gt.path_length


def _final_ba_config(item: str):
    """``anchored_ba``'s final_ba with one ``NAME=JSON`` option changed, through the
    configuration's own overrides (an unknown name or a bad value raises)."""
    if "=" not in item:
        raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
    name, value = item.split("=", 1)
    return Config.from_preset("anchored_ba", **{f"final_ba__{name.strip()}":
                                               json.loads(value)}).final_ba


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("--seed", type=int, default=9)
    c.add_argument("--width", type=int, default=640)
    c.add_argument("--height", type=int, default=480)
    c.add_argument("--motion", default="rotation")
    c.add_argument("--frames", type=int, default=90)
    c.add_argument("--rates", type=float, nargs=3, default=None,
                   metavar=("M_PER_S", "YAW_RAD_PER_S", "PITCH_ROLL_RAD"),
                   help="the generator's rates (e.g. 0.21 0.73 0.3: TUM fr1/360's)")
    c.add_argument("--supersample", type=int, default=1, metavar="S",
                   help="render S x S rays per pixel, averaged (the generator's option)")
    add_override_argument(c, "frontend__max_features=2000")
    c.add_argument("--out", required=True)
    s = sub.add_parser("solve")
    s.add_argument("path")
    s.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="final_ba options for one more solve (repeat for several)")
    s.add_argument("--truth-start", action="store_true",
                   help="also solve from the ground-truth poses (the tracks' floor: no "
                        "global start, no drift hypotheses)")
    args = ap.parse_args()
    if args.cmd == "capture":
        overrides = parse_overrides(args.override, c)
        arrays = capture(args.seed, args.width, args.height, args.motion, args.frames,
                         args.rates, args.supersample, overrides)
        np.savez_compressed(args.out, **arrays)
        print(f"{args.out}: {len(arrays['frame_index'])} frames, {len(arrays['ids'])} "
              f"observations; the run's ATE {100 * float(arrays['run_ate']):.2f} % of the path")
        return
    history, T_cw, K, gt = read_inputs(args.path)
    configs = [("anchored_ba", Config.from_preset("anchored_ba").final_ba)]
    configs += [(item, _final_ba_config(item)) for item in args.set]
    for label, cfg in configs:
        r = refine_poses(history, T_cw, K, cfg)
        print(f"{label:40s} {r.status:28s} ATE {100 * ate_of(r, gt):.2f} % of the path "
              f"(final cost {r.final_cost:.1f})")
    if args.truth_start:
        cfg = dataclasses.replace(configs[0][1], global_start=False, global_drift_deg=())
        r = refine_poses(history, truth_poses(gt), K, cfg)
        print(f"{'from the true poses':40s} {r.status:28s} ATE {100 * ate_of(r, gt):.2f} % "
              f"of the path (final cost {r.final_cost:.1f}; {r.edges} observations, "
              f"{r.points} points)")


if __name__ == "__main__":
    main()
