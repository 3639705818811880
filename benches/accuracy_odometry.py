"""Accuracy of the odometry, every front end and refinement side by side (our Table 5).

    python benches/accuracy_odometry.py                        # everything, markdown table
    python benches/accuracy_odometry.py --frontends klt orb --synthetic-seeds 0 1
    python benches/accuracy_odometry.py --json out.json
    python benches/accuracy_odometry.py --preset anchored --frontends klt --refine none
    python benches/accuracy_odometry.py --preset anchored_ba --frontends klt --refine none \
        --skip-real --motions rotation --rotation-rates 0.21 0.73 0.3 --size 640 480 \
        --synthetic-seeds 0 1 2 3 4 5 6 7 8 9

Rows: the real development sequences in ``../shared/data/sequences`` (when present) and
synthetic sequences from :mod:`mambavo.data.synthetic` (320x240 or ``--size``, 90 frames, room with
boxes, noise sigma 1; slow, fast and rotation-heavy motion; seeds from the command line;
``--supersample 2``: 2 x 2 rays per pixel, averaged).
Columns: front end x refinement. Each cell: ATE RMSE after Sim(3) alignment over **all**
frames (``mambavo.eval.ate``, as ``evo_ape -as``), as metres and as % of the ground-truth
path length, and how many frames were placed. A configuration the installation cannot run
(e.g. ``refine='gmm'`` without weights) is reported as such, not skipped silently.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Dict, List

from mambavo.data import load_sequence
from mambavo.data.synthetic import make_sequence
from mambavo.eval import ate
from mambavo.odometry import Odometry
from _overrides import add_override_argument, parse_overrides
from _paths import shared_sequences

REAL = ["tartanair_189", "kitti06_0000-0050", "hololens_000"]
MOTIONS = ["slow", "fast", "rotation"]




def run_one(camera, frames, ground_truth, **overrides) -> Dict:
    t0 = time.perf_counter()
    try:
        odo = Odometry(camera=camera, **overrides)
    except NotImplementedError as exc:
        return {"error": str(exc).split(";")[0]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for f in frames:
            odo.track(f.image, f.timestamp)
        res = odo.finish()
    wall = time.perf_counter() - t0
    length = ground_truth.path_length
    try:
        a = ate(ground_truth, res.trajectory, align="sim3")
    except ValueError as exc:  # e.g. every frame at one position: no alignment possible
        return {"error": f"no ATE: {exc}", "placed": int(res.placed.sum()),
                "frames": len(frames)}
    return {"ate_m": float(a.rmse), "ate_pct": 100.0 * float(a.rmse) / length,
            "path_m": length, "placed": int(res.placed.sum()), "frames": len(frames),
            "keyframes": int(res.stats.get("keyframes", 0)),
            "reinitialisations": int(res.stats.get("reinitialisations", 0)),
            "top_ups": int(res.stats.get("top_ups", 0)),
            "fps": len(frames) / wall}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frontends", nargs="+", default=["klt", "orb", "sift", "learned"])
    p.add_argument("--preset", default="default", help="configuration preset, e.g. anchored")
    p.add_argument("--refine", nargs="+", default=["none", "gmm"])
    p.add_argument("--synthetic-seeds", type=int, nargs="*", default=[0, 1, 2])
    p.add_argument("--skip-real", action="store_true")
    p.add_argument("--motions", nargs="+", default=MOTIONS, choices=MOTIONS)
    p.add_argument("--rotation-rates", type=float, nargs=3, default=None,
                   metavar=("M_PER_S", "YAW_RAD_PER_S", "TILT_RAD"),
                   help="rates of the rotation-heavy walk instead of the preset's, e.g. "
                        "0.21 0.73 0.3 (TUM fr1/360's)")
    p.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"),
                   help="synthetic image size (the same 70 deg field of view)")
    p.add_argument("--supersample", type=int, default=1, metavar="S",
                   help="synthetic rendering with S x S rays per pixel, averaged (1: one "
                        "ray per pixel, which aliases fine texture; 2: as a sensor's "
                        "pixel area, README accuracy)")
    add_override_argument(p, "frontend__max_features=2000")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    overrides = parse_overrides(args.override, p)

    rows: List[tuple] = []
    root = shared_sequences()
    if root is not None and not args.skip_real:
        for name in REAL:
            if (root / name).is_dir():
                seq = load_sequence(root / name)
                rows.append((name, seq.camera, list(seq), seq.ground_truth))
    for motion in args.motions:
        rates = args.rotation_rates if motion == "rotation" else None
        label = motion if rates is None else f"{motion} {'/'.join(f'{v:g}' for v in rates)}"
        for seed in args.synthetic_seeds:
            seq = make_sequence(seed=seed, num_frames=90, width=args.size[0],
                                height=args.size[1],
                                motion=motion, scene="boxes", noise=1.0, rates=rates,
                                supersample=args.supersample)
            rows.append((f"synthetic {label} s{seed}", seq.camera,
                         [seq[i] for i in range(len(seq))], seq.ground_truth))

    configs = [(fe, rf) for fe in args.frontends for rf in args.refine]
    results: Dict[str, Dict[str, Dict]] = {}
    for name, camera, frames, gt in rows:
        results[name] = {}
        for fe, rf in configs:
            r = run_one(camera, frames, gt, preset=args.preset, frontend=fe, refine=rf,
                        **overrides)
            results[name][f"{fe}/{rf}"] = r
            msg = r.get("error") or (f"ATE {r['ate_m']:.3f} m ({r['ate_pct']:.2f} %), "
                                     f"{r['placed']}/{r['frames']} placed, {r['fps']:.1f} fps, "
                                     f"{r['top_ups']} top-ups")
            print(f"{name:28s} {fe}/{rf:5s} {msg}", flush=True)

    head = "| sequence | " + " | ".join(f"{fe} / {rf}" for fe, rf in configs) + " |"
    print("\n" + head)
    print("|---|" + "---|" * len(configs))
    for name, _, frames, gt in rows:
        cells = []
        for fe, rf in configs:
            r = results[name][f"{fe}/{rf}"]
            if "error" in r:
                cells.append("n/a" if "placed" not in r
                             else f"failed, {r['placed']}/{r['frames']}")
            else:
                cells.append(f"{r['ate_m']:.3f} m ({r['ate_pct']:.1f} %)"
                             + ("" if r["placed"] == r["frames"]
                                else f", {r['placed']}/{r['frames']}"))
        print(f"| {name} ({gt.path_length:.1f} m) | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
