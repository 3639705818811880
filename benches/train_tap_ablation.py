"""TAP on/off at equal steps (the paper's Fig. 3 at our scale): validation ATE vs step.

    python benches/train_tap_ablation.py --preset tiny --steps 80 --val-every 10 \
        --out out/tap_ablation

Runs the same preset, seed and data with TAP (g and Λ), without g, without Λ and with
neither, one after the other in this process, then plots ``val_ate`` of each log.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mambavo.train.config import TrainConfig
from mambavo.train.plot import plot_validation
from mambavo.train.trainer import Trainer

VARIANTS = {
    "TAP (g + Λ)": {},
    "no g": {"tap__grad_weight": False},
    "no Λ": {"tap__history_balance": False},
    "neither": {"tap__grad_weight": False, "tap__history_balance": False},
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--val-every", type=int, default=10)
    p.add_argument("--val-sequences", type=int, default=2)
    p.add_argument("--variants", default="TAP (g + Λ),neither")
    p.add_argument("--out", default="out/tap_ablation")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    a = p.parse_args()
    out = Path(a.out)
    extra = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    logs, finals = {}, {}
    for name in a.variants.split(","):
        cfg = TrainConfig.from_preset(a.preset, steps=a.steps, val_every=a.val_every,
                                      threads=1, data__val_sequences=a.val_sequences,
                                      **extra, **VARIANTS[name])
        d = out / name.replace(" ", "_").replace("(", "").replace(")", "").replace("+", "")
        tr = Trainer(cfg, d, progress=False)
        rows = tr.train()
        logs[name] = tr.log_path
        finals[name] = [r.get("val_ate") for r in rows if "val_ate" in r]
        print(name, "val ATE:", ["%.4f" % v for v in finals[name]], flush=True)
    plot_validation(logs, out / "tap_ablation.png",
                    title=f"preset {a.preset}: validation ATE, TAP on/off")
    (out / "summary.json").write_text(json.dumps(finals, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
