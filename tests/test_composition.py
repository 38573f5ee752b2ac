"""The DDN world model composed into TorchRL pipelines (issue 12, "Composition").

The latent env with dataset queries and TorchRL's standard transforms and collectors, TorchRL's own
CEM/MPPI planners on its relaxed action, the TensorDict views of f, g, h, T, the ``crosstask``
registration on ``import ddn_rl`` and an offline-RL loss reading a dataset batch.
"""

import subprocess
import sys
import warnings

import pytest
import torch
from tensordict import TensorDict

from ddn_rl.modules import DDNConfig, DualDynamicsNetwork

OBS, A, L = 12, 5, 6


def make_ddn(seed=0, **overrides):
    torch.manual_seed(seed)
    return DualDynamicsNetwork(OBS, A, DDNConfig(latent_dim=L, hidden_dim=8, prior_hidden=8, **overrides)).eval()


# ---- the TensorDict views (LatentWorldModel, g, h) ----------------------------------------------------
def test_latent_world_model_name_and_deprecated_alias():
    import torchrl.modules

    import ddn_rl.modules as modules
    from ddn_rl.modules import LatentWorldModel

    ddn = make_ddn()
    assert isinstance(ddn.world_model_module(), LatentWorldModel)
    assert LatentWorldModel is not torchrl.modules.WorldModel
    with pytest.warns(DeprecationWarning, match="LatentWorldModel"):
        old = modules.WorldModel
    assert old is LatentWorldModel
    with pytest.warns(DeprecationWarning):
        from ddn_rl.modules import WorldModel  # noqa: F401
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from ddn_rl.modules import LatentWorldModel as again  # noqa: F401  (no warning)


def test_action_embedding_and_decoder_modules():
    ddn = make_ddn()
    td = TensorDict({"action": torch.tensor([0, 3, A])}, [3])  # the start token embeds too
    ddn.action_embedding_module()(td)
    with torch.no_grad():
        assert torch.equal(td["action_embedding"], ddn.embed(td["action"]))
        ddn.action_decoder_module()(td)
        assert torch.allclose(td["action_logits"], ddn.action_decoder(td["action_embedding"]))
    assert td["action_logits"].shape == (3, A)
    soft = TensorDict({"probs": torch.softmax(torch.randn(2, A), -1)}, [2])
    ddn.action_embedding_module(in_key="probs", out_key="emb")(soft)
    with torch.no_grad():
        assert torch.allclose(soft["emb"], soft["probs"] @ ddn.action_embedding.all_actions(), atol=1e-6)


# ---- the crosstask dataset: registered on `import ddn_rl`, readable by offline-RL losses ---------------
@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.toy import write_toy_release

    tmp = tmp_path_factory.mktemp("composition")
    root = write_toy_release(tmp / "release", num_tasks=3, videos_per_task=6, min_segments=3, max_segments=7, seed=2)
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, val_fraction=0.2)
    return config, tmp / "cache"


REGISTRATION_SCRIPT = """
import sys, time
{before}
t0 = time.perf_counter()
import ddn_rl
dt = time.perf_counter() - t0
assert {torch_absent} or 'torch' in sys.modules
print('torch imported by import ddn_rl:', 'torch' in sys.modules, 'torchrl:', 'torchrl' in sys.modules)
from torchrl.data.datasets import load_dataset
from ddn_rl.data.curation import CurationConfig
config = CurationConfig(**{config!r})
ds = load_dataset('crosstask:train', horizon=3, config=config, root={root!r}, batch_size=2)
print(type(ds).__name__, ds.split, ds.sample().batch_size)
"""


