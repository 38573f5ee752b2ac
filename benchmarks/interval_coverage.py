"""Coverage of 90 % intervals on the real test split's video structure, with simulated per-video effects.

    python benchmarks/interval_coverage.py                     # data=default (PDPP lists), T = 3, 200 datasets
    python benchmarks/interval_coverage.py --datasets 50       # quicker
    python benchmarks/interval_coverage.py --split plate --horizon 4

The windows are the test split's (``count``/``describe_windows`` from the annotations: each video's
number of steps, each window T consecutive steps). The outcomes are simulated: video v has a step
accuracy ``q_v ~ Beta(2, 3)`` and each of its steps is right with probability ``q_v``; a window succeeds
when its T steps are right (so windows sharing steps are correlated, as real ones are). The truth is
``E[q^T]``. For each of ``--datasets`` draws the 90 % percentile bootstrap over windows (i.i.d.) and over
videos is computed and its coverage of the truth counted. Results go to
``benchmarks/results/interval_coverage.json``.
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


def main(argv=None) -> dict:
    from ddn_rl.data.annotations import load_crosstask
    from ddn_rl.data.curation import CurationConfig, describe_windows
    from ddn_rl.metrics.bootstrap import bootstrap_interval
    from ddn_rl.utils.io import atomic_write_json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", type=int, default=200)
    parser.add_argument("--resamples", type=int, default=500)
    parser.add_argument("--split", default="pdpp")
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "interval_coverage.json"))
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    a, b, T = 2.0, 3.0, args.horizon
    truth = float(np.prod([(a + k) / (a + b + k) for k in range(T)]))  # E[q^T], q ~ Beta(a, b)
    rows = describe_windows(load_crosstask(), CurationConfig(split=args.split), T, "test")
    episodes = np.array([r["episode"] for r in rows])
    first = np.array([r["segments"][0] for r in rows])  # window = steps first … first + T - 1 of its video
    videos, video = np.unique(episodes, return_inverse=True)
    steps = np.zeros(videos.size, dtype=np.int64)
    np.maximum.at(steps, video, first + T)
    rng = np.random.default_rng(0)
    hits = {"windows": 0, "videos": 0}
    widths = {"windows": [], "videos": []}
    for d in range(args.datasets):
        q = rng.beta(a, b, size=videos.size)
        right = rng.random((videos.size, int(steps.max()))) < q[:, None]
        values = np.ones(len(rows))
        for k in range(T):
            values *= right[video, first + k]
        for method, groups in (("windows", None), ("videos", video)):
            low, high = bootstrap_interval(values, n_resamples=args.resamples, seed=d, groups=groups)
            hits[method] += low <= truth <= high
            widths[method].append(high - low)
    result = {
        "split": args.split, "horizon": T, "test_windows": len(rows), "test_videos": int(videos.size),
        "datasets": args.datasets, "resamples": args.resamples, "nominal": 0.9, "truth": truth,
        "coverage": {m: hits[m] / args.datasets for m in hits},
        "median_width": {m: float(np.median(w)) for m, w in widths.items()},
        "seconds": time.perf_counter() - t0,
    }
    atomic_write_json(Path(args.out), result)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
