"""TorchRL's own CEMPlanner / MPPIPlanner on the latent env's relaxed action, against the beam planner.

    python benchmarks/torchrl_planners.py CKPT --max-videos 200 --split test --out benchmarks/results/torchrl_planners.json

A TorchRL user's script: the checkpoint's DDN in ``LatentPlanningEnv(ddn, T, action_mode="logits")``
(``relaxation="soft"``: T steps on ``softmax(a) @ E``; ``"argmax"``: on ``g(argmax a)``), TorchRL's
planner as the policy of ``env.rollout(T, planner)`` (receding-horizon MPC: a new search before each
of the T steps, each over the steps left, as ``MPCPlannerBase`` does), the plan the argmax of the
committed actions. The planners maximise the reward summed over the plan: ``--reward env``, the env's
own (``-||x_t - x_g||²`` after each step), or ``--reward progress`` (``GoalProgressReward``: the
progress to the goal over the mean start distance of the train split, whose sum ranks plans by their
final distance, as ``score=distance`` does); MPPI's advantage is that sum (TD(λ = 1), γ = 1, a zero
value network). The beam
planner plans the same queries with the checkpoint's settings and with ``score=distance``; random
plans are the floor. SR / mAcc / mIoU (%) over every window of the split, and the time per plan (one
intra-op thread, the machine as it is: shared and loaded, so compare rows of one run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--features", default="standin")
    parser.add_argument("--max-videos", type=int, default=None)
    parser.add_argument("--split", default="test", choices=["val", "test"])
    parser.add_argument("--limit", type=int, default=None, help="plan only the first N windows")
    parser.add_argument("--candidates", type=int, default=256)
    parser.add_argument("--top-k", type=int, default=16)
    parser.add_argument("--optim-steps", type=int, default=8)
    parser.add_argument("--reward", default="progress", choices=["env", "progress"])
    parser.add_argument("--temperature", type=float, default=1.0, help="MPPI's")
    parser.add_argument("--only-torchrl", action="store_true", help="skip random and the beam planner")
    parser.add_argument("--chunk", type=int, default=64, help="queries per planner call")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from tensordict import TensorDict
    from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
    from torchrl.objectives.value import TDLambdaEstimator

    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.queries import planning_query
    from torchrl.envs import TransformedEnv

    from ddn_rl.envs import LatentPlanningEnv
    from ddn_rl.envs.transforms import GoalProgressReward, mean_start_distance
    from ddn_rl.metrics import planning_metrics
    from ddn_rl.training.checkpoint import load_system

    system = load_system(args.checkpoint).eval()
    ddn, T = system.ddn, system.horizon
    data = CrossTaskPlanning(args.split, horizon=T, config=CurationConfig(features=args.features, max_videos=args.max_videos),
                             batch_size=args.chunk)
    queries, gts = [], []
    for batch in data.iter_windows(args.chunk):
        queries.append(planning_query(batch))
        gts.append(batch["action"])
        if args.limit and sum(q.shape[0] for q in queries) >= args.limit:
            break
    gt = torch.cat(gts)[: args.limit]
    n = gt.shape[0]
    scale = None
    if args.reward == "progress":
        train = CrossTaskPlanning("train", horizon=T, config=data.config)
        scale = mean_start_distance(LatentPlanningEnv(ddn, T, reset_source=train))

    class ZeroValue(torch.nn.Module):
        def forward(self, state):
            return torch.zeros(*state.shape[:-1], 1, device=state.device)

    def torchrl_planner(kind, relaxation):
        env = LatentPlanningEnv(ddn, T, action_mode="logits", relaxation=relaxation)
        if scale is not None:
            env = TransformedEnv(env, GoalProgressReward(scale))
        common = dict(planning_horizon=T, optim_steps=args.optim_steps, num_candidates=args.candidates, top_k=args.top_k)
        if kind == "cem":
            return env, CEMPlanner(env, **common)
        advantage = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=ValueOperator(ZeroValue(), in_keys=["state"]))
        return env, MPPIPlanner(env, advantage, temperature=args.temperature, **common)

    def run_torchrl(kind, relaxation):
        env, planner = torchrl_planner(kind, relaxation)
        plans = []
        for q in queries:
            with torch.no_grad():
                start = env.reset(getattr(env, "base_env", env).encode_queries(q))
                rollout = env.rollout(T, planner, tensordict=start, auto_reset=False)
            plans.append(getattr(env, "base_env", env).action_ids(rollout["action"]))
        return torch.cat(plans)[:n]

    def run_beam(options):
        if options:
            system.set_planner(options)
        plans = [system.plan(q.clone())["plan"] for q in queries]
        return torch.cat(plans)[:n]

    def run_random():
        g = torch.Generator().manual_seed(args.seed)
        return torch.randint(0, ddn.num_actions, (n, T), generator=g)

    checkpoint_planner = dict(system.config["planner"])
    rows = []
    methods = [
        ("random", run_random),
        (f"beam ({checkpoint_planner.get('score', 'distance')}, checkpoint's)", lambda: run_beam(None)),
        ("beam (score=distance)", lambda: run_beam({"score": "distance", "prior_weight": 0.0})),
        ("CEMPlanner, soft", lambda: run_torchrl("cem", "soft")),
        ("CEMPlanner, argmax", lambda: run_torchrl("cem", "argmax")),
        ("MPPIPlanner, soft", lambda: run_torchrl("mppi", "soft")),
        ("MPPIPlanner, argmax", lambda: run_torchrl("mppi", "argmax")),
    ]
    if args.only_torchrl:
        methods = [m for m in methods if m[0].startswith(("CEM", "MPPI"))]
    for name, fn in methods:
        torch.manual_seed(args.seed)
        t0 = time.perf_counter()
        plans = fn()
        seconds = time.perf_counter() - t0
        metrics = planning_metrics(plans, gt)
        row = {"method": name, "reward": args.reward if name.startswith(("CEM", "MPPI")) else None, "windows": n, "ms_per_plan": 1000 * seconds / n,
               **{k: round(100 * float(v), 2) for k, v in metrics.items() if k in ("success_rate", "mean_accuracy", "miou")}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"checkpoint": str(args.checkpoint), "split": args.split, "features": data.feature_source, "reward_scale": scale,
              "horizon": T, "num_actions": ddn.num_actions, "settings": {k: v for k, v in vars(args).items() if k != "out"},
              "checkpoint_planner": checkpoint_planner, "rows": rows}
    if args.out:
        from ddn_rl.utils.io import atomic_write_json

        atomic_write_json(args.out, result, indent=1, sort_keys=False)
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
