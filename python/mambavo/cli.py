"""The `mambavo` command line: `mambavo selfcheck | eval | run | demo ...`.

Subcommands import their modules lazily, so `mambavo --help` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence


def _selfcheck(args: argparse.Namespace) -> int:
    from mambavo.selfcheck import main

    return main(seed=args.seed)


def _eval(args: argparse.Namespace) -> int:
    from mambavo.eval.cli import run

    return run(args)


def _run(args: argparse.Namespace) -> int:
    from mambavo.run_cli import run_command

    return run_command(args)


def _demo(args: argparse.Namespace) -> int:
    from mambavo.run_cli import demo_command

    return demo_command(args)


def _train(args: argparse.Namespace) -> int:
    from mambavo.train.cli import run

    return run(args)


def _vocab(args: argparse.Namespace) -> int:
    from mambavo.loop.train_vocabulary import vocab_command

    return vocab_command(args)


def build_parser() -> argparse.ArgumentParser:
    from mambavo import __version__

    parser = argparse.ArgumentParser(prog="mambavo", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"mambavo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    check = sub.add_parser("selfcheck", help="check the installation (Rust core vs torch)")
    check.add_argument("--seed", type=int, default=0)
    check.set_defaults(handler=_selfcheck)

    ev = sub.add_parser("eval", help="ATE/RPE of an estimated trajectory against ground truth")
    from mambavo.eval.cli import add_arguments

    add_arguments(ev)
    ev.set_defaults(handler=_eval)

    from mambavo.run_cli import add_demo_arguments, add_run_arguments

    run = sub.add_parser("run", help="visual odometry on a sequence (trajectory, ATE/RPE)")
    add_run_arguments(run)
    run.set_defaults(handler=_run)
    demo = sub.add_parser("demo", help="visual odometry on a synthetic sequence made on the fly")
    add_demo_arguments(demo)
    demo.set_defaults(handler=_demo)

    from mambavo.train.cli import add_arguments as add_train_arguments

    train = sub.add_parser("train", help="train GIM + GMM through the differentiable BA (TAP)")
    add_train_arguments(train)
    train.set_defaults(handler=_train)

    from mambavo.loop.train_vocabulary import add_build_arguments

    vocab = sub.add_parser("vocab", help="ORB vocabulary for loop closure (place recognition)")
    vocab_sub = vocab.add_subparsers(dest="vocab_command", required=True, metavar="ACTION")
    vocab_build = vocab_sub.add_parser("build", help="train a vocabulary tree on images, folders or sequences")
    add_build_arguments(vocab_build)
    vocab_build.set_defaults(handler=_vocab)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
