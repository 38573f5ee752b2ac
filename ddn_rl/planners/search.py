"""The latent search problem every DDN planner solves: proposals, successors and the plan score.

A plan ``a_0 … a_{T-1}`` from a start ``x_0 = f(o_t)`` to a goal ``x_g = f(o_g)`` is scored, higher
is better, by

- ``mode="ddn"`` (full DDN): ``score = -w · ||x_T - x_g||² + λ · Σ_t log P(a_t | x_t, a_{t-1}, x_g)``
  with ``x_{t+1} = T(x_t, g(a_t))``; partial plans are ranked by the same formula at their newest
  state. ``score="distance"`` (the paper's ranking with ``λ = 0``): ``w = 1``.
  ``score="likelihood"``: the plan's log-likelihood under DDN, ``λ Σ log P + log N(x_g; x_T, σ²_0 I)``
  (``λ = 1`` is the likelihood), i.e. ``w = 1 / (2 σ²_r)`` where ``σ²_r`` is T's measured per-dimension
  squared error to the goal with ``r`` steps still to go (:func:`~ddn_rl.planners.calibration.calibrate_goal_variance`,
  stored in the network, ``ddn.goal_variance``); so how much the goal counts follows from T's error.
  With ``goal_term="final"`` partial plans are ranked by ``λ Σ log P`` alone and the goal enters at
  the last step; with ``"every"`` a partial plan with ``r`` steps to go is ranked with ``σ²_r``;
- ``mode="no_t"`` (w/o T, no forward dynamics): ``score = Σ_t log P(a_t | x_0, a_{t-1}, x_g)`` — the
  state never moves, so P's state input stays the start state while its recurrent state and previous
  action advance;
- ``mode="no_p"`` (w/o P, no prior): ``score = -||x_T - x_g||²``; every action is expanded (P's
  log-probabilities are replaced by the uniform ``-log A``).

The mode defaults to what the model has (no forward dynamics -> ``no_t``, no prior -> ``no_p``); a
full model can be planned with either ablation. :class:`LatentSearch` holds these three functions for
one model, so that the beam planner, the queue planner and the exhaustive reference rank plans
identically.

The score itself, its formula and its weights, is :class:`ddn_rl.envs.score.PlanScore`
(:attr:`LatentSearch.plan_score`), which the latent env's ``reward="plan_score"`` pays the gains of:
an episode's return there is the planner's ``plan_score`` of the actions taken. T and P are used only through their interface (:mod:`ddn_rl.modules.dynamics`), so a
user's own T or P plugs in.

Speed: T's first layer sees ``[x, g(a)]``, so its pre-activation splits into ``W_x x + W_a g(a)``;
the second term is precomputed for all actions once per search (``T.action_table``, in
:meth:`LatentSearch.context`), and expanding a state with ``k`` actions costs one ``W_x x`` plus ``k``
additions before the remaining layers (``T.successors``, ``T.goal_offsets``). P's GRU input
``[x, g(a_prev), x_g]`` is split the same way (``P.prepare``, ``P.log_prior_step``): the action term
is a table lookup and the goal term is computed once per goal, not per beam. These kernels are
methods of the modules that own the weight layout; they are exact (tests check them against
``ddn.transition`` and ``ddn.propose``), and a module without them is planned with its plain calls.
Where a step's ranking ignores the children's states (the likelihood score's partial plans with
``goal_term="final"``), :meth:`LatentSearch.select` keeps the survivors first and T steps only them.

Examples:
    >>> import torch
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> search = LatentSearch(ddn)
    >>> ctx = search.context()
    >>> x = torch.randn(3, 8)
    >>> nxt = search.successors(ctx, x, torch.tensor([[0, 4], [1, 2], [3, 3]]))
    >>> nxt.shape, torch.allclose(nxt[:, 1], ddn.transition(x, torch.tensor([4, 2, 3])), atol=1e-6)
    (torch.Size([3, 2, 8]), True)
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any

import torch

from ddn_rl.envs.latent import squared_distance
from ddn_rl.envs.score import GOAL_TERMS, MODES, SCORES, PlanScore
from ddn_rl.modules.dynamics import ScratchMemory, broadcasts_to
from ddn_rl.utils.finite import all_finite

__all__ = ["MODES", "EXPANSIONS", "SCORES", "GOAL_TERMS", "LatentSearch", "PlanningInputError", "SearchStart", "resolve_mode"]

#: how a beam chooses the actions it expands
EXPANSIONS = ("topk", "sample")


class PlanningInputError(ValueError):
    """Planner inputs or options that cannot be used (widths, NaN, horizon, beam width ...)."""


def resolve_mode(ddn, mode: str | None) -> str:
    """The planning mode for ``ddn``: ``mode`` if given and possible, else what the model has."""
    has_t, has_p = ddn.forward_dynamics is not None, ddn.conjugate_dynamics is not None
    if mode is None:
        return "ddn" if (has_t and has_p) else ("no_t" if has_p else "no_p")
    if mode not in MODES:
        raise PlanningInputError(f"mode: {mode!r} is not one of {list(MODES)}")
    if mode in ("ddn", "no_p") and not has_t:
        raise PlanningInputError(f"mode={mode!r} needs forward dynamics, but the model has none (w/o T)")
    if mode in ("ddn", "no_t") and not has_p:
        raise PlanningInputError(f"mode={mode!r} needs the action prior P, but the model has none (w/o P)")
    return mode


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise PlanningInputError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


@dataclass
class SearchStart:
    """The flattened queries of one search: ``[N, ...]`` tensors on the model's device."""

    state: torch.Tensor  # x_0 [N, L]
    goal: torch.Tensor  # x_g [N, L]
    prev_action: torch.Tensor  # [N] int64
    hidden: torch.Tensor | None  # P's recurrent state [N, layers, H] (None: zeros / no P)
    batch_shape: torch.Size  # the queries' batch shape (N = its product)
    generator: torch.Generator | None = None  # the draws of expansion="sample" (None: torch's global generator)


