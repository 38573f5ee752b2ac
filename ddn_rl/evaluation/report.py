"""Reporting shared by the evaluate / compare / sweep recipes: Markdown tables, predictions, results.

- :func:`metrics_table` renders ``{system: {metric: value or (value, low, high)}}`` as a Markdown
  table with cells like ``12.18 [10.9, 13.5]``.
- :func:`write_predictions` writes one row per window (id, ground truth ids and names, plan ids and
  names, correct?, and where the window lies: task, video, step positions, seconds) as JSON Lines
  (``.jsonl``) or CSV (``.csv``), atomically.
- :func:`describe_evaluation` is the block every table and results file carries: the data protocol
  (split, vocabulary, rounding, step order, observation window, short videos, features), the interval
  method and how each metric variant was computed.
- :func:`write_results` writes a results dict as JSON atomically, after turning numpy scalars and
  arrays, tuples and NaN (-> ``null``) into plain JSON.

Examples:
    >>> print(metrics_table({"DDN": {"success_rate": (0.1218, 0.109, 0.135)}}))
    | system | SR |
    |---|---|
    | DDN | 12.18 [10.9, 13.5] |
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ddn_rl.utils.io import atomic_path, atomic_write_json

__all__ = [
    "DEFAULT_LABELS",
    "describe_evaluation",
    "evaluation_note",
    "percent",
    "percent1",
    "plain",
    "metrics_table",
    "write_predictions",
    "write_results",
    "to_jsonable",
]

#: column headers for the common metric keys (anything else is shown as its key)
DEFAULT_LABELS = {
    "success_rate": "SR",
    "mean_accuracy": "mAcc",
    "mean_accuracy/macro_precision": "mAcc (macro prec.)",
    "miou": "mIoU",
    "miou/batch": "mIoU (batch)",
    "miou/cumulative": "mIoU (cumulative)",
    "miou/bitwise": "mIoU (bitwise)",
    "first_step_accuracy": "a_1 acc",
    "last_step_accuracy": "a_T acc",
    "hamming_distance": "Hamming",
    "pairwise_accuracy": "pairwise acc",
    "mode_precision": "ModePrec",
    "mode_recall": "ModeRec",
    "nll": "NLL",
    "kl": "KL",
    "nll/pdpp": "NLL (release)",
    "kl/pdpp": "KL (release)",
    "mode_recall/with_duplicates": "ModeRec (with duplicates)",
}


def percent(value: float) -> str:
    """A fraction as a percentage with 2 decimals: ``0.1218 -> "12.18"``.

    Examples:
        >>> percent(0.1218), percent(1.0)
        ('12.18', '100.00')
    """
    return f"{100.0 * value:.2f}"


def percent1(value: float) -> str:
    """A fraction as a percentage with 1 decimal (the default for interval bounds).

    Examples:
        >>> percent1(0.109)
        '10.9'
    """
    return f"{100.0 * value:.1f}"


def plain(value: float) -> str:
    """A number with 2 decimals, unscaled (NLL, KL, Hamming distance).

    Examples:
        >>> plain(0.2649)
        '0.26'
    """
    return f"{value:.2f}"


def _split(cell: Any) -> tuple[float, float | None, float | None]:
    if isinstance(cell, Mapping):
        return float(cell["value"]), cell.get("low"), cell.get("high")
    if isinstance(cell, (tuple, list)):
        if len(cell) == 1:
            return float(cell[0]), None, None
        if len(cell) != 3:
            raise ValueError(f"a metric cell must be a value or (value, low, high), got {cell!r}")
        return float(cell[0]), cell[1], cell[2]
    return float(cell), None, None


def _is_missing(x: Any) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def metrics_table(
    rows: Mapping[str, Mapping[str, Any]],
    metrics: Sequence[str] | None = None,
    fmt: Callable[[float], str] | Mapping[str, Callable[[float], str]] = percent,
    interval_fmt: Callable[[float], str] | Mapping[str, Callable[[float], str]] | None = None,
    labels: Mapping[str, str] | None = None,
    system_header: str = "system",
) -> str:
    """A Markdown table: one row per system, one column per metric.

    Args:
        rows: ``{system: {metric: cell}}``; a cell is a float, a ``(value, low, high)`` tuple/list or a
            ``{"value", "low", "high"}`` dict. A missing metric or NaN value shows as ``–``, a missing
            or NaN interval shows the value alone.
        metrics: the columns, in order (default: every metric, in order of first appearance).
        fmt: value formatter, or ``{metric: formatter}`` (metrics not in it use :func:`percent`).
        interval_fmt: bound formatter (same forms; default :func:`percent1` where the value uses
            :func:`percent`, else the value's formatter).
        labels: column headers (default :data:`DEFAULT_LABELS`, else the key).

    Examples:
        >>> rows = {"RB": {"success_rate": 0.0805, "hamming_distance": 0.88},
        ...         "DDN": {"success_rate": (0.1218, 0.109, 0.135)}}
        >>> print(metrics_table(rows, fmt={"hamming_distance": plain}))
        | system | SR | Hamming |
        |---|---|---|
        | RB | 8.05 | 0.88 |
        | DDN | 12.18 [10.9, 13.5] | – |
    """
    if metrics is None:
        metrics = list(dict.fromkeys(m for cells in rows.values() for m in cells))
    labels = {**DEFAULT_LABELS, **(labels or {})}

    def pick(spec: Any, metric: str, default: Callable[[float], str]) -> Callable[[float], str]:
        if spec is None:
            return default
        if isinstance(spec, Mapping):
            return spec.get(metric, default)
        return spec

    header = [system_header] + [labels.get(m, m) for m in metrics]
    lines = ["| " + " | ".join(_escape(h) for h in header) + " |", "|" + "---|" * len(header)]
    for system, cells in rows.items():
        out = [_escape(system)]
        for m in metrics:
            value_fmt = pick(fmt, m, percent)
            bound_fmt = pick(interval_fmt, m, percent1 if value_fmt is percent else value_fmt)
            if m not in cells:
                out.append("–")
                continue
            value, low, high = _split(cells[m])
            if math.isnan(value):
                out.append("–")
            elif _is_missing(low) or _is_missing(high):
                out.append(value_fmt(value))
            else:
                out.append(f"{value_fmt(value)} [{bound_fmt(float(low))}, {bound_fmt(float(high))}]")
        lines.append("| " + " | ".join(out) + " |")
    return "\n".join(lines)


def _plans(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"write_predictions: {name} must be a non-empty [N, T] array, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"write_predictions: {name} must hold integer action ids, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _name_of(action_names: Any, i: int) -> str:
    try:
        return str(action_names[i])
    except (IndexError, KeyError):
        raise ValueError(f"write_predictions: action id {i} has no name in action_names") from None


def _scalar(x: Any) -> Any:
    return x.item() if isinstance(x, np.generic) else x


def write_predictions(
    path: str | os.PathLike,
    window_ids: Sequence[Any],
    gt: Any,
    pred: Any,
    action_names: Sequence[str] | Mapping[int, str],
    format: str | None = None,
    window_info: Sequence[Mapping[str, Any]] | None = None,
) -> Path:
    """Write one record per window: id, ground-truth ids and names, plan ids and names, correct?

    ``window_info`` (one mapping per window, e.g. from :func:`ddn_rl.data.curation.describe_windows`:
    ``task``, ``video``, ``segments``, ``steps``, ``seconds``) is added to each record.

    ``format`` is ``"jsonl"`` or ``"csv"`` (default: from the suffix; ``.jsonl``/``.json`` -> JSON
    Lines, ``.csv`` -> CSV). In CSV, ids are space-separated and names ``" ; "``-separated. ``correct``
    is True when the whole plan equals the ground truth; ``n_correct`` counts the right steps.
    ``action_names`` is indexed by id (a list or a ``{id: name}`` mapping). The write is atomic.

    Examples:
        >>> import tempfile, os, json
        >>> d = tempfile.mkdtemp()
        >>> p = write_predictions(os.path.join(d, "pred.jsonl"), [7], [[0, 1]], [[0, 2]], ["a", "b", "c"])
        >>> json.loads(open(p).readline())["plan_names"]
        ['a', 'c']
    """
    path = Path(path)
    if format is None:
        suffix = path.suffix.lower()
        if suffix in (".jsonl", ".json"):
            format = "jsonl"
        elif suffix == ".csv":
            format = "csv"
        else:
            raise ValueError(
                f"write_predictions: cannot infer the format of {path}; use .jsonl or .csv or pass format="
            )
    if format not in ("jsonl", "csv"):
        raise ValueError(f"write_predictions: format must be 'jsonl' or 'csv', got {format!r}")
    g, p = _plans(gt, "gt"), _plans(pred, "pred")
    if g.shape != p.shape:
        raise ValueError(f"write_predictions: gt has shape {g.shape} but pred has shape {p.shape}")
    ids = list(window_ids.tolist() if hasattr(window_ids, "tolist") else window_ids)
    if len(ids) != len(g):
        raise ValueError(f"write_predictions: {len(ids)} window ids for {len(g)} windows")
    if window_info is not None and len(window_info) != len(g):
        raise ValueError(f"write_predictions: {len(window_info)} window_info rows for {len(g)} windows")
    extra_keys = list(dict.fromkeys(k for row in (window_info or []) for k in row))
    records = []
    for i, (wid, gi, pi) in enumerate(zip(ids, g.tolist(), p.tolist())):
        records.append(
            {
                "window": _scalar(wid),
                **({k: to_jsonable(window_info[i].get(k)) for k in extra_keys} if window_info is not None else {}),
                "gt": gi,
                "gt_names": [_name_of(action_names, a) for a in gi],
                "plan": pi,
                "plan_names": [_name_of(action_names, a) for a in pi],
                "correct": gi == pi,
                "n_correct": int(sum(a == b for a, b in zip(gi, pi))),
            }
        )
    with atomic_path(path) as tmp:
        if format == "jsonl":
            with open(tmp, "w", encoding="utf-8") as f:
                for rec in records:
                    f.write(json.dumps(rec, ensure_ascii=False) + "\n")
        else:
            buf = io.StringIO()
            writer = csv.writer(buf)
            writer.writerow(["window", *extra_keys, "gt", "gt_names", "plan", "plan_names", "correct", "n_correct"])
            for rec in records:
                writer.writerow(
                    [
                        rec["window"],
                        *(json.dumps(rec[k]) if isinstance(rec[k], (list, dict)) else rec[k] for k in extra_keys),
                        " ".join(map(str, rec["gt"])),
                        " ; ".join(rec["gt_names"]),
                        " ".join(map(str, rec["plan"])),
                        " ; ".join(rec["plan_names"]),
                        rec["correct"],
                        rec["n_correct"],
                    ]
                )
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                f.write(buf.getvalue())
    return path


def describe_evaluation(protocol: Mapping[str, str] | None, interval: Mapping[str, Any] | None = None,
                        variants: Mapping[str, Any] | None = None) -> dict:
    """The self-description stored in results files: ``{"protocol", "interval", "metric_variants"}``."""
    return {"protocol": dict(protocol or {}), "interval": dict(interval or {}), "metric_variants": dict(variants or {})}


def evaluation_note(description: Mapping[str, Any],
                    variants: Sequence[str] = ("miou/batch", "miou/cumulative", "miou/bitwise")) -> str:
    """``describe_evaluation``'s dict as Markdown lines for the head of a table.

    Examples:
        >>> d = describe_evaluation({"split": "pdpp", "features": "stand-in"}, {"description": "bootstrap over videos",
        ...                         "confidence": 0.9}, {"miou/batch": "batches of 32"})
        >>> print(evaluation_note(d))
        - Protocol: split pdpp; features stand-in
        - Intervals: 90 % bootstrap over videos
        - mIoU (batch): batches of 32
    """
    lines = []
    protocol = description.get("protocol") or {}
    if protocol:
        lines.append("- Protocol: " + "; ".join(f"{k.replace('_', ' ')} {v}" for k, v in protocol.items()))
    interval = description.get("interval") or {}
    if interval:
        level = f"{int(round(100 * float(interval['confidence'])))} % " if interval.get("confidence") is not None else ""
        units = f" ({interval['num_videos']} videos, {interval['num_windows']} windows)" if interval.get("num_videos") else ""
        lines.append(f"- Intervals: {level}{interval.get('description', interval.get('method', ''))}{units}")
    known = description.get("metric_variants") or {}
    for key in variants:
        if key in known:
            lines.append(f"- {DEFAULT_LABELS.get(key, key)}: {known[key]}")
    return "\n".join(lines)


def to_jsonable(obj: Any) -> Any:
    """Plain-JSON form of results: numpy/torch scalars and arrays -> numbers/lists, tuples -> lists,
    NaN/inf -> None, Path -> str, mapping keys -> str.

    Examples:
        >>> to_jsonable({"sr": np.float32(0.5), "ci": (0.1, float("nan")), 3: np.arange(2)})
        {'sr': 0.5, 'ci': [0.1, None], '3': [0, 1]}
    """
    if hasattr(obj, "detach") and hasattr(obj, "cpu"):  # torch.Tensor
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"to_jsonable: cannot write a {type(obj).__name__} to JSON: {obj!r}")


def write_results(path: str | os.PathLike, results: Mapping[str, Any]) -> Path:
    """Write ``results`` as JSON (indent 2, sorted keys) atomically, via :func:`to_jsonable`.

    Examples:
        >>> import tempfile, os, json
        >>> p = write_results(os.path.join(tempfile.mkdtemp(), "results.json"), {"sr": (0.12, 0.1, 0.14)})
        >>> json.load(open(p))
        {'sr': [0.12, 0.1, 0.14]}
    """
    if not isinstance(results, Mapping):
        raise TypeError(f"write_results: results must be a mapping, got {type(results).__name__}")
    return atomic_write_json(path, to_jsonable(results), allow_nan=False)
