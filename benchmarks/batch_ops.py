"""The per-batch operations of an evaluation or training step, the library's form against the one it replaced.

Timed on one thread at the shapes the full comparison gives them (T = 3, 3,200-d features), the two forms
alternating, ``--repeats`` rounds of ``--calls`` calls; medians; each pair is checked to give the same
result (bit for bit, or the same answer):

- ``input_check``: the NaN/inf test of a walkthrough batch ``[1024, 4, 3200]`` and of a planning batch's
  starts ``[1024, 3200]``: ``torch.isfinite(x).all()`` against :func:`ddn_rl.utils.finite.all_finite`;
- ``pick_steps``: the walkthrough's shuffled clips (``[1024, 4, 3200]`` by ``[1024, 4]`` permutations) and
  causal InfoGAN's picked pair (``[256, 3, 3200]`` by ``[256, 1]``): ``torch.take_along_dim`` with the
  index broadcast over the features against :func:`ddn_rl.utils.indexing.take_steps`;
- ``window_goal``: a ``[256, 3]`` batch's goal, the window's last next-observation for every step:
  a ``[B, T, D]`` copy against one ``[B, 1, D]`` copy expanded (what ``CrossTaskPlanning`` batches hold);
- ``window_frames``: UAAA's training batch (``sample()`` of 256 windows of the comparison's T = 3 training
  split with its frames kept): every step's frames (``batch_frames="all"``) against the start's alone
  (``"start"``, what the comparison gives UAAA); the same windows, every other entry and the start's
  frames equal. The split is curated into the cache on first use (about a minute); ``--toy-data`` uses a
  small generated release instead (smoke runs).

    python benchmarks/batch_ops.py                  # benchmarks/results/batch_ops.json
    python benchmarks/batch_ops.py --scale 0.05 --calls 2 --repeats 1 --toy-data --out /tmp/ops.json   # a smoke run
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "batch_ops.json"


def timed(fn, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls


def compare(old, new, same, calls: int, repeats: int) -> dict:
    """Medians of ``old`` and ``new`` (seconds a call), alternating, and whether ``same(old(), new())``."""
    equal = bool(same(old(), new()))
    times = {"old": [], "new": []}
    for _ in range(repeats):
        times["old"].append(timed(old, calls))
        times["new"].append(timed(new, calls))
    old_s, new_s = statistics.median(times["old"]), statistics.median(times["new"])
    return {"old_ms": old_s * 1e3, "new_ms": new_s * 1e3, "speedup": old_s / new_s, "same_result": equal,
            "ms": {k: [t * 1e3 for t in v] for k, v in times.items()}}


def frame_batches(batch: int, toy: bool):
    """UAAA's ``sample()`` with every step's frames and with the start's alone, and their check."""
    import atexit
    import shutil
    import tempfile

    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import START_FRAMES_KEY, WINDOW_KEYS, CrossTaskPlanning

    root = None
    config = CurationConfig(keep_frames=True)  # the comparison's data (configs/data/default.yaml) with frames
    if toy:
        from ddn_rl.data.toy import write_toy_release

        tmp = Path(tempfile.mkdtemp(prefix="batch-ops-"))
        atexit.register(shutil.rmtree, tmp, True)
        release = write_toy_release(tmp / "release", num_tasks=3, videos_per_task=8, min_segments=3, max_segments=9, seed=1)
        config, root = CurationConfig(annotations_root=str(release), split="random", vocabulary=133, keep_frames=True), tmp / "cache"
    every = CrossTaskPlanning("train", horizon=3, config=config, root=root, batch_size=batch, seed=0)
    start = CrossTaskPlanning("train", horizon=3, config=config, root=root, batch_size=batch, seed=0, batch_frames="start")

    def same(a, b) -> bool:  # the first call of each: the same windows (the two samplers are seeded alike)
        return (all(torch.equal(a[k], b[k]) for k in WINDOW_KEYS)
                and torch.equal(a["observation_frames"][:, 0], b[START_FRAMES_KEY][:, 0]))

    return every.sample, start.sample, same


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=10, help="calls per turn")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--scale", type=float, default=1.0, help="batch sizes times this (a smoke run: small)")
    parser.add_argument("--toy-data", action="store_true", help="window_frames on a small generated release (smoke runs)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from ddn_rl.utils.finite import all_finite
    from ddn_rl.utils.indexing import take_steps
    from ddn_rl.utils.io import atomic_write_json

    gen = torch.Generator().manual_seed(0)
    walk_b, train_b = max(2, round(1024 * args.scale)), max(2, round(256 * args.scale))
    clips = torch.randn(walk_b, 4, 3200, generator=gen)
    starts = clips[:, 0].contiguous()
    sigma = torch.stack([torch.cat([torch.tensor([0]), torch.randperm(2, generator=gen) + 1, torch.tensor([3])]) for _ in range(walk_b)])
    after = torch.randn(train_b, 3, 3200, generator=gen)
    pick = torch.randint(3, (train_b, 1), generator=gen)
    load_before = os.getloadavg()[0]
    rows = {
        "input_check": {
            "walkthrough_clips": compare(lambda: bool(torch.isfinite(clips).all()), lambda: all_finite(clips),
                                         lambda a, b: a == b, args.calls, args.repeats),
            "planning_starts": compare(lambda: bool(torch.isfinite(starts).all()), lambda: all_finite(starts),
                                       lambda a, b: a == b, args.calls, args.repeats),
        },
        "pick_steps": {
            "walkthrough_shuffle": compare(lambda: torch.take_along_dim(clips, sigma[..., None], dim=1), lambda: take_steps(clips, sigma),
                                           torch.equal, args.calls, args.repeats),
            "causal_infogan_pair": compare(lambda: torch.take_along_dim(after, pick[..., None], dim=1), lambda: take_steps(after, pick),
                                           torch.equal, args.calls, args.repeats),
        },
        "window_goal": compare(lambda: after[:, -1:].expand_as(after).clone(), lambda: after[:, -1:].clone().expand_as(after),
                               torch.equal, args.calls, args.repeats),
        "window_frames": compare(*frame_batches(train_b, args.toy_data), args.calls, args.repeats),
    }
    result = {
        "benchmark": "per-batch operations, the library's form against the one it replaced (benchmarks/batch_ops.py)",
        **rows,
        "_run": {"calls_per_turn": args.calls, "repeats": args.repeats, "scale": args.scale, "threads": 1, "toy_data": args.toy_data,
                 "walkthrough_batch": walk_b, "training_batch": train_b, "torch": torch.__version__,
                 "machine": platform.machine(), "cpu_count": os.cpu_count(),
                 "load_average_before": load_before, "load_average_after": os.getloadavg()[0]},
    }
    for group, value in rows.items():
        for name, row in (value.items() if "old_ms" not in value else [("", value)]):
            print(f"{group:12s} {name:22s} old {row['old_ms']:8.2f} ms  new {row['new_ms']:7.2f} ms  "
                  f"{row['speedup']:5.1f}x  same result: {row['same_result']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
