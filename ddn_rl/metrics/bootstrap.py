"""Uncertainty of the headline numbers: percentile-bootstrap intervals over test **videos** (or
windows), and intervals over training seeds that include test-sampling error.

- :func:`bootstrap_interval` resamples per-window values with replacement and returns the
  ``(1 - confidence)/2`` and ``(1 + confidence)/2`` quantiles of the statistic — the percentile
  bootstrap. With ``groups`` (one label per window, e.g. its video id) it resamples **groups**: each
  resample draws as many videos as there are, with replacement, and keeps all windows of every drawn
  video (the cluster bootstrap). Windows of one video overlap and share the video's difficulty, so
  resampling windows i.i.d. understates the error (on simulated per-video effects a 90 % window
  interval covers the truth far less often than 90 %; ``docs/metrics.md``). For the mean, a resample's
  value is ``Σ_v sum_v / Σ_v n_v`` over the drawn videos, computed from per-video sums and counts as one
  ``[n_resamples, V]`` index matrix (in memory-bounded chunks, no loop over resamples).
- :func:`bootstrap_metrics` does this for planning metrics with the same resamples for every metric
  (paired). For mean accuracy the per-window value is the window's accuracy; with T fixed, the mean of
  these equals the accuracy over all N·T positions. Metrics that are not a mean over windows
  (``mean_accuracy/macro_precision``, ``miou/batch``) are recomputed on each resample (a Python loop
  over resamples; slower but exact).
- :func:`seed_video_interval` is the interval of a mean over training seeds that are all scored on the
  same test windows: ``mean ± t_{(1+c)/2, df} · √(s²_seed / S + v_video)``, with ``s²_seed`` the variance
  of the S per-seed values, ``v_video`` the cluster-bootstrap variance (over videos) of the seed-averaged
  value and ``df`` the Welch–Satterthwaite degrees of freedom of the two parts (``S - 1`` and ``V - 1``).
  It covers both the training-seed spread and the test-sampling error; a system without seed spread
  (retrieval) gets the width of its test-sampling error, not zero.
- :func:`seed_resample_interval` is the same interval from each seed's value and its values on shared
  resamples (for metrics recomputed on each resample, such as the uncertainty metrics).
- :func:`aggregate_over_seeds` summarises one number per training seed as its mean and a Student-t
  interval ``mean ± t_{(1+c)/2, n-1} · s / √n`` (``method="t"``: seed spread only, no test-sampling
  error), or the percentile interval over seeds (``"percentile"``).

Examples:
    >>> low, high = bootstrap_interval([0.0, 1.0] * 50, n_resamples=200)
    >>> 0.35 < low < 0.5 < high < 0.65
    True
    >>> low, high = bootstrap_interval([0.0, 0.0, 1.0, 1.0] * 25, groups=np.arange(100) // 2, n_resamples=200)
    >>> 0.3 < low < 0.5 < high < 0.7  # 50 videos of two identical windows: wider than over 100 windows
    True
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ddn_rl.metrics.planning import (
    PER_SAMPLE_METRIC_KEYS,
    PLANNING_METRIC_KEYS,
    check_plans,
    per_sample_metrics,
    planning_metric,
)

__all__ = [
    "INTERVAL_METHODS",
    "bootstrap_interval",
    "bootstrap_metrics",
    "seed_video_interval",
    "seed_resample_interval",
    "aggregate_over_seeds",
    "student_t_quantile",
    "group_index",
]

#: One-line descriptions of the interval methods, as written into tables and results.json.
INTERVAL_METHODS = {
    "videos": "percentile bootstrap over test videos (all windows of a resampled video together)",
    "windows": "percentile bootstrap over test windows (i.i.d.; understates the error: windows of a video are correlated)",
    "seeds+videos": "t-interval over training seeds with the test-sampling error added "
                    "(mean ± t_df √(s²_seed/S + bootstrap variance over videos), Welch–Satterthwaite df)",
    "seeds": "Student-t interval over training seeds only (no test-sampling error)",
    "videos/recomputed": "bootstrap over test videos with the metric recomputed on each resample (references "
                         "included): value ± t_{V-1} · sd over the resamples",
    "windows/recomputed": "bootstrap over test windows (i.i.d.) with the metric recomputed on each resample: "
                          "value ± t_{N-1} · sd over the resamples",
    "seeds+videos/recomputed": "t-interval over training seeds with the test-sampling error added (mean ± t_df "
                               "√(s²_seed/S + variance over video resamples of the seed-averaged recomputed metric))",
}

# at most this many resampled values are held in memory at once
_MAX_ELEMENTS = 1 << 23


def _check_confidence(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return float(confidence)


def _check_resamples(n_resamples: int) -> int:
    if int(n_resamples) != n_resamples or n_resamples < 1:
        raise ValueError(f"n_resamples must be a positive integer, got {n_resamples!r}")
    return int(n_resamples)


def _as_values(values: Any) -> np.ndarray:
    if hasattr(values, "detach") and hasattr(values, "cpu"):
        values = values.detach().cpu().numpy()
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"per_sample_values must be 1-D (one value per window), got shape {v.shape}")
    if v.size == 0:
        raise ValueError("per_sample_values is empty; nothing to bootstrap")
    if not np.isfinite(v).all():
        raise ValueError("per_sample_values contains NaN or infinite values")
    return v


def _resample_indices(n: int, n_resamples: int, seed: int, rows_per_chunk: int):
    """Yield ``(start, idx)`` with ``idx`` an ``[m, n]`` block of the ``[n_resamples, n]`` index matrix."""
    rng = np.random.default_rng(seed)
    for start in range(0, n_resamples, rows_per_chunk):
        m = min(rows_per_chunk, n_resamples - start)
        yield start, rng.integers(0, n, size=(m, n))


def _apply_statistic(statistic: Callable, x: np.ndarray) -> np.ndarray:
    """``statistic`` over the last axis of ``x [m, n]``; vectorised when it takes ``axis=``."""
    try:
        out = np.asarray(statistic(x, axis=-1), dtype=np.float64)
        if out.shape == (x.shape[0],):
            return out
    except TypeError:
        pass
    return np.array([statistic(row) for row in x], dtype=np.float64)


def group_index(groups: Any, n: int) -> tuple[np.ndarray, int]:
    """``(codes [n], V)``: each window's group (video) as ``0 … V-1`` in order of first appearance.

    Examples:
        >>> codes, v = group_index(["b", "b", "a", "c", "a"], 5)
        >>> codes.tolist(), v
        ([0, 0, 1, 2, 1], 3)
    """
    if hasattr(groups, "detach") and hasattr(groups, "cpu"):
        groups = groups.detach().cpu().numpy()
    g = np.asarray(groups)
    if g.ndim != 1 or g.shape[0] != n:
        raise ValueError(f"groups must be 1-D with one label per window ({n}), got shape {g.shape}")
    _, first, inverse = np.unique(g, return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[inverse.reshape(-1)], int(first.size)


class _Resampler:
    """Draws resamples of windows (``groups=None``) or of whole groups, and means over them."""

    def __init__(self, n: int, groups: Any = None):
        self.n = n
        if groups is None:
            self.codes, self.units = None, n
            self.counts = None
        else:
            self.codes, self.units = group_index(groups, n)
            self.counts = np.bincount(self.codes, minlength=self.units).astype(np.float64)
            self.order = np.argsort(self.codes, kind="stable")
            self.starts = np.concatenate([[0], np.cumsum(self.counts[:-1])]).astype(np.int64)

    def chunks(self, n_resamples: int, seed: int, width: int = 1):
        """Yield ``(start, idx)``: ``idx`` an ``[m, units]`` block of the resampled units."""
        rows = max(1, _MAX_ELEMENTS // (self.units * max(1, width)))
        yield from _resample_indices(self.units, n_resamples, seed, rows)

    def unit_sums(self, table: np.ndarray) -> np.ndarray:
        """``table [M, N]`` of per-window values -> per-unit sums ``[M, units]``."""
        if self.codes is None:
            return table
        out = np.zeros((table.shape[0], self.units))
        for j in range(table.shape[0]):
            out[j] = np.bincount(self.codes, weights=table[j], minlength=self.units)
        return out

    def means(self, sums: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Resampled means ``[M, m]`` from per-unit sums ``[M, units]`` and drawn units ``idx [m, units]``."""
        if self.codes is None:
            return sums[:, idx].mean(axis=2)
        return sums[:, idx].sum(axis=2) / self.counts[idx].sum(axis=1)

    def windows(self, row: np.ndarray) -> np.ndarray:
        """The window indices of one resample (all windows of every drawn group)."""
        if self.codes is None:
            return row
        n = self.counts[row].astype(np.int64)
        offsets = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        return self.order[np.repeat(self.starts[row], n) + offsets]


