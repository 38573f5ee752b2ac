"""What the beam and the queue planner share: the TorchRL MPC planner contract and the outputs.

:class:`LatentMPCPlanner` is a :class:`~torchrl.modules.planners.MPCPlannerBase` handed a
:class:`~ddn_rl.envs.LatentPlanningEnv` (as TorchRL's ``CEMPlanner(env, …)`` is): the model it plans
with is ``env.ddn``, the plan length ``env.horizon``, and ``forward`` writes actions of the env's
action spec, so ``env.rollout(policy=planner)`` is receding-horizon MPC in that env.
``Planner.from_model(ddn, horizon, **options)`` builds the env (default options) for a model. The plan
score the planner ranks by is :attr:`LatentMPCPlanner.plan_score` (:mod:`ddn_rl.envs.score`), the
same definition whose gains the env pays with ``reward="plan_score"``. Subclasses implement
``_search(start, horizon)``, which returns, for the ``N`` flattened queries,

- ``plans [N, K, T]`` int64, best first; ``plan_states [N, T+1, L]`` (``x_0`` and the predicted
  states of the best plan); ``plans_score [N, K]`` (higher is better, :mod:`ddn_rl.planners.search`);
  ``plans_log_prob [N, K]`` (``Σ log P`` of each plan);
- ``root_hidden [N, layers, H]`` (P's recurrent state after the first step) or ``None``.

``plan(td)`` writes ``plan``, ``plan_states``, ``plan_score``, ``plans``, ``plans_score`` and, where P
is used, ``plan_log_prob``. ``forward(td)`` is receding-horizon MPC: it plans over the steps left to
the env's horizon (``horizon - step_count``) and returns the first action; when ``td`` carries P's
``recurrent_state`` (an env with :func:`~ddn_rl.envs.recurrent_state_primer`) the search continues
from it and P's state after the committed step is written to ``("next", "recurrent_state")``.

A planner keeps no per-call state: what one call computes travels in its return values and the
tensordict, so one planner may plan from several threads at once (tests). Changes of torch's
intra-op thread count for a search (:func:`intra_op_threads`) are counted across threads, and the
setting is restored when the last concurrent search ends.

Examples:
    >>> import torch
    >>> before = torch.get_num_threads()
    >>> with intra_op_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
"""

from __future__ import annotations

import contextlib
import threading

import torch
from tensordict import TensorDictBase
from torchrl.modules.planners import MPCPlannerBase

from ddn_rl.envs.latent import LatentPlanningEnv
from ddn_rl.planners.search import EXPANSIONS, LatentSearch, PlanningInputError, SearchStart, positive_int

__all__ = ["LatentMPCPlanner", "check_planning_env", "intra_op_threads"]

_threads_lock = threading.Lock()
_threads_state = {"depth": 0, "saved": None}


@contextlib.contextmanager
def intra_op_threads(count: int | None):
    """Run the block with ``torch.set_num_threads(count)`` (``None``: unchanged), then restore torch's setting.

    Safe when searches on several threads overlap: the setting before the first of them is restored
    when the last one ends (a plain save/restore per call would let an inner call "restore" an outer
    call's temporary value for good).
    """
    if count is None:
        yield
        return
    with _threads_lock:
        if _threads_state["depth"] == 0:
            _threads_state["saved"] = torch.get_num_threads()
        _threads_state["depth"] += 1
        torch.set_num_threads(count)
    try:
        yield
    finally:
        with _threads_lock:
            _threads_state["depth"] -= 1
            if _threads_state["depth"] == 0:
                torch.set_num_threads(_threads_state["saved"])


def check_planning_env(env, planner: str = "a latent planner") -> None:
    """Raise :class:`PlanningInputError` unless ``env`` is a :class:`~ddn_rl.envs.LatentPlanningEnv`-like env
    a latent planner can be handed: ``ddn`` and ``horizon`` attributes, the env specs, a categorical action,
    not batch-locked (as TorchRL's MPC planners need)."""
    if isinstance(env, torch.nn.Module) and hasattr(env, "num_actions") and hasattr(env, "encode"):
        raise PlanningInputError(
            f"{planner} is handed an env, not a model (as TorchRL's CEMPlanner(env, ...)): "
            f"{planner}(LatentPlanningEnv(ddn, horizon), ...), or {planner}.from_model(ddn, horizon, ...)"
        )
    missing = [name for name in ("ddn", "horizon", "action_spec", "observation_spec") if not hasattr(env, name)]
    if missing:
        raise PlanningInputError(
            f"{planner} needs a LatentPlanningEnv-like env (with ddn, horizon and the env specs); "
            f"{type(env).__name__} has no {', '.join(missing)}"
        )
    mode = getattr(env, "action_mode", "categorical")
    if mode != "categorical":
        raise PlanningInputError(
            f"{planner} writes action ids: its env needs action_mode='categorical', got {mode!r}"
        )
    if env.batch_locked:
        raise PlanningInputError(f"{planner} plans any batch of queries: its env must not be batch-locked")


