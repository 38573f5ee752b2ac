"""Bootstrap intervals of the uncertainty metrics (ModePrec, ModeRec, KL, NLL), recomputed on every
resample of test videos.

A window's uncertainty metrics depend on the other test windows: its reference distribution is the
ground truth of every window of its query group (:mod:`ddn_rl.metrics.uncertainty`). Resampling its
per-window values, as the planning metrics' bootstrap does, holds the references fixed and leaves out
their share of the error (on one of four simulated populations with per-video effects its 90 % interval
of ModeRec covered 73 %; ``docs/metrics.md``). Here a resample of videos gives each window a multiplicity
``c_i`` (how often its video was drawn), and every metric is what it would be on the resampled test
set, with each drawn video's windows repeated: the reference of a group is the ``c``-weighted ground
truth of its windows, and the metric is the ``c``-weighted mean over windows.

All resamples are computed at once. What does not depend on the resample is summed once per
(video, mode) pair — e.g. the sample mass each video's windows put on each reference mode of their
group — and a resample only needs the video counts ``C [R, V]``:

- ``mult[r, m] = Σ_v C[r, v] · #windows of v with ground truth m`` (per group: ``size[r, g]``), so the
  resampled reference is ``p_r(m) = mult / size`` and mode m is present when ``mult > 0``;
- ModePrec ``= Σ_(v,m) C[r, v] · mass[v, m] · [mult[r, m] > 0] / Σ_v C[r, v] n_v``;
  ModeRec ``= Σ_(v,m) C[r, v] · covered[v, m] · [mult > 0] / modes_present[r, g(m)] / …``, with
  duplicates ``… · p_r(m)``;
- plan NLL ``= -c0 - Σ_(v,m) C[r, v] · Σ_i (log q_im - c0) · p_r(m) / …`` with ``c0`` the smoothed log
  probability of a plan no sample hit (``log(w A^-T / (K + w))``), and KL = NLL − the resampled
  reference entropy; the per-step variants the same over (group, step, action) entries; the release
  (``pdpp``) variant through the softmax's normaliser ``Z = A + Σ_entries (exp(10 p) − 1)``.

Each sum runs over the sparse (video, mode) or (video, entry) pairs, so a resample costs about as
much as one pass over the windows' K plans. With every count 1 the values equal
:func:`~ddn_rl.metrics.uncertainty.uncertainty_metrics`; with integer counts they equal that function
on the windows repeated (``tests/test_probabilistic_intervals.py`` checks both).

Examples:
    >>> gt = [[1, 2, 3], [1, 4, 3], [5, 5, 5], [5, 5, 5]]
    >>> samples = [[[1, 2, 3], [1, 4, 3]], [[1, 2, 3], [1, 0, 3]], [[5, 5, 5], [5, 5, 5]], [[5, 5, 5], [0, 5, 5]]]
    >>> r = uncertainty_intervals(samples, gt, num_actions=6, units=[0, 0, 1, 2], n_resamples=200)
    >>> value, low, high = r["mode_precision"]
    >>> round(value, 4), low <= value <= high
    (0.75, True)
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ddn_rl.metrics.bootstrap import _check_resamples, _resample_indices, group_index, seed_resample_interval
from ddn_rl.metrics.uncertainty import _prepare, uncertainty_metrics

__all__ = ["RESAMPLED_UNCERTAINTY_KEYS", "uncertainty_resamples", "uncertainty_intervals"]

#: the metrics recomputed on each resample (the keys of :func:`uncertainty_metrics` without the diagnostics)
RESAMPLED_UNCERTAINTY_KEYS = (
    "mode_precision", "mode_recall", "mode_recall/with_duplicates",
    "kl", "nll", "kl/step", "nll/step", "kl/pdpp", "nll/pdpp",
)
_PDPP_SCALE = 10.0
# at most this many gathered values per block of resamples
_MAX_ELEMENTS = 1 << 22


class _Pairs:
    """Sums of a per-window quantity over (unit, target) pairs, sorted by target then unit."""

    def __init__(self, unit: np.ndarray, target: np.ndarray, weight: np.ndarray, n_units: int, n_targets: int):
        key = target.astype(np.int64) * n_units + unit.astype(np.int64)
        uniq, inverse = np.unique(key, return_inverse=True)
        self.weight = np.bincount(inverse.reshape(-1), weights=weight, minlength=uniq.size)
        self.unit, self.target, self.n_targets = uniq % n_units, uniq // n_units, n_targets
        self.starts = np.flatnonzero(np.r_[True, self.target[1:] != self.target[:-1]]) if uniq.size else uniq

    @property
    def size(self) -> int:
        return int(self.unit.size)

    def scatter(self, counts: np.ndarray) -> np.ndarray:
        """``out[m, r] = Σ_(u, m) counts[u, r] · weight`` -> ``[n_targets, R]`` (resamples last: row gathers)."""
        out = np.zeros((self.n_targets, counts.shape[1]))
        if self.size:
            out[self.target[self.starts]] = np.add.reduceat(counts[self.unit] * self.weight[:, None], self.starts, axis=0)
        return out

    def dot(self, counts: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``Σ_(u, m) counts[u, r] · x[m, r] · weight`` -> ``[R]``."""
        if not self.size:
            return np.zeros(counts.shape[1])
        return self.weight @ (counts[self.unit] * x[self.target])


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def _xlogy_ratio(x: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``x · log(x / den)`` with ``0 · log 0 := 0``."""
    ratio = _ratio(x, den)
    return np.where(x > 0, x * np.log(np.where(ratio > 0, ratio, 1.0)), 0.0)


class _Structure:
    """Everything about the windows that does not change with the resample."""

    def __init__(self, samples, gt, num_actions, units, groups, weights, prior_weight):
        d = _prepare(samples, gt, groups, weights)
        top = max(int(d.samples.max()), int(d.gt.max()))
        if int(num_actions) != num_actions or num_actions < 1 or top >= num_actions:
            raise ValueError(f"num_actions must be an integer > every action id ({top}), got {num_actions!r}")
        if not (np.isfinite(prior_weight) and prior_weight > 0):
            raise ValueError(f"prior_weight must be finite and > 0 for resampled intervals (0 makes KL infinite), got {prior_weight!r}")
        n, k, t = d.samples.shape
        a, w = int(num_actions), float(prior_weight)
        unit, self.n_units = units
        self.n, self.t, self.n_groups = n, t, d.n_groups
        self.unit_windows = np.bincount(unit, minlength=self.n_units).astype(np.float64)
        ones = np.ones(n)

        # reference modes: (group, plan) pairs, sorted by group
        modes, mode_of = np.unique(d.group * d.n_codes + d.gt_code, return_inverse=True)
        mode_of = mode_of.reshape(-1)
        self.mode_group = modes // d.n_codes
        self.group_starts = np.flatnonzero(np.r_[True, self.mode_group[1:] != self.mode_group[:-1]])
        self.window_modes = _Pairs(unit, mode_of, ones, self.n_units, modes.size)
        # sample mass on the modes of the window's own group
        key = d.group[:, None] * d.n_codes + d.sample_code
        pos = np.minimum(np.searchsorted(modes, key), modes.size - 1)
        hit = modes[pos] == key
        rows = np.nonzero(hit)[0]
        pair, inverse = np.unique(rows * modes.size + pos[hit], return_inverse=True)
        mass = np.bincount(inverse.reshape(-1), weights=d.weights[hit], minlength=pair.size)
        cov_unit, cov_mode = unit[pair // modes.size], pair % modes.size
        self.prec = _Pairs(cov_unit, cov_mode, mass, self.n_units, modes.size)
        self.cover = _Pairs(cov_unit, cov_mode, np.ones(pair.size), self.n_units, modes.size)
        log_prior = np.log(w) - t * np.log(a)
        self.c0_plan = log_prior - np.log(k + w)
        log_q = np.logaddexp(np.log(k * mass), log_prior) - np.log(k + w)
        self.plan_gain = _Pairs(cov_unit, cov_mode, log_q - self.c0_plan, self.n_units, modes.size)

        # per-step entries: (group, step, action) of the ground truth, sorted by (group, step)
        steps = np.arange(t)
        entries, entry_of = np.unique((d.group[:, None] * t + steps) * a + d.gt, return_inverse=True)
        self.entry_gt = entries // a  # group * T + step
        self.entry_group = entries // (a * t)
        self.gt_starts = np.flatnonzero(np.r_[True, self.entry_gt[1:] != self.entry_gt[:-1]])
        self.window_entries = _Pairs(np.repeat(unit, t), entry_of.reshape(-1), np.ones(n * t), self.n_units, entries.size)
        # per-step sample mass q[i, t, a] (sparse) and where it meets an entry of the window's group
        cell = (np.arange(n)[:, None, None] * t + steps[None, None, :]) * a + d.samples  # [N, K, T]
        cells, inverse = np.unique(cell.ravel(), return_inverse=True)
        q = np.bincount(inverse.reshape(-1), weights=np.repeat(d.weights, t), minlength=cells.size)
        window, step, action = cells // (a * t), (cells // a) % t, cells % a
        ekey = (d.group[window] * t + step) * a + action
        epos = np.minimum(np.searchsorted(entries, ekey), entries.size - 1)
        on_entry = entries[epos] == ekey
        e_unit, e_entry, e_q = unit[window[on_entry]], epos[on_entry], q[on_entry]
        self.c0_step = np.log(w / a) - np.log(k + w)
        gain = np.log((k * e_q + w / a) / (k + w)) - self.c0_step
        self.step_gain = _Pairs(e_unit, e_entry, gain, self.n_units, entries.size)
        # the release formula: log-normaliser of softmax(10 q) per (window, step), averaged over steps, per unit
        lse = np.log(a + np.bincount(window * t + step, weights=np.expm1(_PDPP_SCALE * q), minlength=n * t))
        self.pdpp_lse = np.bincount(unit, weights=lse.reshape(n, t).mean(axis=1), minlength=self.n_units)
        self.pdpp_q = _Pairs(e_unit, e_entry, e_q, self.n_units, entries.size)
        self.num_actions = a
        self.widest = max(self.window_modes.size, self.prec.size, self.window_entries.size, self.step_gain.size, 1)

    def means(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        """Every metric of :data:`RESAMPLED_UNCERTAINTY_KEYS` for each column of unit counts ``[U, R]``."""
        t, a = self.t, self.num_actions
        total = self.unit_windows @ counts
        mult = self.window_modes.scatter(counts)  # [M, R]
        size = np.add.reduceat(mult, self.group_starts, axis=0)  # [G, R]
        present = (mult > 0).astype(np.float64)
        n_present = np.add.reduceat(present, self.group_starts, axis=0)
        p_mode = _ratio(mult, size[self.mode_group])
        out = {
            "mode_precision": self.prec.dot(counts, present),
            "mode_recall": self.cover.dot(counts, _ratio(present, n_present[self.mode_group])),
            "mode_recall/with_duplicates": self.cover.dot(counts, p_mode),
        }
        out["nll"] = -self.c0_plan * total - self.plan_gain.dot(counts, p_mode)
        out["kl"] = out["nll"] + _xlogy_ratio(mult, size[self.mode_group]).sum(axis=0)
        # per-step marginals of the resampled references
        mult_e = self.window_entries.scatter(counts)  # [E, R]
        size_e = size[self.entry_group]
        p_entry = _ratio(mult_e, size_e)
        out["nll/step"] = -self.c0_step * total - self.step_gain.dot(counts, p_entry) / t
        out["kl/step"] = out["nll/step"] + _xlogy_ratio(mult_e, size_e).sum(axis=0) / t
        # the release formula: P = softmax(10 p) over the A actions, Q = softmax(10 q) (fixed per window)
        boost = np.expm1(_PDPP_SCALE * p_entry)  # exp(10 p) - 1: 0 where the entry is absent from the resample
        z = a + np.add.reduceat(boost, self.gt_starts, axis=0)  # [G*T, R], every (group, step) has an entry
        size_gt = np.repeat(size, t, axis=0)
        # Σ_a P log Q = 10 Σ_a P_a q_a - LSE_Q, and Σ_a P_a q_a = (1 + Σ_entries (exp(10 p) - 1) q) / Z
        cross = (_PDPP_SCALE * (size_gt / z).sum(axis=0)
                 + _PDPP_SCALE * self.pdpp_q.dot(counts, boost / z[self.entry_gt])) / t
        out["nll/pdpp"] = self.pdpp_lse @ counts - cross
        # Σ_a P log P = 10 Σ_entries P p - log Z, with P = exp(10 p) / Z on the entries
        neg_entropy = _PDPP_SCALE * np.add.reduceat((boost + 1.0) * p_entry, self.gt_starts, axis=0) / z - np.log(z)
        out["kl/pdpp"] = out["nll/pdpp"] + (size_gt * neg_entropy).sum(axis=0) / t
        return {key: out[key] / total for key in RESAMPLED_UNCERTAINTY_KEYS}


def _unit_codes(units: Any, n: int) -> tuple[np.ndarray, int]:
    if units is None:
        return np.arange(n), n
    return group_index(units, n)


def uncertainty_resamples(
    samples: Any,
    gt: Any,
    num_actions: int,
    units: Any = None,
    n_resamples: int = 1000,
    seed: int = 0,
    groups: Any = None,
    weights: Any = None,
    prior_weight: float = 1.0,
    counts: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """``{metric: [R]}``: each uncertainty metric on ``n_resamples`` resamples of ``units``.

    ``units [N]``: each window's resampling unit (its video; ``None``: windows). A resample draws as many
    units as there are, with replacement (the cluster bootstrap, seeded by ``seed``: the same seed and
    units give the same resamples whatever the samples, so several systems or training seeds scored
    on one test split share them). ``counts [R, U]`` (how often each unit, in order of first
    appearance, is drawn) replaces the random draws. ``groups``, ``weights``, ``prior_weight`` (> 0) as
    in :func:`~ddn_rl.metrics.uncertainty.uncertainty_metrics`.

    Examples:
        >>> gt = [[1, 2], [1, 2], [3, 4]]
        >>> s = [[[1, 2], [0, 2]], [[1, 2], [1, 2]], [[3, 4], [3, 0]]]
        >>> r = uncertainty_resamples(s, gt, num_actions=5, counts=np.array([[1, 1, 1], [0, 2, 1]]))
        >>> r["mode_precision"].tolist()  # all windows once; window 1 twice, window 0 out
        [0.6666666666666666, 0.8333333333333334]
    """
    n = len(gt) if not hasattr(gt, "shape") else gt.shape[0]
    structure = _Structure(samples, gt, num_actions, _unit_codes(units, n), groups, weights, prior_weight)
    if counts is not None:
        c = np.asarray(counts, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != structure.n_units or (c < 0).any():
            raise ValueError(f"counts must be [R, {structure.n_units}] non-negative unit counts, got shape {c.shape}")
        return structure.means(np.ascontiguousarray(c.T))
    r = _check_resamples(n_resamples)
    v = structure.n_units
    out = {key: np.empty(r) for key in RESAMPLED_UNCERTAINTY_KEYS}
    rows_per_chunk = max(1, _MAX_ELEMENTS // max(structure.widest, v))
    for start, idx in _resample_indices(v, r, seed, rows_per_chunk):
        m = len(idx)
        # unit counts [V, m]: column j counts how often resample j drew each unit
        c = np.bincount((idx * m + np.arange(m)[:, None]).ravel(), minlength=v * m).reshape(v, m).astype(np.float64)
        for key, values in structure.means(c).items():
            out[key][start : start + m] = values
    return out


def uncertainty_intervals(
    samples: Any,
    gt: Any,
    num_actions: int,
    units: Any = None,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
    groups: Any = None,
    weights: Any = None,
    prior_weight: float = 1.0,
    metrics: Sequence[str] = RESAMPLED_UNCERTAINTY_KEYS,
) -> dict[str, tuple[float, float, float]]:
    """``{metric: (value, low, high)}``: the value on all windows and a bootstrap interval over ``units``.

    The interval is ``value ± t_{(1+c)/2, U-1} · sd`` with ``sd`` the standard deviation of the metric
    over the resamples of :func:`uncertainty_resamples` (the metric recomputed on each, references
    included). Not the percentile interval: a resample holds about 63 % of the distinct videos, so
    rare reference modes drop out of it and the resampled ModeRec and KL are shifted against the value;
    the percentiles inherit that shift, the standard deviation much less (``docs/metrics.md``).

    Examples:
        >>> gt = [[1, 2], [1, 2], [3, 4], [3, 4]]
        >>> s = [[[1, 2], [0, 2]], [[1, 2], [1, 2]], [[3, 4], [3, 0]], [[3, 4], [3, 4]]]
        >>> value, low, high = uncertainty_intervals(s, gt, 5, units=[0, 1, 2, 3], n_resamples=200)["mode_precision"]
        >>> value, low < value < high
        (0.75, True)
    """
    unknown = [m for m in metrics if m not in RESAMPLED_UNCERTAINTY_KEYS]
    if unknown:
        raise KeyError(f"unknown uncertainty metrics {unknown}; known: {RESAMPLED_UNCERTAINTY_KEYS}")
    values = uncertainty_metrics(samples, gt, num_actions=num_actions, groups=groups, weights=weights, prior_weight=prior_weight)
    boot = uncertainty_resamples(samples, gt, num_actions, units, n_resamples, seed, groups, weights, prior_weight)
    n_units = _unit_codes(units, len(np.asarray(gt)))[1]
    return {key: seed_resample_interval([values[key]], boot[key][None], n_units, confidence) for key in metrics}
