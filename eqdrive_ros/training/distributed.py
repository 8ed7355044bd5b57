"""Data-parallel training across processes (torchrun + DistributedDataParallel, gloo).

``torchrun --nproc-per-node N -m eqdrive_ros.train ...`` sets RANK / WORLD_SIZE /
LOCAL_RANK / MASTER_ADDR / MASTER_PORT (or a rendezvous: ``--nnodes 2 --rdzv-backend
c10d --rdzv-endpoint HOST:PORT`` for several machines); a plain run is a world of one and
needs none of it. CPU ranks use gloo, CUDA ranks nccl (each on cuda:LOCAL_RANK).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from eqdrive_ros.training.device import distributed_backend


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: torch.device | None = None) -> DistContext:
    """Join the process group when launched by torchrun, else a world of one. The
    backend follows this rank's ``device``: nccl for CUDA, gloo for the CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if not dist.is_initialized():
        device = device or torch.device("cpu")
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=distributed_backend(device))
    return DistContext(dist.get_rank(), dist.get_world_size())


def shutdown_distributed(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


def mean_across(ctx: DistContext, value: float) -> float:
    """Average a scalar over all processes (identity for a world of one)."""
    if not ctx.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item()) / ctx.world_size


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()
