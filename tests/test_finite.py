"""``ddn_rl.utils.finite.all_finite``: the input checks' NaN/inf test, a sum with an exact fallback."""

import pytest
import torch

from ddn_rl.utils.finite import all_finite


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_all_finite_agrees_with_isfinite_everywhere(dtype):
    gen = torch.Generator().manual_seed(0)
    big = torch.finfo(dtype).max
    for bad in (float("nan"), float("inf"), -float("inf")):
        x = torch.randn(64, 3, 5, generator=gen).to(dtype)
        assert all_finite(x)
        x[7, 1, 2] = bad
        assert not all_finite(x) and all_finite(x) == bool(torch.isfinite(x).all())
    cancel = torch.tensor([float("inf"), -float("inf"), 1.0]).to(dtype)  # the sum is NaN
    assert not all_finite(cancel)
    overflow = torch.full((8,), big, dtype=dtype)  # finite values whose sum is inf: the exact fallback
    assert all_finite(overflow) and not bool(torch.isfinite(overflow.sum()))


def test_all_finite_of_integers_empty_and_graph_tensors():
    assert all_finite(torch.arange(5)) and all_finite(torch.zeros(0)) and all_finite(torch.tensor([True]))
    x = torch.randn(4, requires_grad=True)
    assert all_finite(x * 2)
    assert not all_finite(torch.log(torch.tensor([0.0, -1.0])))
