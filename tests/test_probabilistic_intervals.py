"""Intervals of the uncertainty metrics: the resampled metrics equal the metrics on the resampled test
set, the intervals are reported by evaluate_uncertainty and compare, and they cover on simulated data."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from recipe_modules import import_recipe

from ddn_rl.metrics.uncertainty import uncertainty_metrics
from ddn_rl.metrics.uncertainty_bootstrap import RESAMPLED_UNCERTAINTY_KEYS, uncertainty_intervals, uncertainty_resamples


def _split(seed: int, n: int = 60, k: int = 5, t: int = 3, a: int = 7, videos: int = 20):
    rng = np.random.default_rng(seed)
    gt = rng.integers(0, a, (n, t))
    gt[:, 0], gt[:, -1] = rng.integers(0, 2, n), rng.integers(0, 2, n)  # few groups, several modes each
    samples = np.where(rng.random((n, k, t)) < 0.6, gt[rng.integers(0, n, n)][:, None], rng.integers(0, a, (n, k, t)))
    weights = rng.dirichlet(np.ones(k), n)
    video = np.sort(rng.integers(0, videos, n))
    return samples, gt, weights, video, a


@pytest.mark.parametrize("seed", range(3))
def test_each_resample_is_the_metric_on_the_repeated_windows(seed):
    samples, gt, weights, video, a = _split(seed, t=[3, 1, 4][seed])
    units = np.unique(video, return_index=True)[1].argsort().argsort()[np.unique(video, return_inverse=True)[1]]  # first-appearance codes
    n_units = units.max() + 1
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 3, (4, n_units))
    counts[0] = 1  # the split itself
    counts[1, :] = 0
    counts[1, :3] = [2, 0, 1]  # most videos out
    got = uncertainty_resamples(samples, gt, a, units=video, weights=weights, counts=counts)
    for r in range(len(counts)):
        keep = np.concatenate([np.flatnonzero(units == u) for u in range(n_units) for _ in range(counts[r, u])])
        expected = uncertainty_metrics(samples[keep], gt[keep], a, weights=weights[keep])
        for key in RESAMPLED_UNCERTAINTY_KEYS:
            assert got[key][r] == pytest.approx(expected[key], rel=1e-9, abs=1e-12), (r, key)


def test_resamples_are_seeded_shared_and_vectorised():
    samples, gt, weights, video, a = _split(0)
    one = uncertainty_resamples(samples, gt, a, units=video, n_resamples=300, seed=3)
    assert all(v.shape == (300,) for v in one.values())
    again = uncertainty_resamples(samples, gt, a, units=video, n_resamples=300, seed=3)
    assert all((one[k] == again[k]).all() for k in one)
    # another system on the same split gets the same resamples: a perfect system scores 1 on every one
    perfect = uncertainty_resamples(np.repeat(gt[:, None], 5, axis=1), gt, a, units=video, n_resamples=300, seed=3)
    assert (perfect["mode_precision"] == 1.0).all()
    assert uncertainty_resamples(samples, gt, a, units=None, n_resamples=10)["kl"].shape == (10,)  # windows as units
    with pytest.raises(ValueError, match="prior_weight"):
        uncertainty_resamples(samples, gt, a, units=video, prior_weight=0.0)
    with pytest.raises(ValueError, match="counts"):
        uncertainty_resamples(samples, gt, a, units=video, counts=np.ones((2, 3)))


def test_intervals_are_centred_on_the_value_and_widen_with_fewer_videos():
    samples, gt, weights, _, a = _split(1, n=40)
    samples, gt, weights = (np.repeat(x, 3, axis=0) for x in (samples, gt, weights))  # each video: 3 equal windows
    video = np.repeat(np.arange(40), 3)
    value = uncertainty_metrics(samples, gt, a, weights=weights)
    many = uncertainty_intervals(samples, gt, a, units=np.arange(120), weights=weights, n_resamples=300)
    few = uncertainty_intervals(samples, gt, a, units=video, weights=weights, n_resamples=300)
    for key in ("mode_precision", "mode_recall", "kl", "nll", "kl/pdpp"):
        v, low, high = few[key]
        assert v == pytest.approx(value[key]) and low < v < high
        assert high - v == pytest.approx(v - low)
        assert few[key][2] - few[key][1] > 1.3 * (many[key][2] - many[key][1])  # 40 videos, not 120 windows
    with pytest.raises(KeyError, match="unknown"):
        uncertainty_intervals(samples, gt, a, units=video, metrics=("sample_modes",))


@pytest.mark.slow
def test_resampled_intervals_cover_on_simulated_videos():
    """The benchmark's simulation, smaller: t · sd over resamples with the references recomputed."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from uncertainty_interval_coverage import coverage

    result = coverage(videos=80, datasets=120, resamples=150, truth_sets=300, methods=("t_sd",))
    cov = result["coverage"]["t_sd"]
    # nominal 0.90 (the benchmark, 300 splits: 87-94 %); 120 splits: ± 2.7 points of sampling error
    assert min(cov.values()) >= 0.82, cov


