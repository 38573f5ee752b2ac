"""Planning with an unknown horizon: plan every length in ``[t_min, t_max]``, then choose one per query.

A fixed-horizon system plans one length (``td["horizon"]``). :func:`plan_every_length` asks it for each
length ``T`` of a range and keeps, per query and length, the best plan and what the system says about
it; :func:`choose_length` then picks a length per query by a **rule** (docs/variable_horizon.md):

- ``likelihood`` (DDN, T and P): the plan's log-likelihood under the model,
  ``Σ log P + log N(x_g; x̂_T, σ²_T I)`` with the Gaussian's normaliser, ``σ²_T`` being T's
  per-dimension error at the goal after ``T`` true steps, calibrated on validation windows of ``T``
  steps (:func:`~ddn_rl.planners.calibration.calibrate_goal_variance`). The normaliser
  ``-(L/2) log 2πσ²_T`` is what makes lengths comparable: a longer rollout is less certain, so the
  same distance to the goal is likelier for it;
- ``log_prob`` (P alone, ``ddn_no_t``): ``Σ log P`` of the plan — P has no stop action, so every
  further step only lowers it; with ``+prior`` the log of the training split's share of windows of
  each length is added (each rule's ``+prior`` variant does the same), the only length information P alone has;
- ``epsilon`` (DDN with T): stop at the shortest ``T`` whose predicted end ``x̂_T`` is within ``ε``
  of the goal (per-dimension mean squared distance), else the closest; ``ε`` calibrated on validation
  windows (:func:`~ddn_rl.planners.calibration.calibrate_stop_epsilon`);
- ``epsilon_relative`` (DDN with T): the same with the distance in units of T's own error at that
  length, ``‖x̂_T − x_g‖² / (L σ²_T)``: a longer rollout is allowed to end as much farther from the goal
  as T's rollouts of true plans of that length do;
- ``nearest`` (retrieval): the length of the nearest training window over the indexes of every length
  (the largest ``plan_score``, minus the distance);
- ``learned_stop`` (DDN, T and P, or P alone): the plan's log-probability with a learned end token,
  ``Σ log P + log p(stop at T) + Σ_{t<T} log(1 − p(stop at t))``, the stop probabilities from a
  :class:`~ddn_rl.modules.length_heads.StopHead` read along the plan (``stop_head``): P's joint
  probability of the actions *and* of ending after the last one;
- ``length_head`` (any system): the most likely length under a
  :class:`~ddn_rl.modules.length_heads.LengthHead` (a classifier of the number of steps from the start and
  goal observations, ``length_head``), whatever the plans.

For DDN each length is planned with its own calibration (``goal_variances[T]``, swapped into the
network while that length is searched, :func:`~ddn_rl.planners.calibration.goal_variance_in_use`).
:class:`VariableHorizonPlanner` puts the two steps behind the planning contract.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.systems import build_system
    >>> ddn = build_system("ddn", obs_dim=6, num_actions=4, horizon=3,
    ...                    config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    >>> td = TensorDict({"observation": torch.randn(5, 6), "goal_observation": torch.randn(5, 6)}, [5])
    >>> found = plan_every_length(ddn, td, [2, 3, 4])
    >>> found.plans.shape, found.log_prob.shape, found.distance.shape, int(found.plans[0, 0, 2])
    (torch.Size([5, 3, 4]), torch.Size([5, 3]), torch.Size([5, 3]), -1)
    >>> choose_length(found, "epsilon", epsilon=0.0).shape  # ε = 0: the closest end
    torch.Size([5])
    >>> planner = VariableHorizonPlanner(ddn, [2, 3, 4], rule="log_prob")
    >>> out = planner.plan(td)
    >>> out["plan"].shape, bool((out["plan_length"] == 2).all())  # Σ log P alone: the shortest plan
    (torch.Size([5, 4]), True)
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDictBase

from ddn_rl.planners.calibration import goal_variance_in_use, stop_index
from ddn_rl.planners.search import PlanningInputError

__all__ = ["LENGTH_RULES", "STOP_RULES", "LengthCandidates", "VariableHorizonPlanner", "check_lengths", "choose_length", "length_log_prior",
           "length_scores", "parse_rule", "plan_every_length", "stop_distance"]

#: the length rules and what each needs from the plans of every length (module docstring)
LENGTH_RULES = {
    "likelihood": ("log_prob", "distance"),
    "log_prob": ("log_prob",),
    "epsilon": ("distance",),
    "epsilon_relative": ("distance",),
    "nearest": ("score",),
    "learned_stop": ("log_prob", "stop_log_prob"),
    "length_head": ("length_log_prob",),
}
#: the stopping rules: the first length within a threshold (the others: the best score)
STOP_RULES = ("epsilon", "epsilon_relative")
#: the rules whose score a length prior can be added to (scores in nats)
PRIOR_RULES = ("likelihood", "log_prob")
#: what each need is, in error messages
NEEDS = {"log_prob": "Σ log P of its plans (an action prior P)", "distance": "T's predicted states (forward dynamics)",
         "score": "a plan score (plan_score)", "stop_log_prob": "a learned stop (stop_head: a StopHead fitted on its DDN)",
         "length_log_prob": "a length head (length_head: a LengthHead fitted on windows of several lengths)"}


def check_lengths(lengths: Sequence[int], name: str = "lengths") -> tuple[int, ...]:
    """Plan lengths: distinct integers >= 1, returned ascending.

    Examples:
        >>> check_lengths([4, 3])
        (3, 4)
        >>> check_lengths([3, 3])
        Traceback (most recent call last):
        ...
        ddn_rl.planners.search.PlanningInputError: lengths: expected distinct integers >= 1, got [3, 3]
    """
    values = list(lengths)
    if not values or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values) or len(set(values)) != len(values):
        raise PlanningInputError(f"{name}: expected distinct integers >= 1, got {values}")
    return tuple(sorted(values))


def parse_rule(rule: str) -> tuple[str, bool]:
    """``"likelihood+prior"`` -> ``("likelihood", True)``; unknown rules and priors that cannot apply raise.

    Examples:
        >>> parse_rule("log_prob+prior"), parse_rule("nearest")
        (('log_prob', True), ('nearest', False))
    """
    name, _, suffix = str(rule).partition("+")
    if name not in LENGTH_RULES or suffix not in ("", "prior"):
        raise PlanningInputError(f"length rule {rule!r}: expected one of {list(LENGTH_RULES)}, optionally with '+prior'")
    if suffix and name not in PRIOR_RULES:
        raise PlanningInputError(f"length rule {rule!r}: a length prior adds to a log-likelihood; only {list(PRIOR_RULES)} take '+prior'")
    return name, bool(suffix)


def length_log_prior(counts: Mapping[int, int], lengths: Sequence[int]) -> torch.Tensor:
    """``[L]`` log-shares of each length among ``counts`` (e.g. the training split's windows per length).

    Examples:
        >>> length_log_prior({3: 30, 4: 10}, [3, 4]).exp().tolist()
        [0.75, 0.25]
    """
    values = torch.tensor([float(counts.get(t, 0)) for t in lengths], dtype=torch.float64)
    if not bool((values > 0).all()):
        raise PlanningInputError(f"length prior: every length needs windows, got counts {dict(counts)} for lengths {list(lengths)}")
    return (values / values.sum()).log().float()


@dataclass
class LengthCandidates:
    """Each query's best plan of every length (``lengths`` ascending) and what the system says about it.

    ``plans [B, L, t_max]`` int64, ``-1`` past each length; ``log_prob [B, L]``: ``Σ log P`` of each plan
    (None without P); ``distance [B, L]``: ``‖x̂_T − x_g‖² / latent_dim`` of its predicted end (None
    without T); ``score [B, L]``: the system's ``plan_score`` (None if it gives none); ``latent_dim``;
    ``stop_log_prob [B, L]``: ``log p(length = T)`` of each plan under a learned stop (None without one);
    ``length_log_prob [B, L]``: the length head's log-probability of each length (None without one).
    """

    lengths: tuple[int, ...]
    plans: torch.Tensor
    log_prob: torch.Tensor | None = None
    distance: torch.Tensor | None = None
    score: torch.Tensor | None = None
    latent_dim: int | None = None
    stop_log_prob: torch.Tensor | None = None
    length_log_prob: torch.Tensor | None = None

    def plan_at(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(plans [B, t_max], lengths [B])`` of the chosen length index per query."""
        index = index.to(self.plans.device).long()
        lengths = torch.tensor(self.lengths, device=self.plans.device)
        return self.plans[torch.arange(self.plans.shape[0], device=self.plans.device), index], lengths[index]


def _system_for(systems, length: int):
    if isinstance(systems, Mapping):
        if length not in systems:
            raise PlanningInputError(f"no system for plan length {length}; the systems are for lengths {sorted(systems)}")
        return systems[length]
    return systems


def _uses_dynamics(system, length: int) -> bool:
    """Whether ``system`` rolls T out for a plan (a DDN system planned in a mode with T)."""
    ddn = getattr(system, "ddn", None)
    if ddn is None or getattr(ddn, "forward_dynamics", None) is None:
        return False
    planner = system.planner(length) if hasattr(system, "planner") else None
    return bool(getattr(getattr(planner, "search", None), "uses_dynamics", True))


@torch.no_grad()
def plan_every_length(systems, td: TensorDictBase, lengths: Sequence[int],
                      goal_variances: Mapping[int, torch.Tensor] | None = None, stop_head=None,
                      length_head=None) -> LengthCandidates:
    """Plan the ``[B]`` queries of ``td`` (``observation``, ``goal_observation``) once for every length.

    ``systems``: one system that plans any length (``td["horizon"]``: DDN, its ablations, diffusion) or
    ``{length: system}`` (retrieval: one index per length). ``goal_variances``: ``{T: σ²_r [T]}`` for a
    DDN, used while length ``T`` is searched (and by the ``likelihood`` rule). ``stop_head``: a
    :class:`~ddn_rl.modules.length_heads.StopHead` fitted on the system's DDN, read along each plan
    (``stop_log_prob``); ``length_head``: a :class:`~ddn_rl.modules.length_heads.LengthHead` of these
    lengths (``length_log_prob``).
    """
    lengths = check_lengths(lengths)
    if td.batch_dims != 1 or td.batch_size[0] == 0:
        raise PlanningInputError(f"plan_every_length plans a non-empty [B] batch of queries, got batch size {tuple(td.batch_size)}")
    b, t_max = td.batch_size[0], lengths[-1]
    plans = torch.full((b, len(lengths), t_max), -1, dtype=torch.long)
    found: dict[str, list] = {"log_prob": [], "distance": [], "score": [], "stop_log_prob": []}
    latent_dim = None
    for length in lengths:
        system = _system_for(systems, length)
        query = td.select("observation", "goal_observation", *[k for k in ("observation_frames",) if k in td.keys()]).clone(False)
        query.set("horizon", torch.full((b,), length, dtype=torch.long, device=td.device))
        ddn = getattr(system, "ddn", None)
        variance = None if goal_variances is None or ddn is None else goal_variances.get(length)
        was_training = getattr(system, "training", False)
        if hasattr(system, "eval"):
            system.eval()
        try:
            with goal_variance_in_use(ddn, variance) if ddn is not None else contextlib.nullcontext():
                out = system.plan(query)
            plan = out.get("plan")
            if plan.shape != (b, length):
                raise PlanningInputError(f"{type(system).__name__}.plan returned plans of shape {tuple(plan.shape)} for length {length}")
            plans[:, lengths.index(length), :length] = plan.to("cpu").long()
            keys = out.keys()
            found["log_prob"].append(out.get("plan_log_prob").to("cpu").float() if "plan_log_prob" in keys else None)
            found["score"].append(out.get("plan_score").to("cpu").float() if "plan_score" in keys else None)
            distance = None
            if "plan_states" in keys and _uses_dynamics(system, length):
                end = out.get("plan_states")[:, -1]
                goal = ddn.encode(td.get("goal_observation").to(end.device))
                latent_dim = int(end.shape[-1])
                distance = ((end - goal).pow(2).sum(-1) / latent_dim).to("cpu").float()
            found["distance"].append(distance)
            found["stop_log_prob"].append(None if stop_head is None else _stop_log_prob(system, stop_head, td, plan))
        finally:
            if was_training:
                system.train()
    stacked = {k: torch.stack(v, dim=1) if all(x is not None for x in v) else None for k, v in found.items()}
    if length_head is not None:
        obs, goal = _query_observations(td, length_head)
        stacked["length_log_prob"] = length_head.log_prob_of(obs, goal, lengths).to("cpu").float()
    return LengthCandidates(lengths, plans, latent_dim=latent_dim, **stacked)


def _query_observations(td: TensorDictBase, module) -> tuple[torch.Tensor, torch.Tensor]:
    device = next(module.buffers(), torch.empty(0)).device
    return td.get("observation").to(device), td.get("goal_observation").to(device)


def _stop_log_prob(system, stop_head, td: TensorDictBase, plan: torch.Tensor) -> torch.Tensor:
    """``[B]`` ``log p(length = T)`` of the ``[B, T]`` plans under ``stop_head`` read along them on the system's DDN."""
    from ddn_rl.modules.length_heads import stop_features

    ddn = getattr(system, "ddn", None)
    if ddn is None or ddn.conjugate_dynamics is None:
        raise PlanningInputError(f"a learned stop reads P's state along the plan; {type(system).__name__} has no DDN with an action prior P")
    obs, goal = _query_observations(td, ddn)
    with torch.no_grad():
        logits = stop_head(stop_features(ddn, obs, goal, plan.to(obs.device).long()))
    return stop_head.length_log_prob(logits).to("cpu").float()


def _needed(candidates: LengthCandidates, rule: str) -> None:
    missing = [need for need in LENGTH_RULES[rule] if getattr(candidates, need) is None]
    if missing:
        raise PlanningInputError(f"length rule {rule!r} needs {' and '.join(NEEDS[m] for m in missing)}; this system gives none")


def _goal_variance(candidates: LengthCandidates, rule: str, goal_variances) -> torch.Tensor:
    """``[L]``: T's calibrated goal variance ``σ²_T`` (``σ²_r`` at ``r = 0``) of each length."""
    missing = [t for t in candidates.lengths if goal_variances is None or t not in goal_variances]
    if missing:
        raise PlanningInputError(f"length rule {rule!r} needs T's goal variance for lengths {missing} "
                                 "(calibrate_goal_variance on validation windows of each length)")
    return torch.tensor([float(torch.as_tensor(goal_variances[t]).reshape(-1)[0]) for t in candidates.lengths])


def stop_distance(candidates: LengthCandidates, rule: str, goal_variances: Mapping[int, Any] | None = None) -> torch.Tensor:
    """``[B, L]``: what a stopping rule compares with its threshold (module docstring)."""
    if rule not in STOP_RULES:
        raise PlanningInputError(f"stop_distance: rule {rule!r} is not one of {list(STOP_RULES)}")
    _needed(candidates, rule)
    if rule == "epsilon":
        return candidates.distance
    return candidates.distance / _goal_variance(candidates, rule, goal_variances)


def length_scores(candidates: LengthCandidates, rule: str, goal_variances: Mapping[int, Any] | None = None,
                  log_prior: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, L]`` scores (higher is better) of each length by ``rule`` (not a stopping rule), plus
    ``log_prior [L]`` when given."""
    if rule not in LENGTH_RULES or rule in STOP_RULES:
        raise PlanningInputError(f"length_scores: rule {rule!r} is not one of {[r for r in LENGTH_RULES if r not in STOP_RULES]}")
    _needed(candidates, rule)
    if rule == "nearest":
        scores = candidates.score.clone()
    elif rule == "log_prob":
        scores = candidates.log_prob.clone()
    elif rule == "learned_stop":
        scores = candidates.log_prob + candidates.stop_log_prob
    elif rule == "length_head":
        scores = candidates.length_log_prob.clone()
    else:
        variance = _goal_variance(candidates, rule, goal_variances)
        dim = candidates.latent_dim
        log_normal = -dim * candidates.distance / (2.0 * variance) - 0.5 * dim * torch.log(2.0 * math.pi * variance)
        scores = candidates.log_prob + log_normal
    if log_prior is not None:
        if log_prior.shape != (len(candidates.lengths),):
            raise PlanningInputError(f"length prior has shape {tuple(log_prior.shape)}, expected [{len(candidates.lengths)}]")
        if rule not in PRIOR_RULES:
            raise PlanningInputError(f"length rule {rule!r} takes no length prior (only {list(PRIOR_RULES)})")
        scores = scores + log_prior.to(scores)
    return scores


def choose_length(candidates: LengthCandidates, rule: str, *, goal_variances: Mapping[int, Any] | None = None,
                  epsilon: float | None = None, log_prior: torch.Tensor | None = None) -> torch.Tensor:
    """``[B]`` index into ``candidates.lengths`` chosen by ``rule`` (module docstring); ties: the shorter."""
    if rule not in LENGTH_RULES:
        raise PlanningInputError(f"length rule {rule!r} is not one of {list(LENGTH_RULES)}")
    if rule in STOP_RULES:
        if epsilon is None or not math.isfinite(float(epsilon)) or float(epsilon) < 0:
            raise PlanningInputError(f"length rule {rule!r} needs a finite epsilon >= 0 (calibrate_stop_epsilon), got {epsilon!r}")
        if log_prior is not None:
            raise PlanningInputError(f"length rule {rule!r} takes no length prior")
        return stop_index(stop_distance(candidates, rule, goal_variances), float(epsilon))
    scores = length_scores(candidates, rule, goal_variances, log_prior)
    return scores.argmax(dim=1)  # the first maximum: the shorter length


class VariableHorizonPlanner:
    """A system planned with an unknown horizon: every length of ``lengths``, one chosen by ``rule``.

    Args:
        systems: a system planning any length, or ``{length: system}`` (see :func:`plan_every_length`).
        lengths: the lengths to choose from (``[t_min … t_max]``).
        rule: a rule of :data:`LENGTH_RULES`, optionally ``"+prior"`` (``length_log_prior`` then needed).
        goal_variances: ``{T: σ²_r [T]}`` (DDN; needed by ``likelihood``).
        epsilon: the threshold of a stopping rule (``epsilon``, ``epsilon_relative``).
        length_log_prior: ``[L]`` log-shares of the lengths (:func:`length_log_prior`).
        stop_head: a :class:`~ddn_rl.modules.length_heads.StopHead` of the system's DDN (``learned_stop``).
        length_head: a :class:`~ddn_rl.modules.length_heads.LengthHead` of ``lengths`` (``length_head``).

    ``plan(td)`` writes ``plan [B, t_max]`` (``-1`` past the chosen length), ``plan_length [B]`` and
    ``plans_by_length [B, L, t_max]``.
    """

    def __init__(self, systems, lengths: Sequence[int], rule: str = "likelihood", goal_variances: Mapping[int, Any] | None = None,
                 epsilon: float | None = None, length_log_prior: torch.Tensor | None = None, stop_head=None, length_head=None):
        self.systems = systems
        self.stop_head, self.length_head = stop_head, length_head
        self.lengths = check_lengths(lengths)
        self.rule, with_prior = parse_rule(rule)
        if with_prior and length_log_prior is None:
            raise PlanningInputError(f"length rule {rule!r} needs length_log_prior (the training split's windows per length)")
        self.log_prior = length_log_prior if with_prior else None
        self.goal_variances = goal_variances
        self.epsilon = epsilon

    def plan(self, td: TensorDictBase) -> TensorDictBase:
        found = plan_every_length(self.systems, td, self.lengths, self.goal_variances, stop_head=self.stop_head,
                                  length_head=self.length_head)
        index = choose_length(found, self.rule, goal_variances=self.goal_variances, epsilon=self.epsilon, log_prior=self.log_prior)
        plan, length = found.plan_at(index)
        device = td.device
        td.set("plan", plan.to(device) if device is not None else plan)
        td.set("plan_length", length.to(device) if device is not None else length)
        td.set("plans_by_length", found.plans.to(device) if device is not None else found.plans)
        return td