@dataclass
class SearchContext:
    """Per-search precomputations (recomputed on each search: the weights may have changed).

    ``dynamics_table`` is ``T.action_table(g(every action))`` and ``prior_tables`` is
    ``P.prepare(g(every action))`` (None: that module is planned with its plain calls);
    ``scratch`` is the memory the kernels reuse across the steps of a search (one per thread).
    """

    dynamics_table: torch.Tensor | None
    prior_tables: Any = None
    scratch: ScratchMemory = field(default_factory=ScratchMemory)

    def buffer(self, name: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
        """A scratch tensor of ``shape`` (contents undefined), reused by later calls with the same name."""
        return self.scratch.buffer(name, shape, like)


def flat_index(index: torch.Tensor, per_query: int) -> torch.Tensor:
    """``index [q, m]`` into each query's ``per_query`` items -> the same items' index into all ``q · per_query``."""
    if index.shape[0] == 1:  # one query: already flat (and no op for the interactive case)
        return index
    return index + torch.arange(0, index.shape[0] * per_query, per_query, device=index.device)[:, None]


def parent_rows(state: torch.Tensor, index: torch.Tensor, k: int) -> torch.Tensor:
    """The parents ``[q, m, L]`` (of ``state [q, n, L]``) of the children at flat ``index [q, m]``, ``k`` per parent."""
    parents = torch.div(index, k, rounding_mode="floor")
    return state.reshape(-1, state.shape[-1]).index_select(0, parents.view(-1)).view(*index.shape, state.shape[-1])


def _versions(params) -> tuple:
    return tuple((p._version, p.data_ptr(), p.device) for p in params)


def _parameter_list(module: torch.nn.Module) -> list:
    """Every parameter of ``module`` and its submodules, in a fixed order (a submodule shared by two parents once).

    A plain walk over ``_modules`` / ``_parameters``: what :meth:`LatentSearch.context` checks the weights
    with on every search, at a few microseconds instead of ``Module.parameters()``'s generators.
    """
    out, stack, seen = [], [module], set()
    while stack:
        m = stack.pop()
        if id(m) in seen:
            continue
        seen.add(id(m))
        out.extend(p for p in m._parameters.values() if p is not None)
        stack.extend(c for c in m._modules.values() if c is not None)
    return out


class LatentSearch:
    """Proposals, successors and scores of DDN's latent search (module docstring) for one model.

    Args:
        ddn: a :class:`~ddn_rl.modules.DualDynamicsNetwork`.
        mode: ``"ddn"``, ``"no_t"`` or ``"no_p"`` (default: from the model).
        prior_weight: ``λ`` of the ``ddn`` score (ignored, with a log message, by the ablations).
        score: ``"distance"`` or ``"likelihood"`` (module docstring).
        goal_term: ``"every"`` or ``"final"``: the likelihood score's goal term on partial plans.
    """

    def __init__(self, ddn, mode: str | None = None, prior_weight: float = 0.0, score: str = "distance", goal_term: str = "every"):
        self.ddn = ddn
        self.mode = resolve_mode(ddn, mode)
        try:
            #: the plan score every search function ranks by (and the env's ``reward="plan_score"`` pays)
            self.plan_score = PlanScore(ddn, self.mode, score, prior_weight, goal_term)
        except ValueError as err:
            raise PlanningInputError(str(err)) from None
        self._tables = None  # (what the weights were, (T's table, P's tables)): context()'s cache

    @property
    def prior_weight(self) -> float:
        """``λ`` of the ``ddn`` score (0 in the ablations)."""
        return self.plan_score.prior_weight

    @property
    def num_actions(self) -> int:
        return self.ddn.num_actions

    @property
    def uses_prior(self) -> bool:
        return self.mode != "no_p"

    @property
    def uses_dynamics(self) -> bool:
        return self.mode != "no_t"

    @property
    def device(self) -> torch.device:
        return next(self.ddn.parameters()).device

    def distance_weight(self, step: int, horizon: int) -> float:
        """``w`` of ``-w ||x - x_g||²`` for a partial plan of ``step + 1`` actions out of ``horizon``
        (:meth:`PlanScore.distance_weight <ddn_rl.envs.score.PlanScore.distance_weight>`; 0 for ``no_t``)."""
        return self.plan_score.distance_weight(step, horizon)

    # inputs ------------------------------------------------------------------------------------
    def start(self, td) -> SearchStart:
        """Validate and encode the queries of ``td`` (any batch shape).

        Start: ``state`` (a latent) or ``observation`` (encoded with f); goal: ``goal_state`` or
        ``goal_observation``. Optional: ``prev_action`` (default: the start token),
        ``recurrent_state`` (P's, default zeros) with ``is_init`` (True resets it).
        """
        ddn = self.ddn
        device = self.device
        keys = set(td.keys())
        start_key = "state" if "state" in keys else ("observation" if "observation" in keys else None)
        goal_key = "goal_state" if "goal_state" in keys else ("goal_observation" if "goal_observation" in keys else None)
        if start_key is None or goal_key is None:
            raise PlanningInputError(
                "planning needs a start ('observation' or 'state') and a goal ('goal_observation' or "
                f"'goal_state'); the tensordict has {sorted(map(str, keys))}"
            )
        start, goal = td.get(start_key), td.get(goal_key)
        if start_key == "observation" and goal_key == "goal_observation" and start.shape[-1:] != goal.shape[-1:]:
            raise PlanningInputError(
                f"start and goal observations differ in width: {start.shape[-1]} vs {goal.shape[-1]}"
            )
        batch_shape = td.batch_size
        tensors = []
        for key, value in ((start_key, start), (goal_key, goal)):
            latent = key in ("state", "goal_state")
            width = ddn.latent_dim if latent else ddn.obs_dim
            what = "latent" if latent else "observation"
            if value.shape[:-1] != batch_shape or value.ndim != len(batch_shape) + 1:
                raise PlanningInputError(f"{key} has shape {tuple(value.shape)}; expected {(*batch_shape, width)}")
            if value.shape[-1] != width:
                raise PlanningInputError(
                    f"{key} has width {value.shape[-1]}, but the model was built for {what} width {width}"
                )
            if not value.is_floating_point():
                raise PlanningInputError(f"{key} must be floating point, got {value.dtype}")
            if not all_finite(value):
                raise PlanningInputError(f"{key} contains NaN or inf values")
            value = value.reshape(-1, width).to(device)
            tensors.append(value if latent else ddn.encode(value))
        n = tensors[0].shape[0]
        prev = td.get("prev_action", None)
        if prev is None:
            prev = torch.full((n,), ddn.start_token, dtype=torch.long, device=device)
        else:
            prev = prev.reshape(n).to(device=device, dtype=torch.long)
            if ((prev < 0) | (prev > ddn.start_token)).any():
                raise PlanningInputError(f"prev_action must be in [0, {ddn.start_token}] (the start token)")
        hidden = None
        if self.uses_prior and "recurrent_state" in keys:
            hidden = td.get("recurrent_state").to(device)
            hidden = hidden.reshape(n, *hidden.shape[len(batch_shape):])
            is_init = td.get("is_init", None)
            if is_init is not None:
                hidden = hidden.masked_fill(is_init.reshape(n, 1, 1).to(device), 0.0)
        return SearchStart(tensors[0], tensors[1], prev, hidden, batch_shape)

    # the search functions --------------------------------------------------------------------------
    def context(self) -> SearchContext:
        """Precompute what does not depend on the queries: the action terms of T's and P's first layers.

        Each comes from the module that owns the layout (``T.action_table``, ``P.prepare``); a module
        without those methods, or that returns None, is planned with its plain calls. The tables are
        kept (without autograd) until the model's parameters change: other tensors, new values written in
        place (an optimizer step, ``load_state_dict``; their version counters) or another device. Writes
        through ``param.data``, which bypass the version counters, are not seen: call
        :meth:`clear_cache` after those. Each call returns fresh scratch memory.
        """
        params = _parameter_list(self.ddn)
        cached = self._tables
        if cached is not None:
            refs, versions, tables = cached
            if len(refs) == len(params) and all(r() is p for r, p in zip(refs, params)) and versions == _versions(params):
                return SearchContext(*tables)
        ddn = self.ddn
        with torch.no_grad():
            embeddings = ddn.embed(torch.arange(ddn.num_actions + 1, device=self.device))  # g of every action and the start token
            fd, cd = ddn.forward_dynamics, ddn.conjugate_dynamics
            table = fd.action_table(embeddings) if self.uses_dynamics and hasattr(fd, "action_table") else None
            prior = cd.prepare(embeddings) if self.uses_prior and hasattr(cd, "prepare") else None
        self._tables = ([weakref.ref(p) for p in params], _versions(params), (table, prior))
        return SearchContext(table, prior)

    def clear_cache(self) -> None:
        """Forget the tables :meth:`context` keeps (needed only after writes through ``param.data``)."""
        self._tables = None

    def goal_gates(self, ctx: SearchContext, goal: torch.Tensor):
        """P's goal term for :meth:`log_prior` (``P.goal_gates``), computed once per search; None if P has none."""
        cd = self.ddn.conjugate_dynamics
        if not self.uses_prior or ctx.prior_tables is None or not hasattr(cd, "goal_gates"):
            return None
        return cd.goal_gates(ctx.prior_tables, goal)

    def log_prior(self, ctx: SearchContext, state, prev_action, goal, hidden, goal_gates=None):
        """``log P(· | state, prev_action, goal)`` ``[..., A]`` and P's next recurrent state.

        ``state [..., L]``, ``prev_action [...]``, ``goal`` broadcastable to ``state``, ``hidden``
        ``[..., layers, H]`` broadcastable to ``state``'s batch shape (beams sharing their parent's) or
        None (zeros); ``goal_gates``: :meth:`goal_gates` of ``goal`` (optional). ``no_p``: the uniform
        ``-log A`` and no recurrent state.
        """
        if not self.uses_prior:
            shape = (*state.shape[:-1], self.num_actions)
            return torch.full(shape, -math.log(self.num_actions), device=state.device, dtype=state.dtype), None
        batch = state.shape[:-1]
        if hidden is not None and hidden.shape[:-2] != batch:
            if not broadcasts_to(hidden.shape[:-2], batch):
                raise PlanningInputError(f"recurrent state of shape {tuple(hidden.shape)} does not broadcast to the beams {tuple(batch)}")
            if ctx.prior_tables is None:
                hidden = hidden.expand(*batch, *hidden.shape[-2:])
        if ctx.prior_tables is None:  # P's plain call
            logits, next_hidden = self.ddn.propose(state, prev_action, goal.expand_as(state), hidden)
            return torch.log_softmax(logits, dim=-1), next_hidden
        cd = self.ddn.conjugate_dynamics
        if goal_gates is None:
            return cd.log_prior_step(ctx.prior_tables, state, prev_action, goal, hidden)
        return cd.log_prior_step(ctx.prior_tables, state, prev_action, goal, hidden, goal_gates=goal_gates)

    def candidates(self, log_prior: torch.Tensor, k: int, expansion: str = "topk", generator: torch.Generator | None = None):
        """The ``k`` actions each node expands, ``(actions [..., k], their log P [..., k])``.

        ``no_p`` or ``k >= A``: every action. ``topk``: P's ``k`` most likely. ``sample``: ``k``
        distinct actions drawn from P (Gumbel top-k, without replacement), with ``generator``.
        """
        num = self.num_actions
        if not self.uses_prior or k >= num:
            actions = torch.arange(num, device=log_prior.device).expand(log_prior.shape)
            return actions, log_prior
        keys = log_prior
        if expansion == "sample":
            uniform = torch.rand(log_prior.shape, device=log_prior.device, dtype=log_prior.dtype, generator=generator).clamp_(1e-20, 1.0)
            keys = log_prior - torch.log(-torch.log(uniform))
        values, actions = keys.topk(k, dim=-1, sorted=False)  # their order does not matter
        return actions, values if keys is log_prior else log_prior.gather(-1, actions)

    def successors(self, ctx: SearchContext, state: torch.Tensor, actions: torch.Tensor, reuse: bool = False) -> torch.Tensor:
        """Next states for every (state, action) pair: ``state [..., L]``, ``actions [..., k]`` -> ``[..., k, L]``.

        ``no_t``: the state itself (a broadcast view). With ``reuse=True`` the result lives in the
        context's scratch memory and is overwritten by the next ``reuse=True`` call (the beam search
        copies the survivors out before that; it saves an allocation of every candidate per step).
        """
        if not self.uses_dynamics:
            return state.unsqueeze(-2).expand(*actions.shape, state.shape[-1])
        fd = self.ddn.forward_dynamics
        if ctx.dynamics_table is None:  # T's plain call
            expanded = state.unsqueeze(-2).expand(*actions.shape, state.shape[-1])
            return fd(expanded, self.ddn.embed(actions)).mean
        return fd.successors(ctx.dynamics_table, state, actions, ctx.scratch if reuse else None)

    def goal_offset(self, ctx: SearchContext, goal: torch.Tensor) -> torch.Tensor | None:
        """T's goal offset for :meth:`expand` (``T.goal_offset``), computed once per search; None if T has none."""
        fd = self.ddn.forward_dynamics
        if self.mode == "no_t" or ctx.dynamics_table is None or not hasattr(fd, "goal_offset"):
            return None
        return fd.goal_offset(goal)

    def expand(self, ctx: SearchContext, state: torch.Tensor, actions: torch.Tensor, goal: torch.Tensor, cum_log_prior: torch.Tensor,
               distance_weight: float = 1.0, goal_offset: torch.Tensor | None = None):
        """Successors and plan scores of every (state, action) pair, in the context's scratch memory.

        ``state [..., L]``, ``actions [..., k]``, ``goal`` broadcastable to ``[..., k, L]``, ``cum_log_prior
        [..., k]``. Returns ``(values [..., k, L], scores [..., k], goal_relative)``: the successors are
        ``values + goal`` if ``goal_relative`` else ``values``. Same results as :meth:`successors` then
        :meth:`score`, but T's ``goal_offsets`` kernel writes ``x' - x_g`` directly where it can, so the
        candidates' states are never written twice. The values are overwritten by the next call.
        ``goal_offset``: :meth:`goal_offset` of ``goal`` (optional).
        """
        if self.mode == "no_t" or ctx.dynamics_table is None:
            states = self.successors(ctx, state, actions, reuse=True)
            return states, self.score(states, goal, cum_log_prior, ctx, distance_weight), False
        fd = self.ddn.forward_dynamics
        if goal_offset is None:
            values, goal_relative = fd.goal_offsets(ctx.dynamics_table, state, actions, goal, ctx.scratch)
        else:
            values, goal_relative = fd.goal_offsets(ctx.dynamics_table, state, actions, goal, ctx.scratch, goal_offset)
        if not goal_relative:
            return values, self.score(values, goal, cum_log_prior, ctx, distance_weight), False
        sq = torch.linalg.vector_norm(values, dim=-1).square_()
        return values, self.plan_score(sq, cum_log_prior, distance_weight, inplace=True), True

    def select(self, ctx: SearchContext, state: torch.Tensor, actions: torch.Tensor, goal: torch.Tensor,
               cum_log_prior: torch.Tensor, distance_weight: float, width: int, goal_offset: torch.Tensor | None = None) -> tuple:
        """The ``width`` best children of each query's beams: ``(scores [q, width] best first, index [q, width], states [q, width, L])``.

        ``state [q, n, L]`` are the beams, ``actions [q, n, k]`` the actions they expand with ``Σ log P``
        ``cum_log_prior [q, n, k]``, ``goal [q, 1, L]``; ``index`` is *flat*: it points into all ``q · n · k``
        children (query ``i``'s are ``i · n · k`` to ``(i + 1) · n · k - 1``), so that the beam search gathers
        with it in one ``take`` / ``index_select``; ``states`` are the chosen children's. The children are ranked
        by :meth:`score` with ``distance_weight``: ``no_t``: by ``Σ log P``, the states stay the parents';
        ``distance_weight == 0`` (the likelihood score's partial plans with ``goal_term="final"``): by ``λ Σ log P``,
        which does not depend on the children's states, so T steps only the ``width`` survivors; otherwise T
        steps and scores every child (:meth:`expand`; ``goal_offset``: :meth:`goal_offset` of ``goal[:, :, None]``).
        """
        q, n, k = actions.shape
        latent = state.shape[-1]
        if not self.uses_dynamics:
            best, index = cum_log_prior.reshape(q, -1).topk(width, dim=1)
            index = flat_index(index, n * k)
            return best, index, parent_rows(state, index, k)
        if distance_weight == 0.0:
            best, index = self.plan_score(None, cum_log_prior, 0.0).reshape(q, -1).topk(width, dim=1)
            index = flat_index(index, n * k)
            parents = parent_rows(state, index, k)
            return best, index, self.successors(ctx, parents, actions.take(index)[..., None])[..., 0, :]
        values, scores, relative = self.expand(ctx, state, actions, goal[:, :, None], cum_log_prior, distance_weight, goal_offset)
        best, index = scores.reshape(q, -1).topk(width, dim=1)
        index = flat_index(index, n * k)
        states = values.reshape(-1, latent).index_select(0, index.view(-1)).view(q, width, latent)
        if relative:
            states += goal
        return best, index, states

    def score(self, state: torch.Tensor, goal: torch.Tensor, cum_log_prior: torch.Tensor, ctx: SearchContext | None = None,
              distance_weight: float = 1.0) -> torch.Tensor:
        """The plan score (higher is better) of nodes whose newest state is ``state``.

        ``distance_weight`` is :meth:`distance_weight` of the nodes' step (0: the states do not count,
        e.g. ``no_t``). With a context, ``state - goal`` is formed in its scratch memory.
        """
        if distance_weight == 0.0 or self.mode == "no_t":
            return self.plan_score(None, cum_log_prior, 0.0)
        if ctx is None:
            sq = squared_distance(state, goal)
        else:
            shape = torch.broadcast_shapes(state.shape, goal.shape)
            diff = torch.sub(state, goal, out=ctx.buffer("difference", tuple(shape), state))
            sq = torch.linalg.vector_norm(diff, dim=-1).square_()
        return self.plan_score(sq, cum_log_prior, distance_weight, inplace=True)
