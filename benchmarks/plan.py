"""Planning speed: the batched beam planner against the paper's queue form, on one machine, in one run.

Measures (medians over repeats, ``torch.set_num_threads`` left at its default):

- plans/s of :class:`~ddn_rl.planners.BeamPlanner` at batch 1, 64 and 1024 for T = 3, 4, 6
  (η = 20 beams, each expanding P's top 20, 105 actions, the paper-sized DDN
  ``DualDynamicsNetwork(3200, 105)`` with its default config; random weights: speed does not depend
  on them);
- plans/s of :class:`~ddn_rl.planners.QueuePlanner` (β = 20T, η = 20, ε = 1e-5) on the same model,
  on fewer queries (it plans one query at a time, so its cost per plan does not depend on the batch),
  with torch's default threads and with one thread (its small ops are often faster on one), and the
  speed-up of the beam planner at batch 1024 over the faster of the two (target: >= 50x), as the
  median over rounds of the ratio within a round (both timed back to back, under the same load);
- plans/s of the diffusion planner (``model=diffusion``, :class:`~ddn_rl.planners.diffusion.DiffusionPlanner`:
  the default ``configs/model/diffusion.yaml`` network on 3200-d inputs, 105 actions, 18 tasks, random
  weights, 10 DDIM jumps) at batch 1 and 64 and T = 3 (``--diffusion-batches``, ``--diffusion-horizons``:
  it costs 0.57 GFLOP per sampled plan at T = 3, so larger settings take minutes), with ``K = 1`` and ``K = 10``
  sampled plans per query, and the ratio of the beam planner's plans/s to it, as the median over rounds of the ratio within
  a round (both timed back to back);
- plans/s of TorchRL's own ``CEMPlanner`` (``torchrl.modules``) on the same DDN in the latent env's relaxed
  action (``LatentPlanningEnv(ddn, T, action_mode="logits", relaxation="soft")``, 256 candidates, top 16,
  8 iterations, receding horizon through ``env.rollout``: the settings of ``benchmarks/torchrl_planners.py``,
  which also scores its plans) at batch 1 and T = 3 (``--cem-batches``, ``--cem-horizons``), and the ratio
  of the beam planner's plans/s to it (median over rounds, both timed back to back);
- the whole CrossTask test split of the default protocol (pdpp split, 105 actions, T = 3), planned in
  one call (target: < 5 s); the windows come from ``ddn_rl.data``'s dataset (stand-in features) or,
  with ``--no-dataset`` or when it cannot be built, their count from the annotations and random features;
- achieved GFLOP/s: the matmul FLOPs of f, P and T per plan, counted analytically from the layer
  shapes (2 per multiply-add, elementwise work not counted), over the measured time, against a
  2048² fp32 ``torch.mm`` and a matmul of the shape of T's candidate layer, measured in the same run.

Beam and queue repeats are interleaved in time, and each measurement also records the process CPU
time: on a shared machine, other processes slow small multi-threaded ops far more than large ones
(a 2-thread op waits for a descheduled thread), so compare figures only from runs whose load
averages (recorded) are low; ``--threads 1`` gives figures that are much less sensitive to that.

Writes ``benchmarks/results/plan.json`` (atomically). ``--quick`` is a smoke run with small sizes
(written only with an explicit ``--out``).

    python benchmarks/plan.py            # the full run (about two minutes on 2 idle cores)
    python benchmarks/plan.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDict

from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
from ddn_rl.planners import BeamPlanner, QueuePlanner
from ddn_rl.planners.diffusion import DiffusionPlanner
from ddn_rl.planners.beam import CPU_CHUNK_SIZE, CUDA_CHUNK_SIZE
from ddn_rl.utils.io import atomic_write_json

RESULTS = Path(__file__).resolve().parent / "results" / "plan.json"


def timed(fn, repeats: int, warmup: int = 1, cpu: list | None = None) -> list[float]:
    """Wall-clock seconds of ``repeats`` calls (after ``warmup``); CPU seconds of the process go to ``cpu``."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        if cpu is not None:
            cpu.append(time.process_time() - start_cpu)
    return times


