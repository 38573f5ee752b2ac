"""Calibration on validation windows: T's goal variance per step to go, and the ε of the ε-stop rule.

- :func:`calibrate_goal_variance`: how far T's rollout of the true plan ends from the goal, per step to go;
  :func:`goal_variance_in_use` plans a block with another calibration (one per plan length,
  docs/variable_horizon.md);
- :func:`calibrate_stop_epsilon`: the threshold of "stop at the shortest plan whose predicted end is
  within ε of the goal" that picks the most true lengths (:mod:`ddn_rl.planners.horizon`).

The likelihood score of :mod:`ddn_rl.planners.search` ranks a plan by
``Σ log P + log N(x_g; x̂, σ²_r I)``: ``σ²_r`` is T's error, not a hand-set weight. It is measured on
windows the model was not trained on (the validation split): from ``x_0 = f(o_0)`` T is rolled out on
the **true** actions, and after step ``t`` (``r = T − 1 − t`` steps still to go) the per-dimension mean
of ``‖x̂_{t+1} − f(o_g)‖²`` is ``σ²_r``. With ``r = 0`` that is T's error at the goal; with ``r > 0``
it also holds how much the remaining steps still change the state, so a partial plan is compared with
the goal only as loosely as a correct partial plan is, on average, away from it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(6, 4, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> B, T = 5, 3
    >>> batch = TensorDict({"observation": torch.randn(B, T, 6), "goal_observation": torch.randn(B, T, 6),
    ...                     "action": torch.randint(0, 4, (B, T))}, [B, T])
    >>> variance = calibrate_goal_variance(ddn, [batch])
    >>> variance.shape, bool((variance > 0).all()), ddn.goal_variance_for(0) == float(variance[0])
    (torch.Size([3]), True, True)
"""

from __future__ import annotations

import contextlib
from typing import Iterable

import torch

from ddn_rl.planners.search import PlanningInputError
from ddn_rl.utils.finite import all_finite

__all__ = ["calibrate_goal_variance", "calibrate_stop_epsilon", "goal_variance_in_use", "stop_index"]

#: candidate thresholds of :func:`calibrate_stop_epsilon`: this many quantiles of the distances
EPSILON_QUANTILES = 257


@torch.no_grad()
def calibrate_goal_variance(ddn, windows: Iterable, store: bool = True) -> torch.Tensor:
    """Measure ``σ²_r`` (module docstring) over ``[B, T]`` window batches; store it in ``ddn.goal_variance``.

    Args:
        ddn: a :class:`~ddn_rl.modules.DualDynamicsNetwork` with forward dynamics.
        windows: batches with ``observation`` ``[B, T, D]`` (step 0 is the start), ``goal_observation``
            (``[B, T, D]`` or ``[B, D]``) and ``action`` ``[B, T]``; e.g. ``dataset.iter_windows(1024)``.
        store: write the result into ``ddn.goal_variance`` (the rest of the buffer: 0, not measured).

    Returns:
        ``σ²_r`` for ``r = 0 … T − 1``, float32 on the CPU.
    """
    if ddn.forward_dynamics is None:
        raise PlanningInputError("calibrate_goal_variance: the model has no forward dynamics (w/o T)")
    was_training = ddn.training
    ddn.eval()
    device = ddn.goal_variance.device
    sums = counts = None
    try:
        for batch in windows:
            action = batch.get("action").to(device)
            obs, goal = batch.get("observation").to(device), batch.get("goal_observation").to(device)
            if goal.ndim == 3:
                goal = goal[:, 0]
            horizon = action.shape[1]
            if sums is None:
                sums = torch.zeros(horizon, dtype=torch.float64, device=device)
                counts = torch.zeros(horizon, dtype=torch.float64, device=device)
            elif sums.numel() != horizon:
                raise PlanningInputError(f"calibrate_goal_variance: batches of horizons {sums.numel()} and {horizon}")
            state, goal_state = ddn.encode(obs[:, 0]), ddn.encode(goal)
            for t in range(horizon):
                state = ddn.transition(state, action[:, t])
                remaining = horizon - 1 - t
                sums[remaining] += (state - goal_state).pow(2).sum(-1).double().sum()
                counts[remaining] += state.shape[0]
    finally:
        ddn.train(was_training)
    if sums is None or not bool((counts > 0).all()):
        raise PlanningInputError("calibrate_goal_variance: no windows to calibrate on")
    variance = (sums / (counts * ddn.latent_dim)).float().clamp_min(1e-8)
    if store:
        buffer = ddn.goal_variance
        buffer.zero_()
        n = min(buffer.numel(), variance.numel())
        buffer[:n] = variance[:n].to(buffer.device)
    return variance.cpu()


