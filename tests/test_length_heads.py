"""Planning an unknown horizon with learned lengths: the mixed-length sampler, the stop and length heads, their rules."""

from __future__ import annotations

import tempfile

import pytest
import torch
from tensordict import TensorDict

from ddn_rl.data.mixed_horizon import HorizonSchedule, MixedHorizonWindows, check_train_horizons
from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
from ddn_rl.modules.length_heads import LengthHead, StopHead, stop_features
from ddn_rl.objectives.length_heads import length_loss, stop_loss
from ddn_rl.planners.horizon import LengthCandidates, PlanningInputError, VariableHorizonPlanner, choose_length, plan_every_length
from ddn_rl.systems import build_system
from ddn_rl.training.length_heads import fit_length_head, fit_stop_head
from ddn_rl.training.synthetic import SyntheticWindows

SMALL_DDN = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8}


def _mixed(split="train", sizes=None, batch_size=8):
    sizes = sizes or {2: 40, 3: 20, 4: 10}
    return MixedHorizonWindows({t: SyntheticWindows(num_windows=n, horizon=t, obs_dim=6, num_actions=5, batch_size=batch_size, split=split,
                                                    sequence_length=7) for t, n in sizes.items()}, batch_size=batch_size)


def test_schedule_draws_each_length_in_proportion_to_its_windows_and_is_seeded():
    schedule = HorizonSchedule({2: 40, 3: 20, 4: 10}, batch_size=8)
    assert schedule.batches_per_round == {2: 5, 3: 3, 4: 2}
    gen = torch.Generator().manual_seed(3)
    drawn = [schedule.next(gen) for _ in range(10 * 4)]  # four rounds
    assert {t: drawn.count(t) for t in (2, 3, 4)} == {2: 20, 3: 12, 4: 8}
    for start in range(0, 40, 10):  # every round holds each length's batches exactly
        assert sorted(drawn[start:start + 10]) == [2] * 5 + [3] * 3 + [4] * 2
    again = HorizonSchedule({2: 40, 3: 20, 4: 10}, batch_size=8)
    gen = torch.Generator().manual_seed(3)
    assert [again.next(gen) for _ in range(40)] == drawn
    other = HorizonSchedule({2: 40, 3: 20, 4: 10}, batch_size=8)
    gen = torch.Generator().manual_seed(4)
    assert [other.next(gen) for _ in range(40)] != drawn


def test_schedule_state_resumes_the_same_sequence():
    schedule, gen = HorizonSchedule({2: 16, 3: 8}, batch_size=4), torch.Generator().manual_seed(0)
    first = [schedule.next(gen) for _ in range(3)]
    state, gen_state = schedule.state_dict(), gen.get_state()
    rest = [schedule.next(gen) for _ in range(9)]
    resumed, gen2 = HorizonSchedule({2: 16, 3: 8}, batch_size=4), torch.Generator()
    resumed.load_state_dict(state)
    gen2.set_state(gen_state)
    assert [resumed.next(gen2) for _ in range(9)] == rest and len(first) == 3


def test_mixed_windows_sample_one_length_per_batch_with_the_shared_api():
    data = _mixed()
    assert data.horizons == (2, 3, 4) and data.num_windows == 70 and data.horizon == 4 and data.obs_dim == 6
    data.set_rng(torch.Generator().manual_seed(0))
    shapes = [tuple(data.sample().shape) for _ in range(10)]
    assert sorted(s[1] for s in shapes) == [2] * 5 + [3] * 3 + [4] * 2 and all(s[0] == 8 for s in shapes)
    assert sum(b.shape[0] for b in data.iter_windows(16)) == 70
    assert data.config_digest.startswith("mixed-") and data.config_digest != _mixed(sizes={2: 40, 3: 20}).config_digest


def test_bad_horizons_are_refused_with_the_key():
    with pytest.raises(ValueError, match="train_horizons: 3 is repeated"):
        check_train_horizons([3, 4, 3])
    with pytest.raises(ValueError, match="train_horizons: expected a non-empty list"):
        check_train_horizons([])
    with pytest.raises(ValueError, match="not an integer >= 1"):
        check_train_horizons([0, 3])
    with pytest.raises(ValueError, match=r"train_horizons: no windows of length \[4\]"):
        HorizonSchedule({3: 10, 4: 0}, batch_size=4)

    class Empty(SyntheticWindows):
        num_windows = 0

    with pytest.raises(ValueError, match=r"no windows of length \[3\]"):
        MixedHorizonWindows({2: SyntheticWindows(num_windows=4, horizon=2, obs_dim=6, num_actions=5),
                             3: Empty(num_windows=4, horizon=3, obs_dim=6, num_actions=5)})
    with pytest.raises(ValueError, match="the dataset for horizon 3 holds 2-step windows"):
        MixedHorizonWindows({2: SyntheticWindows(horizon=2), 3: SyntheticWindows(horizon=2)})
    with pytest.raises(ValueError, match="differ in obs_dim"):
        MixedHorizonWindows({2: SyntheticWindows(horizon=2, obs_dim=6), 3: SyntheticWindows(horizon=3, obs_dim=4)})


