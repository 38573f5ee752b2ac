"""Planning queries from window batches: the start and goal of each window (and the start's frames).

Training-time validation and evaluation build their queries here, so a system sees the same inputs
in both (UAAA, for one, reads the start's frames when the data keep them).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> batch = TensorDict({"observation": torch.zeros(2, 3, 4), "goal_observation": torch.ones(2, 3, 4)}, [2, 3])
    >>> query = planning_query(batch)
    >>> query.batch_size, sorted(query.keys())
    (torch.Size([2]), ['goal_observation', 'observation'])
"""

from __future__ import annotations

from tensordict import TensorDict

__all__ = ["OPTIONAL_QUERY_KEYS", "planning_query"]

#: per-window inputs passed on to ``plan`` when the data have them (the start's frames, for UAAA)
OPTIONAL_QUERY_KEYS = ("observation_frames",)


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
        if key in keys and key not in extra_keys:
            td[key] = batch[key][:, 0]
    for key in extra_keys:  # used by tests (oracles) and by systems that need more than start and goal
        td[key] = batch["action"] if key == "_gt" else batch[key][:, 0]
    return td
