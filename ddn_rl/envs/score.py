"""The plan score: one definition for the latent env's reward and the planners' ranking.

A plan (or partial plan) whose newest state is ``x`` scores, higher is better,
``-w · ||x - x_g||² + λ · Σ_t log P(a_t | …)``. :class:`~ddn_rl.envs.LatentPlanningEnv`'s default
reward is this score of the partial plan after each step with ``w = 1``, ``λ = 0``;
:class:`~ddn_rl.planners.LatentSearch` ranks beams by it with its ``w`` (1, or ``1 / (2 σ²_r)`` for the
likelihood score) and ``λ`` (``prior_weight``).

Examples:
    >>> import torch
    >>> plan_score(torch.tensor([4.0, 1.0])).tolist()
    [-4.0, -1.0]
    >>> plan_score(torch.tensor([4.0]), torch.tensor([-2.0]), distance_weight=0.5, prior_weight=1.0).tolist()
    [-4.0]
"""

from __future__ import annotations

import torch

__all__ = ["plan_score"]


def plan_score(sq_distance: torch.Tensor, log_prior: torch.Tensor | None = None, distance_weight: float = 1.0,
               prior_weight: float = 0.0, inplace: bool = False) -> torch.Tensor:
    """``-distance_weight · sq_distance + prior_weight · log_prior`` (``log_prior`` is needed when ``prior_weight ≠ 0``).

    ``sq_distance`` is ``||x - x_g||²`` of the plans' newest states, ``log_prior`` their ``Σ log P``;
    with ``inplace`` ``sq_distance`` is overwritten (the planners' scratch memory).
    """
    if distance_weight == 0.0:
        return torch.zeros_like(sq_distance) if log_prior is None else prior_weight * log_prior
    score = sq_distance.mul_(-distance_weight) if inplace else sq_distance * -distance_weight
    if prior_weight != 0.0:
        score = score + prior_weight * log_prior
    return score
