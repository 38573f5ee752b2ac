"""``WindowSampler``: TorchRL's ``SamplerWithoutReplacement`` over the *windows* of a step storage.

The curated storage holds each video's steps once; a ``T``-step window is the slice of rows
``start … start + T - 1``. This sampler permutes the window starts (not the rows) once per epoch,
hands out ``batch_size // T`` windows per call and expands them to their ``T`` consecutive rows, so
a replay buffer iterated with it visits every window exactly once per epoch, uniformly over windows
(as in ``SamplerWithoutReplacement``, the last batch of an epoch may be smaller unless ``drop_last``).
With ``shard=(rank, world_size)`` every rank draws the same epoch permutation (from ``seed`` and the
epoch counter) and takes every ``world_size``-th window, like ``DistributedSampler``.

Examples:
    >>> import torch
    >>> from torchrl.data import LazyTensorStorage
    >>> sampler = WindowSampler(torch.tensor([0, 1, 5]), horizon=2, shuffle=False)
    >>> rows, _ = sampler.sample(LazyTensorStorage(8), batch_size=4)
    >>> rows.tolist(), sampler.ran_out
    ([0, 1, 1, 2], False)
    >>> rows, _ = sampler.sample(LazyTensorStorage(8), batch_size=4)
    >>> rows.tolist(), sampler.ran_out
    ([5, 6], True)
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement


class WindowSampler(SamplerWithoutReplacement):
    """Sample whole ``horizon``-row windows without replacement (see the module doc).

    Args:
        window_starts: the first storage row of every window, ``[num_windows]`` int64.
        horizon: rows per window (``T``); the requested ``batch_size`` (rows) must be a multiple of it.
        shuffle: permute windows each epoch (``False``: storage order).
        drop_last: as in ``SamplerWithoutReplacement`` (counted in windows).
        shard: ``(rank, world_size)``: use every ``world_size``-th window of the epoch order.
        seed: seed of the epoch permutations (epoch ``e`` uses ``seed + e``); ``None`` uses the
            replay buffer's / torch's global generator (a shard then needs a seed).
    """

    def __init__(
        self,
        window_starts: torch.Tensor,
        horizon: int,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        shard: tuple[int, int] | None = None,
        seed: int | None = None,
    ):
        super().__init__(drop_last=drop_last, shuffle=shuffle)
        self.window_starts = torch.as_tensor(window_starts, dtype=torch.int64)
        self.horizon = int(horizon)
        rank, world = shard if shard is not None else (0, 1)
        if not (0 <= rank < world):
            raise ValueError(f"shard: expected (rank, world_size) with 0 <= rank < world_size, got {shard!r}")
        if shard is not None and world > 1 and shuffle and seed is None:
            seed = 0  # every rank must draw the same permutation
        self.shard = (int(rank), int(world))
        self.seed = seed
        self.epoch = 0
        self._offsets = torch.arange(self.horizon)

    @property
    def num_windows(self) -> int:
        """Windows of this shard per epoch."""
        rank, world = self.shard
        return len(range(rank, len(self.window_starts), world))

    def _storage_len(self, storage) -> int:
        return self.num_windows

    def _get_sample_list(self, storage, len_storage: int, batch_size: int):
        n = len(self.window_starts)
        if self.shuffle:
            if self.seed is not None:
                gen = torch.Generator().manual_seed(int(self.seed) + self.epoch)
            else:
                gen = self._rng
            order = torch.randperm(n, generator=gen)
        else:
            order = torch.arange(n)
        self.epoch += 1
        rank, world = self.shard
        self._sample_list = order[rank::world]
        if self.drop_last:
            self._remaining_batches = self._sample_list.numel() // batch_size
        else:
            self._remaining_batches = -(self._sample_list.numel() // -batch_size)

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if batch_size % self.horizon:
            raise ValueError(f"WindowSampler: batch_size {batch_size} (rows) is not a multiple of horizon {self.horizon}")
        windows, info = super().sample(storage, batch_size // self.horizon)
        rows = (self.window_starts[windows].unsqueeze(-1) + self._offsets).reshape(-1)
        return rows, info

    def restart(self) -> None:
        """Forget the current epoch: the next call draws epoch 0's permutation afresh (from ``seed``, or from
        the generator set then). The last batch of an epoch already draws the next epoch's permutation, so
        without this a dataset reused by a second training run would start it with a permutation drawn
        from the first run's generator."""
        self._sample_list = None
        self.len_storage = 0
        self.epoch = 0
        self._ran_out = False

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["epoch"] = self.epoch
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict = dict(state_dict)
        self.epoch = int(state_dict.pop("epoch", 0))
        super().load_state_dict(state_dict)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(windows={len(self.window_starts)}, horizon={self.horizon}, "
                f"shuffle={self.shuffle}, drop_last={self.drop_last}, shard={self.shard})")