@contextlib.contextmanager
def goal_variance_in_use(ddn, variance: torch.Tensor | None):
    """Plan the block with ``ddn.goal_variance`` set to ``variance`` (``σ²_r``, r = 0 …; the rest 0), then restore it.

    ``None``: unchanged. The likelihood score of a plan of ``T`` steps should use the calibration of
    ``T``-step windows (T's error grows with the steps it rolls out), so a planner of several lengths
    swaps the calibration per length.

    Examples:
        >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
        >>> ddn = DualDynamicsNetwork(6, 4, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
        >>> with goal_variance_in_use(ddn, torch.tensor([0.5, 2.0])):
        ...     ddn.goal_variance_for(0), ddn.goal_variance_for(1)
        (0.5, 2.0)
        >>> ddn.goal_variance_for(0) is None  # restored: uncalibrated
        True
    """
    if variance is None:
        yield
        return
    buffer = ddn.goal_variance
    saved = buffer.clone()
    values = torch.as_tensor(variance, dtype=buffer.dtype).reshape(-1)
    if values.numel() == 0 or not bool((values > 0).all()):
        raise PlanningInputError(f"goal_variance_in_use: variances must be positive, got {values.tolist()}")
    n = min(buffer.numel(), values.numel())
    try:
        buffer.zero_()
        buffer[:n] = values[:n].to(buffer.device)
        yield
    finally:
        buffer.copy_(saved)


def stop_index(distance: torch.Tensor, epsilon: float) -> torch.Tensor:
    """The ε-stop rule: for ``distance [N, L]`` (plan lengths ascending), the first length within ``epsilon``,
    else the closest one; ``[N]`` indices.

    Examples:
        >>> stop_index(torch.tensor([[3.0, 0.5, 0.1], [3.0, 2.0, 2.5]]), 1.0).tolist()
        [1, 1]
    """
    within = distance <= epsilon
    first = within.float().argmax(dim=1)  # the first True (0 when none)
    return torch.where(within.any(dim=1), first, distance.argmin(dim=1))


@torch.no_grad()
def calibrate_stop_epsilon(distance: torch.Tensor, true_index: torch.Tensor) -> tuple[float, float]:
    """``(ε, accuracy)``: the ε of :func:`stop_index` that picks the true length of the most windows.

    ``distance [N, L]``: each length's predicted end-to-goal distance on validation windows;
    ``true_index [N]``: the position of each window's true length. The candidates are
    :data:`EPSILON_QUANTILES` quantiles of the distances and 0 (never stop early: the closest); ties go
    to the smallest ε.

    Examples:
        >>> d = torch.tensor([[0.2, 0.1, 0.0], [0.9, 0.3, 0.1], [0.8, 0.7, 0.6]])
        >>> eps, acc = calibrate_stop_epsilon(d, torch.tensor([0, 1, 2]))
        >>> 0.3 <= eps < 0.6, acc
        (True, 1.0)
    """
    distance = torch.as_tensor(distance, dtype=torch.float64)
    true_index = torch.as_tensor(true_index, dtype=torch.long).reshape(-1)
    if distance.ndim != 2 or distance.shape[0] == 0 or true_index.shape != distance.shape[:1]:
        raise PlanningInputError(f"calibrate_stop_epsilon: distance must be [N, L] and true_index [N], got "
                                 f"{tuple(distance.shape)} and {tuple(true_index.shape)}")
    if not all_finite(distance):
        raise PlanningInputError("calibrate_stop_epsilon: the distances hold NaN or inf values")
    if true_index.min() < 0 or true_index.max() >= distance.shape[1]:
        raise PlanningInputError(f"calibrate_stop_epsilon: true_index must be in [0, {distance.shape[1]})")
    levels = torch.linspace(0.0, 1.0, EPSILON_QUANTILES, dtype=torch.float64)
    candidates = torch.cat([torch.zeros(1, dtype=torch.float64), torch.quantile(distance.reshape(-1), levels)]).unique()
    best_eps, best_acc = 0.0, -1.0
    for eps in candidates.tolist():  # sorted ascending: strict > keeps the smallest of equal accuracies
        acc = float((stop_index(distance, eps) == true_index).double().mean())
        if acc > best_acc:
            best_eps, best_acc = eps, acc
    return best_eps, best_acc
