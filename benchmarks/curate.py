"""Benchmark: curate the full CrossTask release with stand-in features; time and peak memory.

    python benchmarks/curate.py            # T=3 and T=6 on all 2,750 videos, T=3 on 25 % / 50 % / 100 %
    python benchmarks/curate.py --quick    # 5 % / 10 % only (a smoke test of the script)

Every build runs in a fresh subprocess with an empty cache root, so each measurement includes the
whole curation (parse the release, render the stand-in features of the needed seconds, write the
memory-mapped trajectories and the report) and its own peak resident memory (``ru_maxrss``, which
counts the written pages of the memory-mapped output while they are mapped). The interpreter start
and the torch/torchrl imports are timed separately. A second, cached construction of the dataset is
timed too. Targets (issue 2): full T=3 build < 2 min, peak memory < 2 GB, cost linear in the videos.
Results go to ``benchmarks/results/curate.json`` (written atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "curate.json"

_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from ddn_rl.data.curation import CurationConfig
from ddn_rl.data.dataset import CrossTaskPlanning, ensure_curated
t_import = time.perf_counter() - t0
horizon, fraction, root = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
config = CurationConfig(video_fraction=fraction)
t1 = time.perf_counter()
path = ensure_curated(config, horizon, root)
t_build = time.perf_counter() - t1
rss_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t2 = time.perf_counter()
ds = CrossTaskPlanning("train", horizon=horizon, config=config, root=root, batch_size=256)
batch = ds.sample()
t_load = time.perf_counter() - t2
report = ds.report
print(json.dumps({
    "import_s": round(t_import, 2), "curate_s": round(t_build, 2), "cached_load_and_sample_s": round(t_load, 3),
    "peak_rss_mb": round(rss_build, 1),
    "videos_selected": report["videos"]["selected_videos"],
    "videos_kept": sum(report["splits"][s]["total"]["videos_kept"] for s in report["splits"]),
    "steps_stored": sum(report["splits"][s]["total"]["steps"] for s in report["splits"]),
    "windows": {s: report["splits"][s]["total"]["windows"] for s in report["splits"]},
    "batch_shape": list(batch["observation"].shape),
    "cache_mb": round(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20, 1),
}))
"""


def run_case(horizon: int, fraction: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="ddn_rl-bench-") as root:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(horizon), str(fraction), root],
                              capture_output=True, text=True, cwd=REPO)
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark case T={horizon} fraction={fraction} failed:\n{proc.stderr}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result.update({"horizon": horizon, "video_fraction": fraction, "process_wall_s": round(wall, 2)})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small fractions only (smoke test)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    cases = [(3, 0.05), (3, 0.1)] if args.quick else [(3, 0.25), (3, 0.5), (3, 1.0), (6, 1.0)]
    load_before = os.getloadavg()
    results = []
    for horizon, fraction in cases:
        r = run_case(horizon, fraction)
        results.append(r)
        print(f"T={horizon} {fraction:>5.0%} of videos: curate {r['curate_s']:6.1f} s (+ import {r['import_s']:.1f} s), "
              f"peak RSS {r['peak_rss_mb']:7.1f} MB, {r['steps_stored']} steps, windows {r['windows']}, "
              f"cache {r['cache_mb']} MB, cached load+sample {r['cached_load_and_sample_s']} s", flush=True)
    t3 = [r for r in results if r["horizon"] == 3]
    per_video = [r["curate_s"] / r["videos_selected"] for r in t3]
    summary = {
        "features": "stand-in (renderer v1, seed 0); real annotations",
        "protocol": "default CurationConfig (pdpp split, 105 actions, pdpp observation window)",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in os.getloadavg()]},
        "cases": results,
        "t3_seconds_per_video": [round(x * 1000, 2) for x in per_video],
        "t3_seconds_per_video_unit": "ms",
        "targets": {"full_t3_under_s": 120, "peak_rss_under_mb": 2048},
    }
    full = [r for r in results if r["horizon"] == 3 and r["video_fraction"] == 1.0]
    if full:
        summary["full_t3_meets_targets"] = full[0]["curate_s"] < 120 and full[0]["peak_rss_mb"] < 2048
    from ddn_rl.utils.io import atomic_write_json

    atomic_write_json(args.out, summary, indent=2, sort_keys=False)
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