@pytest.mark.slow  # two subprocesses, each importing torchrl
@pytest.mark.parametrize("torchrl_first", [False, True])
def test_import_ddn_rl_registers_crosstask_lazily(toy_data, torchrl_first):
    config, cache = toy_data
    before = "import torchrl.data.datasets" if torchrl_first else ""
    script = REGISTRATION_SCRIPT.format(
        before=before, torch_absent=not torchrl_first, root=str(cache),
        config={"annotations_root": config.annotations_root, "split": "random", "vocabulary": 133, "val_fraction": 0.2},
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    if not torchrl_first:  # import ddn_rl stays cheap: neither torch nor torchrl
        assert "torch imported by import ddn_rl: False torchrl: False" in out.stdout
    assert "CrossTaskPlanning train torch.Size([2, 3])" in out.stdout


def test_window_batches_carry_reward_and_next_entries(toy_data):
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.queries import GOAL_REWARD, STEP_REWARD
    from ddn_rl.training.synthetic import SyntheticWindows

    config, cache = toy_data
    for batch in (CrossTaskPlanning("train", horizon=3, config=config, root=cache, batch_size=4).sample(),
                  SyntheticWindows(num_windows=8, horizon=3, batch_size=4).sample()):
        reward = batch["next", "reward"]
        assert reward.shape == (4, 3, 1) and reward.dtype == torch.float32
        assert (reward[:, :-1] == STEP_REWARD).all() and (reward[:, -1] == GOAL_REWARD).all()
        assert torch.equal(batch["next", "done"], batch["next", "terminated"])
        assert torch.equal(batch["next", "goal_observation"], batch["goal_observation"])
        assert torch.equal(batch["next", "prev_action"], batch["action"])
        assert torch.equal(batch["next", "step_count"], batch["step_count"] + 1)
        # the next step's prev_action is the root's one step on
        assert torch.equal(batch["next", "prev_action"][:, :-1], batch["prev_action"][:, 1:])


class _GoalQNet(torch.nn.Module):
    def __init__(self, obs_dim, num_actions):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(2 * obs_dim, 16), torch.nn.ReLU(), torch.nn.Linear(16, num_actions))

    def forward(self, observation, goal_observation):
        return self.net(torch.cat([observation, goal_observation], -1))


@pytest.mark.parametrize("loss_name", ["DQNLoss", "DiscreteCQLLoss"])
def test_torchrl_offline_rl_loss_reads_a_dataset_batch(toy_data, loss_name):
    import torchrl.objectives
    from torchrl.data import Categorical
    from torchrl.modules import QValueActor

    from ddn_rl.data.dataset import CrossTaskPlanning

    config, cache = toy_data
    ds = CrossTaskPlanning("train", horizon=3, config=config, root=cache, batch_size=4)
    torch.manual_seed(0)
    qnet = QValueActor(_GoalQNet(ds.obs_dim, ds.num_actions), in_keys=["observation", "goal_observation"],
                       spec=Categorical(ds.num_actions), action_space="categorical")
    loss = getattr(torchrl.objectives, loss_name)(qnet, action_space="categorical", delay_value=True)
    loss.make_value_estimator(gamma=0.99)
    out = loss(ds.sample())
    values = [v for k, v in out.items() if k.startswith("loss")]
    assert values and all(torch.isfinite(v).all() for v in values)
    sum(values).backward()
    assert all(p.grad is not None for p in qnet.parameters())


# ---- the latent env: reset sources, TorchRL's transforms and collectors, batched ----------------------
def _synthetic(num_windows=20, obs_dim=OBS, num_actions=A):
    from ddn_rl.training.synthetic import SyntheticWindows

    return SyntheticWindows(num_windows=num_windows, horizon=3, obs_dim=obs_dim, num_actions=num_actions, seed=0)


def _encoded_starts_and_goals(ddn, data):
    batch = data.get_windows(torch.arange(data.num_windows))
    with torch.no_grad():
        return ddn.encode(batch["observation"][:, 0]), ddn.encode(batch["goal_observation"][:, 0])


def _rows_of(x, table):
    """For each row of x, the index of the equal row of table (-1: none)."""
    close = (x[:, None] - table[None]).abs().amax(-1) < 1e-5
    return torch.where(close.any(-1), close.float().argmax(-1), -1)