def one_thread(fn):
    """Call ``fn`` with ``torch.set_num_threads(1)``, restoring the thread count after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn()
    finally:
        torch.set_num_threads(threads)


def matmul_gflops(rows: int, inner: int, cols: int, repeats: int) -> float:
    a, b = torch.randn(rows, inner), torch.randn(inner, cols)
    seconds = statistics.median(timed(lambda: a @ b, repeats, warmup=2))
    return 2 * rows * inner * cols / seconds / 1e9


def linear_flops(layers) -> int:
    return sum(2 * m.in_features * m.out_features for m in layers if isinstance(m, torch.nn.Linear))


def flops_per_plan(ddn: DualDynamicsNetwork, horizon: int, beam_width: int, expand_k: int, batch: int) -> dict:
    """Matmul FLOPs per plan of the beam planner as implemented, and of the plain (unfactorised) model calls.

    As implemented (``total``): f twice; per expanded beam P's GRU input products (``W_x x`` only in
    the first layer: the previous-action term is a table lookup, the goal term is computed once per
    query and step) and P's head; ``W_hh h`` once per distinct recurrent state (none at the root,
    which starts from zeros; once per query at the first expansion, whose beams share the root's);
    T's ``W_x x`` per expanded beam and T's later layers per candidate; per call the two action tables.
    ``model_equivalent`` counts the same plans done with plain ``ddn.propose`` / ``ddn.transition``.
    """
    latent = ddn.latent_dim
    encoder = linear_flops(ddn.state_encoder.net.modules())
    gru = ddn.conjugate_dynamics.gru
    size, gates = gru.hidden_size, 3 * gru.hidden_size
    head = linear_flops([ddn.conjugate_dynamics.head])
    input_plain = 2 * gates * gru.input_size + (gru.num_layers - 1) * 2 * gates * size
    input_beam = 2 * gates * latent + (gru.num_layers - 1) * 2 * gates * size
    recurrent = gru.num_layers * 2 * gates * size  # W_hh h of every layer
    prior_goal = 2 * gates * latent  # W_g x_g, per query and step
    net = ddn.forward_dynamics.net
    first = net[0]
    t_state = 2 * latent * first.out_features  # W_x x, once per expanded beam
    t_candidate = linear_flops(list(net)[1:])  # the layers after the first, per candidate
    t_plain = linear_flops(net.modules())  # the unfactorised T, per candidate
    tables = 2 * (ddn.num_actions + 1) * latent * (first.out_features + gates)  # once per call
    beams, expanded, candidates, distinct_hidden = 1, 0, 0, 0
    for t in range(horizon):
        expanded += beams
        candidates += beams * expand_k
        distinct_hidden += 0 if t == 0 else (1 if t == 1 else beams)
        beams = min(beam_width, beams * expand_k)
    f_flops = 2 * encoder
    p_flops = expanded * (input_beam + head) + distinct_hidden * recurrent + horizon * prior_goal
    t_flops = expanded * t_state + candidates * t_candidate
    return {
        "total": f_flops + p_flops + t_flops + tables / batch,
        "f": f_flops,
        "P": p_flops,
        "T": t_flops,
        "action_tables_per_plan": tables / batch,
        "model_equivalent": f_flops + expanded * (input_plain + recurrent + head) + candidates * t_plain,
        "P_calls_per_plan": expanded,
        "T_candidates_per_plan": candidates,
    }


def diffusion_model() -> PlanDiffusionModel:
    """The diffusion planner's network as ``configs/model/diffusion.yaml`` builds it for 3200-d inputs, 105 actions, 18 tasks."""
    from ddn_rl.systems import build_system

    return build_system("diffusion", 3200, 105, 3, {}).model


