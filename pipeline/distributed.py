"""Multi-process training under ``torchrun``, keyed on its environment variables.

``torchrun --nproc_per_node G -m bkind run PROJECT.yaml --stage discover`` starts G
processes with ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE`` set. Every rank runs the stage
function (which wraps its model in DistributedDataParallel); rank 0 alone writes
checkpoints, history, pictures and the manifest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from pipeline.errors import BkindError


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in a torchrun job (a single process: rank 0 of 1)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def dist_info() -> DistInfo:
    """Read torchrun's variables; a plain process is rank 0 of a world of 1."""
    try:
        return DistInfo(
            rank=int(os.environ.get("RANK", 0)),
            local_rank=int(os.environ.get("LOCAL_RANK", 0)),
            world_size=int(os.environ.get("WORLD_SIZE", 1)),
        )
    except ValueError as exc:
        raise BkindError(f"RANK/LOCAL_RANK/WORLD_SIZE are not integers: {exc}") from None


def init_process_group(device: str) -> DistInfo:
    """Initialise torch.distributed from the environment (NCCL on GPUs, gloo on CPUs).

    Idempotent; a no-op for a single process.
    """
    info = dist_info()
    if not info.enabled:
        return info
    import torch
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if device == "cuda" else "gloo"
        if device == "cuda":
            torch.cuda.set_device(info.local_rank)
        dist.init_process_group(backend=backend)
    return info


def barrier() -> None:
    """Wait for every rank (no-op outside a distributed job)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def shutdown() -> None:
    """Tear down the process group if one was initialised (avoids NCCL warnings at exit)."""
    import sys

    if "torch.distributed" not in sys.modules:
        return
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
