"""The processes a run trains on: one, or several under `torchrun` / `accelerate launch`.

Every rank draws the same global batch from the sample stream and trains on its contiguous
shard; gradients are averaged by DistributedDataParallel; logged statistics are averaged over
the ranks. Only rank 0 writes the run folder.
"""

from __future__ import annotations

import torch


def dist_info() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside torch.distributed."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main_process() -> bool:
    return dist_info()[0] == 0


def shard(idx: torch.Tensor) -> torch.Tensor:
    """This rank's contiguous share of a global batch (the whole batch on one process)."""
    rank, world = dist_info()
    if world == 1:
        return idx
    return torch.tensor_split(idx, world)[rank]


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """The sum over the ranks, in float64 (a copy; `values` is left as it is)."""
    import torch.distributed as dist

    out = values.detach().clone().double()
    dist.all_reduce(out)
    return out


def wrap_module(module: torch.nn.Module, find_unused: bool) -> torch.nn.Module:
    """`module` under DistributedDataParallel when there are several ranks (its forward must
    compute the loss, so that DDP's gradient hooks fire)."""
    if dist_info()[1] == 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, find_unused_parameters=find_unused)
