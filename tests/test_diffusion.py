"""The diffusion planner (model=diffusion): schedule, U-Net, loss, planner and system on tiny generated data."""

from __future__ import annotations

import tempfile

import pytest
import torch
from tensordict import TensorDict

from ddn_rl.baselines.diffusion import DiffusionSystem
from ddn_rl.evaluation.evaluate import collect_plans, evaluate_uncertainty
from ddn_rl.modules.noise_schedule import NoiseSchedule
from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
from ddn_rl.modules.temporal_unet import TemporalUNet
from ddn_rl.objectives.plan_diffusion import PlanDiffusionLoss
from ddn_rl.planners.diffusion import DiffusionPlanner, order_by_frequency
from ddn_rl.systems import build_system
from ddn_rl.training import train_system
from ddn_rl.training.checkpoint import load_system, save_checkpoint
from ddn_rl.training.synthetic import SyntheticWindows

SMALL = {"num_tasks": 3, "hidden_dim": 16, "dim_mults": [1, 2], "task_hidden": 16, "num_samples": 6, "sampling_steps": 5}


def _data(split="train", num=64, horizon=3, obs_dim=8, num_actions=5, **kw):
    return SyntheticWindows(num_windows=num, horizon=horizon, obs_dim=obs_dim, num_actions=num_actions, split=split, batch_size=32, **kw)


