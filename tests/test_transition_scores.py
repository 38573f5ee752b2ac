"""The fused action-contrast kernel: the plain computation's values and gradients, and its fallback."""

import pytest
import torch
from tensordict import TensorDict

import ddn_rl.modules.transition_scores as kernel
from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
from ddn_rl.modules.dynamics import ForwardDynamics
from ddn_rl.modules.transition_scores import transition_scores
import ddn_rl.objectives.ddn as objective
from ddn_rl.objectives.ddn import DDNLoss


def plain_scores(T, table, x, actions, y):
    return -0.5 * (T.successors(table, x, actions) - y[:, None]).pow(2).sum(-1)


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("learned_variance", [False, True])
def test_scores_and_gradients_equal_autograd_through_t(residual, learned_variance, monkeypatch):
    monkeypatch.setattr(kernel, "BLOCK_ELEMENTS", 300)  # several blocks, the last one short
    torch.manual_seed(0)
    T = ForwardDynamics(6, 4, (10,), residual=residual, learned_variance=learned_variance).double()
    emb = torch.randn(7, 4, dtype=torch.double, requires_grad=True)
    x = torch.randn(23, 6, dtype=torch.double, requires_grad=True)
    y = torch.randn(23, 6, dtype=torch.double, requires_grad=True)
    actions = torch.randint(0, 7, (23, 5))  # repeated actions in a row too: the table's gradient adds up
    weights = torch.randn(23, 5, dtype=torch.double)
    inputs = [x, y, emb, *T.parameters()]

    def grads(fn):
        out = fn(T, T.action_table(emb), x, actions, y)
        return out, torch.autograd.grad((out * weights).sum(), inputs, allow_unused=True)

    fused, fused_grads = grads(transition_scores)
    plain, plain_grads = grads(plain_scores)
    assert torch.allclose(fused, plain, atol=1e-10)
    for a, b in zip(fused_grads, plain_grads):
        b = torch.zeros_like(a) if b is None else b  # T's log-variance rows: no gradient from the means
        assert torch.allclose(a, b, atol=1e-10)
    assert torch.autograd.gradcheck(lambda *v: transition_scores(T, T.action_table(v[2]), v[0], actions, v[1]), (x, y, emb))


def test_only_inputs_that_need_it_get_a_gradient():
    T = ForwardDynamics(5, 3, (8,))
    x, y = torch.randn(4, 5), torch.randn(4, 5)
    with torch.no_grad():
        table = T.action_table(torch.randn(6, 3))
    out = transition_scores(T, table, x, torch.randint(0, 6, (4, 6)), y)
    out.sum().backward()  # only T's weights need gradients
    assert T.net[2].weight.grad is not None and T.net[0].weight.grad is not None
    assert T.net[0].weight.grad[:, 5:].abs().sum() == 0  # the action half is in the (constant) table


@pytest.mark.parametrize("make", [
    lambda: ForwardDynamics(5, 3, (8, 8)),  # two hidden layers
    lambda: ForwardDynamics(5, 3, (8,), activation="tanh"),
])
def test_other_forms_of_t_are_left_to_the_plain_computation(make):
    T = make()
    table = T.action_table(torch.randn(6, 3))
    assert transition_scores(T, table, torch.randn(4, 5), torch.randint(0, 6, (4, 6)), torch.randn(4, 5)) is None

    class Shifted(ForwardDynamics):  # another forward: its own calls must be used
        def forward(self, state, action_embedding):
            return super().forward(state + 1, action_embedding)

    other = Shifted(5, 3, (8,))
    assert transition_scores(other, table, torch.randn(4, 5), torch.randint(0, 6, (4, 6)), torch.randn(4, 5)) is None


@pytest.mark.parametrize("residual", [False, True])
def test_ddn_loss_with_the_kernel_equals_the_loss_without_it(residual, monkeypatch):
    torch.manual_seed(0)
    ddn = DualDynamicsNetwork(12, 6, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8, residual=residual))
    B, T = 5, 3
    action = torch.randint(0, 6, (B, T))
    batch = {
        "observation": torch.randn(B, T, 12), ("next", "observation"): torch.randn(B, T, 12),
        "goal_observation": torch.randn(B, T, 12), "action": action,
        "prev_action": torch.cat([torch.full((B, 1), 6), action[:, :-1]], 1),
    }
    batch = TensorDict(batch, [B, T])
    loss = DDNLoss(ddn, action_contrast_weight=1.0)

    def value_and_grads():
        value = loss(batch)["loss_action_contrast"]
        return value, torch.autograd.grad(value, list(ddn.parameters()), allow_unused=True)

    calls = []
    fused = kernel.transition_scores

    monkeypatch.setattr(objective, "transition_scores", lambda *a: calls.append(1) or fused(*a))
    with_kernel, grads_kernel = value_and_grads()
    assert calls  # the default DDN's T is of the fused form
    monkeypatch.setattr(objective, "transition_scores", lambda *a: None)
    without, grads_plain = value_and_grads()
    assert torch.allclose(with_kernel, without, atol=1e-6)
    for a, b in zip(grads_kernel, grads_plain):
        if a is None or b is None:
            assert (a is None or a.abs().sum() == 0) and (b is None or b.abs().sum() == 0)
        else:
            assert torch.allclose(a, b, atol=1e-5)


def test_every_action_is_recognised_and_gives_the_gathered_scores():
    T = ForwardDynamics(5, 3, (8,), residual=True)
    table = T.action_table(torch.randn(7, 3))  # 6 actions and a start token
    every = torch.arange(6).expand(4, 6)
    assert kernel._is_every_action(every, 7) and kernel._is_every_action(every.clone(), 7)
    assert not kernel._is_every_action(every.flip(1), 7) and not kernel._is_every_action(torch.arange(8).expand(4, 8), 7)
    x, y = torch.randn(4, 5), torch.randn(4, 5)
    broadcast = transition_scores(T, table, x, every, y)
    gathered = transition_scores(T, table, x, every.flip(1), y).flip(1)
    assert torch.allclose(broadcast, gathered, atol=1e-6)
