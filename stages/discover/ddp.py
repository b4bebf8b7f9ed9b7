"""Training under ``torchrun``: the discovery stage's DistributedDataParallel plumbing.

``torchrun --nproc_per_node G -m bkind run PROJECT.yaml --stage discover`` starts G processes
(the framework side, reading ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE`` and starting the process
group, is :mod:`pipeline.distributed`). Every rank builds the same model from the same seed,
converts its BatchNorm layers to synchronised ones (:func:`sync_batchnorm`: the batch
statistics are those of the global batch, as in one process) and is wrapped in
DistributedDataParallel (:func:`wrap_model`). The global batch is ``batch_size`` whatever G is:
every step takes the same ``batch_size`` positions of the epoch's pair order as a single process
would, and rank r trains on its r-th contiguous share of ``batch_size / G`` of them
(:class:`RankSampler`, :func:`local_batch_size`), with the augmentation of each position
unchanged. The logged losses are the means over ranks (the global batch's loss,
:func:`global_values`); the keypoint losses are weighted so that their gradient is that of the
global batch (:func:`stages.discover.losses.compute_losses`). Rank 0 alone writes checkpoints,
pictures and the history; every rank waits for a checkpoint to be on disk before going on, and
on resume every rank loads the same checkpoint. Every rank keeps the same torch random state
(dropout masks repeat across ranks), so the one state that rank 0 checkpoints resumes every
rank exactly. The ``minutes`` limit is decided by all ranks together (:func:`any_rank`), so
they stop at the same step.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from stages.discover.data import EpochSampler


def local_batch_size(batch_size: int, world_size: int) -> int:
    """Pairs per rank and step when ``world_size`` ranks share a global batch of ``batch_size``.

    Raises ``ValueError`` when the global batch does not split evenly.
    """
    if batch_size % world_size:
        raise ValueError(
            f"stages.discover.batch_size: {batch_size} does not split over WORLD_SIZE={world_size} "
            f"processes; the global batch must be a multiple of the number of processes "
            f"(e.g. {world_size * max(1, batch_size // world_size)})"
        )
    return batch_size // world_size


class RankSampler(EpochSampler):
    """:class:`EpochSampler` keys of one rank: its share of every global batch.

    Step s of the epoch takes positions ``s * batch .. s * batch + batch - 1`` of the epoch's
    order, as in one process; rank r gets the r-th contiguous ``batch / world`` of them.
    """

    def __init__(
        self, order: np.ndarray, epoch: int, start_step: int, batch: int, rank: int, world: int
    ):
        super().__init__(order, epoch, start_step * batch)
        self.batch, self.local = batch, batch // world
        self.offset = rank * self.local

    def __iter__(self):
        for base in range(self.start, len(self.order), self.batch):
            for pos in range(base + self.offset, base + self.offset + self.local):
                yield (self.epoch, pos, int(self.order[pos]))

    def __len__(self) -> int:
        return (len(self.order) - self.start) // self.batch * self.local


class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks whose gradient is the sum of every rank's upstream gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        out = x.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        grad = grad.contiguous().clone()
        dist.all_reduce(grad)
        return grad


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are those of the global batch over all ranks.

    ``torch.nn.SyncBatchNorm`` does this on GPUs only; this version runs on any device and
    backend (gloo on CPUs). The statistics are exact two-pass ones (mean, then the mean squared
    deviation from it), summed over ranks by a differentiable all-reduce, so the gradients flow
    through the other ranks' share of the statistics as well.
    Outside training, or without a process group, it is a plain BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        if not (self.training and dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        all_reduce = _AllReduceSum.apply
        c = x.shape[1]
        count = x.new_tensor([x.numel() // c])
        total = all_reduce(torch.cat([x.sum((0, 2, 3)), count]))
        n = total[c]
        mean = total[:c] / n
        centred = x - mean.view(1, c, 1, 1)
        var = all_reduce(centred.pow(2).sum((0, 2, 3))) / n
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                f = (
                    1.0 / float(self.num_batches_tracked)
                    if self.momentum is None
                    else self.momentum
                )
                unbiased = var * n / (n - 1).clamp(min=1)
                self.running_mean.mul_(1 - f).add_(mean.detach(), alpha=f)
                self.running_var.mul_(1 - f).add_(unbiased.detach(), alpha=f)
        y = centred * torch.rsqrt(var + self.eps).view(1, c, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y


def sync_batchnorm(module: nn.Module, device: str) -> nn.Module:
    """Replace every BatchNorm2d by a synchronised one (weights and running statistics kept).

    ``torch.nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm2d` elsewhere. The state-dict
    keys do not change, so checkpoints and ``model.pt`` load into a plain model.
    """
    if device == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    if type(module) is nn.BatchNorm2d:
        new = GlobalBatchNorm2d(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
        )
        new.load_state_dict(module.state_dict())
        new.train(module.training)
        return new
    for name, child in module.named_children():
        module.add_module(name, sync_batchnorm(child, device))
    return module


def wrap_model(net: nn.Module, local_rank: int, device: str) -> nn.Module:
    """``net`` in DistributedDataParallel (on GPU ``local_rank`` under CUDA)."""
    return nn.parallel.DistributedDataParallel(
        net, device_ids=[local_rank] if device == "cuda" else None
    )


def global_values(terms: dict[str, torch.Tensor], world_size: int) -> dict[str, float]:
    """The loss terms of the global batch: this rank's, averaged over ranks."""
    names = list(terms)
    local = torch.stack([terms[k].detach().float() for k in names])
    if world_size > 1:
        import torch.distributed as dist

        dist.all_reduce(local)
        local = local / world_size
    return dict(zip(names, local.tolist(), strict=True))


def any_rank(flag: bool, world_size: int, device: str) -> bool:
    """Whether ``flag`` is true on any rank: every rank gets the same answer.

    A decision taken from a rank's own clock (the ``minutes`` limit) must be the same on every
    rank, or one rank would wait forever in a collective that the others have left.
    """
    if world_size == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([float(flag)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())
