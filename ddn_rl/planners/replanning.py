"""Receding-horizon control with any planning system: replan from each new observation, take the first step.

:class:`ReplanningPolicy` wraps an object with the planning contract (``plan(td)`` writes ``plan [B, T]``,
docs/architecture.md: DDN and its ablations, every baseline) as a TensorDict policy. It reads

- ``observation``, ``goal_observation`` ``[B, D]``: the current observation and the goal;
- ``step_count``, ``horizon`` ``[B, 1]``: the steps taken and the episode's length (an env such as
  :class:`~ddn_rl.envs.replay.WindowReplayEnv` gives both);
- ``prev_action`` ``[B]`` when present (DDN's P reads it: the action of the step just done),

plans ``horizon − step_count`` steps (the ones left) from the current observation and writes the plan's
first action to ``action``. With ``recurrent_state="carry"`` (the default) a system whose plans report P's
state after their first step (``plan_recurrent_state``: DDN and DDN w/o T) gets it back at the next step
as ``recurrent_state``, written to ``("next", "recurrent_state")`` so that ``env.rollout`` carries it: P
then runs along the true steps as it did in training (its state after step ``k`` has read ``o_k`` and
``a_{k-1}``); ``"reset"`` plans every step from P's initial state. The env must carry the entry from step to
step: wrap it with the primer :func:`ddn_rl.evaluation.closed_loop.recurrent_state_primer_for` gives
(``TransformedEnv(env, primer)``; :func:`~ddn_rl.evaluation.closed_loop.collect_closed_loop` does); an env
that drops it (after the first step the input has no ``recurrent_state``) gets a warning, once. Episodes whose steps left differ are planned in one call per distinct value;
an episode with no step left gets action 0 (a rollout stops before it asks). The plans themselves are
written to ``replanned`` ``[B, T]`` (the steps left, then ``-1``), for inspection.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> class CountUp:  # plans 0, 1, 2, ... over the horizon it is asked for
    ...     def plan(self, td):
    ...         h = int(td["horizon"].reshape(-1)[0])
    ...         return td.set("plan", torch.arange(h).expand(td.shape[0], h))
    >>> policy = ReplanningPolicy(CountUp())
    >>> td = TensorDict({"observation": torch.zeros(3, 2), "goal_observation": torch.zeros(3, 2),
    ...                  "step_count": torch.tensor([[0], [2], [3]]), "horizon": torch.tensor([[3], [3], [3]])}, [3])
    >>> out = policy(td)
    >>> out["action"].tolist(), out["replanned"].tolist()
    ([0, 0, 0], [[0, 1, 2], [0, -1, -1], [-1, -1, -1]])
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ReplanningPolicy"]

#: entries passed on to ``system.plan`` when the policy's input has them
PASSED_ON = ("prev_action",)
#: what happens to P's recurrent state between steps: passed on from the step before, or reset
RECURRENT_STATE = ("carry", "reset")


class ReplanningPolicy(TensorDictModuleBase):
    """MPC with a planning system: plan the steps left, act the first (module docstring).

    Args:
        system: anything with ``plan(td)`` (a :class:`~ddn_rl.systems.PlanningSystem`).
        action_key: where the action is written.
        plan_key: where the replanned steps are written (``None``: not written).
    """

    def __init__(self, system, action_key="action", plan_key="replanned", recurrent_state: str = "carry"):
        super().__init__()
        if not callable(getattr(system, "plan", None)):
            raise TypeError(f"ReplanningPolicy needs a planning system with plan(td), got {type(system).__name__}")
        if recurrent_state not in RECURRENT_STATE:
            raise ValueError(f"recurrent_state: expected one of {RECURRENT_STATE}, got {recurrent_state!r}")
        self.__dict__["system"] = system  # not a submodule: the policy owns no parameters
        self.action_key, self.plan_key, self.recurrent_state = action_key, plan_key, recurrent_state
        self._warned = False
        self.in_keys = ["observation", "goal_observation", "step_count", "horizon"]
        self.out_keys = [action_key] + ([plan_key] if plan_key else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in tensordict.keys():
                raise KeyError(f"ReplanningPolicy: the input has no {key!r} entry; it needs {self.in_keys}")
        if tensordict.batch_dims != 1:
            raise ValueError(f"ReplanningPolicy plans a [B] batch of episodes, got batch size {tuple(tensordict.batch_size)}")
        b = tensordict.batch_size[0]
        steps = tensordict.get("step_count").reshape(b)
        total = tensordict.get("horizon").reshape(b)
        left = total - steps
        device = steps.device
        action = torch.zeros(b, dtype=torch.int64, device=device)
        longest = max(int(total.max()), 1)
        replanned = torch.full((b, longest), -1, dtype=torch.int64, device=device)
        carry = self.recurrent_state == "carry"
        passed_on = PASSED_ON + (("recurrent_state",) if carry else ())
        next_state = tensordict.get("recurrent_state", None) if carry else None
        next_state = None if next_state is None else next_state.clone()  # rows with no step left keep theirs
        for h in sorted(set(left[left > 0].tolist())):
            rows = (left == h).nonzero().squeeze(-1)
            query = {"observation": tensordict.get("observation")[rows], "goal_observation": tensordict.get("goal_observation")[rows],
                     "horizon": torch.full((len(rows),), h, dtype=torch.int64, device=device)}
            for key in passed_on:
                if key in tensordict.keys():
                    query[key] = tensordict.get(key)[rows]
            result = self.system.plan(TensorDict(query, batch_size=[len(rows)], device=tensordict.device))
            plan = result["plan"].to(device)
            if carry and "plan_recurrent_state" in result.keys():
                if "recurrent_state" not in tensordict.keys() and bool((steps[rows] > 0).any()) and not self._warned:
                    self._warned = True
                    warnings.warn("ReplanningPolicy(recurrent_state='carry'): the env did not pass P's state on (no "
                                  "'recurrent_state' after the first step), so every replan starts from P's initial state; "
                                  "wrap the env with TransformedEnv(env, recurrent_state_primer_for(system)) "
                                  "(ddn_rl.evaluation.closed_loop) or use recurrent_state='reset'", stacklevel=2)
                state = result["plan_recurrent_state"].to(device)
                if next_state is None:
                    next_state = torch.zeros(b, *state.shape[1:], dtype=state.dtype, device=device)
                next_state[rows] = state
            if plan.shape != (len(rows), h):
                raise RuntimeError(f"{type(self.system).__name__}.plan returned plans of shape {tuple(plan.shape)} for horizon {h}")
            action[rows] = plan[:, 0].long()
            replanned[rows, :h] = plan.long()
        tensordict.set(self.action_key, action)
        if next_state is not None:
            tensordict.set(("next", "recurrent_state"), next_state)
        if self.plan_key:
            tensordict.set(self.plan_key, replanned)
        return tensordict
