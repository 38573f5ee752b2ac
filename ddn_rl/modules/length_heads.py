"""What a planner needs to plan an unknown number of steps: a learned stop for DDN and a length classifier.

- :class:`StopHead`: ``p(stop at t)``, the probability that the goal is reached after ``t`` steps of a
  plan, read from what DDN has at step ``t`` (:func:`stop_features`): P's top-layer hidden state after
  it has read the state ``x_t``, the previous action and the goal (the state from which it would propose
  ``a_t``), the state ``x_t`` itself (T's rollout of the plan; the start state for DDN w/o T, whose P
  reads ``x_0`` at every step), the goal ``x_g`` and the step count ``t`` (one-hot). It is a binary end
  token for P: a plan of ``T`` steps ends at ``T`` with probability
  ``p(stop at T) · Π_{t<T} (1 − p(stop at t))`` (a discrete hazard model over lengths,
  :meth:`StopHead.length_log_prob`).
- :class:`LengthHead`: a classifier of the number of steps from the start and goal observations alone
  (standardised with the training windows' statistics), for any system that plans a given length.

Both are trained on windows of several lengths (:mod:`ddn_rl.training.length_heads`) with the losses of
:mod:`ddn_rl.objectives.length_heads`, on a DDN whose weights stay as they are.

Examples:
    >>> import torch
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(obs_dim=6, num_actions=4, config=DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> obs, goal, plan = torch.randn(5, 6), torch.randn(5, 6), torch.randint(0, 4, (5, 3))
    >>> features = stop_features(ddn, obs, goal, plan)
    >>> features.shape  # [B, T + 1, P's hidden + 2 latents]: steps 0 … T
    torch.Size([5, 4, 24])
    >>> head = StopHead(feature_dim=24, max_steps=6)
    >>> head(features).shape, head.length_log_prob(head(features)).shape
    (torch.Size([5, 4]), torch.Size([5]))
    >>> lengths = LengthHead(obs_dim=6, lengths=[3, 4, 5])
    >>> lengths.log_prob(obs, goal).exp().sum(-1).allclose(torch.ones(5))
    True
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["LengthHead", "StopHead", "stop_features"]


def stop_features(ddn, observation: torch.Tensor, goal_observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``[B, T + 1, H + 2L]``: at each step ``t = 0 … T`` of the plan ``actions [B, T]``, P's top-layer
    hidden state after reading ``(x_t, a_{t−1}, x_g)`` (``a_{−1}``: the start token), ``x_t`` and ``x_g``.

    ``x_t`` is T's rollout of the actions from ``f(o_0)`` (DDN) or ``f(o_0)`` at every step (w/o T).
    """
    if ddn.conjugate_dynamics is None:
        raise ValueError("stop_features: the model has no action prior P (DDN w/o P) to read a stop from")
    if actions.ndim != 2:
        raise ValueError(f"stop_features: actions must be [B, T], got {tuple(actions.shape)}")
    state, goal = ddn.encode(observation), ddn.encode(goal_observation)
    start = state
    prev = torch.full(actions.shape[:1], ddn.start_token, dtype=torch.long, device=actions.device)
    hidden = None
    out = []
    for t in range(actions.shape[1] + 1):
        _, hidden = ddn.propose(state, prev, goal, hidden)
        out.append(torch.cat([hidden[..., -1, :], state, goal], dim=-1))
        if t < actions.shape[1]:
            prev = actions[:, t]
            state = ddn.transition(state, prev) if ddn.forward_dynamics is not None else start
    return torch.stack(out, dim=1)


