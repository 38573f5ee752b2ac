"""The baselines on tiny generated windows: they train, plan valid sequences, and order clips validly."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

from ddn_rl.baselines import (
    CausalInfoGANSystem,
    RandomSystem,
    RetrievalSystem,
    UAAASystem,
    UPNSystem,
    VisualOrderingSystem,
    WLTDOSystem,
)
from ddn_rl.baselines.retrieval import best_assignment, nearest_neighbours
from ddn_rl.baselines.uaaa import viterbi_last_state
from ddn_rl.systems import build_system

CONFIG_DIR = Path(__file__).resolve().parents[1] / "ddn_rl" / "conf" / "model"
BASELINES = ("random", "retrieval", "wltdo", "uaaa", "upn", "diffusion", "visual_ordering", "causal_infogan")
TRAINABLE_PLANNERS = ("wltdo", "uaaa", "upn", "diffusion")
WALKTHROUGH = ("random", "retrieval", "visual_ordering", "causal_infogan")
SMALL = {
    "wltdo": {"latent_dim": 16, "hidden_dim": 16, "rnn_hidden": 16},
    "uaaa": {"latent_dim": 16, "hidden_dim": 16, "rnn_hidden": 16, "recognizer_hidden": 16},
    "upn": {"latent_dim": 16, "hidden_dim": 16, "inner_steps": 3},
    "diffusion": {"num_tasks": 1, "hidden_dim": 16, "dim_mults": [1], "task_hidden": 16, "num_samples": 2, "sampling_steps": 3},
    "visual_ordering": {"latent_dim": 16, "hidden_dim": 16},
    "causal_infogan": {"code_dim": 3, "noise_dim": 4, "hidden_dim": 32},
    "random": {"seed": 3},
    "retrieval": {},
}


class FakeWindows:
    """Windows of a toy world: each action adds its own effect vector to the observation.

    Same API as CrossTaskPlanning where the baselines touch it: ``iter_windows``, ``sample``, ``obs_dim``,
    ``num_actions``, ``horizon``, ``num_windows``; keys of docs/architecture.md (+ frames if asked).
    """

    def __init__(self, num=64, horizon=3, obs_dim=12, num_actions=6, frames=0, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.obs_dim, self.num_actions, self.horizon, self.num_windows = obs_dim, num_actions, horizon, num
        effects = torch.randn(num_actions, obs_dim, generator=g) * 2.0
        nxt = torch.randint(0, num_actions, (num_actions,), generator=g)  # a preferred successor per action
        a = torch.empty(num, horizon, dtype=torch.long)
        a[:, 0] = torch.randint(0, num_actions, (num,), generator=g)
        for k in range(1, horizon):
            jump = torch.rand(num, generator=g) < 0.3
            a[:, k] = torch.where(jump, torch.randint(0, num_actions, (num,), generator=g), nxt[a[:, k - 1]])
        obs = [torch.randn(num, obs_dim, generator=g)]
        for k in range(horizon):
            obs.append(obs[-1] + effects[a[:, k]] + 0.1 * torch.randn(num, obs_dim, generator=g))
        states = torch.stack(obs, 1)  # [num, T+1, D]
        prev = torch.cat([torch.full((num, 1), num_actions), a[:, :-1]], 1)
        done = torch.zeros(num, horizon, 1, dtype=torch.bool)
        done[:, -1] = True
        data = {
            "observation": states[:, :-1],
            ("next", "observation"): states[:, 1:],
            "goal_observation": states[:, -1:].expand(-1, horizon, -1).clone(),
            "action": a,
            "prev_action": prev,
            "task": torch.zeros(num, horizon, dtype=torch.long),
            "episode": torch.arange(num)[:, None].expand(num, horizon).clone(),
            "window": torch.arange(num)[:, None].expand(num, horizon).clone(),
            "step_count": torch.arange(horizon)[None].expand(num, horizon).clone(),
            "is_init": (torch.arange(horizon) == 0)[None, :, None].expand(num, horizon, 1).clone(),
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
            ("next", "truncated"): done.clone(),
        }
        if frames:
            # frames of the start: noisy copies drifting toward the first action's effect
            steps = torch.linspace(0, 0.3, frames)[None, None, :, None]
            f = states[:, :-1, None] + steps * effects[a][:, :, None] + 0.05 * torch.randn(num, horizon, frames, obs_dim, generator=g)
            data["observation_frames"] = f
        self.td = TensorDict(data, [num, horizon])

    def iter_windows(self, batch_size):
        for i in range(0, self.num_windows, batch_size):
            yield self.td[i : i + batch_size]

    def sample(self, batch_size=16):
        return self.td[torch.randint(0, self.num_windows, (batch_size,))]


def _query(windows: FakeWindows, n=None) -> TensorDict:
    td = windows.td if n is None else windows.td[:n]
    return TensorDict({"observation": td["observation"][:, 0].clone(), "goal_observation": td["goal_observation"][:, 0].clone()}, [td.shape[0]])


def _train(system, data, steps=40, lr=1e-2):
    system.fit(data)
    opt = torch.optim.Adam(system.parameters(), lr=lr)
    batch = data.td[:32]
    losses = []
    for _ in range(steps):
        out = system.loss(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def _check_plan(plan, b, horizon, num_actions):
    assert plan.shape == (b, horizon)
    assert plan.dtype == torch.int64
    assert bool(((plan >= 0) & (plan < num_actions)).all())


def _check_perm(perm, b, n):
    assert perm.shape == (b, n) and perm.dtype == torch.int64
    assert (perm[:, 0] == 0).all() and (perm[:, -1] == n - 1).all()
    assert (perm.sort(1).values == torch.arange(n)).all()


# -- registry and configs --------------------------------------------------------------------------
@pytest.mark.parametrize("name", BASELINES)
def test_model_config_builds_registered_system(name):
    cfg = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    assert cfg.pop("name") == name
    system = build_system(name, obs_dim=12, num_actions=6, horizon=3, config=cfg)
    assert system.system_name == name


@pytest.mark.parametrize("name", BASELINES)
def test_unknown_config_key_is_rejected_by_name(name):
    with pytest.raises(ValueError, match="not_a_key"):
        build_system(name, obs_dim=12, num_actions=6, horizon=3, config={"not_a_key": 1})


def test_bad_config_values_name_the_key():
    with pytest.raises(ValueError, match="model.inner_steps"):
        UPNSystem(obs_dim=4, num_actions=3, horizon=2, config={"inner_steps": 0})
    with pytest.raises(ValueError, match="model.distance"):
        RetrievalSystem(obs_dim=4, num_actions=3, horizon=2, config={"distance": "manhattan"})
    with pytest.raises(ValueError, match="model.latent_dim"):
        WLTDOSystem(obs_dim=4, num_actions=3, horizon=2, config={"latent_dim": "big"})
    with pytest.raises(ValueError, match="model.stay_prob"):
        UAAASystem(obs_dim=4, num_actions=3, horizon=2, config={"stay_prob": 1.0})


# -- procedure planning ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", TRAINABLE_PLANNERS)
def test_trainable_baseline_learns_and_plans(name):
    torch.manual_seed(0)
    data = FakeWindows()
    system = build_system(name, data.obs_dim, data.num_actions, data.horizon, SMALL[name])
    assert system.trainable
    out = system.loss(data.td[:8])
    assert any(k.startswith("loss_") for k in out.keys())
    assert all(torch.isfinite(v).all() for v in out.values())
    losses = _train(system, data)
    assert losses[-1] < 0.7 * losses[0], losses  # it fits the training batch
    system.eval()
    td = system.plan(_query(data))
    _check_plan(td["plan"], data.num_windows, data.horizon, data.num_actions)
    acc = (td["plan"] == data.td["action"]).float().mean()
    assert acc > 1.0 / data.num_actions  # better than chance on the windows it trained on (half of them)


@pytest.mark.parametrize("name", TRAINABLE_PLANNERS)
def test_plan_other_horizon_from_td(name):
    data = FakeWindows(num=8)
    system = build_system(name, data.obs_dim, data.num_actions, data.horizon, SMALL[name])
    q = _query(data)
    q["horizon"] = torch.full((8,), 5)
    _check_plan(system.plan(q)["plan"], 8, 5, data.num_actions)


@pytest.mark.parametrize("name", ("random", "retrieval") + TRAINABLE_PLANNERS)
def test_plan_rejects_bad_width(name):
    data = FakeWindows(num=8)
    system = build_system(name, data.obs_dim, data.num_actions, data.horizon, SMALL[name])
    system.fit(data)
    q = TensorDict({"observation": torch.zeros(2, 5), "goal_observation": torch.zeros(2, 5)}, [2])
    with pytest.raises(ValueError, match="width"):
        system.plan(q)


def test_random_is_seeded_and_uniformish():
    a = RandomSystem(4, 7, 3, {"seed": 5})
    b = RandomSystem(4, 7, 3, {"seed": 5})
    q = TensorDict({"observation": torch.zeros(2000, 4), "goal_observation": torch.zeros(2000, 4)}, [2000])
    pa, pb = a.plan(q.clone())["plan"], b.plan(q.clone())["plan"]
    assert torch.equal(pa, pb)
    _check_plan(pa, 2000, 3, 7)
    counts = torch.bincount(pa.reshape(-1), minlength=7).float() / pa.numel()
    assert (counts - 1 / 7).abs().max() < 0.03
    assert not torch.equal(pa, RandomSystem(4, 7, 3, {"seed": 6}).plan(q.clone())["plan"])


def test_retrieval_returns_exactly_the_neighbours_actions():
    # four hand-made training windows; queries are perturbed copies of windows 2, 0 and 3
    starts = torch.tensor([[0.0, 0, 0, 0], [10, 0, 0, 0], [0, 10, 0, 0], [0, 0, 10, 0]])
    goals = torch.tensor([[0.0, 0, 0, 10], [10, 10, 0, 0], [0, 10, 10, 0], [0, 0, 10, 10]])
    actions = torch.tensor([[0, 1], [2, 3], [4, 4], [1, 0]])
    data = FakeWindows(num=4, horizon=2, obs_dim=4, num_actions=5)
    data.td["observation"] = torch.stack([starts, goals], 1)
    data.td["goal_observation"] = goals[:, None].expand(4, 2, 4).clone()
    data.td["action"] = actions
    q = TensorDict({"observation": starts[[2, 0, 3]] + 0.5, "goal_observation": goals[[2, 0, 3]] - 0.5}, [3])
    for cfg in ({}, {"distance": "cosine"}, {"standardize": False, "chunk_size": 1}, {"index_dtype": "float16", "chunk_size": 3}):
        rb = RetrievalSystem(obs_dim=4, num_actions=5, horizon=2, config=cfg)
        rb.fit(data)
        out = rb.plan(q.clone())
        assert out["plan"].tolist() == actions[[2, 0, 3]].tolist(), cfg
        assert out["retrieved_index"].tolist() == [2, 0, 3]


def test_nearest_neighbours_matches_brute_force_across_chunks():
    g = torch.Generator().manual_seed(0)
    keys, query = torch.randn(37, 5, generator=g), torch.randn(9, 5, generator=g)
    expect = torch.cdist(query, keys).argmin(1)
    for chunk in (1, 4, 36, 100):
        idx, d = nearest_neighbours(query, keys, "l2", chunk)
        assert torch.equal(idx, expect)
        assert torch.allclose(d, torch.cdist(query, keys).min(1).values.pow(2), atol=1e-4)


def test_retrieval_index_survives_state_dict_round_trip():
    data = FakeWindows(num=20)
    rb = RetrievalSystem(data.obs_dim, data.num_actions, data.horizon)
    rb.fit(data)
    fresh = RetrievalSystem(data.obs_dim, data.num_actions, data.horizon)
    fresh.load_state_dict(rb.state_dict())
    q = _query(data)
    assert torch.equal(fresh.plan(q.clone())["plan"], rb.plan(q.clone())["plan"])
    assert torch.equal(rb.plan(q.clone())["plan"], data.td["action"])  # each window is its own neighbour


def test_retrieval_rejects_other_horizon_and_empty_index():
    data = FakeWindows(num=4)
    rb = RetrievalSystem(data.obs_dim, data.num_actions, data.horizon)
    with pytest.raises(RuntimeError, match="fit"):
        rb.plan(_query(data))
    rb.fit(data)
    q = _query(data)
    q["horizon"] = torch.full((4,), 4)
    with pytest.raises(ValueError, match="horizon"):
        rb.plan(q)


def test_uaaa_viterbi_and_hmm_prior_from_fit():
    data = FakeWindows(num=64)
    m = UAAASystem(data.obs_dim, data.num_actions, data.horizon, SMALL["uaaa"])
    m.fit(data)
    tr = m.log_action_transition.exp()
    assert torch.allclose(tr.sum(1), torch.ones(data.num_actions), atol=1e-5)
    a = data.td["action"]
    counts = torch.zeros(data.num_actions, data.num_actions)
    for x, y in zip(a[:, :-1].reshape(-1).tolist(), a[:, 1:].reshape(-1).tolist()):
        counts[x, y] += 1
    expect = (counts + 1) / (counts + 1).sum(1, keepdim=True)
    assert torch.allclose(tr, expect, atol=1e-5)
    # a brute-force check of max-product decoding on a random 3-state, 4-frame HMM
    g = torch.Generator().manual_seed(1)
    em = torch.randn(2, 4, 3, generator=g)
    init = torch.randn(3, generator=g).log_softmax(0)
    trans = torch.randn(3, 3, generator=g).log_softmax(1)
    state, score = viterbi_last_state(em, init, trans)
    for b in range(2):
        best = max(
            itertools.product(range(3), repeat=4),
            key=lambda p: init[p[0]] + em[b, 0, p[0]] + sum(trans[p[f - 1], p[f]] + em[b, f, p[f]] for f in range(1, 4)),
        )
        assert state[b].item() == best[-1]


def test_uaaa_uses_observation_frames():
    torch.manual_seed(0)
    data = FakeWindows(num=64, frames=3)
    m = UAAASystem(data.obs_dim, data.num_actions, data.horizon, SMALL["uaaa"])
    assert m._frames(data.td).shape == (64, 3, data.obs_dim)
    losses = _train(m, data)
    assert losses[-1] < losses[0]
    q = _query(data)
    q["observation_frames"] = data.td["observation_frames"][:, 0]
    _check_plan(m.plan(q)["plan"], 64, data.horizon, data.num_actions)
    # the observation as concatenated frames (model.frame_dim divides obs_dim)
    m2 = UAAASystem(data.obs_dim, data.num_actions, data.horizon, {**SMALL["uaaa"], "frame_dim": 4})
    assert m2._frames(_query(data)).shape == (64, 3, 4)


def test_upn_inner_planner_backpropagates_through_unrolled_steps():
    torch.manual_seed(0)
    data = FakeWindows(num=8)
    m = UPNSystem(data.obs_dim, data.num_actions, data.horizon, SMALL["upn"])
    m.loss(data.td)["loss_imitation"].backward()
    assert m.log_inner_lr.grad is not None and m.log_inner_lr.grad.abs() > 0  # only reachable through the inner loop
    assert m.dynamics[0].weight.grad.abs().sum() > 0
    with torch.no_grad():  # planning works under no_grad (the evaluator's context)
        _check_plan(m.plan(_query(data))["plan"], 8, data.horizon, data.num_actions)


# -- walkthrough planning ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", WALKTHROUGH)
def test_walkthrough_baseline_returns_permutations_with_fixed_ends(name):
    torch.manual_seed(0)
    data = FakeWindows(num=32, horizon=4)
    system = build_system(name, data.obs_dim, data.num_actions, data.horizon, SMALL[name])
    assert system.supports_walkthrough
    if system.trainable:
        _train(system, data, steps=5)
    else:
        system.fit(data)
    clips = torch.cat([data.td["observation"][:, :1], data.td["next", "observation"]], 1)
    _check_perm(system.order(clips), 32, 5)


@pytest.mark.parametrize("name", ("visual_ordering", "causal_infogan"))
def test_walkthrough_only_systems_do_not_plan(name):
    system = build_system(name, 12, 6, 3, SMALL[name])
    assert system.supports_planning is False
    with pytest.raises(NotImplementedError):
        system.plan(TensorDict({"observation": torch.zeros(1, 12), "goal_observation": torch.zeros(1, 12)}, [1]))


def test_retrieval_orders_a_shuffled_training_window():
    data = FakeWindows(num=16, horizon=4)
    rb = RetrievalSystem(data.obs_dim, data.num_actions, data.horizon)
    rb.fit(data)
    clips = torch.cat([data.td["observation"][:, :1], data.td["next", "observation"]], 1)
    sigma = torch.tensor([0, 3, 1, 2, 4])
    perm = rb.order(clips[:, sigma])
    assert (sigma[perm] == torch.arange(5)).all()  # each window is its own neighbour: order recovered


def test_best_assignment_exact_and_greedy():
    g = torch.Generator().manual_seed(0)
    cost = torch.rand(3, 4, 4, generator=g)
    exact = best_assignment(cost)
    for b in range(3):
        best = min(itertools.permutations(range(4)), key=lambda p: sum(cost[b, p[k], k] for k in range(4)))
        assert exact[b].tolist() == list(best)
    greedy = best_assignment(cost, max_exact=2)
    assert (greedy.sort(1).values == torch.arange(4)).all()


def test_visual_ordering_learns_to_order_easy_windows():
    torch.manual_seed(0)
    data = FakeWindows(num=128, horizon=3)
    vo = VisualOrderingSystem(data.obs_dim, data.num_actions, data.horizon, SMALL["visual_ordering"])
    opt = torch.optim.Adam(vo.parameters(), lr=1e-2)
    for step in range(150):
        out = vo.loss(data.td[(step * 32) % 128 : (step * 32) % 128 + 32])
        opt.zero_grad()
        out["loss_next_clip"].backward()
        opt.step()
    clips = torch.cat([data.td["observation"][:, :1], data.td["next", "observation"]], 1)
    sigma = torch.tensor([0, 2, 1, 3])
    perm = vo.order(clips[:, sigma])
    recovered = (sigma[perm] == torch.arange(4)).all(1).float().mean()
    assert recovered > 0.75  # a random order of the two middle clips recovers half


def test_causal_infogan_players_only_get_their_own_gradients():
    torch.manual_seed(0)
    data = FakeWindows(num=8)
    m = CausalInfoGANSystem(data.obs_dim, data.num_actions, data.horizon, SMALL["causal_infogan"])
    m.fit(data)
    out = m.loss(data.td)
    out["loss_generator"].backward(retain_graph=True)
    assert all(p.grad is None for p in m.discriminator.parameters())
    assert any(p.grad is not None for p in m.generator.parameters())
    assert any(p.grad is not None for p in m.transition.parameters())
    m.zero_grad(set_to_none=True)
    out["loss_discriminator"].backward()
    assert all(p.grad is None for p in m.generator.parameters())
    assert all(p.grad is not None for p in m.discriminator.parameters())


@pytest.mark.parametrize("horizon", [1, 2, 4])
@pytest.mark.parametrize("pairs", [1, 2, 0])
def test_causal_infogan_real_pairs_are_consecutive_walkthrough_clips(horizon, pairs):
    """The real pairs its discriminator sees: ``(clip j, clip j + 1)`` of ``[o_0, o'_0, ..., o'_{T-1}]``,
    standardised, for ``pairs`` distinct steps ``j`` a window (0 or >= T: every step)."""
    from ddn_rl.baselines.common import window_clips

    data = FakeWindows(num=16, horizon=horizon)
    m = CausalInfoGANSystem(data.obs_dim, data.num_actions, horizon, {**SMALL["causal_infogan"], "pairs_per_window": pairs})
    m.fit(data)
    seen = []
    real_discriminator = m.discriminator.forward
    m.discriminator.forward = lambda x: seen.append(x) or real_discriminator(x)
    torch.manual_seed(3)
    m.loss(data.td)
    real = seen[0].reshape(16, -1, 2 * data.obs_dim)
    clips = m.standardizer(window_clips(data.td))
    every = torch.cat([clips[:, :-1], clips[:, 1:]], -1)  # [B, T, 2D]
    k = pairs if 0 < pairs < horizon else horizon
    assert real.shape[1] == k
    for b in range(16):  # each real pair is one of the window's own consecutive pairs, k distinct ones
        match = [int((every[b] == pair).all(-1).nonzero()[0]) for pair in real[b]]
        assert len(set(match)) == k
    if k == horizon:
        assert torch.equal(real, every)


@pytest.mark.parametrize("name", ("visual_ordering", "causal_infogan"))
def test_walkthrough_only_systems_train_with_ordering_validation(name, tmp_path):
    # train_system validates them by ordering shuffled validation clips and selects on that
    from ddn_rl.training import train_system
    from ddn_rl.training.synthetic import SyntheticWindows

    train = SyntheticWindows(num_windows=32, horizon=3, obs_dim=12, num_actions=6, batch_size=16)
    val = SyntheticWindows(num_windows=16, horizon=3, obs_dim=12, num_actions=6, split="val")
    system = build_system(name, 12, 6, 3, SMALL[name])
    result = train_system(system, train, val, {"epochs": 2, "lr": 1e-3}, tmp_path, progress=False)
    assert result.best_checkpoint.is_file() and result.best_epoch in (1, 2)
    assert 0.0 <= result.val_metrics["pairwise_accuracy"] <= 1.0 and "hamming_distance" in result.val_metrics
    assert all("val/pairwise_accuracy" in record for record in result.history)
    assert "success_rate" in result.val_metrics  # the walkthrough exact-order rate, not a planning one


def test_feature_standardizer_statistics_and_inputs_left_alone():
    from ddn_rl.baselines.common import FeatureStandardizer

    torch.manual_seed(0)
    chunks = [torch.randn(50, 6) * 3 + 1, torch.randn(30, 6).double() * 2 - 1]
    kept = [c.clone() for c in chunks]
    s = FeatureStandardizer(6)
    for c in chunks:
        s.update(c)
    assert all(torch.equal(c, k) for c, k in zip(chunks, kept))  # a float64 input is not squared in place
    s.finalize()
    every = torch.cat([c.double() for c in chunks])
    assert torch.allclose(s.mean.double(), every.mean(0), atol=1e-6)
    assert torch.allclose(s.std.double(), every.std(0, unbiased=False), atol=1e-6)