def test_reset_without_queries_or_source_raises_not_invents():
    from torchrl.envs import RewardSum, TransformedEnv

    from ddn_rl.envs import LatentEnvInputError, LatentPlanningEnv

    env = LatentPlanningEnv(make_ddn(), horizon=3)
    with pytest.raises(LatentEnvInputError, match="no reset_source"):
        env.reset()
    td = TensorDict({"observation": torch.randn(4, OBS), "goal_observation": torch.randn(4, OBS)}, [4])
    # through a TransformedEnv the observations never reach the env: it says so rather than draw N(0, I)
    with pytest.raises(LatentEnvInputError, match="TransformedEnv"):
        TransformedEnv(env, RewardSum()).reset(td.clone())
    # the env itself encodes them; latents pass through transforms
    direct = env.reset(td.clone())
    with torch.no_grad():
        assert torch.allclose(direct["state"], env.ddn.encode(td["observation"]))
    through = TransformedEnv(LatentPlanningEnv(make_ddn(), 3, batch_size=[4]), RewardSum()).reset(env.encode_queries(td))
    assert torch.allclose(through["state"], direct["state"]) and (through["episode_reward"] == 0).all()


@pytest.mark.parametrize("kind", ["synthetic", "crosstask", "tensordict"])
def test_reset_source_draws_real_queries(toy_data, kind):
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.envs import LatentPlanningEnv

    if kind == "crosstask":
        config, cache = toy_data
        data = CrossTaskPlanning("train", horizon=3, config=config, root=cache, batch_size=4)
        torch.manual_seed(0)
        ddn = DualDynamicsNetwork(data.obs_dim, data.num_actions, DDNConfig(latent_dim=L, hidden_dim=8, prior_hidden=8)).eval()
    else:
        data, ddn = _synthetic(), make_ddn()
    starts, goals = _encoded_starts_and_goals(ddn, data)
    queries = torch.cat([starts, goals], -1)
    source = data
    if kind == "tensordict":
        batch = data.get_windows(torch.arange(data.num_windows))
        source = TensorDict({"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]},
                            [data.num_windows])
    env = LatentPlanningEnv(ddn, horizon=3, reset_source=source, seed=3)
    out = env.reset(TensorDict({}, [64]))
    rows = _rows_of(torch.cat([out["state"], out["goal_state"]], -1), queries)
    assert (rows >= 0).all()  # every (start, goal) is f of a window's start and goal
    assert rows.unique().numel() > 1
    again = LatentPlanningEnv(ddn, horizon=3, reset_source=source, seed=3).reset(TensorDict({}, [64]))
    assert torch.equal(again["state"], out["state"])  # seeded
    assert env.reset()["state"].shape == (L,)  # a bare reset of the batch-size-() env: one query


def test_batched_env_with_reward_sum_step_counter_and_a_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from ddn_rl.envs import LatentPlanningEnv

    data, ddn = _synthetic(), make_ddn()
    starts, _ = _encoded_starts_and_goals(ddn, data)
    base = LatentPlanningEnv(ddn, horizon=3, reset_source=data, batch_size=[4], seed=0)
    env = TransformedEnv(base, Compose(StepCounter(), RewardSum(), InitTracker()))
    check_env_specs(env)
    check_env_specs(env, break_when_any_done="both")
    rollout = env.rollout(7, break_when_any_done=False)
    assert rollout.shape == (4, 7)
    done = rollout["next", "done"].squeeze(-1)
    assert done[:, [2, 5]].all() and done.sum() == 8  # the env ends every episode at its horizon
    # StepCounter counts the env's own step_count, the same way
    assert rollout["next", "step_count"].squeeze(-1)[0].tolist() == [1, 2, 3, 1, 2, 3, 1]
    reward = rollout["next", "reward"].squeeze(-1)
    episode = rollout["next", "episode_reward"].squeeze(-1)
    assert torch.allclose(episode[:, 2], reward[:, :3].sum(-1), atol=1e-5)
    assert torch.allclose(episode[:, 5], reward[:, 3:6].sum(-1), atol=1e-5)
    assert (_rows_of(rollout["state"][:, 3], starts) >= 0).all()  # auto-reset: new real queries
    # StepCounter(max_steps) adds truncation before the horizon
    short = TransformedEnv(LatentPlanningEnv(ddn, 3, reset_source=data, batch_size=[4]), StepCounter(max_steps=2))
    assert short.rollout(2, break_when_any_done=False)["next", "truncated"][:, -1].all()
    # a collector, batched
    collector = Collector(env, None, frames_per_batch=24, total_frames=48)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and all(b.shape == (4, 6) for b in batches)
    for b in batches:
        assert b["next", "done"].sum() == 8
        assert (_rows_of(b["state"][b["is_init"].squeeze(-1)], starts) >= 0).all()


def test_partial_reset_keeps_the_other_episodes():
    from ddn_rl.envs import LatentPlanningEnv

    data, ddn = _synthetic(), make_ddn()
    env = LatentPlanningEnv(ddn, horizon=3, reset_source=data, batch_size=[4], seed=1)
    td = env.reset()
    td["action"] = torch.tensor([0, 1, 2, 3])
    td = env.step(td)
    from torchrl.envs.utils import step_mdp

    nxt = step_mdp(td)
    nxt["_reset"] = torch.tensor([True, False, True, False]).unsqueeze(-1)
    before = nxt.clone()
    out = env.reset(nxt)
    assert torch.equal(out["state"][[1, 3]], before["state"][[1, 3]])
    assert (out["step_count"][[1, 3]] == 1).all() and (out["step_count"][[0, 2]] == 0).all()
    assert (out["prev_action"][[0, 2]] == ddn.start_token).all()


# ---- relaxed actions: TorchRL's CEMPlanner / MPPIPlanner on the latent env ---------------------------------
def test_action_modes_step_the_same_world_model():
    from ddn_rl.envs import LatentPlanningEnv

    ddn = make_ddn()
    ids = torch.tensor([0, 3, 4])
    start = TensorDict({"state": torch.randn(3, L), "goal_state": torch.randn(3, L)}, [3])
    ref = LatentPlanningEnv(ddn, 2).step(LatentPlanningEnv(ddn, 2).reset(start.clone()).set("action", ids))["next"]
    logits = torch.randn(3, A).scatter(-1, ids[:, None], 10.0)
    for mode, relaxation, action in (("one_hot", "soft", torch.nn.functional.one_hot(ids, A).bool()),
                                     ("logits", "argmax", logits)):
        env = LatentPlanningEnv(ddn, 2, action_mode=mode, relaxation=relaxation)
        nxt = env.step(env.reset(start.clone()).set("action", action))["next"]
        assert torch.allclose(nxt["state"], ref["state"], atol=1e-6) and torch.equal(nxt["prev_action"], ids)
    soft = LatentPlanningEnv(ddn, 2, action_mode="logits")
    nxt = soft.step(soft.reset(start.clone()).set("action", logits))["next"]
    with torch.no_grad():
        expected = ddn.forward_dynamics(start["state"], torch.softmax(logits, -1) @ ddn.action_embedding.all_actions()).mean
    assert torch.allclose(nxt["state"], expected, atol=1e-6) and torch.equal(nxt["prev_action"], ids)
    with pytest.raises(ValueError, match="action_mode"):
        LatentPlanningEnv(ddn, 2, action_mode="gaussian")


class _ZeroValue(torch.nn.Module):
    def forward(self, state):
        return torch.zeros(*state.shape[:-1], 1)


@pytest.mark.parametrize("planner", ["cem", "mppi"])
@pytest.mark.parametrize("relaxation", ["soft", "argmax"])
def test_torchrl_planners_run_on_the_relaxed_action(planner, relaxation):
    from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
    from torchrl.objectives.value import TDLambdaEstimator

    from ddn_rl.envs import LatentPlanningEnv

    ddn = make_ddn()
    env = LatentPlanningEnv(ddn, horizon=3, action_mode="logits", relaxation=relaxation)
    if planner == "cem":
        policy = CEMPlanner(env, planning_horizon=3, optim_steps=3, num_candidates=32, top_k=4)
    else:
        value = ValueOperator(_ZeroValue(), in_keys=["state"])
        advantage = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value)
        policy = MPPIPlanner(env, advantage, temperature=1.0, planning_horizon=3, optim_steps=3, num_candidates=32, top_k=4)
    start = env.reset(TensorDict({"state": torch.randn(5, L), "goal_state": torch.randn(5, L)}, [5]))
    torch.manual_seed(0)
    with torch.no_grad():
        rollout = env.rollout(3, policy, tensordict=start, auto_reset=False)
    plan = env.action_ids(rollout["action"])
    assert plan.shape == (5, 3) and plan.dtype == torch.int64 and ((plan >= 0) & (plan < A)).all()
    assert rollout["next", "done"][:, -1].all()