class StopHead(nn.Module):
    """``p(stop at t)`` from :func:`stop_features` and the step count (module docstring).

    Args:
        feature_dim: the width of :func:`stop_features` (P's hidden + 2 × latent).
        max_steps: step counts past it share its one-hot (the longest training window).
        hidden: units of the MLP's hidden layer.
    """

    def __init__(self, feature_dim: int, max_steps: int, hidden: int = 64):
        super().__init__()
        if feature_dim < 1 or max_steps < 1 or hidden < 1:
            raise ValueError(f"StopHead: sizes must be >= 1, got feature_dim={feature_dim}, max_steps={max_steps}, hidden={hidden}")
        self.feature_dim, self.max_steps, self.hidden = int(feature_dim), int(max_steps), int(hidden)
        self.net = nn.Sequential(nn.Linear(self.feature_dim + self.max_steps + 1, self.hidden), nn.ReLU(), nn.Linear(self.hidden, 1))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, T + 1]`` stop logits of steps ``0 … T`` (step 0, before any action, is never a stop)."""
        steps = torch.arange(features.shape[1], device=features.device).clamp_max(self.max_steps)
        onehot = F.one_hot(steps, self.max_steps + 1).to(features.dtype).expand(*features.shape[:-1], -1)
        return self.net(torch.cat([features, onehot], dim=-1)).squeeze(-1)

    @staticmethod
    def length_log_prob(logits: torch.Tensor) -> torch.Tensor:
        """``[B]`` ``log p(length = T)`` of plans of ``T = logits.shape[1] − 1`` steps:
        ``log p(stop at T) + Σ_{t=1}^{T−1} log(1 − p(stop at t))``.

        Examples:
            >>> StopHead.length_log_prob(torch.tensor([[0.0, 0.0, 0.0]])).exp()  # p = 1/2 at every step: (1/2)(1/2)
            tensor([0.2500])
        """
        if logits.ndim != 2 or logits.shape[1] < 2:
            raise ValueError(f"length_log_prob: expected [B, T + 1] stop logits with T >= 1, got {tuple(logits.shape)}")
        return F.logsigmoid(logits[:, -1]) + F.logsigmoid(-logits[:, 1:-1]).sum(-1)


class LengthHead(nn.Module):
    """A classifier of the number of steps (one of ``lengths``) from the start and goal observations.

    ``[o_0, o_g]`` are standardised with ``mean`` / ``std`` (:meth:`set_statistics`: the training windows'),
    then an MLP gives a logit per length.
    """

    def __init__(self, obs_dim: int, lengths: Sequence[int], hidden: int = 128):
        super().__init__()
        lengths = [int(t) for t in lengths]
        if obs_dim < 1 or hidden < 1 or len(lengths) < 2 or len(set(lengths)) != len(lengths) or min(lengths) < 1:
            raise ValueError(f"LengthHead: expected obs_dim, hidden >= 1 and >= 2 distinct lengths >= 1, got {obs_dim}, {hidden}, {lengths}")
        self.obs_dim, self.hidden, self.lengths = int(obs_dim), int(hidden), sorted(lengths)
        self.register_buffer("mean", torch.zeros(2 * self.obs_dim))
        self.register_buffer("std", torch.ones(2 * self.obs_dim))
        self.net = nn.Sequential(nn.Linear(2 * self.obs_dim, self.hidden), nn.ReLU(), nn.Linear(self.hidden, self.hidden), nn.ReLU(),
                                 nn.Linear(self.hidden, len(self.lengths)))

    def inputs(self, observation: torch.Tensor, goal_observation: torch.Tensor) -> torch.Tensor:
        return torch.cat([observation, goal_observation], dim=-1)

    def set_statistics(self, inputs: torch.Tensor) -> None:
        """Standardise with the mean and standard deviation of ``inputs [N, 2D]`` (:meth:`inputs` of training windows)."""
        self.mean.copy_(inputs.mean(0))
        self.std.copy_(inputs.std(0).clamp_min(1e-6))

    def forward(self, observation: torch.Tensor, goal_observation: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` logits over ``lengths``."""
        return self.net((self.inputs(observation, goal_observation) - self.mean) / self.std)

    def log_prob(self, observation: torch.Tensor, goal_observation: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` log-probabilities of each length."""
        return F.log_softmax(self(observation, goal_observation), dim=-1)

    def log_prob_of(self, observation: torch.Tensor, goal_observation: torch.Tensor, lengths: Sequence[int]) -> torch.Tensor:
        """``[B, len(lengths)]`` log-probabilities of the given lengths (each one of the head's ``lengths``)."""
        missing = [t for t in lengths if t not in self.lengths]
        if missing:
            raise ValueError(f"LengthHead: lengths {missing} were not trained; the head knows {self.lengths}")
        index = torch.tensor([self.lengths.index(int(t)) for t in lengths], device=observation.device)
        return self.log_prob(observation, goal_observation)[:, index]
