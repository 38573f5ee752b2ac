"""The two dynamics of DDN: the world model T and the action prior P, and their planning kernels.

:class:`ForwardDynamics` is T, ``x_{t+1} ~ N(T(x_t, ā_t), σ²)``: an MLP over ``[x, ā]`` that predicts
the next latent state (optionally with a learned per-dimension log-variance). Its negative
log-likelihood with a fixed variance is the squared error in latent space.

:class:`ConjugateDynamics` is P, ``P(a_t | x_t, ā_{t-1}, x_g)``: a multi-layer GRU whose input is the
concatenation of the current state, the previous latent action and the goal state, with a linear head
that gives logits over the actions. :meth:`ConjugateDynamics.step` advances one step for any batch
shape; the hidden state is ``[..., num_layers, hidden]`` (TorchRL's layout for recurrent states). The
GRU (:class:`GRU`) is written with linear algebra, with ``torch.nn.GRU``'s parameter names, shapes,
initialisation and equations, so that ``torch.func.vmap`` batches P over stacked parameters
(ensembles of P), which ``nn.GRU`` does not allow.

The interface the loss and the planners use is these modules' methods:

- T: ``T(state, action_embedding) -> GaussianPrediction`` (``.mean``, ``.log_var``, ``.nll``);
- P: ``P.step(state, prev_action_embedding, goal_state, hidden) -> (logits, next hidden)``,
  ``P.initial_hidden(batch_shape)``, ``P.num_layers``, ``P.hidden_size``.

The planners' fast kernels are methods of the module that owns the weight layout they exploit:
``T.action_table`` / ``T.successors`` / ``T.goal_offsets`` (T's first layer split as
``W_x x + W_a ā``, the action term tabulated once per search) and ``P.prepare`` /
``P.log_prior_step`` (P's GRU input split as ``W_x x + W_a ā_prev + W_g x_g``). A module without
them, or whose ``action_table`` / ``prepare`` returns None, is planned with the plain calls above
(slower, same results). A T or P given as a TensorDict module (keys below) plugs in through
:func:`as_forward_dynamics` / :func:`as_conjugate_dynamics`, which wrap it in that interface:

=====  ==========================================================  =====================================================
T      ``state [..., L]``, ``action_embedding [..., L_a]``          ``("next", "state")`` (``("next", "state_log_var")``)
P      ``state``, ``prev_action_embedding``, ``goal_state``,         ``action_logits [..., A]``, ``("next", "recurrent_state")``
       ``recurrent_state [..., layers, H]``
=====  ==========================================================  =====================================================

Examples:
    >>> import torch
    >>> T = ForwardDynamics(latent_dim=8, action_dim=8, hidden_dims=(16,))
    >>> x, a = torch.randn(3, 8), torch.randn(3, 8)
    >>> T(x, a).mean.shape
    torch.Size([3, 8])
    >>> P = ConjugateDynamics(latent_dim=8, action_dim=8, num_actions=5, hidden_size=16, num_layers=2)
    >>> logits, hidden = P.step(x, a, torch.randn(3, 8))
    >>> logits.shape, hidden.shape
    (torch.Size([3, 5]), torch.Size([3, 2, 16]))
    >>> params, buffers = torch.func.stack_module_state([P, ConjugateDynamics(8, 8, 5, 16, 2)])  # two P's
    >>> goal = torch.randn(3, 8)
    >>> call = lambda p, b: torch.func.functional_call(P, (p, b), (x, a, goal))
    >>> torch.vmap(call)(params, buffers)[0].shape
    torch.Size([2, 3, 5])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ddn_rl.modules.encoders import mlp

__all__ = [
    "ConjugateDynamics", "ForwardDynamics", "GRU", "GaussianPrediction", "PriorTables", "ScratchMemory",
    "TensorDictConjugateDynamics", "TensorDictForwardDynamics", "as_conjugate_dynamics", "as_forward_dynamics",
]


class GaussianPrediction(NamedTuple):
    """T's prediction: the mean next state and, with a learned variance, its log-variance (else None)."""

    mean: torch.Tensor
    log_var: torch.Tensor | None

    def nll(self, target: torch.Tensor) -> torch.Tensor:
        """Per-sample negative log-likelihood of ``target`` (summed over the latent dimension).

        With a fixed unit variance this is half the squared error (the constant is dropped), which is
        what the paper's ``L_T`` amounts to.
        """
        sq = (target - self.mean).pow(2)
        if self.log_var is None:
            return 0.5 * sq.sum(-1)
        return 0.5 * (sq * torch.exp(-self.log_var) + self.log_var + math.log(2 * math.pi)).sum(-1)