# ---- the progress reward the policy recipe trains on ---------------------------------------------------
def test_goal_progress_reward_telescopes_to_the_final_distance():
    from torchrl.envs import Compose, RewardSum, TransformedEnv

    from ddn_rl.envs import LatentPlanningEnv
    from ddn_rl.envs.transforms import GoalProgressReward, mean_start_distance

    data, ddn = _synthetic(), make_ddn()
    base = LatentPlanningEnv(ddn, horizon=3, reset_source=data, batch_size=[6], seed=0)
    scale = mean_start_distance(base)
    starts, goals = _encoded_starts_and_goals(ddn, data)
    assert scale > 0 and abs(scale - float((starts - goals).pow(2).sum(-1).mean())) < 0.5 * scale
    env = TransformedEnv(base, Compose(GoalProgressReward(scale), RewardSum()))
    rollout = env.rollout(3)
    d2 = lambda x, g: (x - g).pow(2).sum(-1)  # noqa: E731
    expected = (d2(rollout["state"][:, 0], rollout["goal_state"][:, 0])
                - d2(rollout["next", "state"][:, -1], rollout["goal_state"][:, 0])) / scale
    assert torch.allclose(rollout["next", "episode_reward"][:, -1].squeeze(-1), expected, atol=1e-5)
    with pytest.raises(ValueError, match="scale"):
        GoalProgressReward(0.0)


