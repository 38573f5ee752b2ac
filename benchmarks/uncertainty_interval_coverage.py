"""Coverage of 90 % intervals of the uncertainty metrics (ModePrec, ModeRec, KL, NLL) on simulated test
splits with per-video effects, for three ways of resampling videos.

    python benchmarks/uncertainty_interval_coverage.py                 # 100 videos, 300 datasets
    python benchmarks/uncertainty_interval_coverage.py --videos 300 --datasets 200

The simulation (``simulate``): 8 tasks of 5 query contexts each (a first and a last action, ``A`` = 20
actions, T = 3); a context has 1–4 middle actions (its modes) with Dirichlet(1) probabilities. A video
picks a task, has 3–11 windows, each window a context of its task (task-specific context weights)
and a ground-truth plan from the context's modes. The system returns K = 10 plans per window: with
probability ``α_v ~ Beta(2, 3)`` (the video's quality) a plan drawn from the context's modes, else a
random middle action. The truth of each metric is its mean over ``--truth-sets`` independent test
splits of the same number of videos (the metric of a split depends on the split: the references
are its own ground truth). Each dataset's intervals:

- ``per_window``: the percentile bootstrap over videos of the per-window values (the references held
  fixed at the full split's);
- ``percentile``: the metric recomputed on each resample of videos (references included,
  :func:`ddn_rl.metrics.uncertainty_bootstrap.uncertainty_resamples`), its 5 % and 95 % quantiles;
- ``t_sd``: the same resamples, ``value ± t_{0.95, V-1} · sd`` (what the evaluation reports).

Results go to ``benchmarks/results/uncertainty_interval_coverage.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

A, K, T = 20, 10, 3
TASKS, CONTEXTS = 8, 5
KEYS = ("mode_precision", "mode_recall", "kl", "nll", "kl/pdpp", "nll/pdpp")


def make_population(seed: int = 123) -> dict:
    rng = np.random.default_rng(seed)
    n = TASKS * CONTEXTS
    n_modes = rng.integers(1, 5, n)
    middle = np.stack([rng.choice(A, 4, replace=False) for _ in range(n)])  # the first n_modes are the modes
    prob = np.zeros((n, 4))
    for c in range(n):
        prob[c, : n_modes[c]] = rng.dirichlet(np.ones(n_modes[c]))
    return {"first": rng.integers(0, A, n), "last": rng.integers(0, A, n), "middle": middle,
            "cum": np.cumsum(prob, axis=1), "context_cum": np.cumsum(rng.dirichlet(np.ones(CONTEXTS) * 0.7, size=TASKS), axis=1)}


def _pick(cum: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise inverse CDF: the first column whose cumulative probability exceeds ``u``."""
    return np.minimum((u[..., None] >= cum).sum(axis=-1), cum.shape[-1] - 1)


def simulate(pop: dict, rng, videos: int):
    """One test split: ``(samples [N, K, T], gt [N, T], video [N])``."""
    video = np.repeat(np.arange(videos), rng.integers(3, 12, videos))
    n = video.size
    task = rng.integers(0, TASKS, videos)[video]
    quality = rng.beta(2, 3, videos)[video]
    context = task * CONTEXTS + _pick(pop["context_cum"][task], rng.random(n))
    mode = _pick(pop["cum"][context], rng.random(n))
    gt = np.stack([pop["first"][context], pop["middle"][context, mode], pop["last"][context]], axis=1)
    drawn = pop["middle"][context[:, None], _pick(pop["cum"][context][:, None, :].repeat(K, 1), rng.random((n, K)))]
    middle = np.where(rng.random((n, K)) < quality[:, None], drawn, rng.integers(0, A, (n, K)))
    samples = np.stack([np.repeat(gt[:, :1], K, 1), middle, np.repeat(gt[:, 2:], K, 1)], axis=2)
    return samples, gt, video


def per_window_values(samples, gt) -> dict:
    from ddn_rl.metrics.uncertainty import kl_divergence, mode_precision, mode_recall, negative_log_likelihood

    return {"mode_precision": mode_precision(samples, gt, per_sample=True),
            "mode_recall": mode_recall(samples, gt, per_sample=True),
            "kl": kl_divergence(samples, gt, A, per_sample=True),
            "nll": negative_log_likelihood(samples, gt, A, per_sample=True),
            "kl/pdpp": kl_divergence(samples, gt, A, variant="pdpp", per_sample=True),
            "nll/pdpp": negative_log_likelihood(samples, gt, A, variant="pdpp", per_sample=True)}


def coverage(videos: int, datasets: int, resamples: int, truth_sets: int, seed: int = 7, population: int = 123,
             methods=("per_window", "percentile", "t_sd")) -> dict:
    from ddn_rl.metrics.bootstrap import bootstrap_interval, student_t_quantile
    from ddn_rl.metrics.uncertainty import uncertainty_metrics
    from ddn_rl.metrics.uncertainty_bootstrap import uncertainty_resamples

    pop = make_population(population)
    rng = np.random.default_rng(seed)
    draws = [uncertainty_metrics(*simulate(pop, rng, videos)[:2], num_actions=A) for _ in range(truth_sets)]
    truth = {k: float(np.mean([d[k] for d in draws])) for k in KEYS}
    spread = {k: float(np.std([d[k] for d in draws], ddof=1)) for k in KEYS}
    hits = {m: {k: 0 for k in KEYS} for m in methods}
    widths = {m: {k: [] for k in KEYS} for m in methods}
    t = student_t_quantile(0.95, videos - 1)
    for d in range(datasets):
        samples, gt, video = simulate(pop, rng, videos)
        values = per_window_values(samples, gt) if "per_window" in methods else None
        point = uncertainty_metrics(samples, gt, num_actions=A)
        boot = uncertainty_resamples(samples, gt, A, units=video, n_resamples=resamples, seed=d)
        for k in KEYS:
            value = point[k]
            intervals = {
                "per_window": lambda: bootstrap_interval(values[k], n_resamples=resamples, seed=d, groups=video),
                "percentile": lambda: tuple(np.quantile(boot[k], [0.05, 0.95])),
                "t_sd": lambda: (value - t * boot[k].std(ddof=1), value + t * boot[k].std(ddof=1)),
            }
            for m in methods:
                low, high = intervals[m]()
                hits[m][k] += low <= truth[k] <= high
                widths[m][k].append(high - low)
    return {"population": population, "videos": videos, "datasets": datasets, "resamples": resamples, "truth_sets": truth_sets,
            "truth": truth, "sd_over_splits": spread,
            "coverage": {m: {k: hits[m][k] / datasets for k in KEYS} for m in methods},
            "median_width": {m: {k: float(np.median(widths[m][k])) for k in KEYS} for m in methods}}


def main(argv=None) -> dict:
    from ddn_rl.utils.io import atomic_write_json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=int, nargs="+", default=[100])
    parser.add_argument("--datasets", type=int, default=300)
    parser.add_argument("--resamples", type=int, default=400)
    parser.add_argument("--truth-sets", type=int, default=2000)
    parser.add_argument("--populations", type=int, nargs="+", default=[123], help="seeds of the simulated task populations")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "uncertainty_interval_coverage.json"))
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    runs = [coverage(v, args.datasets, args.resamples, args.truth_sets, population=p) for p in args.populations for v in args.videos]
    result = {"nominal": 0.9, "simulation": {"actions": A, "plans_per_window": K, "horizon": T, "tasks": TASKS,
                                             "contexts_per_task": CONTEXTS}, "runs": runs, "seconds": time.perf_counter() - t0}
    atomic_write_json(Path(args.out), result)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
