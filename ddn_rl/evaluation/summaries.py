"""Plans summarised for people: example plans in words, the most-missed actions, the curation report as rows.

Each function returns ``(columns, rows)``, what a dashboard table (:func:`ddn_rl.training.logging.log_table`)
or a printed table takes. Plans are ``[N, T]`` integer arrays of action ids; names come from the
dataset's ``action_names`` (and ``task_names`` for the ``task`` entry of a window).

Examples:
    >>> names = ["crack egg", "whisk", "fry"]
    >>> columns, rows = example_plans([[0, 1, 2], [0, 2, 2]], [[0, 1, 2], [0, 1, 2]], names, window=[7, 9])
    >>> columns
    ['window', 'task', 'video', 'start', 'goal', 'truth', 'plan', 'correct', 'steps right']
    >>> rows[1]
    [9, '', '', 'before crack egg', 'after fry', 'crack egg → whisk → fry', 'crack egg → fry → fry', '✗', '2/3']
    >>> most_missed_actions([[0, 1, 2], [0, 2, 2]], [[0, 1, 2], [0, 1, 2]], names)[1]
    [['whisk', 2, 1, 0.5, 'fry', 1]]
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["example_plans", "most_missed_actions", "curation_report_rows"]

EXAMPLE_COLUMNS = ["window", "task", "video", "start", "goal", "truth", "plan", "correct", "steps right"]
MISSED_COLUMNS = ["action", "occurrences", "missed", "miss rate", "most often planned instead", "times"]


def _name(names: Sequence[str] | None, i: int) -> str:
    if names is not None and 0 <= int(i) < len(names):
        return str(names[int(i)])
    return f"action {int(i)}"


def _plans(x: Any) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2:
        raise ValueError(f"plans must be [N, T] action ids, got shape {a.shape}")
    return a.astype(np.int64)


def example_plans(pred: Any, gt: Any, action_names: Sequence[str] | None, window: Any = None, task: Any = None,
                  task_names: Sequence[str] | None = None, video: Any = None, k: int | None = None) -> tuple[list, list]:
    """The first ``k`` windows (all with ``k=None``) as rows: window id, task, video, start and goal in
    words, the ground-truth plan, the plan, ✓/✗ and the number of steps right.

    The start observation is the video just before the first ground-truth step, the goal just after
    the last one: they are named by those steps (what the planner sees is the video itself).
    """
    p, g = _plans(pred), _plans(gt)
    if p.shape != g.shape:
        raise ValueError(f"example_plans: plans {p.shape} and ground truth {g.shape} differ in shape")
    n = p.shape[0] if k is None else min(int(k), p.shape[0])
    rows = []
    for i in range(n):
        truth, plan = g[i].tolist(), p[i].tolist()
        task_name = "" if task is None else _name(task_names, int(task[i])) if task_names else str(int(task[i]))
        rows.append([
            int(window[i]) if window is not None else i,
            task_name,
            "" if video is None else int(video[i]),
            f"before {_name(action_names, truth[0])}",
            f"after {_name(action_names, truth[-1])}",
            " → ".join(_name(action_names, a) for a in truth),
            " → ".join(_name(action_names, a) for a in plan),
            "✓" if truth == plan else "✗",
            f"{sum(a == b for a, b in zip(truth, plan))}/{len(truth)}",
        ])
    return list(EXAMPLE_COLUMNS), rows


def most_missed_actions(pred: Any, gt: Any, action_names: Sequence[str] | None, k: int = 15) -> tuple[list, list]:
    """The ``k`` ground-truth actions planned wrong most often (over every step of every window): how often
    each occurs, how often it was missed, the miss rate and what was most often planned in its place."""
    p, g = _plans(pred), _plans(gt)
    if p.shape != g.shape:
        raise ValueError(f"most_missed_actions: plans {p.shape} and ground truth {g.shape} differ in shape")
    truth, plan = g.reshape(-1), p.reshape(-1)
    occurrences = Counter(truth.tolist())
    wrong = truth != plan
    missed = Counter(truth[wrong].tolist())
    instead: dict[int, Counter] = {}
    for a, b in zip(truth[wrong].tolist(), plan[wrong].tolist()):
        instead.setdefault(a, Counter())[b] += 1
    order = sorted(missed, key=lambda a: (-missed[a], -missed[a] / occurrences[a], a))[: int(k)]
    rows = []
    for a in order:
        other, times = instead[a].most_common(1)[0]
        rows.append([_name(action_names, a), occurrences[a], missed[a], round(missed[a] / occurrences[a], 4),
                     _name(action_names, other), times])
    return list(MISSED_COLUMNS), rows


def _counts(entry: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in entry.items():
        if isinstance(value, Mapping):
            out.update(_counts(value, prefix=f"{prefix}{key}/"))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[f"{prefix}{key}"] = value
    return out


def curation_report_rows(report: Mapping[str, Any]) -> tuple[list, list]:
    """The curation report's counts as rows: one per split and task, then the split's total.

    Columns: split, task id, task, then every count the report gives (nested counts as ``a/b``).

    Examples:
        >>> report = {"task_names": {"1": "Make Tea"}, "splits": {"train": {
        ...     "per_task": {"1": {"videos": 3, "windows": 5, "videos_dropped": {"short": 1}}},
        ...     "total": {"videos": 3, "windows": 5, "videos_dropped": {"short": 1}}}}}
        >>> columns, rows = curation_report_rows(report)
        >>> columns
        ['split', 'task id', 'task', 'videos', 'videos_dropped/short', 'windows']
        >>> rows
        [['train', '1', 'Make Tea', 3, 1, 5], ['train', 'total', '', 3, 1, 5]]
    """
    names = report.get("task_names") or {}
    entries = []
    for split, info in (report.get("splits") or {}).items():
        for task_id, counts in sorted((info.get("per_task") or {}).items()):
            entries.append((split, str(task_id), str(names.get(task_id, "")), _counts(counts)))
        if info.get("total") is not None:
            entries.append((split, "total", "", _counts(info["total"])))
    keys = sorted({k for *_, counts in entries for k in counts})
    rows = [[split, task_id, name, *[counts.get(k, 0) for k in keys]] for split, task_id, name, counts in entries]
    return ["split", "task id", "task", *keys], rows
