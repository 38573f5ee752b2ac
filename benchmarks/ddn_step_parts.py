"""What each part of the default DDN training step costs, and the factorised rollout against T's own calls.

The default ``model=ddn`` loss (``ddn_rl/conf/model/ddn.yaml``) has two contrastive terms on top of the
paper's losses: the action contrast (every action scored for every observed transition) and the goal
contrast (T's open-loop rollout of the true plan and 16 near misses, ``_rollout``). Settings, one step
(``DDNLoss`` + backward + Adam) each, alternating, ``--repeats`` rounds of ``--steps`` steps:

- ``default``: the library's step;
- ``plain_rollout``: the same, but the rollout calls T step by step on the embedded actions (the code
  before the rollout went through T's action table);
- ``no_goal_contrast``, ``no_action_contrast``, ``neither``: the library's step with those terms off,
  so the differences are what the terms cost.

    python benchmarks/ddn_step_parts.py       # writes benchmarks/results/ddn_step_parts.json
    python benchmarks/ddn_step_parts.py --batch-size 16 --obs-dim 32 --steps 1 --repeats 1 --out /tmp/parts.json  # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402


def plain_rollout(loss, start, actions):
    """``DDNLoss._rollout`` through T's own calls on the embedded actions."""
    world_model, state, preds = loss.ddn.forward_dynamics, start, []
    embedded = loss.ddn.embed(actions)
    for t in range(actions.shape[1]):
        pred = world_model(state, embedded[:, t])
        preds.append(pred)
        state = pred.mean
    return preds


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--obs-dim", type=int, default=3200)
    parser.add_argument("--num-actions", type=int, default=105)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ddn_step_parts.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    from omegaconf import OmegaConf
    from tensordict import TensorDict

    import ddn_rl
    import ddn_rl.objectives.ddn as ddn_loss
    from ddn_rl.modules import DDNConfig, DualDynamicsNetwork

    preset = OmegaConf.to_container(OmegaConf.load(Path(ddn_rl.__file__).parent / "conf" / "model" / "ddn.yaml"))
    arch = {k: v for k, v in preset.items() if k in DDNConfig.__dataclass_fields__}
    ddn = DualDynamicsNetwork(obs_dim=args.obs_dim, num_actions=args.num_actions, config=DDNConfig(**arch))
    loss = ddn_loss.DDNLoss(ddn, **preset["loss"])
    opt = torch.optim.Adam(ddn.parameters(), 1e-3)
    b, t, d, a = args.batch_size, args.horizon, args.obs_dim, args.num_actions
    action = torch.randint(0, a, (b, t))
    obs = torch.randn(b, t + 1, d).relu()
    batch = TensorDict({"observation": obs[:, :-1], ("next", "observation"): obs[:, 1:],
                        "goal_observation": obs[:, -1:].expand(b, t, d), "action": action,
                        "prev_action": torch.cat([torch.full((b, 1), a), action[:, :-1]], 1)}, [b, t])
    weights = {"goal_contrast_weight": loss.goal_contrast_weight, "action_contrast_weight": loss.action_contrast_weight}
    library_rollout = loss._rollout
    settings = {
        "default": ({}, False), "plain_rollout": ({}, True),
        "no_goal_contrast": ({"goal_contrast_weight": 0.0}, False),
        "no_action_contrast": ({"action_contrast_weight": 0.0}, False),
        "neither": ({"goal_contrast_weight": 0.0, "action_contrast_weight": 0.0}, False),
    }

    def use(name):
        off, plain = settings[name]
        for key, value in {**weights, **off}.items():
            setattr(loss, key, value)
        loss._rollout = (lambda start, actions: plain_rollout(loss, start, actions)) if plain else library_rollout

    def step():
        out = loss(batch)
        total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()

    check = {}
    for name in ("default", "plain_rollout"):  # the same goal contrast from the same parameters
        use(name)
        torch.manual_seed(1)  # the same near misses
        with torch.no_grad():
            check[name] = float(loss(batch)["loss_goal_contrast"])
    times = {name: [] for name in settings}
    for _ in range(args.repeats):
        for name in settings:
            use(name)
            step()  # warm-up of this setting's allocations
            start = time.perf_counter()
            for _ in range(args.steps):
                step()
            times[name].append((time.perf_counter() - start) / args.steps)
    use("default")
    median = {name: statistics.median(v) for name, v in times.items()}
    result = {
        "what": "default model=ddn training step (DDNLoss + backward + Adam): its parts, and the rollout through T's action table vs T's own calls",
        "batch_size": b, "horizon": t, "obs_dim": d, "num_actions": a, "threads": args.threads,
        "steps_per_round": args.steps, "repeats": args.repeats, "median_step_s": median,
        "ratio_plain_rollout_over_default": median["plain_rollout"] / median["default"],
        "goal_contrast_s": median["default"] - median["no_goal_contrast"],
        "action_contrast_s": median["default"] - median["no_action_contrast"],
        "loss_goal_contrast_check": check, "all_step_s": times,
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, args.out)
    keys = ("median_step_s", "ratio_plain_rollout_over_default", "goal_contrast_s", "action_contrast_s", "loss_goal_contrast_check")
    print(json.dumps({k: result[k] for k in keys}, indent=1))
    return result


if __name__ == "__main__":
    main()
