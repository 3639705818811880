"""``mambavo train``: arguments and the command (used by :mod:`mambavo.cli`)."""

from __future__ import annotations

import argparse
import json
from typing import Any, Dict

__all__ = ["add_arguments", "run", "config_from_args"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .config import preset_names

    p.add_argument("--preset", default="default", choices=preset_names(),
                   help="training preset (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps")
    p.add_argument("--pretrain-steps", type=int, default=None,
                   help="of which GIM matcher pre-training steps")
    p.add_argument("--out", required=True, help="output folder (log.csv, last.pt, model.pt)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                   help="stop (with a checkpoint) at STEP of the --steps schedule")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="warm start: network weights from CKPT (model.pt or last.pt)")
    p.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--val-every", type=int, default=None)
    p.add_argument("--ckpt-every", type=int, default=None)
    p.add_argument("--tartanair", default=None, metavar="ROOT",
                   help="train on the TartanAir trajectories under ROOT")
    p.add_argument("--no-tap", action="store_true", help="ablation: no g and no Λ")
    p.add_argument("--no-grad-weight", action="store_true", help="ablation: g = 1")
    p.add_argument("--no-history-balance", action="store_true", help="ablation: Λ = 1")
    amp = p.add_mutually_exclusive_group()
    amp.add_argument("--amp", action="store_true",
                     help="bfloat16 autocast of the networks (CPU or CUDA)")
    amp.add_argument("--no-amp", action="store_true", help="no bfloat16 autocast")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any option, section__field=VALUE (VALUE parsed as JSON if it can be)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--plot", action="store_true", help="write OUT/loss.png at the end")


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def config_from_args(args: argparse.Namespace):
    from .config import TrainConfig

    over: Dict[str, Any] = {}
    for name, key in (("steps", "steps"), ("pretrain_steps", "pretrain_steps"),
                      ("device", "device"), ("seed", "seed"), ("threads", "threads"),
                      ("val_every", "val_every"), ("ckpt_every", "ckpt_every")):
        v = getattr(args, name)
        if v is not None:
            over[key] = v
    if args.tartanair:
        over["data__source"] = "tartanair"
        over["data__tartanair_root"] = args.tartanair
    if args.no_tap or args.no_grad_weight:
        over["tap__grad_weight"] = False
    if args.no_tap or args.no_history_balance:
        over["tap__history_balance"] = False
    if args.amp:
        over["amp"] = True
    if args.no_amp:
        over["amp"] = False
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        over[k.strip()] = _value(v)
    return TrainConfig.from_preset(args.preset, **over)


def run(args: argparse.Namespace) -> int:
    from .trainer import Trainer

    cfg = config_from_args(args)
    trainer = Trainer(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                      init_from=args.init)
    if trainer.is_main and trainer.init_missing:
        print(f"init: {len(trainer.init_missing)} tensors not in {args.init}, kept as "
              f"initialised: {', '.join(trainer.init_missing[:8])}")
    try:
        if args.stop_at is not None and args.stop_at < 1:
            raise ValueError(f"--stop-at must be >= 1, got {args.stop_at}")
        trainer.train(args.stop_at)
        if trainer.is_main:
            last = trainer.history[-1] if trainer.history else {}
            print(f"step {trainer.step}: loss {last.get('loss', float('nan'))}, "
                  f"val ATE {last.get('val_ate', 'n/a')}; checkpoint {trainer.out / 'model.pt'}")
            if args.plot and trainer.log_path.is_file():
                from .plot import plot_losses

                plot_losses(trainer.log_path, trainer.out / "loss.png")
    finally:
        trainer.close()
    return 0
