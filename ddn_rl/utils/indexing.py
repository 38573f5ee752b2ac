"""Picking steps of a ``[B, N, ...]`` batch per row, as one gather of whole rows.

``torch.take_along_dim(values, index[..., None], dim=1)`` broadcasts the ``[B, K, 1]`` index over the
feature dimension, so on a CPU it builds and reads an int64 index as large as its output (for the
walkthrough's ``[1024, 4, 3200]`` clips: a 105 MB index). :func:`take_steps` gives the same tensor with one
``index_select`` over the flattened rows: 17 against 111 ms for those clips, 0.29 against 3.0 ms for
causal InfoGAN's ``[256, 1]`` picks of ``[256, 3, 3200]`` (one thread, ``benchmarks/batch_ops.py``). It
copies the same elements, so the values are equal bit for bit.

Examples:
    >>> import torch
    >>> values = torch.arange(24.0).reshape(2, 3, 4)
    >>> index = torch.tensor([[2, 0], [1, 1]])
    >>> picked = take_steps(values, index)
    >>> picked.shape, torch.equal(picked, torch.take_along_dim(values, index[..., None], dim=1))
    (torch.Size([2, 2, 4]), True)
"""

from __future__ import annotations

import torch

__all__ = ["take_steps"]


def take_steps(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``out[b, k] = values[b, index[b, k]]`` for ``values [B, N, ...]`` and an integer ``index [B, K]``."""
    if values.ndim < 2 or index.ndim != 2 or index.shape[0] != values.shape[0]:
        raise ValueError(f"take_steps: expected values [B, N, ...] and index [B, K], got {tuple(values.shape)} and {tuple(index.shape)}")
    b, n = values.shape[:2]
    if index.numel():
        low, high = torch.aminmax(index)
        if int(low) < 0 or int(high) >= n:  # index_select would read another row's step, not fail
            raise IndexError(f"take_steps: index out of range [0, {n}): min {int(low)}, max {int(high)}")
    rows = (index + torch.arange(b, device=index.device)[:, None] * n).reshape(-1)
    return values.reshape(b * n, *values.shape[2:]).index_select(0, rows).view(b, index.shape[1], *values.shape[2:])
