"""The default DDN training step with three computations of the action contrast, in one process.

``DDNLoss``'s action contrast scores every action for every observed transition: ``[B·T, A, L]``
predictions (256·3·105·128 floats = 41 MB at the default batch). Settings:

- ``kernel``: the fused kernel with its written-out backward (``ddn_rl/modules/transition_scores.py``,
  what the loss uses for T's usual form);
- ``blocks``: the plain autograd computation in blocks of ``CONTRAST_BLOCK_ELEMENTS`` (intermediates stay
  in cache; what the loss uses for any other T);
- ``one_pass``: the plain computation in one pass (each elementwise op a memory-bound sweep).

All give the same loss (checked here, and in tests/test_loss.py and tests/test_transition_scores.py).
The settings alternate, ``--repeats`` blocks of ``--steps`` steps each, and the medians are reported
(a busy machine slows all of them).

    python benchmarks/action_contrast_blocks.py     # writes benchmarks/results/action_contrast_blocks.json
    python benchmarks/action_contrast_blocks.py --batch-size 16 --steps 2 --repeats 2 --out /tmp/acb.json  # smoke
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


def step_parser(description: str, steps: int, out: Path) -> argparse.ArgumentParser:
    """The arguments of the default-DDN-step benchmarks (this one and ``ddn_step_parts.py``)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--obs-dim", type=int, default=3200)
    parser.add_argument("--num-actions", type=int, default=105)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=out)
    return parser


def default_training_step(args):
    """``(loss, batch, step)``: ``model=ddn``'s preset network and ``DDNLoss`` on a random ``[B, T]`` batch, and one
    training step (the loss, the sum of its ``loss_*`` entries, backward, Adam)."""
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

    def step():
        out = loss(batch)
        total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
        return out

    return loss, batch, step


def alternate(names, use, step, args) -> dict:
    """Seconds per step of each setting: ``args.repeats`` rounds, each setting in turn (``use(name)``), a warm-up
    step then ``args.steps`` timed ones."""
    times = {name: [] for name in names}
    for _ in range(args.repeats):
        for name in names:
            use(name)
            step()  # warm-up of this setting's allocations
            start = time.perf_counter()
            for _ in range(args.steps):
                step()
            times[name].append((time.perf_counter() - start) / args.steps)
    return times


def write_result(result: dict, args, printed) -> dict:
    """Add the run's machine facts to ``result``, write it atomically to ``args.out`` and print the ``printed`` keys."""
    result.update({"batch_size": args.batch_size, "horizon": args.horizon, "obs_dim": args.obs_dim,
                   "num_actions": args.num_actions, "threads": args.threads, "repeats": args.repeats,
                   "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
                   "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0]})
    from ddn_rl.utils.io import atomic_write_json

    atomic_write_json(args.out, result, indent=1, sort_keys=False)
    print(json.dumps({k: result[k] for k in printed}, indent=1))
    return result


def main(argv=None) -> dict:
    args = step_parser(__doc__.splitlines()[0], 5, Path(__file__).parent / "results" / "action_contrast_blocks.json").parse_args(argv)
    loss, batch, step = default_training_step(args)
    import ddn_rl.objectives.ddn as ddn_loss

    fused = ddn_loss.transition_scores
    plain = lambda *args: None  # noqa: E731  (the loss then takes its plain computation)
    settings = {"kernel": (fused, ddn_loss.CONTRAST_BLOCK_ELEMENTS), "blocks": (plain, ddn_loss.CONTRAST_BLOCK_ELEMENTS),
                "one_pass": (plain, 1 << 62)}

    def use(name):
        ddn_loss.transition_scores, ddn_loss.CONTRAST_BLOCK_ELEMENTS = settings[name]

    check = {}
    for name in settings:  # the same loss from the same parameters
        use(name)
        with torch.no_grad():
            check[name] = float(loss(batch)["loss_action_contrast"])
    times = alternate(list(settings), use, step, args)
    use("kernel")
    median = {name: statistics.median(v) for name, v in times.items()}
    result = {
        "what": "default model=ddn training step (DDNLoss + backward + Adam), action contrast by the fused kernel, in blocks, in one pass",
        "block_elements": settings["blocks"][1], "steps_per_block": args.steps,
        "median_step_s": median, "ratio_one_pass_over_blocks": median["one_pass"] / median["blocks"],
        "ratio_blocks_over_kernel": median["blocks"] / median["kernel"],
        "loss_action_contrast_check": check, "all_step_s": times,
    }
    return write_result(result, args, ("median_step_s", "ratio_blocks_over_kernel", "ratio_one_pass_over_blocks",
                                       "loss_action_contrast_check"))


if __name__ == "__main__":
    main()
