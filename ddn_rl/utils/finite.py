"""Whether a tensor holds no NaN or inf: one read-only pass when it has none.

The input checks run on every planning and walkthrough batch (``[1024, 4, 3200]`` clips, 13 M values).
``torch.isfinite(x).all()`` writes a boolean tensor as large as ``x`` and reads it again (58 ms for those
clips on one CPU thread, ``benchmarks/batch_ops.py``). :func:`all_finite` sums ``x`` instead (1.9 ms): a
NaN or an inf anywhere makes the sum NaN or inf (``inf + -inf`` is NaN). Only when the sum is not finite,
which finite values can also give by overflowing, does it look at every value. The answer is exact
either way.

Examples:
    >>> import torch
    >>> all_finite(torch.tensor([1.0, 2.0])), all_finite(torch.tensor([1.0, float("nan")]))
    (True, False)
    >>> all_finite(torch.tensor([3e38, 3e38]))   # the sum overflows; every value is finite
    True
"""

from __future__ import annotations

import cmath

import torch

__all__ = ["all_finite"]


def all_finite(value: torch.Tensor) -> bool:
    """True when ``value`` has no NaN or inf (a sum, then an element-wise check only if the sum is not finite)."""
    if value.numel() == 0 or not (value.is_floating_point() or value.is_complex()):
        return True
    value = value.detach()
    total = value.sum().item()  # a Python number: at one query's [1, 3200] this is 1.4 µs, a tensor test 5 µs
    if cmath.isfinite(total):
        return True
    return bool(torch.isfinite(value).all())
