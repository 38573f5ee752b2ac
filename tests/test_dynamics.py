"""T and P as modules: P's GRU equals torch.nn.GRU (weights, state dicts, outputs) and vmaps over stacked parameters."""

import copy

import pytest
import torch
from torch import nn

from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
from ddn_rl.modules.dynamics import GRU, ConjugateDynamics, ForwardDynamics


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_gru_is_torch_gru(layers):
    torch.manual_seed(0)
    mine = GRU(7, 5, num_layers=layers)
    torch.manual_seed(0)
    ref = nn.GRU(7, 5, num_layers=layers, batch_first=True)
    # the same parameter names, shapes and initial values (a seed gives the weights it gave nn.GRU)
    assert [(k, v.shape) for k, v in mine.state_dict().items()] == [(k, v.shape) for k, v in ref.state_dict().items()]
    assert all(torch.equal(a, b) for a, b in zip(mine.state_dict().values(), ref.state_dict().values()))
    with torch.no_grad():
        for p in ref.parameters():  # other weights, loaded from nn.GRU's state dict
            p.normal_()
    mine.load_state_dict(ref.state_dict())
    x, h0 = torch.randn(4, 6, 7), torch.randn(layers, 4, 5)
    for hidden in (None, h0):
        out, hn = mine(x, hidden)
        ref_out, ref_hn = ref(x, hidden)
        assert torch.allclose(out, ref_out, atol=1e-6) and torch.allclose(hn, ref_hn, atol=1e-6)
    # one step for any batch shape, the hidden state [..., layers, H] broadcasting against the input
    step_out, step_h = mine.step(x[:, 0].reshape(2, 2, 7), h0.transpose(0, 1).reshape(2, 2, layers, 5))
    ref_out, ref_h = ref(x[:, :1], h0)
    assert torch.allclose(step_out.reshape(4, 5), ref_out[:, 0], atol=1e-6)
    assert torch.allclose(step_h.reshape(4, layers, 5), ref_h.transpose(0, 1), atol=1e-6)
    shared, _ = mine.step(x[:2, 0].reshape(2, 1, 7).expand(2, 3, 7), h0.transpose(0, 1)[:2, None])
    assert torch.allclose(shared, mine.step(x[:2, 0], h0.transpose(0, 1)[:2])[0][:, None].expand(2, 3, 5), atol=1e-6)
    # gradients as nn.GRU's
    out.sum().backward()
    ref(x, h0)[0].sum().backward()
    for (name, a), b in zip(mine.named_parameters(), ref.parameters()):
        assert torch.allclose(a.grad, b.grad, atol=1e-5), name


def test_checkpoints_written_with_torch_gru_load():
    torch.manual_seed(0)
    ddn = DualDynamicsNetwork(10, 4, DDNConfig(latent_dim=6, hidden_dim=8, prior_hidden=8))
    state = ddn.state_dict()
    keys = [k for k in state if k.startswith("conjugate_dynamics.gru.")]
    assert keys == [f"conjugate_dynamics.gru.{w}_l{k}" for k in range(2) for w in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
    old = nn.GRU(18, 8, num_layers=2, batch_first=True)  # what P held before, as in older checkpoints
    state.update({f"conjugate_dynamics.gru.{k}": v for k, v in old.state_dict().items()})
    fresh = DualDynamicsNetwork(10, 4, DDNConfig(latent_dim=6, hidden_dim=8, prior_hidden=8))
    fresh.load_state_dict(state)
    x, a, g = torch.randn(3, 6), torch.randn(3, 6), torch.randn(3, 6)
    logits, hidden = fresh.conjugate_dynamics.step(x, a, g)
    out, hn = old(torch.cat([x, a, g], -1)[:, None])
    assert torch.allclose(logits, fresh.conjugate_dynamics.head(out[:, 0]), atol=1e-6)
    assert torch.allclose(hidden, hn.transpose(0, 1), atol=1e-6)


def _vmapped(modules, args, output=lambda out: out):
    """Call ``modules`` (same architecture) with ``torch.func.functional_call`` + ``torch.vmap`` over their stacked parameters."""
    params, buffers = torch.func.stack_module_state(modules)
    base = copy.deepcopy(modules[0]).to("meta")
    return torch.vmap(lambda p, b: output(torch.func.functional_call(base, (p, b), args)))(params, buffers)


def test_an_ensemble_of_p_and_of_t_vmaps():
    torch.manual_seed(0)
    priors = [ConjugateDynamics(6, 6, num_actions=5, hidden_size=8, num_layers=2) for _ in range(3)]
    x, a, g, h = torch.randn(4, 6), torch.randn(4, 6), torch.randn(4, 6), torch.randn(4, 2, 8)
    for hidden in (None, h):
        logits, nxt = _vmapped(priors, (x, a, g, hidden))
        assert logits.shape == (3, 4, 5) and nxt.shape == (3, 4, 2, 8)
        for i, prior in enumerate(priors):
            ref_logits, ref_hidden = prior.step(x, a, g, hidden)
            assert torch.allclose(logits[i], ref_logits, atol=1e-6) and torch.allclose(nxt[i], ref_hidden, atol=1e-6)
    # gradients through the vmapped ensemble
    params, buffers = torch.func.stack_module_state(priors)
    base = copy.deepcopy(priors[0]).to("meta")
    loss = lambda p: torch.vmap(lambda q: torch.func.functional_call(base, (q, buffers), (x, a, g))[0].logsumexp(-1).sum())(p).sum()  # noqa: E731
    grads = torch.func.grad(loss)(params)
    assert grads["gru.weight_ih_l0"].shape == (3, 24, 18) and bool(grads["gru.weight_ih_l0"].abs().sum() > 0)
    worlds = [ForwardDynamics(6, 6, hidden_dims=(8,)) for _ in range(3)]
    means = _vmapped(worlds, (x, a), lambda prediction: prediction.mean)
    assert all(torch.allclose(means[i], w(x, a).mean, atol=1e-6) for i, w in enumerate(worlds))