def bootstrap_interval(
    per_sample_values: Any,
    statistic: Callable = np.mean,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
    groups: Any = None,
) -> tuple[float, float]:
    """Percentile-bootstrap interval ``(low, high)`` of ``statistic`` over resampled windows or videos.

    ``groups`` (one label per window, e.g. the video id): resample whole groups — each resample draws
    ``V`` groups with replacement and keeps all their windows (``None``: windows i.i.d.). ``statistic``
    is called as ``statistic(x, axis=-1)`` on a ``[m, N]`` block of resamples (numpy
    reductions such as ``np.mean``, ``np.median`` do this); one that does not accept ``axis`` is called
    per resample. Deterministic for a given ``seed``.

    Examples:
        >>> bootstrap_interval([0.25, 0.25, 0.25])
        (0.25, 0.25)
        >>> low, high = bootstrap_interval(np.arange(100.0), statistic=np.median, confidence=0.9)
        >>> 40 < low < 49.5 < high < 60
        True
    """
    v = _as_values(per_sample_values)
    c = _check_confidence(confidence)
    r = _check_resamples(n_resamples)
    stats = np.empty(r)
    if groups is None:
        for start, idx in _resample_indices(v.size, r, seed, max(1, _MAX_ELEMENTS // v.size)):
            stats[start : start + len(idx)] = _apply_statistic(statistic, v[idx])
    else:
        res = _Resampler(v.size, groups)
        sums = res.unit_sums(v[None]) if statistic is np.mean else None
        for start, idx in res.chunks(r, seed):
            if sums is not None:
                stats[start : start + len(idx)] = res.means(sums, idx)[0]
            else:
                stats[start : start + len(idx)] = [float(statistic(v[res.windows(row)])) for row in idx]
    low, high = np.quantile(stats, [(1 - c) / 2, (1 + c) / 2])
    return float(low), float(high)


def bootstrap_metrics(
    pred: Any,
    gt: Any,
    metrics: Sequence[str] = ("success_rate", "mean_accuracy", "miou"),
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
    batch_size: int | None = None,
    id_offset: int = 0,
    groups: Any = None,
) -> dict[str, tuple[float, float, float]]:
    """``{metric: (value, low, high)}``: the value on all windows and its percentile-bootstrap interval.

    ``metrics`` are keys of :data:`~ddn_rl.metrics.planning.PLANNING_METRIC_KEYS`. All metrics use the
    same resamples (the same seed gives the same resamples whatever ``metrics`` holds). ``groups`` (one
    label per window, e.g. its video id) resamples whole videos, as :func:`bootstrap_interval` does.

    Examples:
        >>> pred = [[1, 2, 3]] * 30 + [[3, 2, 1]] * 10
        >>> gt = [[1, 2, 3]] * 40
        >>> r = bootstrap_metrics(pred, gt, n_resamples=200)
        >>> r["success_rate"][0], r["miou"]
        (0.75, (1.0, 1.0, 1.0))
        >>> 0.6 < r["success_rate"][1] < 0.75 < r["success_rate"][2] < 0.9
        True
    """
    p, g = check_plans(pred, gt)
    c = _check_confidence(confidence)
    r = _check_resamples(n_resamples)
    unknown = [m for m in metrics if m not in PLANNING_METRIC_KEYS]
    if unknown:
        raise KeyError(f"unknown planning metrics {unknown}; known: {PLANNING_METRIC_KEYS}")
    n = len(p)
    decomposable = [m for m in metrics if m in PER_SAMPLE_METRIC_KEYS]
    others = [m for m in metrics if m not in PER_SAMPLE_METRIC_KEYS]
    per_window = per_sample_metrics(p, g, id_offset=id_offset)
    table = np.stack([per_window[m] for m in decomposable]) if decomposable else np.zeros((0, n))
    stats = {m: np.empty(r) for m in metrics}
    res = _Resampler(n, groups)
    sums = res.unit_sums(table)
    for start, idx in res.chunks(r, seed, width=len(decomposable)):
        stop = start + len(idx)
        if decomposable:
            means = res.means(sums, idx)  # [metrics, m]
            for j, m in enumerate(decomposable):
                stats[m][start:stop] = means[j]
        for m in others:
            rows = [res.windows(row) for row in idx]
            stats[m][start:stop] = [
                planning_metric(m, p[w], g[w], batch_size=batch_size, id_offset=id_offset) for w in rows
            ]
    out = {}
    for m in metrics:
        value = float(per_window[m].mean()) if m in per_window else planning_metric(
            m, p, g, batch_size=batch_size, id_offset=id_offset
        )
        low, high = np.quantile(stats[m], [(1 - c) / 2, (1 + c) / 2])
        out[m] = (value, float(low), float(high))
    return out


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b) by its continued fraction (modified Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny = 1e-300
    f, c, d = 1.0, 1.0, 0.0
    for i in range(400):
        m = i // 2
        if i == 0:
            num = 1.0
        elif i % 2 == 0:
            num = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            num = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / c
        c = c if abs(c) > tiny else tiny
        f *= c * d
        if abs(1.0 - c * d) < 1e-15:
            break
    return math.exp(log_front) * (f - 1.0) / a


def _student_t_cdf(t: float, df: float) -> float:
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def student_t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t distribution with ``df`` degrees of freedom (bisection on the CDF).

    Examples:
        >>> round(student_t_quantile(0.95, 1), 4), round(student_t_quantile(0.95, 4), 4)
        (6.3138, 2.1318)
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p!r}")
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df!r}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -student_t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while _student_t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def seed_video_interval(
    per_seed_values: Any,
    groups: Any = None,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(mean, low, high)`` of a metric averaged over training seeds, all scored on the same windows.

    ``per_seed_values [S, N]``: the per-window values of each seed (row s = seed s, the same N windows in
    the same order); ``groups [N]``: each window's video (``None``: windows). The interval is
    ``mean ± t_{(1+c)/2, df} · √(s²/S + v)`` with ``s²`` the sample variance of the S per-seed means
    (training-seed spread), ``v`` the variance of the seed-averaged mean over ``n_resamples``
    cluster-bootstrap resamples of videos (test-sampling error, the same resamples for every seed:
    the seeds share one test set) and ``df`` the Welch–Satterthwaite combination of ``S - 1`` and
    ``V - 1`` degrees of freedom. With one seed it is ``mean ± t_{V-1} · √v`` (the video bootstrap's
    variance). On simulated seed and video effects (3 seeds, 80 videos) it covered 91 % at 90 % nominal
    without seed spread and 86 % with strong seed spread (``tests/test_intervals.py``), where the
    t-interval over seeds alone covered 69 % / 86 % and a two-level percentile bootstrap (seeds, then
    videos) 94 % / 78 %.

    Examples:
        >>> v = np.array([[1.0, 0.0, 1.0, 0.0] * 10, [1.0, 0.0, 0.0, 0.0] * 10])
        >>> mean, low, high = seed_video_interval(v, groups=np.arange(40) // 2, n_resamples=200)
        >>> round(mean, 3), low < mean < high
        (0.375, True)
    """
    c = _check_confidence(confidence)
    r = _check_resamples(n_resamples)
    if hasattr(per_seed_values, "detach") and hasattr(per_seed_values, "cpu"):
        per_seed_values = per_seed_values.detach().cpu().numpy()
    x = np.asarray(per_seed_values, dtype=np.float64)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"per_seed_values must be [seeds, windows], got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("per_seed_values contains NaN or infinite values")
    S, n = x.shape
    res = _Resampler(n, groups)
    pooled = res.unit_sums(x.mean(axis=0, keepdims=True))
    boot = np.empty(r)
    for start, idx in res.chunks(r, seed):
        boot[start : start + len(idx)] = res.means(pooled, idx)[0]
    return seed_resample_interval(x.mean(axis=1), boot[None], res.units, confidence=c)


def seed_resample_interval(
    per_seed_values: Any, per_seed_resamples: Any, n_units: int, confidence: float = 0.9
) -> tuple[float, float, float]:
    """``(mean, low, high)`` from each seed's value and its values on shared bootstrap resamples.

    ``per_seed_values [S]``: the metric of each training seed on the test split; ``per_seed_resamples
    [S, R]`` (or ``[1, R]``): its values on R resamples of the split's ``n_units`` videos, the same
    resamples for every seed (column r = resample r). The interval is :func:`seed_video_interval`'s
    ``mean ± t_df · √(s²/S + v)``, with ``v`` the variance over resamples of the seed-averaged values.
    For one seed it is ``value ± t_{V-1} · sd`` of the resamples. It takes resampled values directly,
    so it serves metrics that are recomputed on each resample rather than averaged over windows (the
    uncertainty metrics, :mod:`ddn_rl.metrics.uncertainty_bootstrap`).

    Examples:
        >>> mean, low, high = seed_resample_interval([0.5], [[0.4, 0.5, 0.6]], n_units=3)
        >>> mean, round(high - mean, 4)  # t_{0.95, 2} · sd = 2.92 · 0.1
        (0.5, 0.292)
    """
    c = _check_confidence(confidence)
    values = np.asarray(per_seed_values, dtype=np.float64).reshape(-1)
    boot = np.asarray(per_seed_resamples, dtype=np.float64)
    if values.size == 0 or boot.ndim != 2 or boot.shape[0] not in (1, values.size) or boot.shape[1] == 0:
        raise ValueError(f"per_seed_resamples must be [S, R] for S = {values.size} seeds, got shape {boot.shape}")
    if not (np.isfinite(values).all() and np.isfinite(boot).all()):
        raise ValueError("per_seed_values / per_seed_resamples contain NaN or infinite values")
    S = values.size
    pooled = boot.mean(axis=0)
    v_video = float(pooled.var(ddof=1)) if pooled.size > 1 else 0.0
    mean = float(values.mean())
    a = float(values.var(ddof=1)) / S if S > 1 else 0.0
    var = a + v_video
    if var <= 0.0:
        return mean, mean, mean
    df_video = max(int(n_units) - 1, 1)
    terms = (a * a / (S - 1) if S > 1 else 0.0) + v_video * v_video / df_video
    df = var * var / terms
    half = student_t_quantile((1 + c) / 2, df) * math.sqrt(var)
    return mean, mean - half, mean + half


def aggregate_over_seeds(
    results: Sequence[Mapping[str, Any]], confidence: float = 0.9, method: str = "t"
) -> dict[str, tuple[float, float, float]]:
    """``{metric: (mean, low, high)}`` over one result dict per training seed.

    A value may be a float or a ``(value, low, high)`` tuple (e.g. from :func:`bootstrap_metrics`), of
    which the value is used. Every dict must have the same keys. ``method="t"``: Student-t interval of
    the mean over seeds (sample std, ``n - 1`` degrees of freedom); ``"percentile"``: the quantiles of
    the per-seed values. With a single seed the bounds are NaN. Neither includes test-sampling error (a
    deterministic system gets zero width); :func:`seed_video_interval` does.

    Examples:
        >>> agg = aggregate_over_seeds([{"sr": 0.10}, {"sr": 0.12}, {"sr": 0.14}])
        >>> [round(x, 4) for x in agg["sr"]]  # 0.12 ± 2.92 · 0.02 / √3
        [0.12, 0.0863, 0.1537]
    """
    c = _check_confidence(confidence)
    if method not in ("t", "percentile"):
        raise ValueError(f"method must be 't' or 'percentile', got {method!r}")
    if len(results) == 0:
        raise ValueError("aggregate_over_seeds: no results given")
    keys = list(results[0])
    for i, res in enumerate(results):
        if set(res) != set(keys):
            raise ValueError(
                f"aggregate_over_seeds: result {i} has keys {sorted(res)}, result 0 has {sorted(keys)}"
            )
    out = {}
    for key in keys:
        vals = []
        for res in results:
            v = res[key]
            v = v[0] if isinstance(v, (tuple, list)) else v
            vals.append(float(v))
        x = np.asarray(vals)
        if not np.isfinite(x).all():
            raise ValueError(f"aggregate_over_seeds: metric {key!r} has non-finite values {vals}")
        mean = float(x.mean())
        if x.size < 2:
            out[key] = (mean, float("nan"), float("nan"))
        elif method == "t":
            half = student_t_quantile((1 + c) / 2, x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size)
            out[key] = (mean, mean - half, mean + half)
        else:
            low, high = np.quantile(x, [(1 - c) / 2, (1 + c) / 2])
            out[key] = (mean, float(low), float(high))
    return out
