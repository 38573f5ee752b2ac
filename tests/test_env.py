"""LatentPlanningEnv: specs, resets, steps, rewards, rollouts with P as the policy, bad inputs."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from ddn_rl.envs import LatentEnvInputError, LatentPlanningEnv, recurrent_state_primer
from ddn_rl.modules import DDNConfig, DualDynamicsNetwork

OBS, A, L = 12, 5, 6


def make_ddn(seed=0, **overrides):
    torch.manual_seed(seed)
    cfg = DDNConfig(latent_dim=L, hidden_dim=8, prior_hidden=8, **overrides)
    return DualDynamicsNetwork(OBS, A, cfg).eval()


def queries(batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {"observation": torch.randn(batch, OBS, generator=g), "goal_observation": torch.randn(batch, OBS, generator=g)},
        [batch],
    )


@pytest.mark.parametrize("overrides", [{}, {"use_forward_dynamics": False}, {"use_conjugate_dynamics": False}])
def test_check_env_specs(overrides):
    env = LatentPlanningEnv(make_ddn(**overrides), horizon=3, reset_source="normal")
    check_env_specs(env)
    check_env_specs(env, tensordict=env.reset(env.encode_queries(queries(4))))
    assert not env.batch_locked and env.batch_size == torch.Size([])


def test_reset_encodes_observations_and_takes_latents():
    ddn = make_ddn()
    env = LatentPlanningEnv(ddn, horizon=2)
    td = queries(3)
    out = env.reset(td.clone())
    with torch.no_grad():
        assert torch.allclose(out["state"], ddn.encode(td["observation"]))
        assert torch.allclose(out["goal_state"], ddn.encode(td["goal_observation"]))
    assert (out["prev_action"] == ddn.start_token).all() and (out["step_count"] == 0).all()
    assert not out["done"].any()
    latents = TensorDict({"state": torch.randn(3, L), "goal_state": torch.randn(3, L)}, [3])
    out2 = env.reset(latents.clone())
    assert torch.equal(out2["state"], latents["state"]) and torch.equal(out2["goal_state"], latents["goal_state"])


def test_step_applies_T_and_rewards_distance():
    ddn = make_ddn()
    env = LatentPlanningEnv(ddn, horizon=2)
    td = env.reset(queries(4))
    td["action"] = torch.tensor([0, 1, 2, 4])
    nxt = env.step(td)["next"]
    with torch.no_grad():
        expected = ddn.transition(td["state"], td["action"])
    assert torch.allclose(nxt["state"], expected, atol=1e-6)
    assert torch.allclose(nxt["reward"].squeeze(-1), -(expected - td["goal_state"]).pow(2).sum(-1), atol=1e-5)
    assert torch.equal(nxt["prev_action"], td["action"]) and (nxt["step_count"] == 1).all()
    assert not nxt["done"].any()
    td2 = nxt.clone()
    td2["action"] = torch.zeros(4, dtype=torch.long)
    assert env.step(td2)["next", "done"].all()


def test_reward_variants():
    ddn = make_ddn()
    sq = torch.tensor([0.0, 4.0, 1e-6])
    assert torch.allclose(LatentPlanningEnv(ddn, 1, reward="neg_dist").reward_from_distance(sq), torch.tensor([0.0, -2.0, -1e-3]))
    bonus = LatentPlanningEnv(ddn, 1, reward="success_bonus", success_threshold=1e-5, success_bonus=10.0)
    assert torch.allclose(bonus.reward_from_distance(sq), torch.tensor([10.0, -4.0, 10.0 - 1e-6]))
    with pytest.raises(ValueError, match="reward"):
        LatentPlanningEnv(ddn, 1, reward="dense")


def test_model_without_T_keeps_the_state():
    ddn = make_ddn(use_forward_dynamics=False)
    env = LatentPlanningEnv(ddn, horizon=3)
    rollout = env.rollout(3, tensordict=env.reset(queries(2)), auto_reset=False)
    assert torch.equal(rollout["next", "state"], rollout["state"][:, :1].expand(2, 3, L))


def _manual_greedy_rollout(ddn, td, horizon):
    """P's greedy actions with its recurrent state carried, computed without the env."""
    with torch.no_grad():
        x, g = ddn.encode(td["observation"]), ddn.encode(td["goal_observation"])
        prev = torch.full((td.shape[0],), ddn.start_token)
        hidden, actions = None, []
        for _ in range(horizon):
            logits, hidden = ddn.propose(x, prev, g, hidden)
            prev = logits.argmax(-1)
            actions.append(prev)
            x = ddn.transition(x, prev)
    return torch.stack(actions, -1)


def lively_ddn():
    """A tiny DDN whose greedy P actions vary over queries and steps and depend on P's recurrent state."""
    ddn = make_ddn(seed=2)
    with torch.no_grad():
        for p in ddn.conjugate_dynamics.parameters():
            p.mul_(3)
    return ddn


def test_rollout_with_P_policy_batched_and_unbatched():
    ddn = lively_ddn()
    policy = ddn.action_prior_module(action_key="action")
    env = TransformedEnv(LatentPlanningEnv(ddn, horizon=3, reset_source="normal"), recurrent_state_primer(policy))
    check_env_specs(env)
    td = queries(6)
    with torch.no_grad():
        start = env.reset(env.base_env.encode_queries(td))
        rollout = env.rollout(3, policy, tensordict=start, auto_reset=False)
    with torch.no_grad():
        assert torch.allclose(rollout["state"][:, 0], ddn.encode(td["observation"]))
    assert rollout.shape == torch.Size([6, 3])
    expected = _manual_greedy_rollout(ddn, td, 3)
    assert len(set(map(tuple, expected.tolist()))) > 1  # the check below can tell rollouts apart
    assert torch.equal(rollout["action"], expected)
    assert rollout["next", "done"][:, -1].all() and not rollout["next", "done"][:, :-1].any()
    # unbatched, with the module's own primer
    env1 = TransformedEnv(LatentPlanningEnv(ddn, horizon=3), policy.make_tensordict_primer())
    with torch.no_grad():
        single = env1.rollout(3, policy, tensordict=env1.reset(start[0].select("state", "goal_state")), auto_reset=False)
    assert single.shape == torch.Size([3])
    assert torch.equal(single["action"], rollout["action"][0])
    # batched, with the module's own primer (its zeros follow the reset's batch shape)
    env2 = TransformedEnv(LatentPlanningEnv(ddn, horizon=3), policy.make_tensordict_primer())
    with torch.no_grad():
        batched = env2.rollout(3, policy, tensordict=env2.reset(start.select("state", "goal_state")), auto_reset=False)
    assert torch.equal(batched["action"], rollout["action"])


def test_bad_inputs():
    ddn = make_ddn()
    env = LatentPlanningEnv(ddn, horizon=2)
    with pytest.raises(LatentEnvInputError, match="width 7"):
        env.reset(TensorDict({"observation": torch.randn(2, 7), "goal_observation": torch.randn(2, 7)}, [2]))
    bad = queries(2)
    bad["goal_observation"][0, 3] = float("nan")
    with pytest.raises(LatentEnvInputError, match="goal_observation contains NaN"):
        env.reset(bad)
    with pytest.raises(LatentEnvInputError, match="goal"):
        env.reset(TensorDict({"observation": torch.randn(2, OBS)}, [2]))
    with pytest.raises(ValueError, match="horizon"):
        LatentPlanningEnv(ddn, horizon=0)
