"""Benchmark: the cost of cache verification on a cached load of the default train split.

    python benchmarks/cache_load.py                  # full default protocol (PDPP, T=3, stand-in), 7 rounds
    python benchmarks/cache_load.py --quick          # 40 videos, 5 rounds (a smoke test of the script)
    python benchmarks/cache_load.py --root /path     # reuse (or fill) a cache root instead of a temporary one

The entry is curated once (not timed). Each round then times, back to back in a rotating order, a cached
construction ``CrossTaskPlanning("train", horizon=3, config=...)`` (what a recipe pays: parse the
release, key the entry, check and open it) with each verification mode:

- ``sizes``: layout, file set, sizes and the window index, no checksums (the baseline);
- ``sampled``: the default: also CRC-32 of the first, last and 4 random 1 MiB blocks of every file;
- ``full``: CRC-32 of every byte of the split's files;

plus ``load_cached_split`` alone per mode, and, for reference, the old unsafe
``TensorDict.load_memmap`` of the same split folder. Reported: the median time of each over the rounds
and the median over rounds of the per-round ratio to ``sizes`` (the overhead), and the checksum work
itself (median ``open_<mode>`` minus median ``open_sizes``) as a share of the median cached
construction, a steadier figure on a busy machine. The page cache is warm
(the entry was just written and is read every round): a cold read would cost every mode the disk
time of the bytes it reads, which ``sampled`` keeps at about 12 MiB per split. Results go to
``benchmarks/results/cache_load.json`` (written atomically).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "cache_load.json"
sys.path.insert(0, str(REPO))

MODES = ("sizes", "sampled", "full")


def _timed(fn) -> float:
    gc.collect()  # the previous case's garbage (a whole replay buffer) is not this load's cost
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(root: Path, rounds: int, max_videos: int | None, horizon: int = 3) -> dict:
    import logging

    from ddn_rl.data.cache import BLOCK_SIZE, SAMPLED_BLOCKS
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning, ensure_curated, load_cached_split

    logging.getLogger("ddn_rl").setLevel(logging.WARNING)
    config = CurationConfig(max_videos=max_videos)
    t0 = time.perf_counter()
    entry = ensure_curated(config, horizon, root)
    curate_s = time.perf_counter() - t0
    split_bytes = sum(f.stat().st_size for f in (entry / "train").rglob("*.memmap"))

    def construct(mode):
        return lambda: CrossTaskPlanning("train", horizon=horizon, config=config, root=root, verify=mode)

    def open_only(mode):
        return lambda: load_cached_split(entry, "train", horizon, mode)

    def legacy():
        from tensordict import TensorDict

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            TensorDict.load_memmap(entry / "train")

    cases = {**{f"construct_{m}": construct(m) for m in MODES}, **{f"open_{m}": open_only(m) for m in MODES},
             "open_legacy_tensordict_load_memmap": legacy}
    for fn in cases.values():  # warm-up: imports, page cache
        fn()
    times: dict[str, list[float]] = {name: [] for name in cases}
    names = list(cases)
    for r in range(rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            times[name].append(_timed(cases[name]))

    def ratios(num: str, den: str) -> list[float]:
        return [a / b for a, b in zip(times[num], times[den])]

    out = {
        "medians_s": {name: round(statistics.median(ts), 4) for name, ts in times.items()},
        "overhead_vs_sizes_median_of_round_ratios": {
            f"{kind}_{m}": round(statistics.median(ratios(f"{kind}_{m}", f"{kind}_sizes")) - 1.0, 4)
            for kind in ("construct", "open") for m in ("sampled", "full")
        },
        "rounds_s": {name: [round(t, 4) for t in ts] for name, ts in times.items()},
    }
    med = {name: statistics.median(ts) for name, ts in times.items()}
    full_extra = med["open_full"] - med["open_sizes"]
    # the checksum work is what open_<mode> adds to open_sizes; the construction's own noise (mostly
    # parsing the release) is larger than that work, so this estimate is the steadier one
    out["checksum_cost"] = {
        m: {"extra_s": round(med[f"open_{m}"] - med["open_sizes"], 4),
            "share_of_cached_load": round((med[f"open_{m}"] - med["open_sizes"]) / med["construct_sizes"], 4)}
        for m in ("sampled", "full")
    }
    out["layout_checks_vs_legacy_extra_s"] = round(med["open_sizes"] - med["open_legacy_tensordict_load_memmap"], 4)
    out.update({
        "entry": entry.name,
        "rounds": rounds,
        "train_split_memmap_mb": round(split_bytes / 2**20, 1),
        "train_rows": int(json.loads((entry / "meta.json").read_text())["splits"]["train"]["rows"]),
        "block_size": BLOCK_SIZE,
        "sampled_blocks_per_file": f"first, last + {SAMPLED_BLOCKS} random",
        "full_checksum_throughput_gb_s": round(split_bytes / full_extra / 1e9, 2) if full_extra > 0 else None,
        "curate_s_untimed_setup": round(curate_s, 2),
    })
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="40 videos, 5 rounds (smoke test)")
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds (default 7; --quick: 5)")
    parser.add_argument("--root", type=Path, default=None, help="cache root (default: a temporary one)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rounds = args.rounds or (5 if args.quick else 7)
    if rounds < 5:
        parser.error("--rounds: at least 5")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="ddn_rl-bench-") as tmp:
        root = args.root if args.root is not None else Path(tmp)
        result = run(root, rounds, 40 if args.quick else None)
    result = {
        "what": "cached CrossTaskPlanning('train', horizon=3) with each cache verification mode (warm page cache)",
        "protocol": "default CurationConfig (pdpp split, 105 actions, stand-in features)" + (" , 40 videos" if args.quick else ""),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in os.getloadavg()]},
        **result,
    }
    from ddn_rl.utils.io import atomic_write_json

    atomic_write_json(args.out, result, sort_keys=False)
    print(json.dumps({k: result[k] for k in ("medians_s", "overhead_vs_sizes_median_of_round_ratios", "checksum_cost")},
                     indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
