"""Every trainable system's training step, this checkout against a baseline commit, in one process.

A *step* is what :func:`ddn_rl.training.train_system` runs per batch (:func:`~ddn_rl.training.loop.train_step`:
the system's loss entries, their sum, backward, Adam), at batch 256 on one thread, on the default curated
windows (real CrossTask annotations, stand-in features, T = 3; UAAA on its copy with the start frames, as
``recipes/compare.py`` gives it). For each system both versions get the same initial weights, the same
``fit`` data and the same batches (drawn before timing); their steps alternate, ``--steps`` a turn, for
``--rounds`` rounds; the figures are medians. ``losses_equal``: whether the two versions' loss entries on
the first batch, under the same seed, are equal bit for bit. ``sample_s`` is the dataset's own ``sample()``
per batch (the same code for both). The baseline is imported as a renamed copy of its package
(``plan_bound.baseline_package``). On this shared machine only the ratios within one run are compared.

    nice -n 10 python benchmarks/system_steps.py --baseline 454add1        # benchmarks/results/system_steps.json
    python benchmarks/system_steps.py --toy --systems upn --steps 1 --rounds 1 --out /tmp/s.json   # a smoke run
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the recipes (before torch loads OpenMP)

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "system_steps.json"
SYSTEMS = ("ddn", "ddn_paper", "ddn_no_p", "ddn_no_t", "upn", "uaaa", "wltdo", "visual_ordering", "causal_infogan", "diffusion")


def datasets(args, frames: bool):
    """The training windows: the default curated ones (``frames``: with the start frames) or, with ``--toy``, synthetic ones."""
    if args.toy:
        from ddn_rl.training.synthetic import SyntheticWindows

        return SyntheticWindows(num_windows=64, horizon=3, obs_dim=32, num_actions=6, batch_size=args.batch_size)
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning

    return CrossTaskPlanning("train", horizon=3, config=CurationConfig(keep_frames=frames), batch_size=args.batch_size, seed=0)


def build(package, name: str, data, config: dict, state=None):
    """System ``name`` of ``package`` (``ddn_rl`` or its baseline copy) fitted on ``data``, with ``state`` loaded."""
    system = package.systems.build_system(name, data.obs_dim, data.num_actions, 3, config)
    system.fit(data)
    if state is not None:
        system.load_state_dict(state)
    return system.train()


def step_runner(package, system):
    train_step = package.training.loop.train_step
    optimizer = torch.optim.Adam(system.parameters(), 1e-3)
    return lambda batch: train_step(system, optimizer, batch)


def loss_entries(system, batch, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    with torch.no_grad():
        out = system.loss(batch.clone())
    return {k: v.detach().clone() for k, v in out.items() if k.startswith("loss_")}


def measure(name: str, new_pkg, old_pkg, data, args) -> dict:
    from ddn_rl.pipeline import model_config

    config = model_config(name)  # this checkout's ddn_rl/conf/model/<name>.yaml, as recipes/compare.py reads it
    if args.toy and name == "diffusion":
        config["num_tasks"] = 3  # the synthetic windows' tasks
    torch.manual_seed(0)
    new = build(new_pkg, name, data, config)
    old = build(old_pkg, name, data, config, state=new.state_dict())
    batches = []
    sample_s = []
    for _ in range(max(args.steps, 2)):
        start = time.perf_counter()
        batches.append(data.sample())
        sample_s.append(time.perf_counter() - start)
    a, b = loss_entries(new, batches[0]), loss_entries(old, batches[0])
    equal = a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    runners = {"new": step_runner(new_pkg, new), "baseline": step_runner(old_pkg, old)}
    for run in runners.values():  # warm-up: first-call allocations and lazy initialisation
        run(batches[0])
    times = {key: [] for key in runners}
    for _ in range(args.rounds):
        for key, run in runners.items():
            start = time.perf_counter()
            for i in range(args.steps):
                run(batches[i % len(batches)])
            times[key].append((time.perf_counter() - start) / args.steps)
    row = {"new_step_s": statistics.median(times["new"]), "baseline_step_s": statistics.median(times["baseline"]),
           "speedup": statistics.median(o / n for o, n in zip(times["baseline"], times["new"])),
           "sample_s": statistics.median(sample_s), "losses_equal": bool(equal), "step_s": times}
    print(f"{name:16s} new {row['new_step_s'] * 1e3:7.1f} ms  baseline {row['baseline_step_s'] * 1e3:7.1f} ms  "
          f"speed-up {row['speedup']:.2f}x  sample {row['sample_s'] * 1e3:5.1f} ms  losses equal: {equal}", flush=True)
    return row


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    parser.add_argument("--baseline", default="HEAD", help="a git commit of this repository")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=4, help="steps per turn")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--toy", action="store_true", help="synthetic 32-d windows instead of the curated data (a smoke run)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(REPO / "benchmarks"))
    from plan_bound import baseline_package

    import ddn_rl.systems
    import ddn_rl.training.loop
    from ddn_rl.utils.io import atomic_write_json

    old_pkg = baseline_package(args.baseline)
    for sub in ("systems", "training.loop"):
        __import__(f"{old_pkg.__name__}.{sub}")
    new_pkg = sys.modules["ddn_rl"]
    load_before = os.getloadavg()
    data = {}
    rows = {}
    for name in args.systems:
        frames = name == "uaaa" and not args.toy
        if frames not in data:
            data[frames] = datasets(args, frames)
        rows[name] = measure(name, new_pkg, old_pkg, data[frames], args)
    result = {
        "benchmark": "each trainable system's training step against a baseline commit (benchmarks/system_steps.py)",
        "systems": rows,
        "_run": {"baseline": args.baseline, "batch_size": args.batch_size, "steps_per_turn": args.steps, "rounds": args.rounds,
                 "data": "synthetic" if args.toy else "default curation, stand-in features, T = 3",
                 "torch_threads": torch.get_num_threads(), "load_average_before": load_before, "load_average_after": os.getloadavg(),
                 "cpu_count": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__, "nice": os.nice(0),
                 "statistic": "median over rounds; each round times new then baseline, the same batches"},
    }
    atomic_write_json(args.out, result, indent=2)
    print(f"wrote {args.out}", flush=True)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