def test_prior_log_prob_reward_adds_P_along_the_episode():
    from torchrl.envs import Compose, TransformedEnv

    from ddn_rl.envs import LatentPlanningEnv, recurrent_state_primer
    from ddn_rl.envs.transforms import GoalProgressReward, PriorLogProbReward, likelihood_prior_weight

    data, ddn = _synthetic(), make_ddn()
    prior = ddn.action_prior_module()
    weight = likelihood_prior_weight(ddn, 2.0)
    assert weight == pytest.approx(1.0)  # uncalibrated: sigma^2 = 1, w = 1/2, times scale 2
    base = LatentPlanningEnv(ddn, horizon=3, reset_source=data, batch_size=[5], seed=0)
    plain = TransformedEnv(base, GoalProgressReward(2.0))
    with_prior = TransformedEnv(LatentPlanningEnv(ddn, 3, reset_source=data, batch_size=[5], seed=0),
                                Compose(recurrent_state_primer(prior), GoalProgressReward(2.0), PriorLogProbReward(prior, 0.5)))
    torch.manual_seed(0)
    rollout = with_prior.rollout(3)
    start = rollout[:, 0].select("state", "goal_state")
    td, expected_progress = plain.reset(start.clone()), []
    from torchrl.envs.utils import step_mdp

    for t in range(3):
        td = plain.step(td.set("action", rollout["action"][:, t]))
        expected_progress.append(td["next", "reward"].squeeze(-1))
        td = step_mdp(td)
    with torch.no_grad():  # P's log-probabilities of the actions taken, its hidden state carried
        hidden, prev, log_p = None, torch.full((5,), ddn.start_token), []
        for t in range(3):
            logits, hidden = ddn.propose(rollout["state"][:, t], prev, rollout["goal_state"][:, t], hidden)
            prev = rollout["action"][:, t]
            log_p.append(torch.log_softmax(logits, -1).gather(-1, prev[:, None]).squeeze(-1))
    expected = torch.stack(expected_progress, -1) + 0.5 * torch.stack(log_p, -1)
    assert torch.allclose(rollout["next", "reward"].squeeze(-1), expected, atol=1e-5)
