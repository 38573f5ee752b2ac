"""Where this process stands in a torchrun process group, and its device (no process group: one process).

The lowest layer's view of data parallelism (the recipes' device choice needs it);
:mod:`ddn_rl.training.distributed` joins the group and holds the collectives.

Examples:
    >>> ctx = current_context()
    >>> ctx.world_size, ctx.rank, ctx.is_main
    (1, 0, True)
    >>> local_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistributedContext", "current_context", "local_device"]


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands: its rank, the number of processes, and its local device index."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def current_context() -> DistributedContext:
    """The context of the running process group (one process when none is initialised)."""
    if dist.is_available() and dist.is_initialized():
        return DistributedContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", dist.get_rank())))
    return DistributedContext()


def local_device(device: str | torch.device) -> torch.device:
    """``device`` for this process: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun."""
    device = torch.device(device)
    if device.type == "cuda" and device.index is None and current_context().is_distributed:
        return torch.device("cuda", current_context().local_rank)
    return device
