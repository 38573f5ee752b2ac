"""What each part of the default DDN training step costs, and the factorised rollout against T's own calls.

The default ``model=ddn`` loss (``ddn_rl/conf/model/ddn.yaml``) has two contrastive terms on top of the
paper's losses: the action contrast (every action scored for every observed transition) and the goal
contrast (T's open-loop rollout of the true plan and 16 near misses, ``_rollout``). Settings, one step
(``DDNLoss`` + backward + Adam) each, alternating, ``--repeats`` rounds of ``--steps`` steps:

- ``default``: the library's step;
- ``plain_rollout``: the same, but the rollout calls T step by step on the embedded actions
  (``DDNLoss._plain_rollout``, the code before the rollout went through T's action table);
- ``no_goal_contrast``, ``no_action_contrast``, ``neither``: the library's step with those terms off,
  so the differences are what the terms cost.

    python benchmarks/ddn_step_parts.py       # writes benchmarks/results/ddn_step_parts.json
    python benchmarks/ddn_step_parts.py --batch-size 16 --obs-dim 32 --steps 1 --repeats 1 --out /tmp/parts.json  # smoke
"""

from __future__ import annotations

import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402


def main(argv=None) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))  # the shared step setup, also when imported from elsewhere
    from action_contrast_blocks import alternate, default_training_step, step_parser, write_result

    args = step_parser(__doc__.splitlines()[0], 3, Path(__file__).parent / "results" / "ddn_step_parts.json").parse_args(argv)
    loss, batch, step = default_training_step(args)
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
        loss._rollout = loss._plain_rollout if plain else library_rollout

    check = {}
    for name in ("default", "plain_rollout"):  # the same goal contrast from the same parameters
        use(name)
        torch.manual_seed(1)  # the same near misses
        with torch.no_grad():
            check[name] = float(loss(batch)["loss_goal_contrast"])
    times = alternate(list(settings), use, step, args)
    use("default")
    median = {name: statistics.median(v) for name, v in times.items()}
    result = {
        "what": "default model=ddn training step (DDNLoss + backward + Adam): its parts, and the rollout through T's action table vs T's own calls",
        "steps_per_round": args.steps, "median_step_s": median,
        "ratio_plain_rollout_over_default": median["plain_rollout"] / median["default"],
        "goal_contrast_s": median["default"] - median["no_goal_contrast"],
        "action_contrast_s": median["default"] - median["no_action_contrast"],
        "loss_goal_contrast_check": check, "all_step_s": times,
    }
    return write_result(result, args, ("median_step_s", "ratio_plain_rollout_over_default", "goal_contrast_s",
                                       "action_contrast_s", "loss_goal_contrast_check"))


if __name__ == "__main__":
    main()
