"""``calibrate_goal_variance``: how far T's rollout of the true plan ends from the goal, per step to go.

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

from typing import Iterable

import torch

from ddn_rl.planners.search import PlanningInputError

__all__ = ["calibrate_goal_variance"]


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
