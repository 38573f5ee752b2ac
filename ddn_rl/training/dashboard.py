"""What a run's dashboard shows beyond its scalars: plans in words, the per-step accuracy plot, the most-missed
actions, the curation report as a table.

:class:`ValidationDashboard` is what the training loop calls at each validation (rank 0's logger; a
``None`` logger makes every call a no-op): a table of example plans in words (the same first windows
of the validation split each time, so their plans can be followed across epochs), the per-step
accuracy plot and ``<prefix>/accuracy_by_step/<t>`` scalars; at the end of training, the most-missed
actions of the selected epoch's validation (of the last validation when the selected one was before a
resume). :func:`log_plans` and :func:`log_most_missed` log the same for any split (the evaluation
recipe's test split); :func:`log_curation_report` the curation report as a table (and as JSON text);
:func:`log_results_table` a results table (systems × horizons × metrics, with intervals) as a table and
its bar plot (``recipes/compare.py``'s Tables 1–3, ``recipes/sweep_horizon.py``).

Examples:
    >>> import os, tempfile
    >>> from ddn_rl.training.logging import make_logger
    >>> logger = make_logger({"backend": "csv"}, tempfile.mkdtemp(), "demo")
    >>> class Val:
    ...     action_names = ["crack egg", "whisk", "fry"]
    >>> board = ValidationDashboard(logger, Val())
    >>> plans = {"pred": [[0, 1, 2], [0, 2, 2]], "gt": [[0, 1, 2], [0, 1, 2]], "window": [0, 1]}
    >>> board.validation(1, plans, best=True)
    >>> board.finish()
    >>> sorted(os.listdir(os.path.join(logger.experiment.log_dir, "tables")))
    ['val_example_plans', 'val_most_missed_actions']
    >>> sorted(os.listdir(os.path.join(logger.experiment.log_dir, "images", "val_accuracy_by_step")))
    ['1.png']
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ddn_rl.training.logging import log_image, log_scalars, log_table, log_text

__all__ = ["ValidationDashboard", "log_plans", "log_most_missed", "log_curation_report", "log_results_table"]

#: example plans per validation table (the first windows of the split)
VALIDATION_EXAMPLES = 16
#: rows of the most-missed-actions table
MOST_MISSED = 15


def _names(data, attr: str):
    try:
        return list(getattr(data, attr))
    except (AttributeError, KeyError, TypeError):
        return None


def log_plans(logger, prefix: str, plans: Mapping[str, Any], data, step: int | None = None,
              examples: int = VALIDATION_EXAMPLES, plot_path: str | Path | None = None) -> None:
    """``<prefix>/example_plans`` (the first ``examples`` windows in words), ``<prefix>/accuracy_by_step``
    (plot) and ``<prefix>/accuracy_by_step/<t>`` (scalars, steps from 1) of ``plans`` (``pred``, ``gt`` and
    optional ``window`` / ``task`` / ``video`` arrays); ``data`` gives ``action_names`` / ``task_names``.
    The plot is written to ``plot_path`` when given (kept), else to a temporary file."""
    if logger is None or not plans:
        return
    from ddn_rl.evaluation.plots import plot_accuracy_by_step
    from ddn_rl.evaluation.summaries import example_plans
    from ddn_rl.metrics import accuracy_by_step

    columns, rows = example_plans(plans["pred"], plans["gt"], _names(data, "action_names"), window=plans.get("window"),
                                  task=plans.get("task"), task_names=_names(data, "task_names"), video=plans.get("video"),
                                  k=examples)
    log_table(logger, f"{prefix}/example_plans", columns, rows, step=step)
    accuracy = accuracy_by_step(plans["pred"], plans["gt"])
    log_scalars(logger, {f"{prefix}/accuracy_by_step/{t + 1}": float(a) for t, a in enumerate(accuracy)}, step=step)
    title = f"{prefix}: accuracy by step" + ("" if step is None else f" (epoch {step})")
    if plot_path is not None:
        log_image(logger, f"{prefix}/accuracy_by_step", plot_accuracy_by_step(accuracy, plot_path, title=title), step=step)
        return
    with tempfile.TemporaryDirectory(prefix="ddn_rl_plot_") as tmp:
        plot = plot_accuracy_by_step(accuracy, Path(tmp) / "accuracy_by_step.png", title=title)
        log_image(logger, f"{prefix}/accuracy_by_step", plot, step=step)


def log_most_missed(logger, prefix: str, plans: Mapping[str, Any], data, note: str | None = None, k: int = MOST_MISSED) -> None:
    """``<prefix>/most_missed_actions``: the ``k`` ground-truth actions planned wrong most often (and
    ``note``, e.g. which epoch the plans are from, as ``<prefix>/most_missed_actions_note`` text)."""
    if logger is None or not plans:
        return
    from ddn_rl.evaluation.summaries import most_missed_actions

    columns, rows = most_missed_actions(plans["pred"], plans["gt"], _names(data, "action_names"), k=k)
    log_table(logger, f"{prefix}/most_missed_actions", columns, rows)
    if note:
        log_text(logger, f"{prefix}/most_missed_actions_note", note)


def log_curation_report(logger, report: Mapping[str, Any] | None) -> None:
    """The curation report as a table (``curation_report``: per split and task, and each split's total)
    and as JSON text (``curation_report_json``)."""
    if logger is None or not report:
        return
    from ddn_rl.evaluation.summaries import curation_report_rows

    columns, rows = curation_report_rows(report)
    if rows:
        log_table(logger, "curation_report", columns, rows)
    log_text(logger, "curation_report_json", report)


def _cell(value) -> tuple[float, float, float]:
    if isinstance(value, (tuple, list)):
        mean, low, high = (list(value) + [float("nan")] * 2)[:3]
        return float(mean), float(low), float(high)
    return float(value), float("nan"), float("nan")


def log_results_table(logger, name: str, results: Mapping[str, Mapping[int, Mapping[str, Any]]], metrics: Sequence[str],
                      percent: bool | Sequence[str] = True, title: str | None = None,
                      plot_path: str | Path | None = None) -> Path | None:
    """``results`` = ``{system: {T: {metric: value | (value, low, high)}}}`` as the table ``name`` (a row per
    system and T: each metric with its interval bounds, NaN where none) and its bar plot ``<name>_plot``
    (:func:`~ddn_rl.evaluation.plots.plot_metric_vs_horizon`: a panel per metric, bars grouped by T, error
    bars = the intervals; ``percent``: the metrics shown in %). The plot is written to ``plot_path`` when
    given, also without a logger; returns it.

    Examples:
        >>> import os, tempfile
        >>> from ddn_rl.training.logging import make_logger
        >>> logger = make_logger({"backend": "csv"}, tempfile.mkdtemp(), "demo")
        >>> path = log_results_table(logger, "table1", {"DDN": {3: {"success_rate": (0.12, 0.1, 0.14)}}}, ["success_rate"])
        >>> print(open(os.path.join(logger.experiment.log_dir, "tables", "table1", "final.csv")).read().strip())
        system,T,success_rate,success_rate low,success_rate high
        DDN,3,0.12,0.1,0.14
    """
    if not results or (logger is None and plot_path is None):
        return None
    from ddn_rl.evaluation.plots import plot_metric_vs_horizon

    columns = ["system", "T", *[c for m in metrics for c in (m, f"{m} low", f"{m} high")]]
    rows = []
    for system, by_horizon in results.items():
        for horizon in sorted(by_horizon, key=int):
            cells = by_horizon[horizon]
            rows.append([str(system), int(horizon), *[v for m in metrics for v in (_cell(cells[m]) if m in cells else (float("nan"),) * 3)]])
    log_table(logger, name, columns, rows)
    if plot_path is not None:
        plot = plot_metric_vs_horizon(results, plot_path, metrics=metrics, title=title, percent=percent)
        log_image(logger, f"{name}_plot", plot)
        return plot
    if logger is not None:
        with tempfile.TemporaryDirectory(prefix="ddn_rl_plot_") as tmp:
            log_image(logger, f"{name}_plot", plot_metric_vs_horizon(results, Path(tmp) / f"{name}.png", metrics=metrics,
                                                                     title=title, percent=percent))
    return None


class ValidationDashboard:
    """The training loop's validation views (see the module docstring); rank 0 holds the logger."""

    def __init__(self, logger, data, prefix: str = "val", examples: int = VALIDATION_EXAMPLES):
        self.logger, self.data, self.prefix, self.examples = logger, data, prefix, examples
        self._best: tuple[int, dict] | None = None
        self._last: tuple[int, dict] | None = None

    def validation(self, epoch: int, plans: Mapping[str, Any], best: bool) -> None:
        """Log the validation after ``epoch`` (its plans; ``best``: it is the selected one so far)."""
        if self.logger is None or not plans:
            return
        plans = {k: None if v is None else np.asarray(v) for k, v in plans.items()}
        log_plans(self.logger, self.prefix, plans, self.data, step=epoch, examples=self.examples)
        self._last = (epoch, plans)
        if best:
            self._best = (epoch, plans)

    def finish(self) -> None:
        """The most-missed actions of the selected validation (or of the last one, said so)."""
        held = self._best or self._last
        if self.logger is None or held is None:
            return
        epoch, plans = held
        what = "the selected (best) validation" if self._best is not None else "the last validation (the selected one preceded a resume)"
        log_most_missed(self.logger, self.prefix, plans, self.data,
                        note=f"{self.prefix} plans of epoch {epoch}, {what}: {len(plans['gt'])} windows")