def test_training_on_mixed_windows_validates_every_length_with_its_own_horizon():
    from ddn_rl.training import train_system

    system = build_system("ddn", 6, 5, 4, SMALL_DDN)
    result = train_system(system, _mixed(), _mixed("val", {2: 6, 3: 6, 4: 6}), {"epochs": 1, "lr": 1e-3}, tempfile.mkdtemp(), progress=False)
    m = result.val_metrics
    assert m["windows"] == 18 and {"horizon_2/success_rate", "horizon_3/success_rate", "horizon_4/success_rate"} <= set(m)
    mean = sum(m[f"horizon_{t}/mean_accuracy"] for t in (2, 3, 4)) / 3  # equal windows per length: the plain mean
    assert m["mean_accuracy"] == pytest.approx(mean)
    assert float(system.ddn.goal_variance[3]) > 0  # calibrated on the longest windows: σ²_r for r = 0 … 3


def test_stop_loss_is_the_hazard_nll_of_the_windows_length():
    logits = torch.tensor([[5.0, -2.0, -1.0, 3.0]])  # steps 0 … 3 of a 3-step window
    p = torch.sigmoid(logits[0])
    expected = -(torch.log(1 - p[1]) + torch.log(1 - p[2]) + torch.log(p[3]))  # step 0 is not scored
    assert float(stop_loss(logits)) == pytest.approx(float(expected), rel=1e-5)
    assert float(StopHead.length_log_prob(logits)[0]) == pytest.approx(-float(expected), rel=1e-5)
    logits = torch.zeros(1, 7)  # the lengths' probabilities of a hazard model sum to at most 1
    total = sum(float(StopHead.length_log_prob(logits[:, : t + 1]).exp()) for t in range(1, 7))
    assert total == pytest.approx(1 - 0.5 ** 6)
    with pytest.raises(ValueError, match="stop_loss"):
        stop_loss(torch.zeros(3, 1))
    with pytest.raises(ValueError, match=r"windows of lengths \[6\]"):
        length_loss(torch.zeros(1, 2), torch.tensor([6]), [3, 4])


def test_stop_features_follow_ts_rollout_or_the_start_state_without_t():
    ddn = DualDynamicsNetwork(6, 5, DDNConfig(**SMALL_DDN))
    obs, goal, plan = torch.randn(3, 6), torch.randn(3, 6), torch.randint(0, 5, (3, 2))
    f = stop_features(ddn, obs, goal, plan)
    x1 = ddn.transition(ddn.encode(obs), plan[:, 0])
    assert torch.allclose(f[:, 1, 8:16], x1, atol=1e-6) and torch.allclose(f[:, :, 16:], ddn.encode(goal)[:, None].expand(3, 3, 8))
    no_t = DualDynamicsNetwork(6, 5, DDNConfig(**SMALL_DDN, use_forward_dynamics=False))
    f = stop_features(no_t, obs, goal, plan)
    assert torch.allclose(f[:, 2, 8:16], no_t.encode(obs), atol=1e-6)
    no_p = DualDynamicsNetwork(6, 5, DDNConfig(**SMALL_DDN, use_conjugate_dynamics=False))
    with pytest.raises(ValueError, match="no action prior P"):
        stop_features(no_p, obs, goal, plan)


def test_a_fitted_length_head_learns_the_length_and_is_seeded():
    train, val = _mixed(sizes={2: 48, 4: 48}, batch_size=16), _mixed("val", {2: 16, 4: 16})
    head, record = fit_length_head(train, val, epochs=8, lr=1e-2, seed=0)
    again, _ = fit_length_head(train, val, epochs=8, lr=1e-2, seed=0)
    assert all(torch.equal(a, b) for a, b in zip(head.state_dict().values(), again.state_dict().values()))
    epochs = record["epochs"]
    assert len(epochs) == 8 and record["val_loss"] == min(e["val_loss"] for e in epochs) < epochs[0]["val_loss"]
    assert epochs[-1]["train_loss"] < epochs[0]["train_loss"]
    with pytest.raises(ValueError, match="windows of several lengths"):
        fit_length_head(SyntheticWindows(horizon=2), val)


