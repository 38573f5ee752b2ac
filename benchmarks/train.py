"""Training throughput of the full DDN at batch 256 on CPU: the library step vs a plain-PyTorch loop.

The *library step* is exactly what :func:`ddn_rl.training.train_system` runs per batch
(:func:`~ddn_rl.training.loop.train_step`: the system behind its loss wrapper, ``DDNLoss`` on a
``[B, T]`` TensorDict, the sum of the ``loss_*`` entries, backward, Adam). The *plain loop* runs
the same network (the same f, g, h, T and P modules, copied) on the same tensors with the same math
written directly in PyTorch: no TensorDict, no TorchRL. Both skip data loading (the batches are
drawn once, before timing); the dataset's own ``sample()`` cost is reported separately.

Timings alternate between the two loops, ``--repeats`` times ``--steps`` steps each, and report
medians, so that a busy machine slows both alike. The library is timed with its diagnostics off
(the same math as the plain loop: that ratio is the target, <= 1.25) and on (what training logs).

    python benchmarks/train.py                      # writes benchmarks/results/train.json
    python benchmarks/train.py --steps 3 --repeats 2 --batch-size 32 --out /tmp/train.json   # smoke
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as recipes/train.py (set before torch loads OpenMP)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402


def plain_ddn_loss(ddn, obs, next_obs, goal, action, prev_action, alpha=0.001, action_input="hard", state_input="observed"):
    """α·L_T + L_P of DDN's training rollout in plain PyTorch (the options of ``DDNLoss``, same math)."""
    f, g, h = ddn.state_encoder.net, ddn.action_embedding.table, ddn.action_decoder.net
    world, prior = ddn.forward_dynamics.net, ddn.conjugate_dynamics
    horizon = action.shape[1]
    x = f(obs[:, 0])
    goal_state = f(goal)
    observed = f(obs) if state_input == "observed" else None
    targets = f(next_obs)
    prev_emb = g(prev_action)
    table = g.weight[: ddn.num_actions]
    hidden, logits_steps, nll = None, [], 0.0
    for t in range(horizon):
        if observed is not None and t > 0:
            x = observed[:, t]
        inp = torch.cat([x, prev_emb[:, t], goal_state], -1).unsqueeze(1)
        out, hidden = prior.gru(inp, hidden)
        logits = prior.head(out[:, 0])
        logits_steps.append(logits)
        if action_input == "teacher":
            a_emb = g(action[:, t])
        else:
            probs = logits.softmax(-1)
            if action_input == "hard":
                probs = F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs.dtype) + probs - probs.detach()
            a_emb = probs @ table
        x = world(torch.cat([x, a_emb], -1))
        nll = nll + 0.5 * (targets[:, t] - x).pow(2).sum(-1).mean()
    ce = F.cross_entropy(torch.stack(logits_steps, 1).flatten(0, 1), action.flatten())
    phi = F.cross_entropy(h(g(action)).flatten(0, 1), action.flatten())
    return alpha * nll / horizon + ce + phi


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--obs-dim", type=int, default=3200)
    parser.add_argument("--num-actions", type=int, default=105)
    parser.add_argument("--steps", type=int, default=10, help="steps per timed block")
    parser.add_argument("--repeats", type=int, default=7, help="timed blocks per loop (medians over them)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--action-input", default="hard", choices=["soft", "hard", "teacher"])
    parser.add_argument("--state-input", default="observed", choices=["predicted", "observed"])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from ddn_rl.systems import build_system
    from ddn_rl.training.distributed import wrap_data_parallel
    from ddn_rl.training.loop import train_step
    from ddn_rl.training.synthetic import SyntheticWindows

    torch.manual_seed(0)
    data = SyntheticWindows(num_windows=4 * args.batch_size, horizon=args.horizon, obs_dim=args.obs_dim,
                            num_actions=args.num_actions, batch_size=args.batch_size)
    data.set_rng(torch.Generator().manual_seed(0))
    t = time.perf_counter()
    batches = [data.sample() for _ in range(args.steps)]
    sample_s = (time.perf_counter() - t) / args.steps
    tensors = [
        (b["observation"], b["next", "observation"], b["goal_observation"][:, 0], b["action"], b["prev_action"])
        for b in batches
    ]

    loss_options = {"action_input": args.action_input, "state_input": args.state_input}
    plain_options = dict(loss_options)

    def make_library(diagnostics: bool):
        torch.manual_seed(0)
        system = build_system("ddn", args.obs_dim, args.num_actions, args.horizon,
                              config={"loss": {**loss_options, "diagnostics": diagnostics}})
        model = wrap_data_parallel(system)
        opt = torch.optim.Adam(system.parameters(), lr=1e-4)
        return lambda i: train_step(model, opt, batches[i % len(batches)])

    torch.manual_seed(0)
    plain_net = copy.deepcopy(build_system("ddn", args.obs_dim, args.num_actions, args.horizon).ddn)
    plain_opt = torch.optim.Adam(plain_net.parameters(), lr=1e-4)

    def plain_step(i):
        loss = plain_ddn_loss(plain_net, *tensors[i % len(tensors)], **plain_options)
        plain_opt.zero_grad(set_to_none=True)
        loss.backward()
        plain_opt.step()
        return loss

    # the two compute the same loss on the same weights (both built from seed 0)
    torch.manual_seed(0)
    check = build_system("ddn", args.obs_dim, args.num_actions, args.horizon, config={"loss": loss_options})
    with torch.no_grad():
        lib_loss = float(sum(v for k, v in check.loss(batches[0]).items() if k.startswith("loss_")))
        plain_loss = float(plain_ddn_loss(plain_net, *tensors[0], **plain_options))
    if abs(lib_loss - plain_loss) > 1e-4 * max(1.0, abs(lib_loss)):
        raise AssertionError(f"the plain loop computes another loss: {plain_loss} vs library {lib_loss}")

    loops = {"library": make_library(False), "library_diagnostics": make_library(True), "plain": plain_step}
    for step in loops.values():  # warm-up
        for i in range(2):
            step(i)
    times: dict[str, list[float]] = {k: [] for k in loops}
    load_before = os.getloadavg()
    for _ in range(args.repeats):
        for name, step in loops.items():
            t = time.perf_counter()
            for i in range(args.steps):
                step(i)
            times[name].append((time.perf_counter() - t) / args.steps)
    median = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "what": "DDN training step (f, g, h, T, P; alpha*L_T + L_P; Adam) on CPU, data loading excluded",
        "batch_size": args.batch_size,
        "loss_options": loss_options,
        "horizon": args.horizon,
        "obs_dim": args.obs_dim,
        "num_actions": args.num_actions,
        "steps_per_block": args.steps,
        "repeats": args.repeats,
        "median_step_s": median,
        "samples_per_s": {k: args.batch_size / v for k, v in median.items()},
        "ratio_library_over_plain": median["library"] / median["plain"],
        "ratio_library_with_diagnostics_over_plain": median["library_diagnostics"] / median["plain"],
        "target_ratio": 1.25,
        "loss_check": {"library": lib_loss, "plain": plain_loss},
        "all_step_s": times,
        "synthetic_sample_s": sample_s,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "platform": platform.platform(),
    }
    out = Path(args.out)
    from ddn_rl.utils.io import atomic_write_json

    atomic_write_json(out, result, indent=2, sort_keys=False)
    print(json.dumps({k: result[k] for k in ("samples_per_s", "ratio_library_over_plain",
                                             "ratio_library_with_diagnostics_over_plain")}, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
