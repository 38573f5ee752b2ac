"""Plots for the evaluation recipes. matplotlib (Agg, no pyplot state) is imported inside the function.

Examples:
    >>> import os, tempfile
    >>> res = {"DDN": {3: {"success_rate": 0.12}, 4: {"success_rate": 0.06}}}
    >>> p = plot_metric_vs_horizon(res, os.path.join(tempfile.mkdtemp(), "sr.png"), metrics=("success_rate",))
    >>> open(p, "rb").read(4)
    b'\\x89PNG'
    >>> p = plot_accuracy_by_step([0.5, 0.25, 0.125], os.path.join(tempfile.mkdtemp(), "acc.png"))
    >>> open(p, "rb").read(4)
    b'\\x89PNG'
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from ddn_rl.utils.io import atomic_path

__all__ = ["plot_metric_vs_horizon", "plot_accuracy_by_step"]

_TITLES = {"success_rate": "Success rate", "mean_accuracy": "Mean accuracy", "miou": "mIoU",
           "hamming_distance": "Hamming distance (clips)", "pairwise_accuracy": "Pairwise accuracy",
           "mode_precision": "ModePrec", "mode_recall": "ModeRec", "kl": "KL (nats)", "nll": "NLL (nats)"}


def _cell(cell: Any) -> tuple[float, float | None, float | None]:
    if isinstance(cell, Mapping):
        return float(cell["value"]), cell.get("low"), cell.get("high")
    if isinstance(cell, (tuple, list)):
        if len(cell) == 3:
            return float(cell[0]), cell[1], cell[2]
        if len(cell) == 1:
            return float(cell[0]), None, None
        raise ValueError(f"a metric cell must be a value or (value, low, high), got {cell!r}")
    return float(cell), None, None


def plot_metric_vs_horizon(
    results: Mapping[str, Mapping[int, Mapping[str, Any]]],
    path: str | os.PathLike,
    metrics: Sequence[str] = ("success_rate", "mean_accuracy", "miou"),
    title: str | None = None,
    percent: bool | Sequence[str] = True,
    dpi: int = 120,
) -> Path:
    """The paper's bar plot: one panel per metric, bars grouped by horizon T, one colour per system.

    Args:
        results: ``{system: {horizon: {metric: value | (value, low, high) | {"value", "low", "high"}}}}``;
            an interval draws an error bar. A missing (system, horizon, metric) leaves a gap.
        path: the PNG to write (atomically; parent folders are created).
        metrics: one panel each, left to right.
        title: figure title (e.g. which features the numbers were computed on).
        percent: show fractions as percentages: every metric (True), none (False), or the metrics named
            (e.g. a Hamming distance in clips next to a pairwise accuracy in %).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if not results:
        raise ValueError("plot_metric_vs_horizon: results is empty")
    if not metrics:
        raise ValueError("plot_metric_vs_horizon: no metrics to plot")
    horizons = sorted({int(h) for per_h in results.values() for h in per_h})
    if not horizons:
        raise ValueError("plot_metric_vs_horizon: no horizons in results")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    in_percent = set(metrics) if percent is True else set() if percent is False else set(percent)
    systems = list(results)
    width = 0.8 / len(systems)
    fig = Figure(figsize=(4.2 * len(metrics), 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    for ax, metric in zip(axes, metrics):
        scale = 100.0 if metric in in_percent else 1.0
        for s_idx, system in enumerate(systems):
            xs, ys, ex, ey, err_lo, err_hi = [], [], [], [], [], []
            for h_idx, h in enumerate(horizons):
                cells = results[system].get(h, results[system].get(str(h), {}))
                if metric not in cells:
                    continue
                value, low, high = _cell(cells[metric])
                if math.isnan(value):
                    continue
                x = h_idx - 0.4 + width * (s_idx + 0.5)
                xs.append(x)
                ys.append(scale * value)
                if low is not None and high is not None and not (math.isnan(float(low)) or math.isnan(float(high))):
                    ex.append(x)
                    ey.append(scale * value)
                    err_lo.append(max(0.0, scale * (value - float(low))))
                    err_hi.append(max(0.0, scale * (float(high) - value)))
            ax.bar(xs, ys, width=width * 0.95, label=str(system), color=f"C{s_idx % 10}")
            if ex:  # error bars only where an interval was given
                ax.errorbar(ex, ey, yerr=[err_lo, err_hi], fmt="none", ecolor="black", elinewidth=1.0, capsize=3)
        ax.set_xticks(range(len(horizons)), [f"T={h}" for h in horizons])
        ax.set_title(_TITLES.get(metric, metric))
        ax.set_ylabel(f"{_TITLES.get(metric, metric)}{' (%)' if metric in in_percent else ''}")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize="small")  # beside the panels, never over a bar
    if title:
        fig.suptitle(title)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def plot_accuracy_by_step(accuracy: Sequence[float], path: str | os.PathLike, title: str = "accuracy by step", dpi: int = 120) -> Path:
    """A bar per step of the plan: the fraction of windows whose step ``t`` was planned right, in %.

    ``accuracy`` is :func:`ddn_rl.metrics.accuracy_by_step`'s ``[T]`` fractions; ``path`` the PNG to write
    (atomically).
    """
    if len(accuracy) == 0:
        raise ValueError("plot_accuracy_by_step: no steps")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4, 3), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    steps = list(range(1, len(accuracy) + 1))
    ax.bar(steps, [100 * float(a) for a in accuracy], color="tab:blue")
    ax.set_xticks(steps)
    ax.set_xlabel("step of the plan")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
