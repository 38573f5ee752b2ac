"""Planning queries from window batches: the start and goal of each window (and the start's frames).

Training-time validation and evaluation build their queries here, so a system sees the same inputs
in both (UAAA, for one, reads the start's frames when the data keep them).

:func:`offline_rl_entries` gives a window batch what TorchRL's offline-RL losses read besides the
transitions (``DQNLoss``, ``DiscreteCQLLoss``, ``DiscreteIQLLoss``): ``("next", "reward")`` and the
next-step copies of the entries a goal-conditioned value network reads. The reward is the sparse
goal-reaching one: :data:`STEP_REWARD` (-1) per step, :data:`GOAL_REWARD` (0) on the step that reaches
the goal (the window's last: its next observation is the goal observation), so a window's return is
``-(T - 1)`` and a value is minus the steps still to go before the last one. The step that reaches the
goal is the terminal one (``("next", "terminated")``, as ``done``: no bootstrapping past it).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> batch = TensorDict({"observation": torch.zeros(2, 3, 4), "goal_observation": torch.ones(2, 3, 4)}, [2, 3])
    >>> query = planning_query(batch)
    >>> query.batch_size, sorted(query.keys())
    (torch.Size([2]), ['goal_observation', 'observation'])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["GOAL_REWARD", "OFFLINE_RL_KEYS", "OPTIONAL_QUERY_KEYS", "STEP_REWARD", "offline_rl_entries", "planning_query",
           "start_entry"]

#: ``("next", "reward")`` of a window step that does not reach the goal, and of the one that does
STEP_REWARD, GOAL_REWARD = -1.0, 0.0
#: the entries :func:`offline_rl_entries` adds to a window batch
OFFLINE_RL_KEYS = (("next", "reward"), ("next", "goal_observation"), ("next", "prev_action"), ("next", "step_count"))

#: per-window inputs passed on to ``plan`` when the data have them (the start's frames, for UAAA)
OPTIONAL_QUERY_KEYS = ("observation_frames",)


def start_entry(key: str) -> str:
    """The window-batch entry that holds ``key`` of the window's start alone, expanded over the steps
    (``CrossTaskPlanning(batch_frames="start")``: ``start_observation_frames``).

    Examples:
        >>> start_entry("observation_frames")
        'start_observation_frames'
    """
    return f"start_{key}"


def planning_query(batch, extra_keys=()) -> TensorDict:
    """``[B]`` query of a ``[B, T]`` window batch: step 0's ``observation`` and ``goal_observation``,
    the :data:`OPTIONAL_QUERY_KEYS` the batch has, and ``extra_keys`` (``"_gt"``: the actions)."""
    td = TensorDict(
        {"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]},
        batch_size=batch.shape[:1],
        device=batch.device,
    )
    keys = batch.keys()
    for key in OPTIONAL_QUERY_KEYS:
        if key in extra_keys:
            continue
        start = start_entry(key)  # a batch that carries the start's frames alone (batch_frames="start")
        if start in keys:
            td[key] = batch[start][:, 0]
        elif key in keys:
            td[key] = batch[key][:, 0]
    for key in extra_keys:  # used by tests (oracles) and by systems that need more than start and goal
        td[key] = batch["action"] if key == "_gt" else batch[key][:, 0]
    return td


def offline_rl_entries(goal_observation, action, step_count, last) -> dict:
    """The :data:`OFFLINE_RL_KEYS` of a ``[B, T]`` window batch (see the module doc), computed on the fly.

    ``last`` is the ``[B, T, 1]`` mask of the window's last step (``("next", "done")``); the next-step
    goal is the same tensor (no copy), ``("next", "prev_action")`` is the action taken and
    ``("next", "step_count")`` is ``step_count + 1``.

    Examples:
        >>> last = torch.tensor([[False, False, True]]).unsqueeze(-1)
        >>> out = offline_rl_entries(torch.zeros(1, 3, 2), torch.tensor([[4, 1, 2]]), torch.arange(3)[None], last)
        >>> out["next", "reward"].squeeze(-1).tolist(), out["next", "step_count"].tolist()
        ([[-1.0, -1.0, 0.0]], [[1, 2, 3]])
    """
    reward = torch.full(last.shape, STEP_REWARD, dtype=torch.float32, device=last.device)
    reward = reward.masked_fill(last, GOAL_REWARD)
    return {
        ("next", "reward"): reward,
        ("next", "goal_observation"): goal_observation,
        ("next", "prev_action"): action,
        ("next", "step_count"): step_count + 1,
    }
