"""DDNLoss: the Fig. 2c rollout, the ablations, the options, the diagnostics and bad input."""

from __future__ import annotations

import inspect

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
from ddn_rl.objectives import DDNLoss, latent_statistics
from ddn_rl.objectives.ddn import DDNLossConfig
from ddn_rl.training.synthetic import SyntheticWindows
from ddn_rl.utils.config import build_config, config_dict

OBS, A, T, B = 12, 5, 3, 6


def make_ddn(seed=0, **cfg):
    torch.manual_seed(seed)
    return DualDynamicsNetwork(OBS, A, DDNConfig(latent_dim=8, hidden_dim=16, prior_hidden=8, **cfg))


def make_batch(seed=1):
    g = torch.Generator().manual_seed(seed)
    action = torch.randint(0, A, (B, T), generator=g)
    prev = torch.cat([torch.full((B, 1), A), action[:, :-1]], 1)
    obs = torch.randn(B, T + 1, OBS, generator=g)
    return TensorDict(
        {
            "observation": obs[:, :-1],
            ("next", "observation"): obs[:, 1:],
            "goal_observation": obs[:, -1:].expand(B, T, OBS),
            "action": action,
            "prev_action": prev,
        },
        [B, T],
    )


def reference_loss(ddn, batch, alpha):
    """The paper's rollout written out by hand (soft action to T, predicted state to P)."""
    obs, nxt, goal = batch["observation"], batch["next", "observation"], batch["goal_observation"][:, 0]
    action, prev = batch["action"], batch["prev_action"]
    x = ddn.state_encoder(obs[:, 0])
    xg = ddn.state_encoder(goal)
    emb = ddn.action_embedding.table.weight
    hidden, ce, nll = None, 0.0, 0.0
    for t in range(T):
        logits, hidden = ddn.conjugate_dynamics.step(x, emb[prev[:, t]], xg, hidden)
        ce = ce + F.cross_entropy(logits, action[:, t])
        a_soft = logits.softmax(-1) @ emb[:A]
        x = ddn.forward_dynamics.net(torch.cat([x, a_soft], -1))
        nll = nll + 0.5 * (x - ddn.state_encoder(nxt[:, t])).pow(2).sum(-1).mean()
    phi = F.cross_entropy(ddn.action_decoder(emb[action]).flatten(0, 1), action.flatten())
    return alpha * nll / T, ce / T, phi


def total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def grad_norm(loss, params):
    grads = torch.autograd.grad(loss, list(params), retain_graph=True, allow_unused=True)
    return sum(float(g.abs().sum()) for g in grads if g is not None)


def test_matches_the_hand_written_rollout():
    ddn, batch = make_ddn(), make_batch()
    paper = {"action_input": "soft", "state_input": "predicted"}  # Fig. 2c read literally
    out = DDNLoss(ddn, alpha=0.01, **paper)(batch)
    lt, lp, phi = reference_loss(ddn, batch, 0.01)
    assert torch.allclose(out["loss_world_model"], lt, atol=1e-6)
    assert torch.allclose(out["loss_action_prior"], lp, atol=1e-6)
    assert torch.allclose(out["loss_action_reconstruction"], phi, atol=1e-6)
    # weights are applied inside
    out2 = DDNLoss(ddn, alpha=0.02, prior_weight=2.0, reconstruction_weight=0.5, **paper)(batch)
    assert torch.allclose(out2["loss_world_model"], 2 * lt, atol=1e-6)
    assert torch.allclose(out2["loss_action_prior"], 2 * lp, atol=1e-6)
    assert torch.allclose(out2["loss_action_reconstruction"], 0.5 * phi, atol=1e-6)


def test_world_model_receives_p_prediction_unless_true_action():
    ddn, batch = make_ddn(), make_batch()
    head = list(ddn.conjugate_dynamics.head.parameters())
    for mode in ("soft", "hard"):
        out = DDNLoss(ddn, action_input=mode)(batch)
        assert grad_norm(out["loss_world_model"], head) > 0, mode
    out = DDNLoss(ddn, action_input="teacher")(batch)
    assert grad_norm(out["loss_world_model"], head) == 0