def test_evaluate_uncertainty_reports_intervals_over_videos():
    from ddn_rl.evaluation.evaluate import PlanningOutcome, evaluate_uncertainty, plan_weights
    from ddn_rl.metrics.bootstrap import seed_resample_interval

    samples, gt, _, video, a = _split(2, n=90, videos=30)
    scores = np.random.default_rng(0).normal(size=samples.shape[:2])
    out = PlanningOutcome(window=np.arange(90), task=None, gt=gt, pred=samples[:, 0], video=video, plans=samples,
                          plans_score=scores)
    res = evaluate_uncertainty(out, num_actions=a, n_resamples=200, keep_resamples=True)
    assert res["interval"]["method"] == "videos/recomputed" and res["interval"]["num_videos"] == len(np.unique(video))
    boot = uncertainty_resamples(samples, gt, a, units=video, n_resamples=200, weights=plan_weights(scores))
    for key in RESAMPLED_UNCERTAINTY_KEYS:
        low, high = res["intervals"][key]
        assert low < res["metrics"][key] < high
        assert (res["resamples"][key] == boot[key]).all()
        assert [low, high] == list(seed_resample_interval([res["metrics"][key]], boot[key][None], res["interval"]["num_videos"])[1:])
    by_window = evaluate_uncertainty(out, num_actions=a, n_resamples=200, interval="windows")
    assert by_window["interval"]["method"] == "windows/recomputed" and "resamples" not in by_window


def _compare_recipe():
    return import_recipe("compare", "compare_recipe_for_table3")


def test_compare_table3_interval_covers_seeds_and_videos():
    from ddn_rl.evaluation.evaluate import PlanningOutcome, evaluate_uncertainty
    from ddn_rl.metrics.bootstrap import seed_resample_interval

    compare = _compare_recipe()
    samples, gt, _, video, a = _split(3, n=90, videos=30)
    rng = np.random.default_rng(1)
    records, store = [], {}
    for seed in range(3):
        noisy = np.where(rng.random(samples.shape) < 0.2, rng.integers(0, a, samples.shape), samples)  # the seeds differ
        for name, plans in (("ddn", noisy), ("fixed", samples)):  # "fixed": the same plans at every seed
            out = PlanningOutcome(window=None, task=None, gt=gt, pred=plans[:, 0], video=video, plans=plans,
                                  plans_score=np.zeros(plans.shape[:2]))
            rec = {"system": name, "horizon": 3, "seed": seed,
                   "uncertainty": evaluate_uncertainty(out, a, n_resamples=150, keep_resamples=True)}
            compare.split_per_window(rec, store)
            assert "resamples" not in rec["uncertainty"] and "video" not in rec["uncertainty"]
            records.append(rec)
    table = compare.aggregate(records, "uncertainty", compare.UNCERTAINTY_METRICS, 0.9, per_window=store)
    values = [r["uncertainty"]["metrics"]["kl"] for r in records if r["system"] == "ddn"]
    boot = np.stack([v["kl"] for v in store[("uncertainty", 3, "ddn")]])
    assert table[3]["ddn"]["kl"] == pytest.approx(seed_resample_interval(values, boot, len(np.unique(video))))
    mean, low, high = table[3]["fixed"]["mode_precision"]
    assert low < mean < high  # no seed spread, but the test-sampling error remains
    assert set(table[3]["ddn"]) == set(compare.UNCERTAINTY_METRICS)
