"""Wall-clock of the evaluation's metric functions at the size of the default test split.

    python benchmarks/metrics_speed.py                   # N = 4,567 windows of 753 videos, T = 3, K = 20, A = 105
    python benchmarks/metrics_speed.py --quick           # a small split (smoke)

Times (best of ``--repeats``) of: every planning metric (``planning_metrics``, with ``miou/cumulative``
over batches of 256), the video bootstrap of the per-window planning metrics (1,000 resamples), every
uncertainty metric of K weighted plans (``uncertainty_metrics``), and the video bootstrap of the
uncertainty metrics recomputed on each resample (``uncertainty_resamples``, 1,000 resamples), on
random plans (the times depend on the sizes, not on the values). Writes
``benchmarks/results/metrics_speed.json`` with the machine's load average, since the machine may be
shared.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> dict:
    from ddn_rl.metrics.bootstrap import bootstrap_interval
    from ddn_rl.metrics.planning import PER_SAMPLE_METRIC_KEYS, per_sample_metrics, planning_metrics
    from ddn_rl.metrics.uncertainty import uncertainty_metrics
    from ddn_rl.metrics.uncertainty_bootstrap import uncertainty_resamples
    from ddn_rl.utils.io import atomic_write_json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=4567)
    parser.add_argument("--videos", type=int, default=753)
    parser.add_argument("--plans", type=int, default=20)
    parser.add_argument("--actions", type=int, default=105)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="300 windows of 50 videos, 100 resamples, 1 repeat")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "metrics_speed.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.windows, args.videos, args.resamples, args.repeats = 300, 50, 100, 1
    n, k, t, a = args.windows, args.plans, args.horizon, args.actions
    rng = np.random.default_rng(0)
    gt = rng.integers(0, a, (n, t))
    gt[:, 0], gt[:, -1] = rng.integers(0, 12, n), rng.integers(0, 12, n)  # query groups of several windows
    pred = np.where(rng.random((n, t)) < 0.5, gt, rng.integers(0, a, (n, t)))
    samples = np.where(rng.random((n, k, t)) < 0.5, gt[:, None], rng.integers(0, a, (n, k, t)))
    weights = rng.dirichlet(np.ones(k), n)
    video = np.sort(rng.integers(0, args.videos, n))

    def video_bootstrap():
        values = per_sample_metrics(pred, gt)
        for key in PER_SAMPLE_METRIC_KEYS:
            bootstrap_interval(values[key], n_resamples=args.resamples, groups=video)

    seconds = {
        "planning_metrics": best_of(lambda: planning_metrics(pred, gt, batch_size=256), args.repeats),
        "planning_video_bootstrap": best_of(video_bootstrap, args.repeats),
        "uncertainty_metrics": best_of(lambda: uncertainty_metrics(samples, gt, a, weights=weights), args.repeats),
        "uncertainty_resamples": best_of(
            lambda: uncertainty_resamples(samples, gt, a, units=video, n_resamples=args.resamples, weights=weights), args.repeats),
    }
    result = {"windows": n, "videos": int(np.unique(video).size), "plans_per_window": k, "horizon": t, "actions": a,
              "resamples": args.resamples, "repeats": args.repeats, "seconds": seconds,
              "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count()}
    atomic_write_json(Path(args.out), result)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
