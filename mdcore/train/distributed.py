"""Data-parallel training under torchrun: one process per device, the global batch split.

torchrun sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``; without them training runs as a
single process. Every process draws the whole global batch's data order and noise and keeps
its own share (items ``rank::world``), and DDP averages the gradients, so N processes take
the same optimisation steps as one process with the same global batch.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from mdcore.errors import FieldError


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands among the training processes.

    :ivar rank: global index of this process.
    :ivar world: number of processes.
    :ivar local_rank: index of this process on its host (its CUDA device).
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """The process that writes checkpoints and logs."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def local_batch(self, batch: int) -> int:
        """This process's share of a global batch of ``batch`` samples."""
        if batch % self.world:
            raise FieldError(
                "batch",
                batch,
                f"does not split over {self.world} processes; use a multiple of {self.world}",
            )
        return batch // self.world


def from_env() -> DistInfo:
    """The torchrun environment of this process; a single process when it is not set."""
    return DistInfo(
        rank=int(os.environ.get("RANK", "0")),
        world=int(os.environ.get("WORLD_SIZE", "1")),
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
    )


def process_device(info: DistInfo, device: torch.device) -> torch.device:
    """``device`` with a bare ``cuda`` pinned to this process's own GPU."""
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", info.local_rank)
    return device


@contextmanager
def process_group(info: DistInfo, device: torch.device) -> Iterator[None]:
    """Join the torchrun process group (NCCL on CUDA, gloo on the CPU) for the block."""
    if not info.distributed or dist.is_initialized():
        yield
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend, rank=info.rank, world_size=info.world)
    try:
        yield
    finally:
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def wrap(model: nn.Module, info: DistInfo, device: torch.device) -> nn.Module:
    """``model`` in DistributedDataParallel when there are several processes."""
    if not info.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)


def mean_over_processes(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The element-wise mean of ``values`` over all processes (gloo has no AVG, so SUM)."""
    if not info.distributed:
        return values
    total = values.clone()
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total / info.world