def cem_rollout(ddn: DualDynamicsNetwork, horizon: int, queries: TensorDict, candidates: int = 256, top_k: int = 16,
                optim_steps: int = 8):
    """``env.rollout(T, CEMPlanner(env, …))`` from the queries' starts and goals: a function to time (TorchRL's
    planner searches before each step over the steps left; the plan is the argmax of the committed actions)."""
    from torchrl.modules import CEMPlanner

    from ddn_rl.envs import LatentPlanningEnv

    env = LatentPlanningEnv(ddn, horizon, action_mode="logits", relaxation="soft")
    planner = CEMPlanner(env, planning_horizon=horizon, optim_steps=optim_steps, num_candidates=candidates, top_k=top_k)

    def plan() -> torch.Tensor:
        with torch.no_grad():
            start = env.reset(env.encode_queries(queries))
            return env.action_ids(env.rollout(horizon, planner, tensordict=start, auto_reset=False)["action"])

    return plan


def random_queries(batch: int, obs_dim: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {"observation": torch.randn(batch, obs_dim, generator=g), "goal_observation": torch.randn(batch, obs_dim, generator=g)},
        [batch],
    )


def test_split_queries(horizon: int, use_dataset: bool) -> tuple[TensorDict, dict]:
    """Start/goal observations of every test window of the default protocol, and where they came from."""
    info: dict = {"protocol": "pdpp split, 105 actions, default CurationConfig", "horizon": horizon}
    if use_dataset:
        try:
            from ddn_rl.data.curation import CurationConfig
            from ddn_rl.data.dataset import CrossTaskPlanning

            start = time.perf_counter()
            ds = CrossTaskPlanning("test", horizon=horizon, config=CurationConfig(), batch_size=256)
            opened = time.perf_counter() - start
            start = time.perf_counter()
            obs, goal = [], []
            for batch in ds.iter_windows(batch_size=1024):
                obs.append(batch["observation"][:, 0])
                goal.append(batch["goal_observation"][:, 0])
            read = time.perf_counter() - start
            td = TensorDict({"observation": torch.cat(obs), "goal_observation": torch.cat(goal)}, [sum(map(len, obs))])
            info.update(
                source=f"ddn_rl.data CrossTaskPlanning('test') ({ds.feature_source} features)",
                windows=ds.num_windows,
                num_actions=ds.num_actions,
                obs_dim=ds.obs_dim,
                dataset_open_s=opened,
                read_windows_s=read,
            )
            return td, info
        except Exception as err:  # noqa: BLE001 - fall back to the count, and say why
            info["dataset_error"] = f"{type(err).__name__}: {err}"
    windows = count_test_windows(horizon)
    info.update(source="window count from the annotations (pdpp test list, drop short videos), random features", windows=windows, num_actions=105, obs_dim=3200)
    return random_queries(windows, 3200, seed=1), info


