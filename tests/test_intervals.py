"""Coverage of the reported intervals on simulated per-video (and per-seed) effects.

Windows of one video overlap (a step is in up to T windows) and share the video's difficulty, so the
test split holds fewer independent units than windows. These tests draw a few hundred small simulated
test splits with a known truth and count how often the 90 % intervals contain it.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial.hermite import hermgauss

from ddn_rl.metrics.bootstrap import bootstrap_interval, bootstrap_metrics, group_index, seed_video_interval

T = 3
A, B = 2.0, 3.0  # per-video step accuracy q_v ~ Beta(A, B)
#: P(T consecutive steps right) = E[q^T] for q ~ Beta(A, B) (window counts are independent of q)
TRUTH_SR = A * (A + 1) * (A + 2) / ((A + B) * (A + B + 1) * (A + B + 2))


def simulate_splits(rng, datasets: int, videos: int, max_extra: int = 8):
    """``datasets`` test splits of ``videos`` videos: per-window success (all T steps right) and video ids.

    Video v has ``T + U{0..max_extra}`` steps, each right with probability ``q_v ~ Beta(A, B)``; its
    windows are the ``n_v - T + 1`` runs of T consecutive steps (so they overlap, as curated windows do).
    Vectorised over datasets and videos; returns lists of ``(values [N], groups [N])``.
    """
    steps = T + rng.integers(0, max_extra + 1, size=(datasets, videos))
    length = T + max_extra
    q = rng.beta(A, B, size=(datasets, videos, 1))
    right = rng.random((datasets, videos, length)) < q
    windows = np.lib.stride_tricks.sliding_window_view(right, T, axis=2).all(axis=3)  # [D, V, length - T + 1]
    valid = np.arange(length - T + 1) < (steps - T + 1)[..., None]
    vid = np.broadcast_to(np.arange(videos)[:, None], valid.shape[1:])
    return [(windows[d][valid[d]].astype(float), vid[valid[d]]) for d in range(datasets)]


def coverage(splits, truth, by_video: bool):
    hits = 0
    for d, (values, groups) in enumerate(splits):
        low, high = bootstrap_interval(values, n_resamples=400, seed=d, groups=groups if by_video else None)
        hits += low <= truth <= high
    return hits / len(splits)


def test_video_bootstrap_covers_and_window_bootstrap_does_not():
    splits = simulate_splits(np.random.default_rng(1), datasets=500, videos=100)
    by_video = coverage(splits, TRUTH_SR, by_video=True)
    by_window = coverage(splits, TRUTH_SR, by_video=False)
    # measured: 0.876 over videos, 0.636 over windows (500 splits of 100 videos, ~500 windows each; nominal
    # 0.90; the percentile bootstrap's small shortfall shrinks with more videos: the test split has 805)
    assert by_video >= 0.85, by_video
    assert by_window < 0.75, by_window


def test_bootstrap_metrics_by_video_matches_bootstrap_interval():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 20, size=(120, 3))
    pred = np.where(rng.random((120, 3)) < 0.6, gt, rng.integers(0, 20, size=(120, 3)))
    videos = np.repeat(np.arange(30), 4)
    res = bootstrap_metrics(pred, gt, metrics=("success_rate", "miou/batch"), n_resamples=200, groups=videos)
    sr = (pred == gt).all(axis=1).astype(float)
    assert res["success_rate"][1:] == pytest.approx(bootstrap_interval(sr, n_resamples=200, groups=videos))
    assert res["success_rate"][0] == pytest.approx(sr.mean())
    assert res["miou/batch"][1] <= res["miou/batch"][0] <= res["miou/batch"][2]
    # a video of identical windows counts once: the same as bootstrapping the 30 video means
    per_video = sr.reshape(30, 4).mean(axis=1)
    equal = bootstrap_interval(np.repeat(per_video, 4), n_resamples=200, groups=videos)
    assert equal == pytest.approx(bootstrap_interval(sr, n_resamples=200, groups=videos))
    # a non-mean statistic runs per resample over the windows of the drawn videos
    low, high = bootstrap_interval(sr, statistic=np.median, n_resamples=50, groups=videos)
    assert 0.0 <= low <= high <= 1.0
    codes, n = group_index(videos[::-1], 120)
    assert n == 30 and codes[0] == 0
    with pytest.raises(ValueError, match="one label per window"):
        bootstrap_interval(sr, groups=videos[:-1])


def _truth_seed_video(mu: float, sd_seed: float, sd_video: float) -> float:
    """E[sigmoid(mu + a + u)], a ~ N(0, sd_seed²), u ~ N(0, sd_video²), by Gauss–Hermite quadrature."""
    x, w = hermgauss(60)
    a, b = np.meshgrid(np.sqrt(2) * sd_seed * x, np.sqrt(2) * sd_video * x, indexing="ij")
    weights = np.outer(w, w) / np.pi
    return float((weights / (1 + np.exp(-(mu + a + b)))).sum())


@pytest.mark.parametrize("sd_seed", [0.0, 0.6])
def test_seed_video_interval_covers_both_sources(sd_seed):
    """3 training seeds scored on one test split of 80 videos; truth = a fresh seed on fresh videos."""
    rng = np.random.default_rng(2)
    datasets, videos, seeds, mu = 500, 80, 3, -1.0
    truth = _truth_seed_video(mu, sd_seed, 1.0)
    hits = hits_t = 0
    for d in range(datasets):
        m = rng.integers(1, 12, size=videos)
        groups = np.repeat(np.arange(videos), m)
        u = rng.normal(size=videos)[groups]
        a = rng.normal(size=(seeds, 1)) * sd_seed
        values = (rng.random((seeds, groups.size)) < 1 / (1 + np.exp(-(mu + a + u)))).astype(float)
        mean, low, high = seed_video_interval(values, groups, n_resamples=300, seed=d)
        hits += low <= truth <= high
        s = values.mean(axis=1)
        half = 2.919986 * s.std(ddof=1) / np.sqrt(seeds)  # the t-interval over seeds alone
        hits_t += abs(s.mean() - truth) <= half
    # measured: 0.914 (no seed spread) / 0.862 (seed spread 0.6 on the logit); t over seeds alone: 0.686 / 0.858
    assert hits / datasets >= 0.85, hits / datasets
    if sd_seed == 0.0:
        assert hits_t / datasets < 0.8


def test_seed_video_interval_basics():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(50), 3)
    det = np.tile((rng.random(150) < 0.3).astype(float), (3, 1))  # a deterministic system: seeds agree
    mean, low, high = seed_video_interval(det, groups, n_resamples=300)
    assert low < mean < high  # not zero width: the test-sampling error remains
    one = seed_video_interval(det[:1], groups, n_resamples=300)
    assert one[0] == pytest.approx(mean) and one[2] - one[1] == pytest.approx(high - low, rel=0.05)
    assert seed_video_interval(np.ones((3, 150)), groups) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="seeds, windows"):
        seed_video_interval(np.ones(5), None)


def test_evaluate_planning_reports_its_interval_and_variants():
    from ddn_rl.evaluation.evaluate import PlanningOutcome, evaluate_planning
    from ddn_rl.metrics.planning import miou

    rng = np.random.default_rng(0)
    gt = rng.integers(0, 30, size=(200, 3))
    pred = np.where(rng.random((200, 3)) < 0.5, gt, rng.integers(0, 30, size=(200, 3)))
    video = np.repeat(np.arange(40), 5)
    out = PlanningOutcome(window=np.arange(200), task=np.zeros(200, dtype=int), gt=gt, pred=pred, video=video)
    res = evaluate_planning(out, n_resamples=200)
    assert res["interval"]["method"] == "videos" and res["interval"]["num_videos"] == 40
    assert res["intervals"]["success_rate"] == list(bootstrap_interval((pred == gt).all(1).astype(float), n_resamples=200,
                                                                       groups=video))
    whole = miou(pred, gt, variant="batch")
    assert res["metrics"]["miou/batch"] < whole  # batches of 32 pool fewer ids than one batch of 200
    assert res["metric_variants"]["miou/batch_size"] == 32 and "id numbering" in res["metric_variants"]["miou/bitwise"]
    assert evaluate_planning(out, n_resamples=50, miou_batch_size=None)["metrics"]["miou/batch"] == whole
    # SCHEMA's cumulative mIoU: batches of 256 consecutive windows (here one batch of 200), in the split's order
    assert res["metrics"]["miou/cumulative"] == miou(pred, gt, variant="cumulative", batch_size=256)
    assert res["metric_variants"]["miou/cumulative_batch_size"] == 256 and "SCHEMA" in res["metric_variants"]["miou/cumulative"]
    small = evaluate_planning(out, n_resamples=50, cumulative_batch_size=16)
    assert small["metrics"]["miou/cumulative"] == miou(pred, gt, variant="cumulative", batch_size=16)
    no_video = PlanningOutcome(window=np.arange(200), task=np.zeros(200, dtype=int), gt=gt, pred=pred)
    assert evaluate_planning(no_video, n_resamples=50)["interval"]["method"] == "windows"  # said, not hidden
    kept = evaluate_planning(out, n_resamples=50, keep_per_window=True)
    assert kept["per_window"]["success_rate"].shape == (200,) and (kept["video"] == video).all()
