"""Distributed training helpers: this process's place in a torchrun process group, agreement
across processes, and a parameter checksum to check that the replicas agree."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class DistInfo:
    """This process's place in a (torchrun) process group; the defaults are a single process."""
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        """Whether there are several processes."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0, the process that logs, validates and writes."""
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """torchrun's environment -> process group (NCCL for CUDA, gloo for CPU); single process
    otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def all_true(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True when ``flag`` holds on every process (NCCL needs the tensor on the GPU)."""
    if not info.enabled:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0.5)


def parameter_checksum(model: torch.nn.Module) -> float:
    """Sum of every parameter (float64): equal on every rank when the replicas agree."""
    return float(sum(p.detach().double().sum().item() for p in model.parameters()))
