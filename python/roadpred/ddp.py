"""Data-parallel training with ``torch.distributed``: ``torchrun --nproc-per-node N -m roadpred
train ...`` (gloo on CPU, NCCL on GPU).

Every process holds the whole model and trains on its share of each batch; gradients are
averaged by :class:`~torch.nn.parallel.DistributedDataParallel`, so all replicas take the same
optimizer step. The shares come from :class:`~torch.utils.data.DistributedSampler`, seeded as the
single-process shuffle: rank ``r`` of ``W`` takes every ``W``-th window of the epoch's
permutation, so the union of the ranks' batches ``b`` is the single-process batch ``b`` and one
process is the special case ``W = 1`` (the same permutation as before). Rank 0 validates,
writes checkpoints and logs; the others receive its validation result (for early stopping).

Not exactly the single-process run (see docs/ml.md): the gradient is averaged over ranks in
another floating-point order, the last batch of an epoch is padded with repeated windows when
the training set does not divide by ``W``, and each rank draws its own dropout masks.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import numpy.typing as npt

from roadpred._errors import ConfigError

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = ["DistContext", "setup"]

T = TypeVar("T")


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in a ``torch.distributed`` job (one process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False  # this process initialised the group and destroys it at the end

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Rank 0: the process that validates, checkpoints and logs."""
        return self.rank == 0

    def local_batch(self, batch_size: int) -> int:
        """Windows per rank and step, so that one step still sees ``batch_size`` windows."""
        if batch_size % self.world_size:
            raise ConfigError.invalid(
                "batch_size",
                batch_size,
                f"must divide by the {self.world_size} processes of this torchrun job",
            )
        return batch_size // self.world_size

    def epoch_indices(self, n: int, *, seed: int, epoch: int) -> npt.NDArray[np.int64]:
        """This rank's training windows for ``epoch``, in order (``DistributedSampler``)."""
        from torch.utils.data import DistributedSampler

        sampler: DistributedSampler[int] = DistributedSampler(
            range(n),  # type: ignore[arg-type]  # any sized sequence does
            num_replicas=self.world_size,
            rank=self.rank,
            shuffle=True,
            seed=seed,
        )
        sampler.set_epoch(epoch)
        return np.fromiter(iter(sampler), dtype=np.int64, count=len(sampler))

    def loss_step(
        self,
        model: nn.Module,
        loss_fn: Callable[[Any, torch.Tensor, torch.Tensor], tuple[torch.Tensor, int]],
        device: torch.device,
    ) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, int]]:
        """``(src, tgt) -> (loss, skipped)`` of one batch: ``loss_fn(model, src, tgt)``, inside
        :class:`DistributedDataParallel` when there are several processes (its ``forward`` must
        see the whole loss for the gradient hooks to fire), else ``loss_fn`` itself."""
        if not self.distributed:
            return lambda src, tgt: loss_fn(model, src, tgt)
        from torch import nn
        from torch.nn.parallel import DistributedDataParallel

        class _Loss(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model = model

            def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> tuple[torch.Tensor, int]:
                return loss_fn(self.model, src, tgt)

        ids = [device.index] if device.type == "cuda" else None
        wrapped = DistributedDataParallel(_Loss(), device_ids=ids)
        return lambda src, tgt: wrapped(src, tgt)

    def mean(self, value: float, device: torch.device) -> float:
        """The mean of ``value`` over the ranks."""
        if not self.distributed:
            return value
        import torch
        import torch.distributed as dist

        t = torch.tensor([value], dtype=torch.float64, device=device)
        dist.all_reduce(t)
        return float(t.item()) / self.world_size

    def from_main(self, obj: T) -> T:
        """Rank 0's ``obj`` on every rank."""
        if not self.distributed:
            return obj
        import torch.distributed as dist

        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def gather(self, obj: T) -> list[T]:
        """Every rank's ``obj``, in rank order (on every rank)."""
        if not self.distributed:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        """Wait for every rank, then destroy the process group if this context created it."""
        if not self.distributed:
            return
        import torch.distributed as dist

        dist.barrier()
        if self.owns_group:
            dist.destroy_process_group()


def setup(device: torch.device) -> tuple[DistContext, torch.device]:
    """Join the ``torch.distributed`` job described by torchrun's environment, if any.

    torchrun sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``;
    without them (or with ``WORLD_SIZE=1``) this is one process and nothing is initialised.
    On CUDA each process takes the GPU ``cuda:LOCAL_RANK`` and the backend is NCCL; on CPU gloo.

    Returns
    -------
    (DistContext, torch.device)
        This process's place in the job and the device it trains on.
    """
    import torch

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return DistContext(), device
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise ConfigError(
                f"LOCAL_RANK = {local} is invalid: this machine has {torch.cuda.device_count()} "
                "GPU(s); start at most that many processes per node"
            )
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    ctx = DistContext(
        rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local, owns_group=owns
    )
    return ctx, device
