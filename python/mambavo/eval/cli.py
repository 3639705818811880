"""``mambavo eval GT EST``: ATE and RPE of a trajectory against ground truth.

The main ``mambavo`` command calls :func:`add_arguments` on its ``eval`` sub-parser and
:func:`run` with the parsed arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

from .io import read_trajectory
from .metrics import ate, rpe

__all__ = ["add_arguments", "run", "evaluate"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``eval`` options on ``parser``."""
    parser.add_argument("gt", metavar="GT", help="ground-truth trajectory file")
    parser.add_argument("est", metavar="EST", help="estimated trajectory file")
    parser.add_argument("--format", choices=("auto", "tum", "kitti", "euroc"), default="auto",
                        help="file format; 'euroc' reads GT as an EuRoC csv and EST as TUM "
                             "(as evo_ape euroc); 'auto' detects each file (default)")
    parser.add_argument("--align", choices=("none", "se3", "sim3", "scale"), default="sim3",
                        help="Umeyama alignment of EST to GT before both metrics "
                             "(default sim3; evo: -a is se3, -as is sim3)")
    parser.add_argument("--rpe-delta", type=float, default=1, metavar="N",
                        help="RPE pair spacing (default 1)")
    parser.add_argument("--rpe-unit", choices=("frames", "m"), default="frames",
                        help="unit of --rpe-delta: frames or metres of path (default frames)")
    parser.add_argument("--max-diff", type=float, default=0.01, metavar="S",
                        help="max. timestamp difference for association, seconds (default 0.01)")
    parser.add_argument("--offset", type=float, default=0.0, metavar="S",
                        help="time offset added to EST stamps for association (default 0)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--plot", metavar="OUT.png", default=None,
                        help="write trajectory and error plots to this PNG file")


def evaluate(gt_path: str, est_path: str, *, format: str = "auto", align: str = "sim3",
             rpe_delta: float = 1, rpe_unit: str = "frames", max_diff: float = 0.01,
             offset: float = 0.0, plot: Optional[str] = None) -> dict:
    """Run the evaluation behind the command and return the JSON-ready report."""
    if format == "euroc":
        gt = read_trajectory(gt_path, "euroc")
        est = read_trajectory(est_path, None)
    elif format == "auto":
        gt, est = read_trajectory(gt_path, None), read_trajectory(est_path, None)
    else:
        gt, est = read_trajectory(gt_path, format), read_trajectory(est_path, format)
    common = dict(align=align, max_diff=max_diff, offset=offset)
    a_t = ate(gt, est, relation="translation", **common)
    a_r = ate(gt, est, relation="angle_deg", **common)
    r_t = rpe(gt, est, delta=rpe_delta, delta_unit=rpe_unit, relation="translation", **common)
    r_r = rpe(gt, est, delta=rpe_delta, delta_unit=rpe_unit, relation="angle_deg", **common)
    report = {
        "gt": str(gt_path), "est": str(est_path), "align": align,
        "max_diff": max_diff, "pairs": a_t.num_pairs,
        "alignment": a_t.alignment.as_dict(),
        "ate": {"translation": {"unit": a_t.unit, **a_t.stats.as_dict()},
                "rotation": {"unit": a_r.unit, **a_r.stats.as_dict()}},
        "rpe": {"delta": rpe_delta, "delta_unit": rpe_unit, "pairs": r_t.num_pairs,
                "translation": {"unit": r_t.unit, **r_t.stats.as_dict()},
                "rotation": {"unit": r_r.unit, **r_r.stats.as_dict()}},
    }
    if plot:
        from .plot import plot_evaluation

        plot_evaluation(a_t, plot, rpe_result=r_t,
                        title=f"{Path(est_path).name} vs {Path(gt_path).name} (align {align})")
        report["plot"] = str(plot)
    return report


def _text(report: dict) -> str:
    def row(name: str, s: dict) -> str:
        return (f"  {name:<12} rmse {s['rmse']:.6f}  mean {s['mean']:.6f}  "
                f"median {s['median']:.6f}  std {s['std']:.6f}  min {s['min']:.6f}  "
                f"max {s['max']:.6f}  [{s['unit']}]")

    al = report["alignment"]
    rp = report["rpe"]
    unit = "frames" if rp["delta_unit"] == "frames" else "m"
    lines = [
        f"reference: {report['gt']}",
        f"estimate:  {report['est']}",
        f"alignment: {report['align']} (scale {al['scale']:.6f})",
        f"ATE over {report['pairs']} pairs",
        row("translation", report["ate"]["translation"]),
        row("rotation", report["ate"]["rotation"]),
        f"RPE over {rp['pairs']} pairs, delta {rp['delta']:g} {unit}",
        row("translation", rp["translation"]),
        row("rotation", rp["rotation"]),
    ]
    if "plot" in report:
        lines.append(f"plot: {report['plot']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Execute ``mambavo eval``; returns the process exit status (0 on success)."""
    try:
        report = evaluate(args.gt, args.est, format=args.format, align=args.align,
                          rpe_delta=args.rpe_delta, rpe_unit=args.rpe_unit,
                          max_diff=args.max_diff, offset=args.offset, plot=args.plot)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"mambavo eval: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(_text(report))
    return 0
