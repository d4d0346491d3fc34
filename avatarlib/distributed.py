"""Training on several processes: one batch split across ranks, gradients averaged by DDP.

``torchrun --nproc-per-node=N`` starts N copies of a command with ``RANK``, ``WORLD_SIZE`` and a
rendezvous address in their environment; :func:`init_from_env` joins them into one process
group (gloo on the CPU, nccl for CUDA). Every rank holds the whole model and the whole data.
The course's losses are means over a batch of B scans, so a step splits that way:

1. every rank draws the *whole* step's randomness (the batch's scans, their points, their
   bone points) from its own stream; the streams start alike (the same seeds) and stay alike,
   since every rank draws the same numbers. :meth:`Ranks.check_same` verifies it at each save;
2. each rank computes the loss of its own B / N scans (:meth:`Ranks.shard`);
3. DistributedDataParallel averages the gradients during backward. The mean of the N shard
   means is the mean over the whole batch, so the step equals one process's step on the full
   batch, up to the order of float sums (``tests/test_distributed.py`` measures it).

Rank 0 alone writes checkpoints (:class:`~avatarlib.training.Checkpointed`), atomically; all
ranks resume from the same file, and since their streams are one stream, the file holds it
once. A run interrupted on any rank and resumed equals one never interrupted.

Without torchrun everything is one rank (:data:`ONE`) and nothing here communicates.
"""

from __future__ import annotations

import contextlib
import os
import zlib
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class Ranks:
    """This process's place among the processes training together: ``rank`` of ``world``."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0, the one that writes files and shows progress."""
        return self.rank == 0

    def shard(self, batch: int) -> slice:
        """This rank's part of a batch of ``batch`` items: the ``batch / world`` from
        ``rank * batch / world`` on. A batch that does not split evenly is a ValueError (the
        averaged gradient would weight the ranks' items unequally)."""
        if batch % self.world:
            raise ValueError(
                f"a batch of {batch} does not split over {self.world} ranks: choose a batch "
                f"that is a multiple of --nproc-per-node"
            )
        size = batch // self.world
        return slice(self.rank * size, (self.rank + 1) * size)

    def mean(self, values: list[float]) -> list[float]:
        """The mean of each number over the ranks (all ranks call it, and get the same)."""
        if self.world == 1:
            return list(values)
        t = torch.tensor(values, dtype=torch.float64, device=_device())
        torch.distributed.all_reduce(t)
        return (t / self.world).tolist()

    def check_same(self, what: str, value: bytes) -> None:
        """A RuntimeError on every rank unless ``value`` (``what``, such as a random stream's
        state) is the same on all of them."""
        if self.world == 1:
            return
        crc = torch.tensor([zlib.crc32(value)], dtype=torch.int64, device=_device())
        low, high = crc.clone(), crc.clone()
        torch.distributed.all_reduce(low, torch.distributed.ReduceOp.MIN)
        torch.distributed.all_reduce(high, torch.distributed.ReduceOp.MAX)
        if low.item() != high.item():
            raise RuntimeError(
                f"{what} differs between the ranks: a rank drew random numbers the others did "
                "not (every random draw of a step must be made for the whole batch on every "
                "rank, before the batch is sharded)"
            )

    def barrier(self) -> None:
        """Wait until every rank has got here."""
        if self.world > 1:
            torch.distributed.barrier()

    @contextlib.contextmanager
    def main_first(self):
        """Run the block on rank 0 first, then on the others (building a cache once, say)."""
        if not self.main:
            self.barrier()
        yield
        if self.main:
            self.barrier()

    def loss_runner(self, model: nn.Module, loss_fn):
        """``loss_fn`` (step -> (loss, logs)) as the forward pass of ``model``: on several ranks
        through DistributedDataParallel, so that ``loss.backward()`` averages the gradients of
        all ranks; on one rank ``loss_fn`` itself."""
        if self.world == 1:
            return loss_fn
        from torch.nn.parallel import DistributedDataParallel

        device = model_device(model)
        devices = [device] if device.type == "cuda" else None
        # the warm-up leaves whole networks unused (no occupancy loss before the search)
        return DistributedDataParallel(
            _LossAsForward(model, loss_fn), device_ids=devices, find_unused_parameters=True
        )


ONE = Ranks()


class _LossAsForward(nn.Module):
    """``model`` with ``loss_fn(step)`` as its forward pass, for DDP to wrap: DDP averages the
    gradients of what a forward pass through it used."""

    def __init__(self, model: nn.Module, loss_fn):
        super().__init__()
        self.model, self.loss_fn = model, loss_fn

    def forward(self, step: int):
        return self.loss_fn(step)


def model_device(model: nn.Module) -> torch.device:
    """The device of ``model``'s first parameter (the CPU for a model without any)."""
    return next(model.parameters(), torch.empty(0)).device


def _device() -> torch.device:
    """Where the process group's collectives take their tensors."""
    backend = torch.distributed.get_backend()
    return torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else "cpu"


def current() -> Ranks:
    """The ranks of the process group this process is in (:data:`ONE` outside one)."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return ONE
    return Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())


def init_from_env(device: str = "cpu") -> Ranks:
    """Join the process group torchrun describes in the environment (``WORLD_SIZE`` > 1),
    gloo for ``device`` "cpu", nccl for "cuda" (each rank on GPU ``LOCAL_RANK``); without
    torchrun, :data:`ONE`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return ONE
    if torch.distributed.is_initialized():
        return current()
    backend = "gloo"
    if torch.device(device).type == "cuda":
        backend = "nccl"
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    torch.distributed.init_process_group(backend)
    return current()


def shutdown() -> None:
    """Leave the process group, if this process is in one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
