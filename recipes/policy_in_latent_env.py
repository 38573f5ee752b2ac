"""Train a TorchRL DQN policy inside DDN's latent env from dataset queries, then plan the test split with it.

    python recipes/policy_in_latent_env.py checkpoint=outputs/train/ddn-T3/<run>/checkpoints/best.pt
    python recipes/policy_in_latent_env.py                     # trains a small DDN first (ddn.*, data.*)
    python recipes/policy_in_latent_env.py env.reward=env env.reset_source=normal policy.step_input=false  # the old set-up

The world model is the DDN's T (``LatentPlanningEnv``); the policy never sees a video. Read top to
bottom like TorchRL's sota-implementations: the data and the DDN, the env (``num_envs`` parallel
episodes reset from the train split's windows, reward = progress to the goal scaled by the mean start
distance, ``RewardSum``), the Q network, a ``Collector`` with epsilon-greedy exploration, a replay
buffer, ``DQNLoss`` (double DQN, soft target updates), the loop. Every ``eval.every`` iterations the
greedy policy plans every window of the test split (``env.rollout(T, policy)`` from the encoded
queries) and is scored like any planner (SR / mAcc / mIoU), next to random plans and the DDN's beam
planner. ``results.json`` (written last) holds the curves: the training return per iteration and the
test metrics and return at each evaluation. See docs/planning.md, "A TorchRL policy in the latent env".
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as recipes/train.py: spinning OpenMP waits stall a shared CPU

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
warnings.filterwarnings("ignore", message="No target network updater has been associated")
log = logging.getLogger("policy_in_latent_env")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "policy_in_latent_env.yaml"


# ---- factories ----------------------------------------------------------------------------------------
def make_data(cfg: DictConfig):
    """The train split (the env's reset queries), the validation split (a DDN trained here) and the test split."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.utils.config import build_config
    from ddn_rl.data.dataset import CrossTaskPlanning

    curation = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
    root = cfg.data.get("cache_root")
    root = hydra.utils.to_absolute_path(root) if root else None
    splits = {}
    for split in ("train", "val", cfg.eval.split):
        if split not in splits:
            splits[split] = CrossTaskPlanning(split, horizon=cfg.horizon, config=curation, root=root,
                                              batch_size=int(cfg.ddn.batch_size), seed=int(cfg.seed))
    return splits["train"], splits["val"], splits[cfg.eval.split]


def make_ddn(cfg: DictConfig, train, val, run_dir: Path):
    """The checkpoint's DDN system, or a small one trained here (``ddn.*``) on the train split."""
    from ddn_rl.training.checkpoint import load_system

    if cfg.checkpoint:
        system = load_system(hydra.utils.to_absolute_path(str(cfg.checkpoint)))
        if system.horizon != cfg.horizon or system.obs_dim != train.obs_dim or system.num_actions != train.num_actions:
            raise ValueError(f"checkpoint: a T={system.horizon} system for {system.obs_dim}-d observations and "
                             f"{system.num_actions} actions, but horizon={cfg.horizon} and the data have "
                             f"{train.obs_dim}-d observations and {train.num_actions} actions")
        if not hasattr(system, "ddn"):
            raise ValueError(f"checkpoint: {system.system_name!r} is not a DDN system")
        return system.eval(), None
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system

    model = OmegaConf.to_container(cfg.model, resolve=True)
    name = model.pop("name")
    system = build_system(name, train.obs_dim, train.num_actions, cfg.horizon, config=model)
    optim = {"epochs": int(cfg.ddn.epochs), "lr": float(cfg.ddn.lr)}
    result = train_system(system, train, val, optim, run_dir / "ddn", seed=int(cfg.seed), progress=False)
    if result.best_checkpoint is not None:  # plan with the selected epoch's weights
        system = load_system(result.best_checkpoint)
    return system.eval(), result


def make_env(cfg: DictConfig, ddn, train, scale: float | None, batch_size=()):
    """The latent env with dataset (or N(0, I)) resets, the configured reward, and the episode return."""
    from torchrl.envs import Compose, RewardScaling, RewardSum, TransformedEnv

    from ddn_rl.envs import LatentPlanningEnv, recurrent_state_primer
    from ddn_rl.envs.transforms import GoalProgressReward, PriorLogProbReward, likelihood_prior_weight

    source = train if cfg.env.reset_source == "dataset" else "normal"
    base = LatentPlanningEnv(ddn, cfg.horizon, reset_source=source, batch_size=batch_size, seed=int(cfg.seed))
    if cfg.env.reward == "likelihood":  # progress + log P, weighted as the likelihood plan score
        prior = ddn.action_prior_module()
        weight = likelihood_prior_weight(ddn, scale) * float(cfg.env.prior_scale)
        transforms = [recurrent_state_primer(prior), GoalProgressReward(scale), PriorLogProbReward(prior, weight)]
    else:
        transforms = {"progress": [GoalProgressReward(scale)], "env_scaled": [RewardScaling(0.0, 1.0 / scale)], "env": []}[cfg.env.reward]
    return TransformedEnv(base, Compose(*transforms, RewardSum()))


def make_qnet(cfg: DictConfig, ddn):
    """``Q(state, goal_state[, step_count]) -> [A]`` as a TorchRL ``QValueActor`` (greedy ``action``)."""
    import torch
    from torch import nn
    from torchrl.data import Categorical
    from torchrl.modules import MLP, QValueActor

    L, A, T = ddn.latent_dim, ddn.num_actions, int(cfg.horizon)
    step_input = bool(cfg.policy.step_input)

    class _GoalQNet(nn.Module):
        def __init__(self):
            super().__init__()
            width = 3 * L + (T if step_input else 0)
            self.mlp = MLP(in_features=width, out_features=A, num_cells=[int(cfg.policy.hidden)] * int(cfg.policy.layers))

        def forward(self, state, goal_state, step_count):
            inputs = [state, goal_state, goal_state - state]
            if step_input:
                step = step_count.reshape(*state.shape[:-1]).clamp(0, T - 1)
                inputs.append(torch.nn.functional.one_hot(step, T).to(state.dtype))
            return self.mlp(torch.cat(inputs, -1))

    return QValueActor(_GoalQNet(), in_keys=["state", "goal_state", "step_count"], spec=Categorical(A),
                       action_space="categorical")


# ---- evaluation: plan a split with the policy, random plans and the beam planner --------------------------
def split_queries(data, batch_size: int, limit: int | None):
    """The split's queries (latent-free: observations) and ground-truth plans, in window order."""
    import torch

    from ddn_rl.data.queries import planning_query

    queries, plans = [], []
    for batch in data.iter_windows(batch_size):
        queries.append(planning_query(batch))
        plans.append(batch["action"])
    queries, plans = torch.cat(queries), torch.cat(plans)
    return (queries[:limit], plans[:limit]) if limit else (queries, plans)


def rollout_return(env, start, actions):
    """The return (sum of rewards) of fixed plans ``actions [N, T]`` from ``start`` in ``env``."""
    import torch
    from torchrl.envs.utils import step_mdp

    td, total = env.reset(start.clone()), 0.0
    with torch.no_grad():
        for t in range(actions.shape[-1]):
            td = env.step(td.set("action", actions[:, t]))
            total = total + td["next", "reward"].squeeze(-1)
            td = step_mdp(td)
    return total


def score_plans(plans, gt, returns) -> dict:
    from ddn_rl.metrics import planning_metrics

    metrics = planning_metrics(plans, gt)
    out = {k: float(metrics[k]) for k in ("success_rate", "mean_accuracy", "miou")}
    out["return"] = float(returns.mean())
    return out


def evaluate_policy(policy, env, start, gt) -> dict:
    """Greedy rollouts of ``policy`` from every query: its plans scored, its mean return."""
    import torch

    with torch.no_grad():
        rollout = env.rollout(gt.shape[-1], policy, tensordict=env.reset(start.clone()), auto_reset=False)
    return score_plans(rollout["action"], gt, rollout["next", "reward"].squeeze(-1).sum(-1))


def baselines(cfg: DictConfig, system, env, queries, start, gt) -> dict:
    import torch

    g = torch.Generator().manual_seed(int(cfg.seed))
    random_plans = torch.randint(0, system.num_actions, tuple(gt.shape), generator=g)
    out = {"random": score_plans(random_plans, gt, rollout_return(env, start, random_plans))}
    if cfg.eval.beam:
        t0 = time.perf_counter()
        beam = torch.cat([system.plan(q.clone())["plan"] for q in queries.split(int(cfg.eval.batch_size))])
        out["beam"] = score_plans(beam, gt, rollout_return(env, start, beam))
        out["beam"]["ms_per_plan"] = 1000 * (time.perf_counter() - t0) / max(len(gt), 1)
        out["beam"]["planner"] = dict(system.config.get("planner") or {})
    return out


# ---- the loop -------------------------------------------------------------------------------------------
def run(cfg: DictConfig) -> Path:
    import torch
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.modules import EGreedyModule
    from torchrl.objectives import DQNLoss, SoftUpdate

    from ddn_rl.envs.transforms import mean_start_distance
    from ddn_rl.training.seeding import seed_everything
    from ddn_rl.utils.io import atomic_write_json

    from ddn_rl.training.rundir import check_owner
    from ddn_rl.utils.recipe import check_recipe_config

    check_recipe_config(cfg, CONFIG_FILE)
    t_start = time.perf_counter()
    run_dir = Path(os.getcwd())
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json is never overwritten
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    for key in ("reset_source", "reward"):
        allowed = {"reset_source": ("dataset", "normal"), "reward": ("progress", "likelihood", "env", "env_scaled")}[key]
        if cfg.env[key] not in allowed:
            raise ValueError(f"env.{key}: {cfg.env[key]!r} is not one of {list(allowed)}")
    seed_everything(int(cfg.seed))

    train, val, test = make_data(cfg)
    system, ddn_result = make_ddn(cfg, train, val, run_dir)
    ddn = system.ddn
    for p in ddn.parameters():  # the world model is fixed: only the policy learns
        p.requires_grad_(False)
    probe = make_env(cfg, ddn, train, scale=1.0)
    scale = mean_start_distance(probe) if cfg.env.reward != "env" else None
    env = make_env(cfg, ddn, train, scale, batch_size=[int(cfg.env.num_envs)])
    queries, gt = split_queries(test, int(cfg.eval.batch_size), cfg.eval.limit)
    eval_env = make_env(cfg, ddn, train, scale, batch_size=[len(gt)])  # one episode per query of the split
    start = eval_env.base_env.encode_queries(queries)
    log.info("%d train windows (queries), %d %s windows; DDN latent %d, %d actions; reward %s (scale %s)",
             train.num_windows, len(gt), cfg.eval.split, ddn.latent_dim, ddn.num_actions, cfg.env.reward, scale)

    qnet = make_qnet(cfg, ddn)
    explore = EGreedyModule(env.action_spec, eps_init=float(cfg.dqn.eps_start), eps_end=float(cfg.dqn.eps_end),
                            annealing_num_steps=int(cfg.dqn.eps_frames))
    policy = TensorDictSequential(qnet, explore)
    iterations, frames = int(cfg.dqn.iterations), int(cfg.dqn.frames_per_batch)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=iterations * frames)
    buffer = ReplayBuffer(storage=LazyTensorStorage(int(cfg.dqn.buffer_size)), batch_size=int(cfg.dqn.batch_size))
    loss_fn = DQNLoss(qnet, action_space="categorical", delay_value=True, double_dqn=bool(cfg.dqn.double_dqn))
    loss_fn.make_value_estimator(gamma=float(cfg.dqn.gamma))
    target_update = SoftUpdate(loss_fn, tau=float(cfg.dqn.tau))
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=float(cfg.dqn.lr))

    reference = baselines(cfg, system, eval_env, queries, start, gt)
    curve, evaluations = [], [{"iteration": 0, "frames": 0, **evaluate_policy(qnet, eval_env, start, gt)}]
    log.info("before training: SR %.4f, return %.3f", evaluations[0]["success_rate"], evaluations[0]["return"])
    t_loop = time.perf_counter()
    for i, data in enumerate(collector, start=1):
        buffer.extend(data.reshape(-1).exclude("recurrent_state", ("next", "recurrent_state")))  # P's, for the reward only
        losses = []
        for _ in range(int(cfg.dqn.updates_per_batch)):
            loss = loss_fn(buffer.sample())["loss"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            target_update.step()
            losses.append(float(loss))
        explore.step(data.numel())
        done = data["next", "done"].squeeze(-1)
        record = {"iteration": i, "frames": i * frames, "loss": sum(losses) / len(losses), "epsilon": float(explore.eps),
                  "train_return": float(data["next", "episode_reward"].squeeze(-1)[done].mean()), "episodes": int(done.sum())}
        curve.append(record)
        if i % int(cfg.eval.every) == 0 or i == iterations:
            evaluations.append({"iteration": i, "frames": i * frames, **evaluate_policy(qnet, eval_env, start, gt)})
            e = evaluations[-1]
            log.info("iteration %d: train return %.3f, eps %.2f | %s SR %.4f mAcc %.4f return %.3f",
                     i, record["train_return"], record["epsilon"], cfg.eval.split, e["success_rate"], e["mean_accuracy"], e["return"])
    collector.shutdown()
    loop_s = time.perf_counter() - t_loop
    t0 = time.perf_counter()
    final = evaluate_policy(qnet, eval_env, start, gt)
    final["ms_per_plan"] = 1000 * (time.perf_counter() - t0) / max(len(gt), 1)

    results = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "feature_source": train.feature_source,
        "checkpoint": str(cfg.checkpoint) if cfg.checkpoint else (str(ddn_result.best_checkpoint) if ddn_result else None),
        "ddn_val_metrics": ddn_result.val_metrics if ddn_result else None,
        "reward_scale": scale,
        "split": cfg.eval.split,
        "windows": int(len(gt)),
        "policy": final,
        "baselines": reference,
        "evaluations": evaluations,
        "curve": curve,
        "timing_s": {"loop": loop_s, "total": time.perf_counter() - t_start},
    }
    path = atomic_write_json(run_dir / "results.json", results)
    rows = [("DQN policy", final), ("random", reference["random"])] + ([("beam", reference["beam"])] if "beam" in reference else [])
    for name, m in rows:
        print(f"{name:>10}: {cfg.eval.split} SR {100 * m['success_rate']:.2f} %  mAcc {100 * m['mean_accuracy']:.2f} %  "
              f"mIoU {100 * m['miou']:.2f} %  return {m['return']:.3f}")
    first, last = curve[0]["train_return"], curve[-1]["train_return"]
    print(f"training return {first:.3f} -> {last:.3f} over {len(curve)} iterations; results: {path}")
    return path


@hydra.main(config_path="../configs", config_name="policy_in_latent_env", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