class LatentMPCPlanner(MPCPlannerBase):
    """Base class of the latent-space planners (see the module docstring).

    ``env`` is a :class:`~ddn_rl.envs.LatentPlanningEnv` (or a ``TransformedEnv`` over one, with
    ``action_mode="categorical"`` and the default ``batch_size=()``); the other options are the search's
    (:class:`~ddn_rl.planners.BeamPlanner`).
    """

    def __init__(
        self,
        env,
        beam_width: int = 20,
        expand_k: int | None = None,
        prior_weight: float = 0.0,
        expansion: str = "topk",
        mode: str | None = None,
        score: str = "distance",
        goal_term: str = "every",
        action_key="action",
    ):
        check_planning_env(env, type(self).__name__)
        ddn = env.ddn
        horizon = positive_int("horizon", env.horizon)
        beam_width = positive_int("beam_width", beam_width)
        expand_k = beam_width if expand_k is None else positive_int("expand_k", expand_k)
        if expansion not in EXPANSIONS:
            raise PlanningInputError(f"expansion: {expansion!r} is not one of {list(EXPANSIONS)}")
        search = LatentSearch(ddn, mode=mode, prior_weight=prior_weight, score=score, goal_term=goal_term)
        super().__init__(env=env, action_key=action_key)
        self.search = search
        self.horizon = horizon
        self.beam_width = beam_width
        self.expand_k = min(expand_k, ddn.num_actions)
        self.expansion = expansion

    @classmethod
    def from_model(cls, ddn, horizon: int, **options):
        """The planner for ``ddn`` over ``horizon`` steps, in a default :class:`~ddn_rl.envs.LatentPlanningEnv`
        (``cls(LatentPlanningEnv(ddn, horizon), **options)``)."""
        horizon = positive_int("horizon", horizon)
        try:
            env = LatentPlanningEnv(ddn, horizon)
        except ValueError as err:
            raise PlanningInputError(str(err)) from None
        return cls(env, **options)

    @property
    def ddn(self):
        return self.env.ddn

    @property
    def plan_score(self):
        """The :class:`~ddn_rl.envs.score.PlanScore` plans are ranked by (``plan_score`` outputs are its ``S_T``);
        ``LatentPlanningEnv(ddn, T, reward="plan_score", plan_score=planner.plan_score)`` pays its gains."""
        return self.search.plan_score

    @property
    def mode(self) -> str:
        return self.search.mode

    @property
    def prior_weight(self) -> float:
        return self.search.prior_weight

    @property
    def num_expanded(self) -> int:
        """Actions expanded per node: ``expand_k``, or all ``A`` without P."""
        return self.expand_k if self.search.uses_prior else self.ddn.num_actions

    def _search(self, start: SearchStart, horizon: int) -> dict:
        raise NotImplementedError

    def _plan_threads(self, queries: int) -> int | None:
        """torch's intra-op threads while ``queries`` queries are encoded and searched (None: unchanged)."""
        return None

    # public API -----------------------------------------------------------------------------------
    def plan(self, td: TensorDictBase, horizon: int | None = None) -> TensorDictBase:
        """Plan every query of ``td`` (any batch shape ``*B``) and write the results into it.

        ``td`` holds the start (``observation`` or latent ``state``) and the goal
        (``goal_observation`` or ``goal_state``), optionally ``prev_action`` and ``recurrent_state``.
        Writes ``plan [*B, T]``, ``plan_states [*B, T+1, L]``, ``plan_score [*B]``,
        ``plans [*B, K, T]``, ``plans_score [*B, K]`` and, where P is used, ``plan_log_prob [*B]`` and
        ``plan_recurrent_state [*B, layers, H]``: P's state after its first step, which depends on the
        inputs of that step only (not on the action chosen), so a receding-horizon loop that takes a true
        step next passes it on as ``recurrent_state`` with that step as ``prev_action``.
        """
        horizon = self.horizon if horizon is None else positive_int("horizon", horizon)
        if td.batch_size.numel() == 0:
            raise PlanningInputError(f"nothing to plan: the tensordict has batch size {tuple(td.batch_size)}")
        with torch.no_grad(), intra_op_threads(self._plan_threads(td.batch_size.numel())):
            start = self.search.start(td)
            result = self._search(start, horizon)
        out = {
            "plan": result["plans"][:, 0],
            "plan_states": result["plan_states"],
            "plan_score": result["plans_score"][:, 0],
            "plans": result["plans"],
            "plans_score": result["plans_score"],
        }
        if self.search.uses_prior:
            out["plan_log_prob"] = result["plans_log_prob"][:, 0]
            if result.get("root_hidden") is not None:
                out["plan_recurrent_state"] = result["root_hidden"]
        shape = start.batch_shape
        if len(shape) != 1:  # flat queries already have td's batch shape
            out = {key: value.reshape(*shape, *value.shape[1:]) for key, value in out.items()}
        return td.update(out)

    def plan_first_action(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """MPC step: plan over the steps left to the env's horizon; ``(first action [*B], P's state after it or None)``.

        The recurrent state is ``[*B, layers, H]`` (P's state after the committed first step), None without P.
        """
        remaining = self.horizon
        steps = td.get("step_count", None)
        if steps is not None and steps.numel():
            left = self.horizon - steps.reshape(-1)
            if (left != left[0]).any():
                raise PlanningInputError("MPC planning needs the same step_count for every query of a batch")
            remaining = max(int(left[0]), 1)
        with torch.no_grad(), intra_op_threads(self._plan_threads(td.batch_size.numel())):
            start = self.search.start(td)
            result = self._search(start, remaining)
        shape = start.batch_shape
        hidden = result["root_hidden"]
        action = result["plans"][:, 0, 0].reshape(shape)
        return action, None if hidden is None else hidden.reshape(*shape, *hidden.shape[1:])

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """``MPCPlannerBase``'s contract: the first action of a plan over the steps left (:meth:`plan_first_action`)."""
        return self.plan_first_action(td)[0]

    def forward(self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs):
        """Write the MPC action (and, with ``recurrent_state`` in ``tensordict``, P's next state) into the output."""
        if "params" in kwargs or "vmap" in kwargs:
            raise ValueError("MPCPlannerBase does not currently support functional programming.")
        action, hidden = self.plan_first_action(tensordict)
        out = self._write_to_tensordict(tensordict, (self.action_spec.project(action),), tensordict_out)
        if hidden is not None and "recurrent_state" in tensordict.keys():
            out.set(("next", "recurrent_state"), hidden)
        return out
