"""Closed-loop evaluation: the window replay env, the replanning policy, retrieval's suffixes, the scores."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from ddn_rl.envs.replay import ReplayInputError, WindowReplayEnv
from ddn_rl.evaluation.closed_loop import ClosedLoopOutcome, collect_closed_loop, evaluate_closed_loop, recurrent_state_primer_for
from ddn_rl.evaluation.evaluate import PlanningOutcome, collect_plans
from ddn_rl.planners.replanning import ReplanningPolicy
from ddn_rl.systems import build_system
from ddn_rl.training.synthetic import SyntheticWindows

SMALL_DDN = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8}


def _data(num=10, horizon=3, split="test"):
    return SyntheticWindows(num_windows=num, horizon=horizon, obs_dim=6, num_actions=5, split=split)


def _windows(data):
    return data.get_windows(torch.arange(data.num_windows))


class Oracle:
    """Knows the windows: plans the true remaining actions of the window whose current observation it sees."""

    def __init__(self, windows):
        self.w = windows
        self.calls = []

    def plan(self, td):
        h = int(td["horizon"].reshape(-1)[0])
        self.calls.append((h, td["prev_action"].clone()))
        k = self.w.shape[1] - h
        clips = torch.cat([self.w["observation"][:, :1], self.w["next", "observation"]], 1)[:, k]  # [N, D]
        rows = torch.cdist(td["observation"], clips).argmin(1)
        return td.set("plan", self.w["action"][rows, k:])


def test_env_specs_reset_and_step_reveal_the_true_step():
    data = _data(4)
    w = _windows(data)
    env = WindowReplayEnv(w, num_actions=5)
    check_env_specs(env)
    td = env.reset()
    assert torch.equal(td["observation"], w["observation"][:, 0]) and torch.equal(td["goal_observation"], w["goal_observation"][:, 0])
    assert td["prev_action"].tolist() == [5] * 4 and td["step_count"].squeeze(-1).tolist() == [0] * 4
    assert td["horizon"].squeeze(-1).tolist() == [3] * 4
    wrong = (w["action"][:, 0] + 1) % 5
    action = torch.where(torch.arange(4) < 2, w["action"][:, 0], wrong)
    out = env.step(td.set("action", action))["next"]
    assert out["action_correct"].squeeze(-1).tolist() == [True, True, False, False]
    assert out["reward"].squeeze(-1).tolist() == [1.0, 1.0, 0.0, 0.0]
    # whatever the agent said, the true step happened: the video's next clip and the true action
    assert torch.equal(out["observation"], w["next", "observation"][:, 0]) and torch.equal(out["prev_action"], w["action"][:, 0])
    assert not out["done"].any()
    rollout = env.rollout(3, policy=lambda td: td.set("action", torch.zeros(4, dtype=torch.long)))
    assert rollout.shape == (4, 3) and rollout["next", "done"][:, -1].all() and not rollout["next", "done"][:, :-1].any()
    assert torch.equal(rollout["next", "reward"].squeeze(-1), (w["action"] == 0).float())


def test_env_partial_reset_restarts_only_the_marked_windows():
    env = WindowReplayEnv(_windows(_data(3)), num_actions=5)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(3, dtype=torch.long)))["next"]
    td["_reset"] = torch.tensor([[True], [False], [False]])
    again = env.reset(td)
    assert again["step_count"].squeeze(-1).tolist() == [0, 1, 1]


def test_env_rejects_bad_windows_and_actions():
    w = _windows(_data(3))
    with pytest.raises(ReplayInputError, match="window batch"):
        WindowReplayEnv(w[:, 0], num_actions=5)
    with pytest.raises(ReplayInputError, match="lack"):
        WindowReplayEnv(w.exclude("action"), num_actions=5)
    with pytest.raises(ReplayInputError, match=r"\[0, 2\)"):
        WindowReplayEnv(w, num_actions=2)
    env = WindowReplayEnv(w, num_actions=5)
    td = env.reset()
    with pytest.raises(ReplayInputError, match="action"):
        env.step(td.set("action", torch.zeros(3, 1, dtype=torch.long)))


def test_replanning_oracle_is_always_right_and_plans_the_steps_left():
    data = _data(6)
    w = _windows(data)
    oracle = Oracle(w)
    rollout = WindowReplayEnv(w, num_actions=5).rollout(3, policy=ReplanningPolicy(oracle))
    assert torch.equal(rollout["action"], w["action"])
    assert [h for h, _ in oracle.calls] == [3, 2, 1]
    assert oracle.calls[1][1].tolist() == w["action"][:, 0].tolist()  # P's input: the true step just done
    outcome = collect_closed_loop(oracle, data, batch_size=4)
    assert np.array_equal(outcome.actions, w["action"].numpy()) and np.array_equal(outcome.window, np.arange(6))


def test_retrieval_replans_from_the_suffixes_of_its_windows():
    data = _data(12, split="train")
    rb = build_system("retrieval", 6, 5, 3, {})
    rb.fit(data)
    w = _windows(data)
    for h in (1, 2):  # from the clip before the last h steps of each indexed window: its last h actions
        q = TensorDict({"observation": w["next", "observation"][:, 2 - h], "goal_observation": w["goal_observation"][:, 0],
                        "horizon": torch.full((12,), h)}, [12])
        assert torch.equal(rb.plan(q)["plan"], w["action"][:, 3 - h:])
    outcome = collect_closed_loop(rb, data, batch_size=5)
    assert np.array_equal(outcome.actions, w["action"].numpy())
    no_clips = build_system("retrieval", 6, 5, 3, {"walkthrough_index": False})
    no_clips.fit(data)
    with pytest.raises(RuntimeError, match="walkthrough_index"):
        no_clips.plan(TensorDict({"observation": w["observation"][:, 0], "goal_observation": w["goal_observation"][:, 0],
                                  "horizon": torch.full((12,), 2)}, [12]))


@pytest.mark.parametrize("name", ["ddn", "ddn_no_t", "random"])
def test_env_rollout_with_a_system_as_policy(name):
    data = _data(5)
    system = build_system(name, 6, 5, 3, SMALL_DDN if name.startswith("ddn") else {})
    env = WindowReplayEnv(_windows(data), num_actions=5)
    primer = recurrent_state_primer_for(system)
    assert (primer is None) == (name == "random")
    if primer is not None:
        with pytest.warns(UserWarning, match="did not pass P's state on"):  # a bare env drops it
            env.rollout(3, policy=ReplanningPolicy(system))
        env = TransformedEnv(env, primer)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rollout = env.rollout(3, policy=ReplanningPolicy(system))
    assert rollout.shape == (5, 3) and rollout["action"].dtype == torch.int64
    assert bool(((rollout["action"] >= 0) & (rollout["action"] < 5)).all())
    assert (rollout["replanned"][:, 2, 1:] == -1).all() and (rollout["replanned"][:, 0] >= 0).all()


def test_ddn_first_closed_loop_step_is_its_open_loop_first_action():
    data = _data(8)
    system = build_system("ddn", 6, 5, 3, SMALL_DDN)
    open_loop = collect_plans(system, data, batch_size=8)
    closed = collect_closed_loop(system, data, batch_size=8)
    assert np.array_equal(closed.actions[:, 0], open_loop.pred[:, 0])  # the same query, the same planner


@pytest.mark.parametrize("name", ["ddn", "ddn_no_t"])
def test_carried_recurrent_state_is_ps_state_along_the_true_steps(name):
    """With ``recurrent_state="carry"`` the replan at step k starts from P's state after reading o_0..o_{k-1}
    and the true a_0..a_{k-2} (teacher forcing, as in training); with ``"reset"`` from zeros."""
    torch.manual_seed(0)
    data = _data(4)
    system = build_system(name, 6, 5, 3, SMALL_DDN).eval()
    seen = []
    plan = system.plan
    system.plan = lambda td: (seen.append(td.get("recurrent_state", None)), plan(td))[1]
    collect_closed_loop(system, data, batch_size=4)
    w, ddn = _windows(data), system.ddn
    prior = ddn.action_prior_module()
    clips = torch.cat([w["observation"][:, :1], w["next", "observation"]], 1)  # o_0 .. o_T
    with torch.no_grad():
        td = TensorDict({"goal_state": ddn.encode(w["goal_observation"][:, 0]), "prev_action": torch.full((4,), ddn.start_token),
                         "recurrent_state": torch.zeros_like(seen[1])}, [4])
        for k in range(3):
            assert torch.allclose(seen[k], td["recurrent_state"], atol=1e-6), k
            td.set("state", ddn.encode(clips[:, k]))
            td = prior(td)
            td.set("recurrent_state", td["next", "recurrent_state"]).set("prev_action", w["action"][:, k])
    assert float(seen[2].abs().sum()) > 0
    seen.clear()
    collect_closed_loop(system, data, batch_size=4, recurrent_state="reset")
    assert seen == [None, None, None]
    with pytest.raises(ValueError, match="recurrent_state: expected one of"):
        ReplanningPolicy(system, recurrent_state="keep")


def test_scores_and_paired_gain():
    gt = np.array([[0, 1, 2], [0, 1, 2], [3, 3, 3], [1, 1, 1]])
    closed = ClosedLoopOutcome(gt=gt, actions=np.array([[0, 1, 2], [0, 0, 2], [3, 3, 3], [1, 1, 0]]), video=np.array([0, 0, 1, 2]))
    open_loop = PlanningOutcome(window=None, task=None, gt=gt, pred=np.array([[0, 1, 2], [0, 0, 0], [3, 0, 3], [0, 0, 0]]))
    r = evaluate_closed_loop(closed, open_loop, n_resamples=100)
    m = r["metrics"]
    assert m["step_accuracy"] == pytest.approx(10 / 12) and m["success_rate"] == pytest.approx(0.5)
    assert m["open_loop_success_rate"] == pytest.approx(0.25) and m["success_gain"] == pytest.approx(0.25)
    assert m["accuracy_gain"] == pytest.approx(10 / 12 - 6 / 12)
    assert r["accuracy_by_step"] == [1.0, 0.75, 0.75] and r["interval"]["method"] == "videos"
    low, high = r["intervals"]["success_rate"]
    assert low <= 0.5 <= high
    other = PlanningOutcome(window=None, task=None, gt=gt[::-1].copy(), pred=gt)
    with pytest.raises(ValueError, match="same windows"):
        evaluate_closed_loop(closed, other)
