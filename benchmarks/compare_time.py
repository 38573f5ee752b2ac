"""Benchmark: wall clock of ``recipes/compare.py`` (a preset), this checkout against an earlier one, interleaved.

    git worktree add -f /tmp/perf-before main --detach      # the code to compare against
    nice -n 10 python benchmarks/compare_time.py --before /tmp/perf-before --rounds 2

Each round runs the preset once with each checkout (the order alternates between rounds, so drift in
the machine's load falls on both), each in a fresh subprocess with ``PYTHONPATH`` set to its checkout,
``logger=none`` and the shared data cache (warmed first by an unmeasured run, so curation is not
timed). Recorded per run: wall clock, the 1-min load average before and after, the run's own
``elapsed_s``, every job's ``train_s`` / ``eval_s`` (summed per system), and whether its tables equal
those of the first run of the same checkout and those of the other checkout. Medians over the rounds.
Results go to ``benchmarks/results/compare_time.json`` (written atomically after every run; ``complete``
is false until the last round has run, so a stopped benchmark keeps the runs it made).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "compare_time.json"


def load() -> float:
    return os.getloadavg()[0]


def run(checkout: Path, overrides: list[str], run_dir: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    cmd = [sys.executable, str(checkout / "recipes" / "compare.py"), *overrides, "logger=none", f"hydra.run.dir={run_dir}"]
    before = load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    results = json.loads((run_dir / "results.json").read_text())
    per_system: dict[str, dict[str, float]] = {}
    for r in results["runs"]:
        cell = per_system.setdefault(r["system"], {"train_s": 0.0, "eval_s": 0.0})
        cell["train_s"] += r["train_s"]
        cell["eval_s"] += r["eval_s"]
    return {"wall_s": wall, "elapsed_s": results["elapsed_s"], "load_before": before, "load_after": load(),
            "workers": results["machine"].get("workers", 1), "per_system_s": per_system,
            "job_s_total": sum(c["train_s"] + c["eval_s"] for c in per_system.values()),
            "tables": results["tables"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, default=Path("/tmp/perf-before"), help="checkout of the code to compare against")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--override", action="append", default=[], help="extra recipe overrides (repeatable)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    checkouts = {"before": args.before.resolve(), "after": REPO}
    overrides = [f"compare={args.preset}", *args.override]
    tmp = Path(tempfile.mkdtemp(prefix="compare_time_"))
    # warm the cache: every horizon's splits and UAAA's storage variant curated before anything is timed
    warm = {"seeds": "[0]", "planning_systems": "[random,uaaa]", "walkthrough_systems": "[]", "optim.epochs": "1"}
    run(REPO, [o for o in overrides if o.split("=", 1)[0] not in warm] + [f"{k}={v}" for k, v in warm.items()], tmp / "warm")
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    for i in range(args.rounds):
        for name in (("before", "after") if i % 2 == 0 else ("after", "before")):
            record = run(checkouts[name], overrides, tmp / f"{name}{i}")
            record["round"] = i
            print(f"round {i} {name}: {record['wall_s']:.1f} s (load {record['load_before']:.2f} -> {record['load_after']:.2f})", flush=True)
            runs[name].append(record)
            write(args, checkouts, runs, complete=i == args.rounds - 1 and all(len(rs) == args.rounds for rs in runs.values()))


def write(args, checkouts: dict, runs: dict, complete: bool) -> None:
    """The results so far (``complete`` false until every round has run: a stopped benchmark keeps its runs)."""
    done = {n: rs for n, rs in runs.items() if rs}
    same_within = {n: all(r["tables"] == rs[0]["tables"] for r in rs) for n, rs in done.items()}
    same_across = runs["before"][0]["tables"] == runs["after"][0]["tables"] if len(done) == 2 else None
    med = {n: statistics.median(r["wall_s"] for r in rs) for n, rs in done.items()}
    out = {
        "what": f"recipes/compare.py compare={args.preset} {' '.join(args.override)} logger=none, wall clock, "
                "this checkout (after) against --before, interleaved rounds, data cache warm",
        "before": {"checkout": str(checkouts["before"]), "commit": _commit(checkouts["before"])},
        "after": {"checkout": str(REPO), "commit": _commit(REPO)},
        "rounds": args.rounds,
        "complete": complete,
        "median_wall_s": med,
        "speedup_median": med["before"] / med["after"] if len(med) == 2 else None,
        "median_job_s_total": {n: statistics.median(r["job_s_total"] for r in rs) for n, rs in done.items()},
        "tables_identical_within_checkout": same_within,
        "tables_identical_before_vs_after": same_across,
        "runs": {n: [{k: v for k, v in r.items() if k != "tables"} for r in rs] for n, rs in runs.items()},
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "python": sys.version.split()[0]},
    }
    sys.path.insert(0, str(REPO))
    from ddn_rl.utils.io import atomic_write_json

    atomic_write_json(args.out, out)
    if complete:
        print(json.dumps({k: out[k] for k in ("median_wall_s", "speedup_median", "tables_identical_within_checkout",
                                              "tables_identical_before_vs_after")}, indent=1))


def _commit(path: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"


if __name__ == "__main__":
    main()
