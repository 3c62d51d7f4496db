"""Data-parallel context for ``torchrun --nproc_per_node N genls ae-...``.

Under torchrun (``WORLD_SIZE`` > 1 in the environment) the process group is initialised with
NCCL when training on CUDA (one GPU per local rank) and gloo on CPU. A plain ``genls`` run is a
world of one and never touches torch.distributed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from genls_cli.device import resolve_device
from genls_cli.errors import GenlsError


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        """Sum over ranks (in float64 on the rank's device); identity in a world of one."""
        if not self.active:
            return t
        import torch.distributed as td

        td.all_reduce(t, op=td.ReduceOp.SUM)
        return t

    def gather_objects(self, obj: Any) -> list[Any]:
        if not self.active:
            return [obj]
        import torch.distributed as td

        out: list[Any] = [None] * self.world
        td.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.active:
            import torch.distributed as td

            td.barrier()

    def close(self) -> None:
        if self.active:
            import torch.distributed as td

            if td.is_initialized():
                td.destroy_process_group()


def init_distributed(device: str = "auto") -> Dist:
    """Resolve the device and, under torchrun, join the process group."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    dev = resolve_device(device)
    if world <= 1:
        return Dist(device=torch.device(dev))
    import torch.distributed as td

    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if dev.startswith("cuda"):
        if torch.cuda.device_count() <= local_rank:
            raise GenlsError(
                f"local rank {local_rank} has no GPU ({torch.cuda.device_count()} visible); "
                "use --nproc_per_node <= the number of GPUs or --device cpu"
            )
        torch.cuda.set_device(local_rank)
        torch_dev, backend = torch.device("cuda", local_rank), "nccl"
    else:
        torch_dev, backend = torch.device("cpu"), "gloo"
    if not td.is_initialized():
        td.init_process_group(backend=backend)
    return Dist(rank=rank, world=world, local_rank=local_rank, device=torch_dev, backend=backend)
