"""Plots of training logs (matplotlib, imported lazily)."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Dict, List, Mapping, Sequence, Union

__all__ = ["read_log", "plot_losses", "plot_validation"]

PathLike = Union[str, "os.PathLike[str]"]


def read_log(path: PathLike) -> List[Dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _series(rows, key, phase=None):
    xs, ys = [], []
    for r in rows:
        if phase is not None and r.get("phase") != phase:
            continue
        v = r.get(key, "")
        if v not in ("", None):
            xs.append(int(r["step"]))
            ys.append(float(v))
    return xs, ys


def _smooth(ys: Sequence[float], n: int) -> List[float]:
    out, acc = [], []
    for y in ys:
        acc.append(y)
        if len(acc) > n:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out


def plot_losses(log: PathLike, png: PathLike, smooth: int = 20, title: str = "") -> Path:
    """Loss curves of a ``log.csv`` (raw, faint, and a running mean over ``smooth``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(log)
    fig, axes = plt.subplots(1, 4, figsize=(20, 4))
    for ax, keys, phase in ((axes[0], ("loss_matcher",), "pretrain"),
                            (axes[1], ("loss_pose", "loss_match_hat"), "joint"),
                            (axes[2], ("lambda", "grad_weight"), "joint"),
                            (axes[3], ("epe_init", "epe"), "joint")):
        for key in keys:
            xs, ys = _series(rows, key, phase)
            if xs:
                line, = ax.plot(xs, ys, alpha=0.25)
                ax.plot(xs, _smooth(ys, smooth), color=line.get_color(), label=key)
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
        ax.grid(alpha=0.3)
    axes[3].set_title("GMM: end-point error before / after Δp (px)")
    axes[0].set_title("GIM pre-training (LoFTR losses)")
    axes[1].set_title("joint: eq. 10 pose, eq. 11 match")
    axes[1].set_yscale("log")
    axes[2].set_title("TAP: Λ (eq. 13) and g (eq. 12)")
    axes[2].set_yscale("log")
    xs, ys = _series(rows, "val_ate")
    if xs:
        ax2 = axes[1].twinx()
        ax2.plot(xs, ys, "k.-", label="val ATE (m)")
        ax2.set_ylabel("validation ATE, Sim(3) (m)")
        ax2.legend(loc="lower left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(png)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_validation(logs: Mapping[str, Union[PathLike, Sequence[PathLike]]], png: PathLike,
                    title: str = "") -> Path:
    """Validation ATE against step (steps done) for several runs (e.g. TAP on/off). A value
    of ``logs`` may be a list of logs (seeds of one variant): their mean is drawn, the
    single runs faint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, paths in logs.items():
        many = not isinstance(paths, (str, os.PathLike))
        curves = []
        for path in (paths if many else [paths]):
            xs, ys = _series(read_log(path), "val_ate")
            curves.append(([x + 1 for x in xs], ys))     # the log's step is 0-based
        if not many or len(curves) == 1:
            ax.plot(*curves[0], "o-", label=name)
            continue
        n = min(len(c[0]) for c in curves)
        xs = curves[0][0][:n]
        mean = np.mean([c[1][:n] for c in curves], 0)
        line, = ax.plot(xs, mean, "o-", label=f"{name} (mean of {len(curves)})")
        for cx, cy in curves:
            ax.plot(cx, cy, "-", color=line.get_color(), alpha=0.25, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("validation ATE, Sim(3) (m)")
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    out = Path(png)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