def count_test_windows(horizon: int) -> int:
    """Stride-1 windows of ``horizon`` consecutive steps over the annotated pdpp test videos."""
    import csv

    root = Path(__file__).resolve().parents[1] / "ddn_rl" / "assets" / "crosstask"
    split = json.loads((root / "splits" / "pdpp.json").read_text())["test"]
    total = 0
    for entry in split:
        path = root / "crosstask_release" / "annotations" / f"{entry['task']}_{entry['vid']}.csv"
        with open(path) as fh:
            steps = sum(1 for row in csv.reader(fh) if row)
        total += max(0, steps - horizon + 1)
    return total


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a smoke run")
    parser.add_argument("--horizons", type=int, nargs="+", default=[3, 4, 6])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--queue-queries", type=int, default=16, help="queries the queue form plans per repeat")
    parser.add_argument("--diffusion-samples", type=int, nargs="+", default=[1, 10], help="plans the diffusion planner samples per query")
    parser.add_argument("--diffusion-batches", type=int, nargs="+", default=[1, 64], help="batches (of --batches) the diffusion planner is timed at")
    parser.add_argument("--diffusion-horizons", type=int, nargs="+", default=[3], help="horizons (of --horizons) the diffusion planner is timed at")
    parser.add_argument("--cem-batches", type=int, nargs="+", default=[1], help="batches (of --batches) TorchRL's CEMPlanner is timed at")
    parser.add_argument("--cem-horizons", type=int, nargs="+", default=[3], help="horizons (of --horizons) TorchRL's CEMPlanner is timed at")
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--no-dataset", action="store_true", help="count the test windows instead of loading them")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.quick:
        args.horizons, args.batches, args.queue_queries, args.repeats = [3], [1, 64], 2, 2
        args.diffusion_batches, args.diffusion_samples = [1], [1, 2]
        args.cem_batches = [1]
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    beam_width = expand_k = 20
    ddn = DualDynamicsNetwork(3200, 105, DDNConfig()).eval().to(device)
    diffusion = diffusion_model().eval().to(device)
    load_before = os.getloadavg()
    result: dict = {
        "benchmark": "planning speed (benchmarks/plan.py)",
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "device": str(device),
            "load_average_before": load_before,
        },
        "model": {"obs_dim": 3200, "num_actions": 105, "config": "DDNConfig() defaults", "weights": "random"},
        "diffusion": {"config": "configs/model/diffusion.yaml defaults (hidden_dim 128, dim_mults [1, 2, 4], 200 steps), 18 tasks",
                      "sampling_steps": 10, "samples_per_query": args.diffusion_samples, "weights": "random",
                      "parameters": sum(p.numel() for p in diffusion.parameters())},
        "cem": {"planner": "torchrl.modules.CEMPlanner on LatentPlanningEnv(ddn, T, action_mode='logits', relaxation='soft'), "
                           "env.rollout(T, planner): a search before each step over the steps left",
                "num_candidates": 256, "top_k": 16, "optim_steps": 8},
        "planner": {"beam_width": beam_width, "expand_k": expand_k, "beam_chunk_size": CPU_CHUNK_SIZE if device.type == "cpu" else CUDA_CHUNK_SIZE, "beam_workers": "torch.get_num_threads()", "queue": "beta = 20T, eta = 20, eps = 1e-5"},
        "flop_count": "matmul FLOPs of f, P and T per plan from the layer shapes, 2 per multiply-add, elementwise ops not counted; achieved_gflops counts the work as implemented (factorised first layers), model_equivalent_gflops the same plans done with plain module calls",
        "statistic": f"median of {args.repeats} repeats (batch 1: {4 * args.repeats}) after one warm-up; beam and queue repeats interleaved",
        "timing": "wall clock (perf_counter); cpu_s is the process CPU time (all threads), a check on contention from other processes",
    }
    mm_big = matmul_gflops(2048, 2048, 2048, repeats=max(args.repeats, 5))
    mm_t = matmul_gflops(20 * 20 * 16, 128, 128, repeats=50)
    result["matmul_gflops"] = {"fp32_2048x2048x2048": mm_big, "fp32_6400x128x128 (T candidate layer shape)": mm_t}
    print(f"matmul: {mm_big:.1f} GFLOP/s (2048^3), {mm_t:.1f} GFLOP/s (6400x128x128)", flush=True)

    beam_rows, queue_rows, diffusion_rows, cem_rows = [], [], [], []
    for horizon in args.horizons:
        # one job per batch size and one for the queue form; their repeats are interleaved in time so
        # that load from other processes falls on all of them alike
        jobs = []
        for batch in args.batches:
            planner = BeamPlanner.from_model(ddn, horizon, beam_width=beam_width, expand_k=expand_k)
            td = random_queries(batch, 3200).to(device)
            jobs.append(("beam", batch, partial(planner.plan, td), 4 if batch == 1 else 1))
        for batch in [b for b in args.batches if b in args.diffusion_batches and horizon in args.diffusion_horizons]:
            td = random_queries(batch, 3200).to(device)
            for k in args.diffusion_samples:
                sampler = DiffusionPlanner(diffusion, horizon, num_samples=k, sampling_steps=10)
                jobs.append(("diffusion", (batch, k), partial(sampler, td.clone()), 4 if batch == 1 else 1))
        for batch in [b for b in args.batches if b in args.cem_batches and horizon in args.cem_horizons]:
            jobs.append(("cem", batch, cem_rollout(ddn, horizon, random_queries(batch, 3200).to(device)), 1))
        queue = QueuePlanner.from_model(ddn, horizon, threads=None)  # thread count set here, not by the planner
        queue_td = random_queries(args.queue_queries, 3200, seed=2).to(device)
        jobs.append(("queue", args.queue_queries, partial(queue.plan, queue_td), 1))
        if torch.get_num_threads() > 1:  # its small ops can be faster on one thread: measure that too
            jobs.append(("queue_one_thread", args.queue_queries, partial(one_thread, partial(queue.plan, queue_td)), 1))
        wall = {i: [] for i in range(len(jobs))}
        cpu = {i: [] for i in range(len(jobs))}
        for _, _, fn, _ in jobs:
            fn()  # warm-up
        for _ in range(args.repeats):
            for i, (_, _, fn, per_round) in enumerate(jobs):
                wall[i] += timed(fn, per_round, warmup=0, cpu=cpu[i])
        for i, (kind, n, _, _) in enumerate(jobs):
            med, med_cpu = statistics.median(wall[i]), statistics.median(cpu[i])
            if kind == "diffusion":
                (batch, k), beam_i = n, next(j for j, job in enumerate(jobs) if job[0] == "beam" and job[1] == n[0])
                row = {"horizon": horizon, "batch": batch, "samples_per_query": k, "median_s": med, "plans_per_s": batch / med,
                       "plans_per_cpu_s": batch / med_cpu, "times_s": wall[i], "cpu_s": cpu[i],
                       # per round: beam and diffusion at this batch timed back to back, under the same load
                       "beam_over_diffusion": statistics.median(d / b for b, d in zip(wall[beam_i], wall[i]))}
                diffusion_rows.append(row)
                print(f"diffusion T={horizon} B={batch:5d} K={k:3d}: {row['plans_per_s']:9.1f} plans/s  "
                      f"(beam/diffusion {row['beam_over_diffusion']:.1f}x)", flush=True)
                continue
            if kind == "cem":
                beam_i = next(j for j, job in enumerate(jobs) if job[0] == "beam" and job[1] == n)
                row = {"horizon": horizon, "batch": n, "median_s": med, "plans_per_s": n / med, "plans_per_cpu_s": n / med_cpu,
                       "times_s": wall[i], "cpu_s": cpu[i],
                       "beam_over_cem": statistics.median(c / b for b, c in zip(wall[beam_i], wall[i]))}
                cem_rows.append(row)
                print(f"CEM   T={horizon} B={n:5d}: {row['plans_per_s']:9.2f} plans/s  (beam/CEM {row['beam_over_cem']:.1f}x)", flush=True)
                continue
            row = {
                "horizon": horizon,
                "median_s": med,
                "plans_per_s": n / med,
                "plans_per_cpu_s": n / med_cpu,
                "times_s": wall[i],
                "cpu_s": cpu[i],
            }
            if kind == "beam":
                flops = flops_per_plan(ddn, horizon, beam_width, expand_k, n)
                row.update(
                    batch=n,
                    gflop_per_plan=flops["total"] / 1e9,
                    achieved_gflops=flops["total"] * n / med / 1e9,
                    model_equivalent_gflops=flops["model_equivalent"] * n / med / 1e9,
                    flops_per_plan=flops,
                )
                beam_rows.append(row)
                print(f"beam  T={horizon} B={n:5d}: {row['plans_per_s']:9.1f} plans/s  {row['achieved_gflops']:6.1f} GFLOP/s  ({row['plans_per_cpu_s']:.1f} plans per CPU s)", flush=True)
            else:
                row.update(queries=n, seconds_per_plan=med / n, torch_threads=1 if kind == "queue_one_thread" else torch.get_num_threads())
                queue_rows.append(row)
                print(f"queue T={horizon} ({row['torch_threads']} thread(s)): {row['plans_per_s']:9.2f} plans/s  ({row['plans_per_cpu_s']:.2f} plans per CPU s)", flush=True)
    result["beam"], result["queue"], result["diffusion"], result["cem"]["rows"] = beam_rows, queue_rows, diffusion_rows, cem_rows
    result["beam_over_diffusion_note"] = (
        "median over rounds of (diffusion seconds / beam seconds) for the same batch and horizon, both timed back to back in a "
        "round: how many times more plans per second the beam planner makes; the beam returns its 20 best plans, the "
        "diffusion planner K samples")
    largest = max(args.batches)

    def faster_queue(horizon: int, key: str) -> dict:
        # the queue form's faster thread setting (default threads or one thread) at this horizon
        return max((q for q in queue_rows if q["horizon"] == horizon), key=lambda q: q[key])

    def speedup(key: str) -> dict:
        # ratio of the medians: beam plans/s at the largest batch over the faster queue setting's
        out = {}
        for horizon in args.horizons:
            beam = next(r[key] for r in beam_rows if r["horizon"] == horizon and r["batch"] == largest)
            out[f"T={horizon}, beam batch {largest}"] = beam / faster_queue(horizon, key)[key]
        return out

    def per_round_speedups(horizon: int) -> list[float]:
        # the ratio within each round (beam and queue measured back to back, so under the same load)
        beam = next(r for r in beam_rows if r["horizon"] == horizon and r["batch"] == largest)
        queue = faster_queue(horizon, "plans_per_s")
        return [(largest / b) / (queue["queries"] / q) for b, q in zip(beam["times_s"], queue["times_s"])]

    rounds = {f"T={h}, beam batch {largest}": per_round_speedups(h) for h in args.horizons}
    result["speedup_over_queue"] = {k: statistics.median(v) for k, v in rounds.items()}
    result["speedup_over_queue_per_round"] = rounds
    result["speedup_over_queue_ratio_of_medians"] = speedup("plans_per_s")
    result["speedup_over_queue_cpu_time"] = speedup("plans_per_cpu_s")
    result["speedup_note"] = (
        "median over rounds of (beam plans/s at the largest batch) / (queue plans/s at its faster thread setting, "
        "default threads or one thread), each round timing both back to back in this run; "
        "speedup_over_queue_ratio_of_medians divides the medians instead"
    )
    for key, value in result["speedup_over_queue"].items():
        print(f"speed-up {key}: {value:.1f}x", flush=True)

    if not args.quick:
        td, info = test_split_queries(3, use_dataset=not args.no_dataset)
        split_model = DualDynamicsNetwork(info["obs_dim"], info["num_actions"], DDNConfig()).eval().to(device)
        planner = BeamPlanner.from_model(split_model, 3, beam_width=beam_width, expand_k=expand_k)
        td = td.to(device)
        cpu = []
        times = timed(partial(planner.plan, td), 3, cpu=cpu)
        info.update(median_s=statistics.median(times), times_s=times, cpu_s=cpu, plans_per_s=td.shape[0] / statistics.median(times))
        result["test_split_T3"] = info
        print(f"test split T=3: {info['windows']} windows in {info['median_s']:.2f} s ({info['source']})", flush=True)

    result["machine"]["load_average_after"] = os.getloadavg()
    result["targets"] = {
        "speedup_at_largest_batch_ge_50x": all(v >= 50 for v in result["speedup_over_queue"].values()),
        "test_split_T3_under_5s": None if args.quick else result["test_split_T3"]["median_s"] < 5.0,
    }
    if not args.quick or args.out != RESULTS:
        atomic_write_json(args.out, result, indent=2)
        print(f"wrote {args.out}", flush=True)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
