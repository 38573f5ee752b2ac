"""The replay-buffer storage of the curated windows: TorchRL's ``TensorStorage``, gathering rows with ``index_select``.

A training batch reads ``B · T`` rows of every entry (768 rows of 3,200 floats per observation key at the
default batch). ``TensorStorage.get`` indexes the stored TensorDict with the sampler's index tensor, i.e.
advanced indexing (``aten::index``), which on CPU runs at about half the speed of ``index_select`` for such
rows (measured: 2.5 against 1.1 ms for one 3,200-wide key, 6.1 against 3.1 ms for a batch's rows of every
key). :class:`RowGatherStorage` takes the ``index_select`` path for a 1-D index of non-negative integers
into a full storage whose entries are all tensors, and TorchRL's own ``get`` for anything else; the batch
is the same TensorDict either way.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> data = TensorDict({"observation": torch.arange(12.0).reshape(6, 2), ("next", "done"): torch.zeros(6, 1, dtype=torch.bool)}, [6])
    >>> storage = RowGatherStorage(data)
    >>> rows = storage.get(torch.tensor([4, 0, 4]))
    >>> rows["observation"].tolist(), rows.batch_size, (rows == data[torch.tensor([4, 0, 4])]).all()
    ([[8.0, 9.0], [0.0, 1.0], [8.0, 9.0]], torch.Size([3]), True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.storages import TensorStorage

__all__ = ["RowGatherStorage"]


class RowGatherStorage(TensorStorage):
    """``TensorStorage`` over a TensorDict of tensors whose ``get(index_tensor)`` gathers each entry with ``index_select``."""

    def __init__(self, storage: TensorDictBase, *args, **kwargs):
        super().__init__(storage, *args, **kwargs)
        self._gatherable = isinstance(storage, TensorDictBase) and all(
            isinstance(value, torch.Tensor) and value.ndim >= 1 for value in storage.values(True, True)
        )

    def get(self, index):
        if (
            self._gatherable
            and self._is_full
            and isinstance(index, torch.Tensor)
            and index.ndim == 1
            and index.dtype in (torch.int64, torch.int32)
            and (index.numel() == 0 or int(index.min()) >= 0)
        ):
            index = index.to(device=self._storage.device or index.device, dtype=torch.long)
            return self._storage.apply(lambda value: value.index_select(0, index), batch_size=[index.numel()])
        return super().get(index)