def test_hard_action_is_the_argmax_embedding_in_the_forward_pass():
    ddn, batch = make_ddn(), make_batch()
    loss = DDNLoss(ddn, action_input="hard")
    logits = torch.randn(B, A)
    emb = loss._action_for_world_model(logits, batch["action"][:, 0])
    assert torch.allclose(emb, ddn.embed(logits.argmax(-1)), atol=1e-6)


def test_prior_sees_predicted_states_unless_teacher_forced():
    ddn, batch = make_ddn(), make_batch()
    world = list(ddn.forward_dynamics.parameters())
    out = DDNLoss(ddn, state_input="predicted")(batch)
    assert grad_norm(out["loss_action_prior"], world) > 0
    out = DDNLoss(ddn, state_input="observed")(batch)
    assert grad_norm(out["loss_action_prior"], world) == 0
    # teacher forcing reads the observed intermediate observations
    changed = batch.clone()
    changed["observation"][:, 1:] += 1.0
    assert not torch.allclose(DDNLoss(ddn, state_input="observed")(changed)["loss_action_prior"], out["loss_action_prior"])


def test_detach_target_stops_the_gradient_through_f_of_the_next_observation():
    ddn, batch = make_ddn(), make_batch()
    batch["observation"][:] = 0.0  # f's input gradient then only comes through the targets and the goal
    enc = list(ddn.state_encoder.parameters())
    g_attached = grad_norm(DDNLoss(ddn, action_input="teacher")(batch)["loss_world_model"], enc)
    g_detached = grad_norm(DDNLoss(ddn, action_input="teacher", detach_target=True)(batch)["loss_world_model"], enc)
    assert g_attached > 0 and g_detached != pytest.approx(g_attached)


def test_learned_variance_is_a_gaussian_nll():
    ddn, batch = make_ddn(learned_variance=True), make_batch()
    out = DDNLoss(ddn, alpha=1.0, action_input="teacher")(batch)
    x = ddn.encode(batch["observation"][:, 0])
    pred = ddn.forward_dynamics(x, ddn.embed(batch["action"][:, 0]))
    assert pred.log_var is not None
    assert torch.isfinite(out["loss_world_model"])
    # the first step's NLL includes the log-variance term
    nll0 = pred.nll(ddn.encode(batch["next", "observation"][:, 0])).mean()
    assert not torch.allclose(nll0, 0.5 * (pred.mean - ddn.encode(batch["next", "observation"][:, 0])).pow(2).sum(-1).mean())


def test_without_t_prior_reads_the_start_state_at_every_step():
    ddn, batch = make_ddn(use_forward_dynamics=False), make_batch()
    loss = DDNLoss(ddn)
    out = loss(batch)
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == ["loss_action_prior", "loss_action_reconstruction"]
    assert "latent_error" not in out.keys()
    changed = batch.clone()
    changed["observation"][:, 1:] += 5.0
    changed["next", "observation"][:, :-1] += 5.0  # every intermediate observation (the goal stays)
    assert torch.allclose(loss(changed)["loss_action_prior"], out["loss_action_prior"])
    assert loss.loss_keys() == ["loss_action_prior", "loss_action_reconstruction"]
    assert sorted(loss.out_keys) == sorted(out.keys())  # every entry it writes, the diagnostics included


def test_without_p_is_world_model_plus_reconstruction():
    ddn, batch = make_ddn(use_conjugate_dynamics=False), make_batch()
    out = DDNLoss(ddn, state_input="predicted")(batch)
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == ["loss_action_reconstruction", "loss_world_model"]
    assert "action_accuracy" not in out.keys()
    # T is rolled out on the true actions
    x = ddn.encode(batch["observation"][:, 0])
    nll = 0.0
    for t in range(T):
        pred = ddn.forward_dynamics(x, ddn.embed(batch["action"][:, t]))
        nll = nll + pred.nll(ddn.encode(batch["next", "observation"][:, t])).mean()
        x = pred.mean
    assert torch.allclose(out["loss_world_model"], 0.001 * nll / T, atol=1e-7)
    # teacher-forced: every step starts from the encoded observation
    nll = sum(ddn.forward_dynamics(ddn.encode(batch["observation"][:, t]), ddn.embed(batch["action"][:, t]))
              .nll(ddn.encode(batch["next", "observation"][:, t])).mean() for t in range(T))
    assert torch.allclose(DDNLoss(ddn, state_input="observed")(batch)["loss_world_model"], 0.001 * nll / T, atol=1e-7)


