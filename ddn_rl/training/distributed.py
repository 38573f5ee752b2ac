"""Data-parallel training helpers: process group set-up, the DDP wrapper, and collectives.

The recipes run unchanged under ``torchrun --nproc_per_node=N``: :func:`init_distributed` reads the
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` variables torchrun sets and joins the process group (gloo on
CPU, nccl on CUDA); without them it is a no-op and everything below degrades to one process.
:func:`wrap_data_parallel` puts a system behind :class:`~torch.nn.parallel.DistributedDataParallel`
so that ``model(batch)`` computes the system's loss with gradients averaged over ranks.

Examples:
    >>> ctx = current_context()
    >>> ctx.world_size, ctx.rank, ctx.is_main
    (1, 0, True)
    >>> all_gather_objects([1, 2])
    [[1, 2]]
    >>> mean_over_ranks({"loss": torch.tensor(0.5)})
    {'loss': tensor(0.5000)}
"""

from __future__ import annotations

import datetime
import logging
import os
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from ddn_rl.utils.distributed import DistributedContext, current_context, local_device  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)


def init_distributed(device: str | torch.device | None = None, backend: str | None = None, timeout_s: float = 600.0) -> DistributedContext:
    """Join the process group described by torchrun's environment variables (no-op without them).

    ``backend`` defaults to nccl when ``device`` is CUDA, else gloo. On CUDA the process is bound to
    ``cuda:LOCAL_RANK``.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1 or not dist.is_available():
        return DistributedContext()
    if dist.is_initialized():
        return current_context()
    device = torch.device(device) if device is not None else torch.device("cpu")
    backend = backend or ("nccl" if device.type == "cuda" else "gloo")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    ctx = current_context()
    log.info("joined process group: rank %d of %d (%s)", ctx.rank, ctx.world_size, backend)
    return ctx


def shutdown_distributed() -> None:
    """Leave the process group if one was joined."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


class LossForward(nn.Module):
    """``forward(batch)`` = the system's loss entries as a dict of tensors (what DDP can trace)."""

    def __init__(self, system: nn.Module):
        super().__init__()
        self.system = system

    def forward(self, batch) -> dict[str, torch.Tensor]:
        return dict(self.system.loss(batch).items())


def wrap_data_parallel(system: nn.Module, find_unused_parameters: bool = False) -> nn.Module:
    """A module whose ``forward(batch)`` returns the system's loss entries; DDP-wrapped when distributed."""
    module = LossForward(system)
    ctx = current_context()
    if not ctx.is_distributed:
        return module
    device = next(iter(system.parameters())).device
    device_ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=find_unused_parameters)


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order (``[obj]`` in one process)."""
    ctx = current_context()
    if not ctx.is_distributed:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def mean_over_ranks(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Each tensor averaged over the ranks (one all-reduce for all of them), returned on the CPU.

    The training loop's ``train/*`` epoch means go through it, so rank 0 logs the whole batch's
    numbers, not its shard's. With even shards (every rank the same number of windows per step: the
    loop's ``batch_size / world_size``) the mean of the ranks' means of a loss entry is its mean over
    the global batch, what one process computes on the same windows; a batch statistic such as
    ``latent_std`` becomes the mean of the ranks' values, not the statistic of the whole batch.
    """
    ctx = current_context()
    if not ctx.is_distributed or not values:
        return {k: v.detach().cpu() for k, v in values.items()}
    keys = list(values)
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
    flat = torch.cat([values[k].detach().to(device, torch.float64).reshape(-1) for k in keys])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat = (flat / ctx.world_size).cpu()
    out, i = {}, 0
    for k in keys:
        n = values[k].numel()
        out[k] = flat[i:i + n].reshape(values[k].shape).to(values[k].dtype)
        i += n
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank."""
    if not current_context().is_distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def barrier() -> None:
    if current_context().is_distributed:
        dist.barrier()
