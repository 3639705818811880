"""Arguments and handlers of ``mambavo run`` and ``mambavo demo`` (logic: `mambavo.run`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import FRONTENDS, PRESETS, REFINEMENTS

__all__ = ["add_run_arguments", "add_demo_arguments", "run_command", "demo_command"]


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESETS), default="default",
                        help="configuration preset (default: default)")
    parser.add_argument("--frontend", choices=FRONTENDS, default=None,
                        help="feature front end (default: the preset's, klt)")
    parser.add_argument("--refine", choices=REFINEMENTS, default=None,
                        help="match refinement: none (robust BA with the matcher weights) or gmm (the GMM of the shipped weights)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="PATH",
                        help="a sequence folder or video (any format load_sequence reads)")
    _common(parser)
    parser.add_argument("--loop-closure", action="store_true",
                        help="MambaVO++ loop closure (ORB bag-of-words, PnP-verified Sim(3) loops, pose graph; background thread)")
    parser.add_argument("--stride", type=int, default=1, metavar="N",
                        help="use every N-th frame (default 1)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="stop after N frames")
    parser.add_argument("--use-depth", action="store_true",
                        help="pass the sequence's depth maps (RGB-D) to the tracker")
    parser.add_argument("--out", default="trajectory.txt", metavar="TRAJ.txt",
                        help="trajectory file to write (default trajectory.txt)")
    parser.add_argument("--format", choices=("tum", "kitti"), default="tum",
                        help="trajectory file format (default tum)")
    parser.add_argument("--plot", default=None, metavar="TRAJ.png",
                        help="evaluation plot (default: next to --out when there is ground "
                             "truth)")
    parser.add_argument("--save-map", default=None, metavar="DIR",
                        help="write points.ply, keyframes.txt and trajectory.txt to DIR")
    parser.add_argument("--viz", action="store_true",
                        help="stream to rerun (needs the viz extra)")


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    _common(parser)
    parser.add_argument("--frames", type=int, default=150, help="sequence length (default 150)")
    parser.add_argument("--seed", type=int, default=3, help="scene and trajectory seed")
    parser.add_argument("--out-dir", default="mambavo_demo", metavar="DIR",
                        help="where demo_trajectory.txt and demo.png go (default mambavo_demo)")


def _overrides(args) -> dict:
    out = {}
    if args.frontend is not None:
        out["frontend"] = args.frontend
    if args.refine is not None:
        out["refine"] = args.refine
    if getattr(args, "loop_closure", False):
        out["loop_closure"] = True
    return out


def _fail(msg: str) -> int:
    print(f"mambavo: error: {msg}", file=sys.stderr)
    return 1


def _print_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def run_command(args: argparse.Namespace) -> int:
    from .config import Config
    from .data import load_sequence
    from .eval.io import write_trajectory
    from .run import evaluate_run, format_report, plot_run, run_sequence, save_map

    if args.stride < 1:
        return _fail(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        return _fail(f"--max-frames must be >= 1, got {args.max_frames}")
    try:
        cfg = Config.from_preset(args.preset, **_overrides(args))
    except ValueError as exc:
        return _fail(str(exc))
    try:
        seq = load_sequence(args.path, stride=args.stride)
    except (OSError, ValueError) as exc:
        return _fail(f"cannot read the sequence: {exc}")
    try:
        report = run_sequence(seq, cfg, max_frames=args.max_frames, progress=not args.quiet,
                              viz=args.viz, use_depth=args.use_depth, warn=_print_warning)
    except (ImportError, ValueError) as exc:  # a missing extra, or unusable weights
        return _fail(str(exc))
    write_trajectory(args.out, report.result.trajectory, args.format)
    print(f"trajectory ({len(report.result.trajectory)} poses) written to {args.out}")
    if report.ground_truth is not None:
        evaluate_run(report)
    print(format_report(report))
    if report.skipped:
        print(f"{len(report.skipped)} frame(s) skipped: " + ", ".join(report.skipped))
    plot = args.plot
    if plot is None and report.metrics:
        plot = str(Path(args.out).with_suffix(".png"))
    if plot and report.metrics:
        try:
            plot_run(report, plot)
            print(f"plot written to {plot}")
        except ImportError as exc:
            print(f"no plot: {exc}", file=sys.stderr)
    elif args.plot:
        print("no plot: the sequence has no ground truth", file=sys.stderr)
    if args.save_map:
        d = save_map(report, args.save_map)
        print(f"map written to {d}")
    return 0


def demo_command(args: argparse.Namespace) -> int:
    from .run import format_report, plot_run, run_demo

    if args.frames < 30:
        return _fail(f"--frames must be >= 30, got {args.frames}")
    try:
        report = run_demo(args.out_dir, frames=args.frames, seed=args.seed, preset=args.preset,
                          frontend=args.frontend, progress=not args.quiet,
                          refine=args.refine)
    except ValueError as exc:
        return _fail(str(exc))
    print(f"mambavo demo: synthetic room, {report.frames} frames at 320x240 "
          f"(seed {args.seed})")
    print(format_report(report))
    out = Path(args.out_dir)
    print(f"trajectory written to {out / 'demo_trajectory.txt'}")
    try:
        plot_run(report, out / "demo.png")
        print(f"plot written to {out / 'demo.png'}")
    except ImportError as exc:
        print(f"no plot: {exc}", file=sys.stderr)
    return 0