def test_stop_head_fits_on_a_frozen_ddn_and_leaves_it_unchanged():
    ddn = DualDynamicsNetwork(6, 5, DDNConfig(**SMALL_DDN))
    before = {k: v.clone() for k, v in ddn.state_dict().items()}
    head, record = fit_stop_head(ddn, _mixed(sizes={2: 24, 3: 24}), _mixed("val", {2: 8, 3: 8}), epochs=2, seed=1)
    assert all(torch.equal(before[k], v) for k, v in ddn.state_dict().items())
    assert all(p.requires_grad for p in ddn.parameters()) and head.max_steps == 3 and record["best_epoch"] in (1, 2)


def test_learned_stop_and_length_head_rules_score_each_length():
    plans = torch.zeros(2, 3, 4, dtype=torch.long)
    found = LengthCandidates((2, 3, 4), plans, log_prob=torch.tensor([[-1.0, -2.0, -3.0], [-1.0, -2.0, -3.0]]),
                             stop_log_prob=torch.tensor([[-5.0, -0.1, -4.0], [-0.1, -3.0, -3.0]]),
                             length_log_prob=torch.tensor([[-2.0, -1.0, -0.5], [-0.2, -2.0, -3.0]]))
    assert choose_length(found, "learned_stop").tolist() == [1, 0]  # -6, -2.1, -7 and -1.1, -5, -6
    assert choose_length(found, "length_head").tolist() == [2, 0]
    with pytest.raises(PlanningInputError, match="needs a learned stop"):
        choose_length(LengthCandidates((2, 3), plans[:, :2], log_prob=torch.zeros(2, 2)), "learned_stop")
    with pytest.raises(PlanningInputError, match="needs a length head"):
        choose_length(LengthCandidates((2, 3), plans[:, :2]), "length_head")


def test_planning_every_length_reads_the_stop_along_each_plan_and_the_length_head_once():
    system = build_system("ddn_no_t", 6, 5, 3, SMALL_DDN)
    w = SyntheticWindows(num_windows=4, horizon=3, obs_dim=6, num_actions=5, split="test").get_windows(torch.arange(4))
    td = TensorDict({"observation": w["observation"][:, 0], "goal_observation": w["goal_observation"][:, 0]}, [4])
    stop = StopHead(feature_dim=24, max_steps=4)
    lengths = LengthHead(obs_dim=6, lengths=[2, 3, 4])
    found = plan_every_length(system, td, [2, 3], stop_head=stop, length_head=lengths)
    plan3 = found.plans[:, 1, :3]
    expected = stop.length_log_prob(stop(stop_features(system.ddn, td["observation"], td["goal_observation"], plan3)))
    assert torch.allclose(found.stop_log_prob[:, 1], expected, atol=1e-6)
    assert torch.allclose(found.length_log_prob, lengths.log_prob(td["observation"], td["goal_observation"])[:, :2])
    out = VariableHorizonPlanner(system, [2, 3], rule="learned_stop", stop_head=stop).plan(td.clone())
    assert out["plan_length"].shape == (4,) and set(out["plan_length"].tolist()) <= {2, 3}
    with pytest.raises(ValueError, match=r"lengths \[5\] were not trained"):
        plan_every_length(system, td, [2, 5], length_head=lengths)


def test_the_diffusion_planner_trains_on_mixed_windows_and_plans_the_length_heads_choice():
    from ddn_rl.evaluation.variable_horizon import choose_plans, collect_length_candidates

    config = {"num_tasks": 3, "hidden_dim": 8, "dim_mults": [1], "task_hidden": 8, "num_samples": 2, "sampling_steps": 2}
    system = build_system("diffusion", 6, 5, 4, config)
    data = _mixed(sizes={2: 8, 4: 8})
    system.fit(data)
    for t in (2, 4):  # the U-Net keeps the length: a loss on windows of each length
        loss = sum(v for k, v in system.loss(data.by_horizon[t].sample(4)).items() if k.startswith("loss_"))
        assert torch.isfinite(loss)
    head = LengthHead(obs_dim=6, lengths=[2, 4])
    outcome = collect_length_candidates(system, {t: _mixed("test", {2: 3, 4: 3}).by_horizon[t] for t in (2, 4)}, 8, length_head=head)
    plan, length = choose_plans(outcome, "length_head")
    assert plan.shape == (6, 4) and set(length.tolist()) <= {2, 4} and ((plan >= 0).sum(1) == length).all()
