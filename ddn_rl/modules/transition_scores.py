"""T's score of many candidate actions per observed transition, with a hand-written backward.

DDN's action contrast (``DDNLoss(action_contrast_weight > 0)``) asks T which action explains each
observed transition ``f(o_t) -> f(o_{t+1})``: every candidate action ``a`` gets the logit
``-½ ‖T(x, g(a)) - y‖²``. With the default ``action_contrast_negatives: 0`` that is every action of the
vocabulary, so a batch of 256 windows of 3 steps scores 80,640 (state, action) pairs, and the
candidates' ``[N, C, 128]`` tensors and their autograd graph were most of a DDN training step.

:func:`transition_scores` computes the same logits for T's usual form (``Linear -> ReLU -> Linear``,
the default ``forward_layers: 2``, with or without ``residual`` and ``learned_variance``) in blocks of
rows that stay in cache, and its backward is written out: the gradient of the logits is taken
through T's last layer, the ReLU mask and the first layer in one pass over each block, instead of
autograd's chain of saved elementwise results, and T's bias, the residual and the target are added
to the candidates in one pass. Each block's saved tensors are their own allocation (a few MB, which the
allocator reuses from step to step; one tensor for all the blocks, tens of MB, came from fresh pages
on every call, and their first writes cost as much as the arithmetic). With every action a candidate
(the default contrast), the first layer is a broadcast sum of the table and the state terms, without
a gather. Values and gradients equal the plain computation's up to fp32
rounding (the same sums in another order; tests). A T of another form returns None, and the caller
keeps the plain computation.

Examples:
    >>> import torch
    >>> from ddn_rl.modules.dynamics import ForwardDynamics
    >>> T = ForwardDynamics(latent_dim=4, action_dim=3, hidden_dims=(8,))
    >>> table = T.action_table(torch.randn(5, 3))            # T's first layer for 5 actions
    >>> x, y = torch.randn(6, 4), torch.randn(6, 4)          # 6 observed transitions x -> y
    >>> actions = torch.arange(5).expand(6, 5)               # every action a candidate
    >>> scores = transition_scores(T, table, x, actions, y)
    >>> plain = -0.5 * (T.successors(table, x, actions) - y[:, None]).pow(2).sum(-1)
    >>> scores.shape, torch.allclose(scores, plain, atol=1e-5)
    (torch.Size([6, 5]), True)
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import once_differentiable

__all__ = ["transition_scores"]

#: elements of one block's ``[rows, C, width]`` intermediates (4 MB of fp32): small enough to stay in cache
BLOCK_ELEMENTS = 1 << 20


def _fused_layers(world_model) -> tuple[nn.Linear, nn.Linear] | None:
    """T's first and last layer if it is ``Linear -> ReLU -> Linear`` with biases and the stock forward, else None."""
    from ddn_rl.modules.dynamics import ForwardDynamics

    if not isinstance(world_model, ForwardDynamics) or type(world_model).forward is not ForwardDynamics.forward:
        return None
    if type(world_model).successors is not ForwardDynamics.successors:
        return None
    net = world_model.net
    if len(net) != 3 or type(net[0]) is not nn.Linear or type(net[1]) is not nn.ReLU or type(net[2]) is not nn.Linear:
        return None
    if net[0].bias is None or net[2].bias is None:
        return None
    return net[0], net[2]


