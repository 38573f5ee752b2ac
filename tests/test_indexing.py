"""``ddn_rl.utils.indexing.take_steps``: the steps of a ``[B, N, ...]`` batch picked per row by one row gather."""

import pytest
import torch

from ddn_rl.utils.indexing import take_steps


@pytest.mark.parametrize("shape", [(5, 4, 3), (2, 6, 2, 3), (3, 1, 7)])
def test_take_steps_equals_take_along_dim_bit_for_bit(shape):
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(shape, generator=gen)
    b, n = shape[:2]
    for k in (1, n, n + 2):  # fewer, as many and more picks than steps (repeats allowed)
        index = torch.randint(n, (b, k), generator=gen)
        expected = torch.take_along_dim(values, index.reshape(b, k, *[1] * (values.ndim - 2)), dim=1)
        out = take_steps(values, index)
        assert out.shape == expected.shape and torch.equal(out, expected)


def test_take_steps_reads_non_contiguous_values():
    values = torch.randn(4, 3, 5).transpose(0, 1)  # [3, 4, 5], not contiguous
    index = torch.tensor([[3, 0], [1, 1], [2, 3]])
    assert torch.equal(take_steps(values, index), torch.take_along_dim(values, index[..., None], dim=1))


def test_take_steps_rejects_an_index_outside_the_steps_and_bad_shapes():
    values = torch.randn(2, 3, 4)
    for bad in (torch.tensor([[0, 3], [1, 2]]), torch.tensor([[0, -1], [1, 2]])):
        with pytest.raises(IndexError, match="out of range"):  # would otherwise read the next row's steps
            take_steps(values, bad)
    with pytest.raises(ValueError, match="expected values"):
        take_steps(values, torch.zeros(3, 1, dtype=torch.long))
    assert take_steps(values, torch.zeros(2, 0, dtype=torch.long)).shape == (2, 0, 4)