def test_diagnostics():
    ddn, batch = make_ddn(), make_batch()
    out = DDNLoss(ddn)(batch)
    assert out.keys() >= {"loss_action_prior", "loss_world_model", "loss_action_reconstruction"}
    assert DDNLoss(ddn).options()["action_input"] == "hard" and DDNLoss(ddn).options()["state_input"] == "observed_after"
    assert out["action_accuracy_per_step"].shape == (T,)
    assert 0 <= float(out["action_accuracy"]) <= 1
    assert float(out["latent_error"]) > 0 and float(out["latent_error_relative"]) > 0
    assert float(out["latent_std"]) > 0
    for key in out.keys():
        assert not out[key].requires_grad or key.startswith("loss_")
    assert "latent_std" not in DDNLoss(ddn, diagnostics=False)(batch).keys()
    stats = latent_statistics(torch.ones(5, 4))
    assert float(stats["latent_std"]) == 0 and float(stats["latent_pairwise_distance"]) == 0


def test_set_keys():
    ddn, batch = make_ddn(), make_batch()
    renamed = batch.clone()
    renamed.rename_key_("action", "expert_action")
    loss = DDNLoss(ddn)
    loss.set_keys(action="expert_action")
    assert "expert_action" in loss.in_keys
    assert torch.allclose(loss(renamed)["loss_action_prior"], DDNLoss(ddn)(batch)["loss_action_prior"])


def test_bad_input_and_options():
    ddn, batch = make_ddn(), make_batch()
    with pytest.raises(KeyError, match="prev_action"):
        DDNLoss(ddn)(batch.exclude("prev_action"))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        DDNLoss(ddn)(batch[:, 0])
    with pytest.raises(ValueError, match="model.loss.action_input"):
        DDNLoss(ddn, action_input="gumbel")
    with pytest.raises(ValueError, match="model.loss.state_input"):
        DDNLoss(ddn, state_input="teacher")
    with pytest.raises(ValueError, match="model.loss.alpha"):
        DDNLoss(ddn, alpha=-1)
    with pytest.raises(ValueError, match=r"model\.loss\.alhpa: unknown key"):
        build_config(DDNLossConfig, {"alhpa": 0.1}, "model.loss")


def test_the_loss_config_has_the_constructor_options_and_defaults():
    params = inspect.signature(DDNLoss.__init__).parameters
    defaults = {name: p.default for name, p in params.items() if name not in ("self", "ddn")}
    assert config_dict(DDNLossConfig()) == defaults and DDNLoss.OPTIONS == tuple(defaults)


