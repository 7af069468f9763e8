"""The processes a run trains on: one, or several started by `accelerate launch` (as LeRobot's
`lerobot-train` is launched) or torchrun, joined through accelerate's PartialState.

    accelerate launch --multi_gpu --num_processes 2 $(which hvd-wrap) --policy dp ...
    accelerate launch --multi_gpu --num_processes 2 -m hvd_adapters.cli --policy dp ...

(on a machine without CUDA the same command runs the processes on the CPU over gloo; accelerate's
`--cpu` flag itself starts one process unless MPI is set up.) Every rank draws the same global
batch from the sample stream and trains on its contiguous shard; gradients are averaged by
DistributedDataParallel (accelerate's `prepare_model`); logged statistics are averaged over the
ranks. Only rank 0 writes the run folder.
"""

from __future__ import annotations

import os

import torch


def init() -> tuple[int, int]:
    """Join the processes the launcher started (rank, world size); (0, 1) when run alone. The
    processes run on the CPU (gloo) where CUDA is missing or `accelerate launch --cpu` asked."""
    from accelerate import PartialState

    cpu = not torch.cuda.is_available() or os.environ.get("ACCELERATE_USE_CPU", "").lower() in (
        "1", "true", "yes")
    state = PartialState(cpu=cpu)
    return state.process_index, state.num_processes


def dist_info() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside a process group."""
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
    from accelerate.utils import reduce

    return reduce(values.detach().clone().double(), reduction="sum")


def wait_for_everyone() -> None:
    if dist_info()[1] > 1:
        from accelerate import PartialState

        PartialState().wait_for_everyone()


def wrap_module(module: torch.nn.Module, find_unused: bool) -> torch.nn.Module:
    """`module` under DistributedDataParallel when there are several ranks, by accelerate's
    `prepare_model` (its forward must compute the loss, so that DDP's gradient hooks fire)."""
    if dist_info()[1] == 1:
        return module
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    accelerator = Accelerator(
        device_placement=False,
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=find_unused)])
    return accelerator.prepare_model(module, device_placement=False)