class ScratchMemory:
    """Named scratch tensors that the planning kernels reuse across the steps of one search (one per thread)."""

    def __init__(self):
        self.buffers: dict[str, torch.Tensor] = {}
        self._views: dict[tuple, torch.Tensor] = {}  # (name, shape) -> the view last handed out

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers."""
        return sum(b.numel() * b.element_size() for b in self.buffers.values())

    def buffer(self, name: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
        """A tensor of ``shape`` (contents undefined), reused by later calls with the same name."""
        view = self._views.get((name, shape))
        if view is not None and view.dtype == like.dtype and view.device == like.device:
            return view  # the steps of a search ask for the same shapes: no new view op
        numel = math.prod(shape)
        buf = self.buffers.get(name)
        if buf is None or buf.numel() < numel or buf.device != like.device or buf.dtype != like.dtype:
            buf = torch.empty(numel, device=like.device, dtype=like.dtype)
            self.buffers[name] = buf
            self._views = {key: v for key, v in self._views.items() if key[0] != name}  # views of the old buffer
        view = self._views[(name, shape)] = buf[:numel].view(shape)
        return view


def _out(scratch: ScratchMemory | None, name: str, shape: tuple, like: torch.Tensor):
    return None if scratch is None else scratch.buffer(name, shape, like)


class ForwardDynamics(nn.Module):
    """T: ``(x_t [..., latent], ā_t [..., action_dim]) -> GaussianPrediction`` of ``x_{t+1}``.

    Args:
        residual: predict ``x_t + Δ`` instead of ``x_{t+1}`` directly (off by default, as in the paper).
        learned_variance: add a head for a per-dimension log-variance (clamped to ``[-8, 8]``).

    The planning kernels (:meth:`action_table`, :meth:`successors`, :meth:`goal_offsets`) give the
    same means as :meth:`forward`; a subclass that changes ``forward`` gets the plain calls instead
    (:meth:`action_table` returns None) unless it overrides them too.
    """

    def __init__(
        self,
        latent_dim: int = 128,
        action_dim: int = 128,
        hidden_dims: Sequence[int] = (128,),
        activation: str = "relu",
        learned_variance: bool = False,
        residual: bool = False,
    ):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.action_dim = int(action_dim)
        self.learned_variance = bool(learned_variance)
        self.residual = bool(residual)
        out = latent_dim * (2 if learned_variance else 1)
        self.net = mlp(latent_dim + action_dim, hidden_dims, out, activation)

    def forward(self, state: torch.Tensor, action_embedding: torch.Tensor) -> GaussianPrediction:
        out = self.net(torch.cat([state, action_embedding], dim=-1))
        if self.learned_variance:
            mean, log_var = out.split(self.latent_dim, dim=-1)
            log_var = log_var.clamp(-8.0, 8.0)
        else:
            mean, log_var = out, None
        if self.residual:
            mean = state + mean
        return GaussianPrediction(mean, log_var)

    # planning kernels ------------------------------------------------------------------------------
    def action_table(self, embeddings: torch.Tensor) -> torch.Tensor | None:
        """``W_a ā + b`` of the first layer for every row of ``embeddings [A', L_a]``: ``[A', hidden]``.

        The action half of the first pre-activation, computed once per search. None when this
        module cannot be factorised (a subclass with another ``forward``, another first layer).
        """
        first = self.net[0]
        if (
            type(self).forward is not ForwardDynamics.forward
            or not isinstance(first, nn.Linear)
            or first.in_features != self.latent_dim + embeddings.shape[-1]
        ):
            return None
        weight = first.weight[:, self.latent_dim :].t()
        return embeddings @ weight if first.bias is None else torch.addmm(first.bias, embeddings, weight)

    def _layers(self, table, state, actions, layers, scratch) -> torch.Tensor:
        """The first pre-activation ``table[a] + W_x x`` for every (state, action) pair, then ``layers[1:]``: ``[rows, width]``.

        ``layers`` starts with T's first linear layer (a tuple of ``self.net``'s, taken once per call: indexing
        ``nn.Sequential`` costs more than the small ops here). ``W_x x`` is computed once per state; with
        ``scratch`` every result lives in its memory.
        """
        first = layers[0]
        rows = actions.numel()
        state_term = state @ first.weight[:, : self.latent_dim].t()  # [..., hidden], once per state
        out = torch.index_select(table, 0, actions.reshape(-1), out=_out(scratch, "T0", (rows, first.out_features), state))
        out.view(*actions.shape, -1).add_(state_term.unsqueeze(-2))  # T's first pre-activation, in memory we own
        for i in range(1, len(layers)):
            layer = layers[i]
            if type(layer) is nn.ReLU:
                out = out.relu_()
            elif type(layer) is nn.Linear:
                dst = _out(scratch, f"T{i}", (rows, layer.out_features), state)
                out = torch.mm(out, layer.weight.t(), out=dst) if layer.bias is None else torch.addmm(layer.bias, out, layer.weight.t(), out=dst)
            else:
                out = layer(out)
        return out

    def successors(self, table: torch.Tensor, state: torch.Tensor, actions: torch.Tensor, scratch: ScratchMemory | None = None) -> torch.Tensor:
        """Mean next states of every (state, action) pair: ``state [..., L]``, ``actions [..., k]`` -> ``[..., k, L]``.

        ``table`` is :meth:`action_table` of the embeddings indexed by ``actions``. With ``scratch``
        the result lives in its memory (overwritten by the next call with the same scratch).
        """
        out = self._layers(table, state, actions, tuple(self.net), scratch).view(*actions.shape, -1)
        mean = out[..., : self.latent_dim] if self.learned_variance else out
        if self.residual:
            mean = mean + state.unsqueeze(-2)
        return mean

    def goal_offset(self, goal: torch.Tensor) -> torch.Tensor | None:
        """``b - x_g`` of the last linear layer ``x' = W r + b`` (``-x_g`` without a bias), for :meth:`goal_offsets`;
        None when T does not end in a linear layer (its successors are not formed goal-relative).

        It does not change along a search: compute it once and pass it to :meth:`goal_offsets`.
        """
        net = self.net
        if len(net) < 2 or type(net[-1]) is not nn.Linear:
            return None
        bias = net[-1].bias
        return -goal if bias is None else bias[: self.latent_dim] - goal

    def goal_offsets(self, table: torch.Tensor, state: torch.Tensor, actions: torch.Tensor, goal: torch.Tensor,
                     scratch: ScratchMemory | None = None, goal_offset: torch.Tensor | None = None) -> tuple[torch.Tensor, bool]:
        """``(values [..., k, L], goal_relative)``: the successors minus ``goal`` if ``goal_relative``, else the successors.

        With a last linear layer ``x' = W r + b`` the offset ``b - x_g`` (:meth:`goal_offset` of ``goal``,
        or given as ``goal_offset``) is added to ``W r`` in place, so the candidates' states are never written
        twice (and a learned variance is not computed).
        """
        layers = tuple(self.net)
        if len(layers) < 2 or type(layers[-1]) is not nn.Linear:
            return self.successors(table, state, actions, scratch), False
        latent, last = self.latent_dim, layers[-1]
        out = self._layers(table, state, actions, layers[:-1], scratch)
        offset = self.goal_offset(goal) if goal_offset is None else goal_offset
        if self.residual:
            offset = offset + state.unsqueeze(-2)
        values = torch.mm(out, last.weight[:latent].t(), out=_out(scratch, "T_last", (out.shape[0], latent), state))
        return values.view(*actions.shape, latent).add_(offset), True  # x' - x_g


class GRU(nn.Module):
    """``torch.nn.GRU`` (batch first, with biases, one direction, no dropout) in linear algebra, vmappable.

    Parameters ``weight_ih_l{k}`` ``[3H, in]``, ``weight_hh_l{k}`` ``[3H, H]``, ``bias_ih_l{k}``,
    ``bias_hh_l{k}`` ``[3H]`` as ``nn.GRU``'s (so its state dicts load), initialised the same way
    (``U(-1/√H, 1/√H)`` in the same order, so a seed gives the same weights), with its equations
    (``r, z = σ(W_i x + b_i + W_h h + b_h)``, ``n = tanh(W_in x + b_in + r (W_hn h + b_hn))``,
    ``h' = n + z (h - n)``). ``forward`` has ``nn.GRU``'s call form; :meth:`step` advances one step
    for any batch shape (the hidden state ``[..., num_layers, H]`` broadcasts against the input).

    Examples:
        >>> _ = torch.manual_seed(0); mine = GRU(5, 4, num_layers=2)
        >>> _ = torch.manual_seed(0); ref = nn.GRU(5, 4, num_layers=2, batch_first=True)
        >>> all(torch.equal(p, q) for p, q in zip(mine.parameters(), ref.parameters()))  # the same initial weights
        True
        >>> x = torch.randn(3, 6, 5)
        >>> torch.allclose(mine(x)[0], ref(x)[0], atol=1e-6)
        True
    """

    batch_first = True
    bias = True
    bidirectional = False
    dropout = 0.0

    def __init__(self, input_size: int, hidden_size: int, num_layers: int = 1):
        super().__init__()
        self.input_size, self.hidden_size, self.num_layers = int(input_size), int(hidden_size), int(num_layers)
        gates = 3 * self.hidden_size
        for layer in range(self.num_layers):
            width = self.input_size if layer == 0 else self.hidden_size
            setattr(self, f"weight_ih_l{layer}", nn.Parameter(torch.empty(gates, width)))
            setattr(self, f"weight_hh_l{layer}", nn.Parameter(torch.empty(gates, self.hidden_size)))
            setattr(self, f"bias_ih_l{layer}", nn.Parameter(torch.empty(gates)))
            setattr(self, f"bias_hh_l{layer}", nn.Parameter(torch.empty(gates)))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.hidden_size)
        for weight in self.parameters():
            nn.init.uniform_(weight, -bound, bound)

    def layer(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(weight_ih, weight_hh, bias_ih, bias_hh)`` of layer ``k``."""
        return (getattr(self, f"weight_ih_l{k}"), getattr(self, f"weight_hh_l{k}"),
                getattr(self, f"bias_ih_l{k}"), getattr(self, f"bias_hh_l{k}"))

    def cell(self, k: int, x: torch.Tensor, h: torch.Tensor | None) -> torch.Tensor:
        """Layer ``k``'s next hidden state for input ``x [..., in]`` and hidden ``h [..., H]`` (None: zeros)."""
        w_ih, w_hh, b_ih, b_hh = self.layer(k)
        i_r, i_z, i_n = F.linear(x, w_ih, b_ih).chunk(3, -1)
        h_r, h_z, h_n = (b_hh if h is None else F.linear(h, w_hh, b_hh)).chunk(3, -1)
        r = torch.sigmoid(h_r + i_r)
        z = torch.sigmoid(h_z + i_z)
        n = torch.tanh(i_n + h_n * r)
        return n - z * n if h is None else (h - n) * z + n

    def step(self, x: torch.Tensor, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: ``x [..., in]``, ``hidden [..., layers, H]`` (None: zeros) -> ``(output [..., H], next hidden [..., layers, H])``."""
        states = []
        for k in range(self.num_layers):
            x = self.cell(k, x, None if hidden is None else hidden[..., k, :])
            states.append(x)
        return x, torch.stack(states, -2)

    def forward(self, input: torch.Tensor, hx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``nn.GRU(batch_first=True)``'s form: ``input [B, S, in]``, ``hx [layers, B, H]`` -> ``(output [B, S, H], h_n [layers, B, H])``."""
        hidden = None if hx is None else hx.transpose(0, 1)
        outputs = []
        for t in range(input.shape[1]):
            out, hidden = self.step(input[:, t], hidden)
            outputs.append(out)
        return torch.stack(outputs, 1), hidden.transpose(0, 1)

    def extra_repr(self) -> str:
        return f"{self.input_size}, {self.hidden_size}, num_layers={self.num_layers}, batch_first=True"


@dataclass
class PriorTables:
    """What :meth:`ConjugateDynamics.prepare` precomputes for a search (views of P's weights, and two tables)."""

    prev_table: torch.Tensor  # ā_prev projected by the first GRU layer's input weights, + biases: [A', 3H]
    biases: list  # per GRU layer: b_ih with b_hh's r, z parts folded in [3H]
    state_weight: torch.Tensor | None = None  # W_x of the first layer, transposed [L, 3H]
    goal_weight: torch.Tensor | None = None  # W_g of the first layer, transposed [L, 3H] (None: P ignores the goal)
    input_weights: list = field(default_factory=list)  # per layer k > 0: W_ih transposed [H, 3H] (index k - 1)
    hidden_rz: list = field(default_factory=list)  # per layer: W_hh's r, z rows, transposed [H, 2H]
    hidden_n: list = field(default_factory=list)  # per layer: W_hh's n rows, transposed [H, H]
    hidden_n_bias: list = field(default_factory=list)  # per layer: b_hh's n part [H]


class ConjugateDynamics(nn.Module):
    """P: a GRU over ``[x_t, ā_{t-1}, x_g]`` with a linear head to action logits (module docstring)."""

    def __init__(
        self,
        latent_dim: int = 128,
        action_dim: int = 128,
        num_actions: int = 105,
        hidden_size: int = 128,
        num_layers: int = 2,
        use_goal: bool = True,
    ):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.action_dim = int(action_dim)
        self.use_goal = bool(use_goal)
        self.hidden_size = int(hidden_size)
        self.num_layers = int(num_layers)
        in_dim = latent_dim + action_dim + (latent_dim if use_goal else 0)
        self.gru = GRU(in_dim, hidden_size, num_layers=num_layers)
        self.head = nn.Linear(hidden_size, num_actions)

    def initial_hidden(self, batch_shape: torch.Size, device=None, dtype=None) -> torch.Tensor:
        """Zeros of shape ``[*batch_shape, num_layers, hidden]``."""
        return torch.zeros(*batch_shape, self.num_layers, self.hidden_size, device=device, dtype=dtype)

    def step(
        self,
        state: torch.Tensor,
        prev_action_embedding: torch.Tensor,
        goal_state: torch.Tensor | None,
        hidden: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: returns ``(logits [..., A], next hidden [..., num_layers, hidden])``."""
        parts = [state, prev_action_embedding]
        if self.use_goal:
            if goal_state is None:
                raise ValueError("this action prior is goal-conditioned: goal_state is required")
            parts.append(goal_state)
        out, next_hidden = self.gru.step(torch.cat(parts, dim=-1), hidden)
        return self.head(out), next_hidden

    def forward(self, state, prev_action_embedding, goal_state=None, hidden=None):
        """:meth:`step` (so that ``torch.func.functional_call`` can call P)."""
        return self.step(state, prev_action_embedding, goal_state, hidden)

    # planning kernels ------------------------------------------------------------------------------
    def prepare(self, prev_embeddings: torch.Tensor) -> PriorTables | None:
        """The previous-action term of the first GRU layer for every row of ``prev_embeddings [A', L_a]``, the biases
        and the weight views the step uses.

        None when this module cannot be factorised (a subclass with another ``step``, another GRU).
        """
        if type(self).step is not ConjugateDynamics.step or type(self.gru) is not GRU or prev_embeddings.shape[-1] != self.action_dim:
            return None
        gru, size, latent = self.gru, self.hidden_size, self.latent_dim
        tables = PriorTables(None, [])
        for k in range(gru.num_layers):
            w_ih, w_hh, b_ih, b_hh = gru.layer(k)
            bias = b_ih.clone()
            bias[: 2 * size] += b_hh[: 2 * size]  # r, z see b_ih + b_hh only as a sum
            tables.biases.append(bias)
            if k > 0:
                tables.input_weights.append(w_ih.t())
            tables.hidden_rz.append(w_hh[: 2 * size].t())
            tables.hidden_n.append(w_hh[2 * size :].t())
            tables.hidden_n_bias.append(b_hh[2 * size :])
        w_ih = gru.weight_ih_l0
        tables.prev_table = torch.addmm(tables.biases[0], prev_embeddings, w_ih[:, latent : latent + self.action_dim].t())
        tables.state_weight = w_ih[:, :latent].t()
        tables.goal_weight = w_ih[:, latent + self.action_dim :].t() if self.use_goal else None
        return tables

    def goal_gates(self, tables: PriorTables, goal: torch.Tensor | None) -> torch.Tensor | None:
        """The goal's term ``W_g x_g`` of the first GRU layer's gates, ``[..., 3H]`` (None without a goal input).

        It does not change along a search: compute it once and pass it to :meth:`log_prior_step`.
        """
        return None if tables.goal_weight is None or goal is None else goal @ tables.goal_weight

    def log_prior_step(self, tables: PriorTables, state: torch.Tensor, prev_action: torch.Tensor, goal: torch.Tensor | None,
                       hidden: torch.Tensor | None, goal_gates: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_softmax of P's logits [..., A], next hidden [..., layers, H])`` for integer ``prev_action [...]``.

        The same as :meth:`step` on ``g(prev_action)`` (no autograd): the input ``[x, ā_prev, x_g]`` is
        split as ``W_x x + W_a ā_prev + W_g x_g``; the action term is a lookup in ``tables`` and the
        goal term is computed once per goal (``goal`` broadcasts against ``state``: ``[..., 1 or n, L]``),
        not once per beam, or given as ``goal_gates`` (:meth:`goal_gates`). ``hidden`` may have the batch
        shape of ``state`` or broadcast to it (beams that share their parent share its recurrent state:
        its ``W_hh h`` is computed once per parent).
        """
        latent, size, layers = self.latent_dim, self.hidden_size, self.num_layers
        batch = state.shape[:-1]
        gates_in = tables.prev_table.index_select(0, prev_action.reshape(-1)).addmm_(state.reshape(-1, latent), tables.state_weight)
        if self.use_goal:
            if goal_gates is None:
                goal_gates = self.goal_gates(tables, goal)
            gates_in.view(*batch, 3 * size).add_(goal_gates)  # broadcast over the beams
        rows = gates_in.shape[0]
        shared = hidden is not None and hidden.shape[:-2] != batch
        if shared and not broadcasts_to(hidden.shape[:-2], batch):
            raise ValueError(f"recurrent state of shape {tuple(hidden.shape)} does not broadcast to the beams {tuple(batch)}")
        next_hidden = torch.empty(rows, layers, size, device=state.device, dtype=state.dtype)
        two = 2 * size
        for k in range(layers):
            if k > 0:
                gates_in = torch.addmm(tables.biases[k], next_hidden[:, k - 1], tables.input_weights[k - 1])
            rz, i_n, out = gates_in[:, :two], gates_in[:, two:], next_hidden[:, k]
            if hidden is None:
                rz.sigmoid_()
                n = torch.mul(tables.hidden_n_bias[k], rz[:, :size]).add_(i_n).tanh_()  # tanh(W_in x + b_in + r b_hn)
                torch.addcmul(n, rz[:, size:], n, value=-1.0, out=out)  # n - z n
            elif shared:  # the children of a parent share its state: W_hh h once per parent, broadcast over them
                parent = hidden[..., k, :]
                flat, parents = parent.reshape(-1, size), parent.shape[:-1]
                rz.view(*batch, two).add_(torch.mm(flat, tables.hidden_rz[k]).view(*parents, two))
                h_n = torch.addmm(tables.hidden_n_bias[k], flat, tables.hidden_n[k]).view(*parents, size)
                rz.sigmoid_()
                n = torch.mul(h_n, rz[:, :size].view(*batch, size)).view(rows, size).add_(i_n).tanh_()
                torch.lerp(n.view(*batch, size), parent, rz[:, size:].view(*batch, size), out=out.view(*batch, size))
            else:
                h = hidden[..., k, :].reshape(-1, size)
                rz.addmm_(h, tables.hidden_rz[k])
                h_n = torch.addmm(tables.hidden_n_bias[k], h, tables.hidden_n[k])
                rz.sigmoid_()
                n = h_n.mul_(rz[:, :size]).add_(i_n).tanh_()  # tanh(W_in x + b_in + r (W_hn h + b_hn))
                torch.lerp(n, h, rz[:, size:], out=out)  # (1 - z) n + z h
        last = next_hidden[:, -1]
        head = self.head
        logits = F.linear(last, head.weight, head.bias) if type(head) is nn.Linear else head(last)
        log_prior = torch.log_softmax(logits, dim=-1).view(*batch, -1)
        return log_prior, next_hidden.view(*batch, layers, size)


def broadcasts_to(shape: Sequence[int], target: Sequence[int]) -> bool:
    """Whether a tensor of ``shape`` broadcasts to ``target`` (``torch.broadcast_shapes(shape, target) == target``,
    without its cost on the planners' hot path).

    Examples:
        >>> broadcasts_to((3, 1), (3, 4)), broadcasts_to((4,), (3, 4)), broadcasts_to((3, 4), (3, 1))
        (True, True, False)
    """
    return len(shape) <= len(target) and all(s == 1 or s == t for s, t in zip(reversed(shape), reversed(target)))


# T and P given as TensorDict modules --------------------------------------------------------------
class TensorDictForwardDynamics(nn.Module):
    """T's interface around a TensorDict module ``state, action_embedding -> ("next", "state")``.

    The module may also write ``("next", "state_log_var")`` (a learned variance, if it lists that key
    in its ``out_keys``). No planning kernels: the planners call it on every candidate (the slow path).
    """

    def __init__(self, module: TensorDictModuleBase, state_key="state", action_embedding_key="action_embedding",
                 next_state_key=("next", "state"), log_var_key=("next", "state_log_var")):
        super().__init__()
        self.module = module
        self.keys = (state_key, action_embedding_key, next_state_key, log_var_key)
        self.learned_variance = log_var_key in list(getattr(module, "out_keys", []))

    def forward(self, state: torch.Tensor, action_embedding: torch.Tensor) -> GaussianPrediction:
        state_key, action_key, next_key, log_var_key = self.keys
        batch = torch.broadcast_shapes(state.shape[:-1], action_embedding.shape[:-1])
        td = TensorDict({state_key: state.expand(*batch, state.shape[-1]),
                         action_key: action_embedding.expand(*batch, action_embedding.shape[-1])}, batch)
        out = self.module(td)
        return GaussianPrediction(out.get(next_key), out.get(log_var_key) if self.learned_variance else None)


class TensorDictConjugateDynamics(nn.Module):
    """P's interface around a TensorDict module
    ``state, prev_action_embedding, goal_state, recurrent_state -> action_logits, ("next", "recurrent_state")``.

    ``recurrent_shape`` is P's recurrent state ``(num_layers, hidden)``; a step without one starts from
    zeros. No planning kernels: the planners call it on every beam (the slow path).
    """

    def __init__(self, module: TensorDictModuleBase, recurrent_shape: tuple[int, int], state_key="state",
                 prev_action_embedding_key="prev_action_embedding", goal_key="goal_state",
                 recurrent_state_key="recurrent_state", logits_key="action_logits"):
        super().__init__()
        self.module = module
        self.num_layers, self.hidden_size = (int(v) for v in recurrent_shape)
        self.keys = (state_key, prev_action_embedding_key, goal_key, recurrent_state_key, logits_key)

    def initial_hidden(self, batch_shape: torch.Size, device=None, dtype=None) -> torch.Tensor:
        return torch.zeros(*batch_shape, self.num_layers, self.hidden_size, device=device, dtype=dtype)

    def step(self, state, prev_action_embedding, goal_state, hidden=None):
        state_key, prev_key, goal_key, hidden_key, logits_key = self.keys
        batch = torch.broadcast_shapes(state.shape[:-1], prev_action_embedding.shape[:-1])
        if hidden is None:
            hidden = self.initial_hidden(batch, device=state.device, dtype=state.dtype)
        entries = {state_key: state, prev_key: prev_action_embedding, hidden_key: hidden}
        if goal_state is not None:
            entries[goal_key] = goal_state
        td = TensorDict({k: v.expand(*batch, *v.shape[v.ndim - (2 if k == hidden_key else 1):]) for k, v in entries.items()}, batch)
        out = self.module(td)
        return out.get(logits_key), out.get(("next", hidden_key))

    def forward(self, state, prev_action_embedding, goal_state=None, hidden=None):
        return self.step(state, prev_action_embedding, goal_state, hidden)


def as_forward_dynamics(module: nn.Module) -> nn.Module:
    """``module`` as T: a TensorDict module (keys in the module docstring) is wrapped in
    :class:`TensorDictForwardDynamics`; any other module must already be called as
    ``T(state, action_embedding) -> GaussianPrediction``. Use: ``ddn.forward_dynamics = as_forward_dynamics(my_t)``."""
    return TensorDictForwardDynamics(module) if isinstance(module, TensorDictModuleBase) else module


def as_conjugate_dynamics(module: nn.Module, recurrent_shape: tuple[int, int] | None = None) -> nn.Module:
    """``module`` as P: a TensorDict module is wrapped in :class:`TensorDictConjugateDynamics` (which needs
    ``recurrent_shape``); any other module must offer ``step``, ``initial_hidden``, ``num_layers`` and
    ``hidden_size``. Use: ``ddn.conjugate_dynamics = as_conjugate_dynamics(my_p, (layers, hidden))``."""
    if isinstance(module, TensorDictModuleBase):
        if recurrent_shape is None:
            raise ValueError("as_conjugate_dynamics: a TensorDict module needs recurrent_shape=(num_layers, hidden)")
        return TensorDictConjugateDynamics(module, recurrent_shape)
    return module
