"""The losses of the length heads (:mod:`ddn_rl.modules.length_heads`) on windows of several lengths.

- :func:`stop_loss`: the negative log-likelihood of a window's length under the stop head's hazard
  model, ``−log p(stop at T) − Σ_{t=1}^{T−1} log(1 − p(stop at t))``: a binary cross-entropy at every step
  ``t = 1 … T`` of the window with target 1 after the last step (``t = T``) and 0 before it, **summed**
  over the steps (so that it is the length's NLL, the quantity the ``learned_stop`` rule adds to a
  plan's ``Σ log P``), averaged over windows.
- :func:`length_loss`: the cross-entropy of the window's length under the length head.

Examples:
    >>> import torch
    >>> logits = torch.zeros(2, 4)  # [B, T + 1]: steps 0 … 3 of two 3-step windows, p(stop) = 1/2 everywhere
    >>> round(float(stop_loss(logits)), 4)  # −log (1/2)³
    2.0794
    >>> length_loss(torch.zeros(2, 3), torch.tensor([3, 5]), [3, 4, 5]).item() == torch.log(torch.tensor(3.0)).item()
    True
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

__all__ = ["length_loss", "stop_loss"]


def stop_loss(logits: torch.Tensor) -> torch.Tensor:
    """The mean NLL of the windows' length (module docstring) from ``[B, T + 1]`` stop logits of steps ``0 … T``."""
    if logits.ndim != 2 or logits.shape[1] < 2:
        raise ValueError(f"stop_loss: expected [B, T + 1] stop logits of windows of T >= 1 steps, got {tuple(logits.shape)}")
    steps = logits[:, 1:]  # step 0 (no action taken) is never a stop
    target = torch.zeros_like(steps)
    target[:, -1] = 1.0
    return F.binary_cross_entropy_with_logits(steps, target, reduction="none").sum(-1).mean()


def length_loss(logits: torch.Tensor, horizon: torch.Tensor, lengths: Sequence[int]) -> torch.Tensor:
    """Cross-entropy of the true ``horizon [B]`` under ``logits [B, L]`` over ``lengths``."""
    lengths = [int(t) for t in lengths]
    horizon = torch.as_tensor(horizon).reshape(-1)
    unknown = sorted(set(horizon.tolist()) - set(lengths))
    if unknown:
        raise ValueError(f"length_loss: windows of lengths {unknown} are not among the head's lengths {lengths}")
    lookup = torch.full((max(lengths) + 1,), -1, dtype=torch.long)
    lookup[torch.tensor(lengths)] = torch.arange(len(lengths))
    return F.cross_entropy(logits, lookup[horizon.cpu()].to(logits.device))