def _query(data, n=None):
    batch = data.get_windows(torch.arange(n or data.num_windows))
    return TensorDict({"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]}, [batch.shape[0]])


@pytest.mark.parametrize("kind", ["cosine", "linear"])
def test_schedule_decreases_and_ddim_recovers_a_known_clean_sample(kind):
    s = NoiseSchedule(200, kind)
    a = s.alphas_cumprod
    assert a.shape == (200,) and bool((a[1:] < a[:-1]).all()) and 0 < float(a[-1]) < 0.05 < 0.99 < float(a[0])
    assert s.alpha_bar(torch.tensor([-1])).item() == 1.0
    x0 = torch.randn(4, 3, 2)
    noise = torch.randn_like(x0)
    t = torch.tensor([5, 50, 120, 199])
    xt = s.add_noise(x0, t, noise)
    # one DDIM move with the true x_0 lands on the noised sample of the earlier step with the same noise (eta = 0)
    t_prev = t - 5
    assert torch.allclose(s.ddim_step(xt, x0, t, t_prev), s.add_noise(x0, t_prev, noise), atol=1e-5)
    assert s.jump_times(10).tolist() == list(range(180, -1, -20)) and s.jump_times(3).tolist() == [133, 66, 0]
    with pytest.raises(ValueError, match="sampling steps"):
        s.jump_times(201)
    with pytest.raises(ValueError, match="schedule"):
        NoiseSchedule(10, "quadratic")


def test_unet_split_input_layer_equals_one_convolution_of_the_concatenation():
    net = TemporalUNet(x_channels=4, condition_channels=6, out_channels=4, hidden_dim=8, dim_mults=(1, 2))
    x, cond = torch.randn(2, 4, 3), torch.randn(2, 6, 3)
    joint = torch.nn.Conv1d(10, 8, 3, padding=1)
    with torch.no_grad():
        joint.weight.copy_(torch.cat([net.input_x.weight, net.input_condition.weight], 1))
        joint.bias.copy_(net.input_x.bias)
    assert torch.allclose(net.input_x(x) + net.encode_condition(cond), joint(torch.cat([x, cond], 1)), atol=1e-6)
    for length in (1, 2, 5):  # any plan length
        assert net(torch.randn(3, 4, length), torch.tensor([0, 7, 199]), net.encode_condition(torch.randn(3, 6, length))).shape == (3, 4, length)
    with pytest.raises(ValueError, match="channels"):
        net.encode_condition(torch.randn(2, 5, 3))


def test_condition_holds_start_at_the_first_step_and_goal_at_the_last():
    model = PlanDiffusionModel(3, 2, 2, hidden_dim=8, dim_mults=(1,), task_hidden=8)
    start, goal = torch.ones(1, 3), 2 * torch.ones(1, 3)
    cond = model.condition(start, goal, model.task_onehot(torch.tensor([1])), horizon=3)[0]  # [C + 2D, T]
    assert cond[:2].tolist() == [[0, 0, 0], [1, 1, 1]]
    assert cond[2:5].tolist() == [[1, 0, 0]] * 3 and cond[5:8].tolist() == [[0, 0, 2]] * 3
    one_step = model.condition(start, goal, model.task_onehot(torch.tensor([0])), horizon=1)[0]
    assert one_step[2:, 0].tolist() == [1, 1, 1, 2, 2, 2]  # a one-step plan sees both
    with pytest.raises(ValueError, match="num_tasks"):
        model.task_onehot(torch.tensor([2]))


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
@pytest.mark.parametrize("num_tasks", [0, 3])
def test_condition_features_equal_the_convolution_of_the_condition_sequence(kernel_size, num_tasks):
    torch.manual_seed(0)
    model = PlanDiffusionModel(7, 4, num_tasks, hidden_dim=8, dim_mults=(1,), kernel_size=kernel_size, task_hidden=8)
    model.set_observation_statistics(torch.randn(7), torch.rand(7) + 0.5)
    weight = model.unet.input_condition.weight
    for horizon in (1, 2, 3, 4, 6):  # shorter and longer than the kernel
        start, goal = torch.randn(5, 7), torch.randn(5, 7)
        task = model.task_onehot(torch.randint(0, num_tasks, (5,))) if num_tasks else None
        dense = model.unet.encode_condition(model.condition(start, goal, task, horizon))
        sparse = model.condition_features(start, goal, task, horizon)
        assert sparse.shape == dense.shape == (5, 8, horizon)
        assert torch.allclose(sparse, dense, atol=1e-5)
        upstream = torch.randn_like(dense)
        g_dense, = torch.autograd.grad(dense, weight, upstream)
        g_sparse, = torch.autograd.grad(sparse, weight, upstream)
        assert torch.allclose(g_sparse, g_dense, atol=1e-5)
    if num_tasks:
        with pytest.raises(ValueError, match="task condition"):
            model.condition_features(start, goal, None, 3)


def test_loss_entries_gradients_and_suffix_training():
    data = _data()
    model = PlanDiffusionModel(8, 5, 3, hidden_dim=8, dim_mults=(1,), task_hidden=8)
    loss = PlanDiffusionLoss(model)
    batch = data.sample(16)
    out = loss(batch)
    assert set(out.keys()) == set(loss.out_keys) == {"loss_denoise", "loss_task", "denoise_accuracy", "task_accuracy"}
    out["loss_task"].backward()  # the task loss trains the classifier only: the U-Net sees the true task
    assert model.task_classifier[0].weight.grad is not None and model.unet.input_x.weight.grad is None
    out = loss(batch)
    out["loss_denoise"].backward()
    assert model.unet.input_x.weight.grad.abs().sum() > 0
    seen = []
    original = model.condition_features
    model.condition_features = lambda *a, **k: seen.append(a[3]) or original(*a, **k)
    suffix = PlanDiffusionLoss(model, suffix_prob=1.0)
    for _ in range(6):
        suffix(batch)
    assert set(seen) <= {1, 2} and seen  # training mode: always a suffix shorter than T = 3
    seen.clear()
    suffix.eval()
    suffix(batch)
    assert seen == [3]  # eval mode (validation loss): the whole windows
    with pytest.raises(KeyError, match="task"):
        loss(batch.exclude("task"))
    with pytest.raises(ValueError, match="suffix_prob"):
        PlanDiffusionLoss(model, suffix_prob=1.5)


def test_order_by_frequency_keeps_identical_plans_together():
    plans = torch.tensor([[[1], [2], [1], [3], [2], [1]]])
    ordered, counts = order_by_frequency(plans)
    assert ordered[0, :, 0].tolist() == [1, 1, 1, 2, 2, 3] and counts[0].tolist() == [3, 3, 3, 2, 2, 1]


def test_config_errors_name_the_key():
    for bad, key in (({"hidden_dm": 8}, "hidden_dm"), ({"schedule": "quad"}, "schedule"), ({"sampling_steps": 300}, "sampling_steps"),
                     ({"selection": "best"}, "selection"), ({"hidden_dim": 7}, "hidden_dim"), ({"dim_mults": []}, "dim_mults"),
                     ({"suffix_prob": 2.0}, "suffix_prob"), ({"num_samples": 0}, "num_samples")):
        with pytest.raises(ValueError, match=key):
            build_system("diffusion", 8, 5, 3, {**SMALL, **bad})


def test_fit_standardises_and_checks_the_task_ids():
    data = _data()
    system = build_system("diffusion", 8, 5, 3, SMALL)
    system.fit(data)
    clips = torch.cat([data.get_windows(torch.arange(64))["observation"][:, :1], data.get_windows(torch.arange(64))["next", "observation"]], 1)
    assert torch.allclose(system.model.obs_mean, clips.reshape(-1, 8).mean(0), atol=0.05)
    with pytest.raises(ValueError, match="num_tasks"):
        build_system("diffusion", 8, 5, 3, {**SMALL, "num_tasks": 2}).fit(data)


def test_plans_are_seeded_sorted_by_frequency_and_give_a_distribution():
    data = _data(split="test", num=12)
    system = build_system("diffusion", 8, 5, 3, {**SMALL, "hidden_dim": 8, "dim_mults": [1]})
    system.fit(data)
    out = system.plan(_query(data))
    assert out["plan"].shape == (12, 3) and out["plans"].shape == (12, 6, 3) and out["plans"].dtype == torch.int64
    assert bool((out["plans"][:, 0] == out["plan"]).all()) and bool((out["plans_score"] == 0).all())
    _, counts = order_by_frequency(out["plans"])
    assert bool((counts[:, :-1] >= counts[:, 1:]).all())  # most frequent first
    system.reset()
    assert torch.equal(system.plan(_query(data))["plans"], out["plans"])  # the same stream again
    short = _query(data)
    short["horizon"] = torch.full((12,), 1)
    assert system.plan(short)["plan"].shape == (12, 1)
    outcome = collect_plans(system, data, batch_size=5)
    assert outcome.plans.shape == (12, 6, 3)
    assert evaluate_uncertainty(outcome, data.num_actions)["k"] == 6
    with pytest.raises(ValueError, match="width"):
        system.plan(TensorDict({"observation": torch.zeros(2, 7), "goal_observation": torch.zeros(2, 7)}, [2]))


def test_planner_is_an_mpc_policy_over_the_steps_left():
    model = PlanDiffusionModel(8, 5, 0, hidden_dim=8, dim_mults=(1,))
    planner = DiffusionPlanner(model, horizon=4, num_samples=2, sampling_steps=2)
    td = TensorDict({"observation": torch.randn(3, 8), "goal_observation": torch.randn(3, 8), "step_count": torch.full((3, 1), 1)}, [3])
    out = planner(td)
    assert out["plan"].shape == (3, 3) and out["action"].tolist() == out["plan"][:, 0].tolist()
    assert "plan_task" not in out.keys()


def test_diffusion_learns_the_toy_world_and_survives_a_checkpoint(tmp_path):
    torch.manual_seed(0)
    train, val = _data(num=128, noise=0.0), _data(split="val", num=32, noise=0.0)
    system = build_system("diffusion", 8, 5, 3, {**SMALL, "hidden_dim": 32, "task_hidden": 32, "num_samples": 4})
    result = train_system(system, train, val, {"epochs": 6, "lr": 3e-3, "val_every": 6}, tmp_path / "run", progress=False)
    m = result.val_metrics
    assert m["task_accuracy"] > 0.75, m
    assert m["mean_accuracy"] > 0.4, m  # random plans: 0.2
    path = save_checkpoint(tmp_path / "ckpt.pt", system)
    loaded = load_system(path)
    assert torch.equal(loaded.model.obs_mean, system.model.obs_mean)
    system.reset()
    assert torch.equal(loaded.plan(_query(val, 8))["plans"], system.plan(_query(val, 8))["plans"])
