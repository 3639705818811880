"""Evaluation plots (PNG): estimate against ground truth, top view and per axis; errors
over time. matplotlib is imported only when a plot is drawn (extra ``viz``)."""

from __future__ import annotations

import os
from typing import Optional, Union

import numpy as np

from .metrics import APEResult, RPEResult

__all__ = ["plot_evaluation", "top_view_axes"]


def _require_matplotlib():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError("plotting needs matplotlib: pip install 'mambavo[viz]' "
                          "(or pip install matplotlib)") from exc
    return Figure, FigureCanvasAgg


def top_view_axes(positions: np.ndarray) -> tuple:
    """The two world axes to draw in the top view: all but the one of least extent
    (z for z-up worlds such as TUM/EuRoC, y for camera-style worlds such as KITTI)."""
    extent = np.ptp(np.asarray(positions, dtype=np.float64), axis=0)
    drop = int(np.argmin(extent))
    return tuple(a for a in range(3) if a != drop)


def _time_axis(result) -> tuple:
    ts = result.est.timestamps
    if ts is None:
        return np.arange(len(result.est), dtype=np.float64), "frame"
    return ts - ts[0], "time [s]"


def plot_evaluation(ate_result: APEResult, path: Union[str, "os.PathLike[str]"],
                    rpe_result: Optional[RPEResult] = None, title: Optional[str] = None,
                    dpi: int = 110) -> None:
    """Write a PNG with the top view, the per-axis positions and the error over time.

    ``ate_result`` supplies the associated, aligned trajectories; ``rpe_result`` (same
    pair of trajectories) adds its errors to the error panel.
    """
    Figure, FigureCanvasAgg = _require_matplotlib()
    gt = ate_result.gt.positions
    est = ate_result.est.positions
    t, t_label = _time_axis(ate_result)
    names = "xyz"

    # Figure/canvas objects (not pyplot) keep matplotlib's global state untouched.
    fig = Figure(figsize=(12, 8), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(3, 2, width_ratios=(1.25, 1))
    ax_top = fig.add_subplot(gs[0:2, 0])
    a, b = top_view_axes(gt)
    ax_top.plot(gt[:, a], gt[:, b], "--", color="0.35", lw=1.2, label="ground truth")
    sc = ax_top.scatter(est[:, a], est[:, b], c=ate_result.errors, s=4, cmap="viridis",
                        label="estimate", zorder=3)
    ax_top.plot(est[:, a], est[:, b], "-", color="tab:blue", lw=0.6, alpha=0.6)
    ax_top.set_xlabel(f"{names[a]} [m]")
    ax_top.set_ylabel(f"{names[b]} [m]")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("top view (colour: ATE)")
    fig.colorbar(sc, ax=ax_top, shrink=0.8, label=f"ATE [{ate_result.unit}]")

    for k in range(3):
        ax = fig.add_subplot(gs[k, 1])
        ax.plot(t, gt[:, k], "--", color="0.35", lw=1.0, label="ground truth")
        ax.plot(t, est[:, k], "-", color="tab:blue", lw=1.0, label="estimate")
        ax.set_ylabel(f"{names[k]} [m]")
        if k == 0:
            ax.legend(loc="best", fontsize=8)
            ax.set_title("position per axis")
        if k == 2:
            ax.set_xlabel(t_label)

    ax_err = fig.add_subplot(gs[2, 0])
    ax_err.plot(t, ate_result.errors, color="tab:red", lw=1.0,
                label=f"ATE (rmse {ate_result.rmse:.4g} {ate_result.unit})")
    if rpe_result is not None:
        ts = rpe_result.est.timestamps
        j = rpe_result.pairs[:, 1]
        tr = (ts[j] - ts[0]) if ts is not None else j.astype(np.float64)
        ax_err.plot(tr, rpe_result.errors, color="tab:green", lw=0.8,
                    label=f"RPE (rmse {rpe_result.rmse:.4g} {rpe_result.unit})")
    ax_err.set_xlabel(t_label)
    ax_err.set_ylabel(f"translation error [{ate_result.unit}]" if ate_result.unit else "error")
    ax_err.legend(loc="best", fontsize=8)
    ax_err.set_title("error over time")
    if title:
        fig.suptitle(title)
    fig.savefig(os.fspath(path))
