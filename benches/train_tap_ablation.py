"""TAP on/off at equal steps (the paper's Fig. 3 at our scale): validation ATE vs step.

    python benches/train_tap_ablation.py --preset tiny --steps 80 --val-every 10 \
        --out out/tap_ablation
    # the run behind benches/results/tap_ablation.md (4 variants x 2 seeds, 300 steps):
    python benches/train_tap_ablation.py --preset tiny --steps 300 --val-every 50 \
        --val-sequences 4 --set data__val_frames=17 --set data__train_sequences=4 \
        --set data__frames=24 --variants all --seeds 0,1 --out out/tap_ablation300

    # merge finished runs (e.g. seeds 0-2 and 3-4 in two folders) into one plot and table:
    python benches/train_tap_ablation.py --report out/tap_ablation1000 \
        out/tap_ablation1000_s34 --late-from 500 --out benches/results/tap_ablation_1000

Runs the same preset, seed and data with TAP (g and Λ), without g, without Λ and with
neither, one after the other in this process (for each seed of ``--seeds``), then plots
``val_ate`` of each log (several seeds: their mean, with the per-seed curves faint) and
writes ``summary.json`` (``{seed: {variant: [[step, val_ate], ...]}}``, rewritten after
every run, so a killed run keeps what finished) and ``summary.md`` (a table).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

from mambavo.train.config import TrainConfig
from mambavo.train.plot import plot_validation, read_log
from mambavo.train.trainer import Trainer

VARIANTS = {
    "TAP (g + Λ)": {},
    "no g": {"tap__grad_weight": False},
    "no Λ": {"tap__history_balance": False},
    "neither": {"tap__grad_weight": False, "tap__history_balance": False},
}


def _dirname(name: str) -> str:
    return name.replace(" ", "_").replace("(", "").replace(")", "").replace("+", "")


def _table(summary, variants) -> str:
    """Markdown: per variant and validation step, mean ± half-range over the seeds."""
    seeds = list(summary)
    steps = sorted({s for sd in summary.values() for v in sd.values() for s, _ in v})
    head = "| variant | " + " | ".join(str(s) for s in steps) + " |"
    lines = [head, "|---" * (len(steps) + 1) + "|"]
    for name in variants:
        cells = []
        for st in steps:
            vals = [dict(map(tuple, summary[sd][name]))[st] for sd in seeds
                    if name in summary[sd] and st in dict(map(tuple, summary[sd][name]))]
            if not vals:
                cells.append("")
            elif len(vals) == 1:
                cells.append(f"{vals[0]:.4f}")
            else:
                cells.append(f"{np.mean(vals):.4f} ({min(vals):.4f}–{max(vals):.4f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _seed_dirs(folder: Path, seeds):
    return {s: folder / (f"seed{s}" if (folder / f"seed{s}").is_dir() else "") for s in seeds}


def report(folders, late_from: int, out: Path) -> str:
    """Merge the runs of ``folders`` (outputs of this script): ``out``.png (mean curves and
    per-seed curves), ``out``.json (curves and statistics) and a markdown table (returned
    and written to ``out``.md): per variant, the validation ATE averaged over the
    validations at steps >= ``late_from`` (mean ± std over seeds), the same for the
    PnP-only poses, the last validation, and means of training terms over the last 200
    steps; then the per-seed paired difference to 'neither'."""
    runs = {}                                          # variant -> {seed: log rows}
    cfg = None
    for folder in map(Path, folders):
        summ = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        cfg = cfg or summ["config"]
        for seed, per in summ["val_ate"].items():
            d = _seed_dirs(folder, [seed])[seed]
            for name in per:
                with open(d / _dirname(name) / "log.csv", newline="", encoding="utf-8") as f:
                    runs.setdefault(name, {})[seed] = list(csv.DictReader(f))
    names = [n for n in VARIANTS if n in runs]
    stats, curves = {}, {}
    for name in names:
        st = {}
        for seed, rows in runs[name].items():
            val = [(int(r["step"]) + 1, float(r["val_ate"]), float(r["val_ate_init"]))
                   for r in rows if r.get("val_ate", "") != ""]
            late = [v for v in val if v[0] >= late_from]
            tail = rows[-200:]

            def mean(key):
                xs = [float(r[key]) for r in tail if r.get(key, "") != ""]
                return float(np.mean(xs)) if xs else float("nan")
            st[seed] = {"late_ate": float(np.mean([v[1] for v in late])),
                        "late_ate_init": float(np.mean([v[2] for v in late])),
                        "final_ate": val[-1][1], "pose": mean("loss_pose"),
                        "match_hat": mean("loss_match_hat"), "epe": mean("epe"),
                        "g": mean("grad_weight"), "lambda": mean("lambda"),
                        "pnp_ok": mean("pnp_ok"), "num_matches": mean("num_matches")}
            curves.setdefault(name, {})[seed] = [[s, a] for s, a, _ in val]
        stats[name] = st

    def ms(name, key, p=4):
        xs = [v[key] for v in stats[name].values()]
        sd = float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0
        return f"{np.mean(xs):.{p}f} ± {sd:.{p}f}"
    seeds = sorted({s for st in stats.values() for s in st}, key=int)
    lines = [f"| variant | val ATE, steps ≥ {late_from} (m) | PnP-only ATE, same (m) | "
             f"last val ATE (m) | per seed {'/'.join(seeds)} (steps ≥ {late_from}) | "
             "L_pose | L̂_match | EPE after Δp (px) | g | Λ |", "|---" * 10 + "|"]
    for name in names:
        per = " / ".join(f"{stats[name][s]['late_ate']:.4f}" for s in seeds
                         if s in stats[name])
        lines.append(f"| {name} | {ms(name, 'late_ate')} | {ms(name, 'late_ate_init')} | "
                     f"{ms(name, 'final_ate')} | {per} | {ms(name, 'pose')} | "
                     f"{ms(name, 'match_hat', 3)} | {ms(name, 'epe', 2)} | "
                     f"{np.mean([v['g'] for v in stats[name].values()]):.3g} | "
                     f"{np.mean([v['lambda'] for v in stats[name].values()]):.3g} |")
    lines.append("")
    lines.append("(mean ± std over seeds; L_pose, L̂_match, EPE, g, Λ: means over the last "
                 "200 training steps)")
    if "neither" in stats:
        lines.append("")
        for name in names:
            if name == "neither":
                continue
            common = [s for s in seeds if s in stats[name] and s in stats["neither"]]
            d = [stats[name][s]["late_ate"] - stats["neither"][s]["late_ate"] for s in common]
            better = sum(x < 0 for x in d)
            lines.append(f"- {name} − neither, per seed: "
                         + " / ".join(f"{x:+.4f}" for x in d)
                         + f" m (mean {np.mean(d):+.4f}; lower in {better} of {len(d)})")
    text = "\n".join(lines) + "\n"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    logs = {}
    for folder in map(Path, folders):
        summ = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        for seed, per in summ["val_ate"].items():
            for name in per:
                logs.setdefault(name, []).append(
                    _seed_dirs(folder, [seed])[seed] / _dirname(name) / "log.csv")
    plot_validation({n: logs[n] for n in names}, out.with_suffix(".png"),
                    title=f"preset {cfg['preset']}, {cfg['steps']} steps: validation ATE "
                          f"(mean of {len(seeds)} seeds)")
    out.with_suffix(".json").write_text(json.dumps(
        {"config": cfg, "late_from": late_from, "val_ate": curves, "stats": stats},
        indent=1, ensure_ascii=False), encoding="utf-8")
    out.with_suffix(".md").write_text(text, encoding="utf-8")
    return text


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--val-every", type=int, default=10)
    p.add_argument("--val-sequences", type=int, default=2)
    p.add_argument("--variants", default="TAP (g + Λ),neither",
                   help="comma-separated names of %s, or 'all'" % list(VARIANTS))
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default: 0)")
    p.add_argument("--out", default="out/tap_ablation")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    p.add_argument("--report", nargs="+", default=None, metavar="DIR",
                   help="merge finished output folders instead of training (see above)")
    p.add_argument("--late-from", type=int, default=0,
                   help="--report: average the validations at steps >= this")
    a = p.parse_args()
    if a.report:
        print(report(a.report, a.late_from, Path(a.out)))
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    variants = list(VARIANTS) if a.variants == "all" else a.variants.split(",")
    seeds = [int(s) for s in a.seeds.split(",")]
    logs = {name: [] for name in variants}
    summary, seconds = {}, {}
    for seed in seeds:
        summary[str(seed)] = {}
        for name in variants:
            cfg = TrainConfig.from_preset(a.preset, steps=a.steps, val_every=a.val_every,
                                          threads=1, data__val_sequences=a.val_sequences,
                                          seed=seed, **{**extra, **VARIANTS[name]})
            d = out / (f"seed{seed}" if len(seeds) > 1 else "") / _dirname(name)
            t0 = time.perf_counter()
            tr = Trainer(cfg, d, progress=False)
            tr.train()
            seconds[f"{seed}/{name}"] = round(time.perf_counter() - t0, 1)
            logs[name].append(tr.log_path)
            curve = [[int(r["step"]) + 1, float(r["val_ate"])] for r in read_log(tr.log_path)
                     if r.get("val_ate", "") != ""]
            summary[str(seed)][name] = curve
            print(f"seed {seed} {name} ({seconds[f'{seed}/{name}']} s) val ATE:",
                  ["%d: %.4f" % (s, v) for s, v in curve], flush=True)
            (out / "summary.json").write_text(json.dumps(
                {"config": {"preset": a.preset, "steps": a.steps, "val_every": a.val_every,
                            "val_sequences": a.val_sequences, "set": extra},
                 "seconds": seconds, "val_ate": summary}, indent=1, ensure_ascii=False),
                encoding="utf-8")
    seed_txt = f"seed {seeds[0]}" if len(seeds) == 1 else f"mean of seeds {a.seeds}"
    plot_validation({k: v if len(v) > 1 else v[0] for k, v in logs.items()},
                    out / "tap_ablation.png",
                    title=f"preset {a.preset}, {a.steps} steps: validation ATE ({seed_txt})")
    (out / "summary.md").write_text(_table(summary, variants), encoding="utf-8")
    print(_table(summary, variants))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