def transition_scores(world_model, table: torch.Tensor, state: torch.Tensor, actions: torch.Tensor,
                      targets: torch.Tensor) -> torch.Tensor | None:
    """``-½ ‖T(state_i, g(a)) - targets_i‖²`` for every candidate ``a = actions[i, c]``: ``[N, C]``, or None.

    ``table`` is ``T.action_table`` of the action embeddings (its gradient flows back to the
    embeddings and T's first layer through autograd), ``state`` and ``targets`` are ``[N, L]``,
    ``actions [N, C]`` int64. None when T is not of the fused form (module docstring).
    """
    layers = _fused_layers(world_model)
    if layers is None or state.ndim != 2 or actions.ndim != 2 or targets.shape != state.shape:
        return None
    first, last = layers
    latent = world_model.latent_dim
    width = max(table.shape[-1], latent)
    rows = max(1, BLOCK_ELEMENTS // (actions.shape[1] * width))
    return _TransitionScores.apply(
        state, targets, table, first.weight[:, :latent], last.weight[:latent], last.bias[:latent],
        actions, bool(world_model.residual), rows, _is_every_action(actions, table.shape[0]),
    )


def _is_every_action(actions: torch.Tensor, table_rows: int) -> bool:
    """Whether every row of ``actions`` is ``0, 1, …, C - 1`` (the contrast over the whole vocabulary): then the
    first layer is a broadcast sum of the table and the state terms, with no gather (one pass, not two)."""
    n, c = actions.shape
    if n == 0 or c > table_rows:
        return False
    row = torch.arange(c, device=actions.device)
    return bool((actions[0] == row).all()) and (actions.stride(0) == 0 or bool((actions == row).all()))


class _TransitionScores(torch.autograd.Function):
    """``-½ ‖W₂ relu(table[a] + W_x x) + b₂ (+ x) - y‖²`` over ``[N, C]`` candidates, in blocks of ``rows`` states."""

    @staticmethod
    def forward(ctx, state, targets, table, w_state, w_out, b_out, actions, residual, rows, every_action):
        n, c = actions.shape
        width, latent = table.shape[1], w_out.shape[0]
        # relu(z) and T(x, a) - y of each block, kept for the backward: one allocation a block (a few MB, which
        # the allocator reuses from step to step), not one for all (tens of MB, fresh pages on every call)
        hidden, diff = [], []
        logits = torch.empty(n, c, dtype=state.dtype, device=state.device)
        state_term = state @ w_state.t()  # W_x x, once per state
        offset = b_out - targets  # T(x, a) - y = W₂ r + (b₂ (+ x) - y): one pass over the candidates, not three
        if residual:
            offset += state
        for lo in range(0, n, rows):
            hi = min(n, lo + rows)
            if every_action:
                z = torch.add(table[:c], state_term[lo:hi, None]).view(-1, width)
            else:
                z = torch.index_select(table, 0, actions[lo:hi].reshape(-1))
                z.view(hi - lo, c, width).add_(state_term[lo:hi, None])
            z.relu_()
            d = torch.mm(z, w_out.t()).view(hi - lo, c, latent).add_(offset[lo:hi, None])
            torch.linalg.vector_norm(d, dim=-1, out=logits[lo:hi])
            hidden.append(z)
            diff.append(d)
        logits.square_().mul_(-0.5)
        ctx.save_for_backward(state, actions, w_state, w_out)
        ctx.hidden, ctx.diff, ctx.residual, ctx.rows, ctx.table_shape = hidden, diff, residual, rows, table.shape
        ctx.every_action = every_action
        return logits

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        state, actions, w_state, w_out = ctx.saved_tensors
        hidden, diff, residual, rows = ctx.hidden, ctx.diff, ctx.residual, ctx.rows
        n, c = actions.shape
        width, latent = hidden[0].shape[-1], diff[0].shape[-1]
        need = ctx.needs_input_grad
        grad_out_w = torch.zeros_like(w_out)
        like = dict(dtype=grad.dtype, device=grad.device)
        grad_out_b = torch.zeros(latent, **like)
        grad_table = torch.zeros(ctx.table_shape, **like)
        grad_state_term = torch.empty(n, width, **like)
        grad_targets = torch.empty(n, latent, **like) if need[1] else None
        grad_state = torch.zeros(n, latent, **like) if need[0] else None
        grad_v = torch.empty(min(rows, n) * c, latent, **like)
        grad_z = torch.empty(min(rows, n) * c, width, **like)
        neg_grad = -grad
        for block, lo in enumerate(range(0, n, rows)):
            hi = min(n, lo + rows)
            m = (hi - lo) * c
            r = hidden[block]
            # d logit / d T(x, a) = -(T(x, a) - y)
            g_v = torch.mul(diff[block], neg_grad[lo:hi, :, None], out=grad_v[:m].view(hi - lo, c, latent))
            per_state = g_v.sum(1)  # [rows, L]: Σ over the candidates
            if grad_targets is not None:
                torch.neg(per_state, out=grad_targets[lo:hi])
            if grad_state is not None and residual:
                grad_state[lo:hi] += per_state
            grad_out_b += per_state.sum(0)
            g_v = g_v.view(m, latent)
            grad_out_w.addmm_(g_v.t(), r)
            g_z = torch.mm(g_v, w_out, out=grad_z[:m])
            torch.ops.aten.threshold_backward.grad_input(g_z, r, 0.0, grad_input=g_z)  # through the ReLU, in place
            if ctx.every_action:
                grad_table[:c] += g_z.view(hi - lo, c, width).sum(0)
            else:
                grad_table.index_add_(0, actions[lo:hi].reshape(-1), g_z)
            torch.sum(g_z.view(hi - lo, c, width), 1, out=grad_state_term[lo:hi])
        grad_w_state = grad_state_term.t() @ state if need[3] else None
        if grad_state is not None:
            grad_state.addmm_(grad_state_term, w_state)
        return (grad_state, grad_targets, grad_table if need[2] else None, grad_w_state,
                grad_out_w if need[4] else None, grad_out_b if need[5] else None, None, None, None, None)