def _train(ddn, steps=300, seed=0, alpha=0.001):
    data = SyntheticWindows(num_windows=256, horizon=T, obs_dim=OBS, num_actions=A, batch_size=64, seed=seed)
    data.set_rng(torch.Generator().manual_seed(seed))
    loss = DDNLoss(ddn, alpha=alpha)
    opt = torch.optim.Adam(ddn.parameters(), lr=3e-3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is faster, and immune to a busy machine
    try:
        first = loss(data.sample())
        for _ in range(steps):
            out = loss(data.sample())
            opt.zero_grad()
            total(out).backward()
            opt.step()
        return first, loss(data.sample())
    finally:
        torch.set_num_threads(threads)


def test_without_p_the_latent_space_collapses_and_with_p_it_does_not():
    first_p, last_p = _train(make_ddn(use_conjugate_dynamics=False))
    first_full, last_full = _train(make_ddn())
    # w/o P: f is only trained to be predictable -> its spread shrinks towards 0
    assert float(last_p["latent_std"]) < 0.6 * float(first_p["latent_std"])
    assert float(last_p["latent_pairwise_distance"]) < 0.6 * float(first_p["latent_pairwise_distance"])
    # with P the cross-entropy keeps the states apart
    assert float(last_full["latent_std"]) > 2 * float(last_p["latent_std"])
    assert float(last_full["action_accuracy"]) > float(first_full["action_accuracy"])


def test_observed_after_feeds_the_state_after_the_previous_step():
    """The teacher-forced state of step t is f(o after step t-1): T's target, what the planner feeds back."""
    ddn, batch = make_ddn(), make_batch()
    loss = DDNLoss(ddn, state_input="observed_after", action_input="teacher")
    out = loss(batch)
    changed = batch.clone()
    changed["observation"][:, 1:] += 5.0  # the observations at the start of steps 1.. are not read
    assert torch.allclose(loss(changed)["loss_action_prior"], out["loss_action_prior"])
    assert torch.allclose(loss(changed)["loss_world_model"], out["loss_world_model"])
    nxt = ddn.encode(batch["next", "observation"])
    inputs = torch.cat([ddn.encode(batch["observation"][:, :1]), nxt[:, :-1]], 1)
    nll = sum(ddn.forward_dynamics(inputs[:, t], ddn.embed(batch["action"][:, t])).nll(nxt[:, t]).mean() for t in range(T))
    assert torch.allclose(out["loss_world_model"], 0.001 * nll / T, atol=1e-7)
    assert DDNLoss(ddn, state_input="observed").options()["state_input"] == "observed_start"  # the earlier name


def test_rollout_loss_is_the_open_loop_nll_on_the_true_actions():
    ddn, batch = make_ddn(), make_batch()
    out = DDNLoss(ddn, rollout_weight=2.0)(batch)
    x, nll = ddn.encode(batch["observation"][:, 0]), 0.0
    for t in range(T):
        pred = ddn.forward_dynamics(x, ddn.embed(batch["action"][:, t]))
        nll = nll + pred.nll(ddn.encode(batch["next", "observation"][:, t])).mean()
        x = pred.mean
    assert torch.allclose(out["loss_rollout"], 2.0 * nll / T, atol=1e-6)
    assert "loss_rollout" in DDNLoss(ddn, rollout_weight=2.0).out_keys and "loss_rollout" not in DDNLoss(ddn).out_keys


def test_goal_contrast_ranks_the_true_plan_against_near_misses():
    ddn, batch = make_ddn(), make_batch()
    loss = DDNLoss(ddn, goal_contrast_weight=1.0, goal_contrast_negatives=4)
    torch.manual_seed(0)
    out = loss(batch)
    value = out["loss_goal_contrast"]
    assert torch.isfinite(value) and value > 0 and 0.0 <= float(out["goal_contrast_accuracy"]) <= 1.0
    # with a T that maps every plan to the goal it cannot tell them apart: log(1 + K)
    assert grad_norm(value, ddn.forward_dynamics.parameters()) > 0 and grad_norm(value, ddn.state_encoder.parameters()) > 0
    plans = []
    original = loss._rollout
    loss._rollout = lambda start, actions: plans.append(actions) or original(start, actions)
    loss(batch)
    candidates = plans[-1].view(B, 5, T)
    assert torch.equal(candidates[:, 0], batch["action"])
    differ = (candidates[:, 1:] != batch["action"][:, None]).sum(-1)
    assert bool((differ == 1).all())  # each negative changes exactly one step


@pytest.mark.parametrize("residual", [False, True])
def test_action_contrast_is_the_cross_entropy_of_the_true_action_over_every_action(residual):
    ddn, batch = make_ddn(residual=residual), make_batch()
    out = DDNLoss(ddn, action_contrast_weight=2.0)(batch)
    x = ddn.encode(batch["observation"][:, 0])
    targets = ddn.encode(batch["next", "observation"])
    states = torch.cat([x[:, None], targets[:, :-1]], 1)
    every = ddn.action_embedding.all_actions()
    ce = 0.0
    for t in range(T):  # by hand: every action's prediction from the observed state, scored against the next one
        pred = torch.stack([ddn.forward_dynamics(states[:, t], every[a].expand(B, -1)).mean for a in range(ddn.num_actions)], 1)
        logits = -0.5 * (pred - targets[:, t, None]).pow(2).sum(-1)
        ce = ce + F.cross_entropy(logits, batch["action"][:, t])
    assert torch.allclose(out["loss_action_contrast"], 2.0 * ce / T, atol=1e-5)
    assert 0.0 <= float(out["action_contrast_accuracy"]) <= 1.0
    assert grad_norm(out["loss_action_contrast"], ddn.forward_dynamics.parameters()) > 0
    sampled = DDNLoss(ddn, action_contrast_weight=1.0, action_contrast_negatives=2)(batch)["loss_action_contrast"]
    assert torch.isfinite(sampled) and grad_norm(sampled, ddn.state_encoder.parameters()) > 0
    assert "loss_action_contrast" not in DDNLoss(ddn).out_keys
    ddn.forward_dynamics.action_table = lambda embeddings: None  # a T that cannot be factorised: the plain calls
    plain = DDNLoss(ddn, action_contrast_weight=2.0)(batch)["loss_action_contrast"]
    assert torch.allclose(plain, out["loss_action_contrast"], atol=1e-5)


def test_action_contrast_blocks_give_the_same_loss_and_gradients(monkeypatch):
    import ddn_rl.objectives.ddn as ddn_loss

    ddn, batch = make_ddn(residual=True), make_batch()
    loss = DDNLoss(ddn, action_contrast_weight=1.0)
    whole = loss(batch)["loss_action_contrast"]
    grads = torch.autograd.grad(whole, list(ddn.forward_dynamics.parameters()))
    monkeypatch.setattr(ddn_loss, "CONTRAST_BLOCK_ELEMENTS", 1)  # one state per block
    blocked = loss(batch)["loss_action_contrast"]
    assert torch.allclose(blocked, whole, atol=1e-6)
    for a, b in zip(torch.autograd.grad(blocked, list(ddn.forward_dynamics.parameters())), grads):
        assert torch.allclose(a, b, atol=1e-5)


def test_latent_regulariser_penalises_a_collapsed_encoder():
    ddn, batch = make_ddn(), make_batch()
    out = DDNLoss(ddn, latent_reg_weight=1.0)(batch)
    assert "loss_latent_reg" in out.keys() and grad_norm(out["loss_latent_reg"], ddn.state_encoder.parameters()) > 0
    with torch.no_grad():
        for p in ddn.state_encoder.parameters():
            p.zero_()
    assert float(DDNLoss(ddn, latent_reg_weight=1.0)(batch)["loss_latent_reg"]) == pytest.approx(0.99, abs=1e-3)  # std floor sqrt(1e-4)


@pytest.mark.parametrize("key,value", [("rollout_weight", -1.0), ("goal_contrast_weight", float("inf")),
                                       ("goal_contrast_negatives", 0), ("latent_reg_weight", "x"),
                                       ("action_contrast_weight", -0.5), ("action_contrast_negatives", -1)])
def test_new_options_are_checked(key, value):
    with pytest.raises(ValueError, match=f"model.loss.{key}"):
        DDNLoss(make_ddn(), **{key: value})


def test_prior_head_decoder_is_p_predicting_a_latent_action_decoded_by_h():
    ddn, batch = make_ddn(prior_head="decoder"), make_batch()
    head = ddn.conjugate_dynamics.head
    assert head[1] is ddn.action_decoder and head[0].out_features == ddn.latent_dim
    out = DDNLoss(ddn)(batch)
    assert grad_norm(out["loss_action_prior"], ddn.action_decoder.parameters()) > 0  # P's CE trains h too
    with pytest.raises(ValueError, match="model.prior_head"):
        make_ddn(prior_head="mlp")


def test_select_out_keys_and_keyword_calls_as_in_torchrl_losses():
    ddn, batch = make_ddn(), make_batch()
    loss = DDNLoss(ddn)
    full = loss(batch)
    assert loss.out_keys[:3] == loss.loss_keys() and sorted(loss.out_keys) == sorted(full.keys())
    assert loss.select_out_keys("loss_world_model", "loss_action_prior") is loss
    assert list(loss(batch).keys()) == ["loss_world_model", "loss_action_prior"]
    kwargs = dict(observation=batch["observation"], next_observation=batch["next", "observation"],
                  goal_observation=batch["goal_observation"], action=batch["action"], prev_action=batch["prev_action"])
    world, prior = loss(**kwargs)  # keyword call: the selected entries, in the selected order
    assert torch.allclose(world, full["loss_world_model"]) and torch.allclose(prior, full["loss_action_prior"])
    loss.reset_out_keys()
    assert loss.out_keys == loss.out_keys_source and sorted(loss(batch).keys()) == sorted(full.keys())
    single = loss.select_out_keys("loss_action_reconstruction")(**kwargs)  # one key: the tensor itself
    assert torch.is_tensor(single) and torch.allclose(single, full["loss_action_reconstruction"])
    single.backward()
    with pytest.raises(ValueError, match="loss_rollout"):
        DDNLoss(ddn).select_out_keys("loss_rollout")  # not an entry of this configuration


def test_a_users_own_t_and_p_as_tensordict_modules_plug_into_the_loss():
    from tensordict.nn import TensorDictModule

    from ddn_rl.modules.dynamics import as_conjugate_dynamics, as_forward_dynamics

    ddn, batch = make_ddn(), make_batch()
    reference = DDNLoss(ddn)(batch)
    t, p = ddn.forward_dynamics, ddn.conjugate_dynamics
    user_t = TensorDictModule(lambda x, a: t(x, a).mean, in_keys=["state", "action_embedding"], out_keys=[("next", "state")])
    user_p = TensorDictModule(lambda x, a, g, h: p.step(x, a, g, h),
                              in_keys=["state", "prev_action_embedding", "goal_state", "recurrent_state"],
                              out_keys=["action_logits", ("next", "recurrent_state")])
    ddn.forward_dynamics = as_forward_dynamics(user_t)
    ddn.conjugate_dynamics = as_conjugate_dynamics(user_p, (p.num_layers, p.hidden_size))
    out = DDNLoss(ddn)(batch)
    for key in reference.keys():
        assert torch.allclose(out[key], reference[key], atol=1e-6), key
    total(out).backward()
    assert t.net[0].weight.grad is not None and p.gru.weight_hh_l0.grad is not None


@pytest.mark.parametrize("residual", [False, True])
def test_the_rollout_through_t_s_action_table_equals_t_s_own_calls(residual):
    """The goal contrast's and the rollout NLL's rollout uses T's factorised first layer: the same means
    (up to fp32 rounding) and gradients as T called step by step on the embedded actions."""
    ddn, batch = make_ddn(residual=residual), make_batch()
    loss = DDNLoss(ddn, goal_contrast_weight=1.0, rollout_weight=1.0)
    start = ddn.encode(batch["observation"][:, 0])
    fast = loss._rollout(start, batch["action"])
    state, plain = start, []
    for t in range(T):
        state = ddn.forward_dynamics(state, ddn.embed(batch["action"][:, t])).mean
        plain.append(state)
    for a, b in zip(fast, plain):
        assert torch.allclose(a.mean, b, atol=1e-5)
    params = list(ddn.parameters())
    g_fast = torch.autograd.grad(fast[-1].mean.square().sum(), params, allow_unused=True, retain_graph=True)
    g_plain = torch.autograd.grad(plain[-1].square().sum(), params, allow_unused=True)
    for a, b in zip(g_fast, g_plain):
        assert (a is None) == (b is None) and (a is None or torch.allclose(a, b, atol=1e-4))


def test_a_t_with_a_learned_variance_rolls_out_with_its_own_calls():
    ddn, batch = make_ddn(learned_variance=True), make_batch()
    preds = DDNLoss(ddn, goal_contrast_weight=1.0)._rollout(ddn.encode(batch["observation"][:, 0]), batch["action"])
    assert all(p.log_var is not None for p in preds)  # its NLL needs the variance head
