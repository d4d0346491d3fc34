"""Training on several processes: one batch split across ranks, gradients averaged by hand.

``torchrun --nproc-per-node=N`` starts N copies of a command with ``RANK``, ``WORLD_SIZE`` and a
rendezvous address in their environment; :func:`init_from_env` joins them into one process
group (gloo on the CPU, nccl for CUDA). Every rank holds the whole model and the whole data.
The course's losses are means over a batch of B items (scans, images), so a step splits that way:

1. every rank draws the *whole* step's randomness (the batch's items, their points, their
   noise) from its own stream; the streams start alike (the same seeds) and stay alike, since
   every rank draws the same numbers. :meth:`Ranks.check_same` verifies it at each save;
2. each rank computes the loss of its own B / N items (:meth:`Ranks.shard`): a mean over them,
   or, where the items weigh unequally (a mean over pixels of pictures that cover different
   numbers of them), its share of the whole batch's mean (:meth:`Ranks.mean_over`);
3. :func:`~avatarlib.training.descend` averages the gradients over the ranks after backward
   (:meth:`Ranks.average_gradients`). The mean of the N shard means is the mean over the whole
   batch, so the step equals one process's step on the full batch, up to the order of float
   sums (``tests/test_distributed.py`` measures it).

Averaging by hand, as EG3D (AG3D's base) does, instead of wrapping the model in
DistributedDataParallel: a GAN step is two backward passes on two networks with their own
optimisers, and R1 differentiates a gradient, neither of which fits DDP's one forward, one
backward. One mechanism then serves every loop of the library.

Rank 0 alone writes checkpoints (:class:`~avatarlib.checkpoint.Checkpointed`), atomically; all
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


@dataclass(frozen=True)
class Ranks:
    """This process's place among the processes training together: ``rank`` of ``world``."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0, the one that writes files and shows progress."""
        return self.rank == 0

    def shard(self, batch: int, group: int = 1) -> torch.Tensor:
        """This rank's items (an index tensor) of a batch of ``batch``.

        On one rank, all of them; with ``group`` 1, the ``batch / world`` from
        ``rank * batch / world`` on. A discriminator's minibatch standard deviation
        (:func:`~avatarlib.discriminator.minibatch_stddev`) couples the items of each of its
        groups, item i with items i + batch / group, i + 2 batch / group, ...: with ``group``
        g, each rank gets whole groups, in the order in which its own g-groups are the same
        ones. A batch that does not split into ``world`` x ``group`` is a ValueError (the
        averaged gradient would weight the ranks' items unequally, or the groups would
        change)."""
        if self.world == 1:
            return torch.arange(batch)
        if batch % (self.world * group):
            whole = "" if group == 1 else f" in whole groups of {group}"
            raise ValueError(
                f"a batch of {batch} does not split over {self.world} ranks{whole}: choose a "
                f"batch that is a multiple of {self.world * group} (--nproc-per-node"
                + ("" if group == 1 else f" x {group}")
                + ")"
            )
        columns = batch // group // self.world  # of the (group, batch / group) grid
        grid = torch.arange(batch).view(group, batch // group)
        return grid[:, self.rank * columns : (self.rank + 1) * columns].reshape(-1)

    def mean(self, values: list[float]) -> list[float]:
        """The mean of each number over the ranks (all ranks call it, and get the same)."""
        if self.world == 1:
            return list(values)
        t = torch.tensor(values, dtype=torch.float64, device=_device())
        torch.distributed.all_reduce(t)
        return (t / self.world).tolist()

    def mean_over(self, values: torch.Tensor) -> torch.Tensor:
        """This rank's share of the mean of all ranks' ``values`` (any shape, this rank's
        count of them may differ from the others'): sum(values) x world / the total count, so
        that the ranks' average is the mean over all. On one rank, ``values.mean()``; with no
        values anywhere, 0 (still connected to ``values``' graph)."""
        if self.world == 1:
            return values.mean() if values.numel() else values.sum() * 0
        count = torch.tensor([values.numel()], dtype=torch.float64, device=_device())
        torch.distributed.all_reduce(count)
        return values.sum() * (self.world / max(count.item(), 1.0))

    def average_gradients(self, parameters) -> None:
        """Replace each parameter's gradient by its mean over the ranks, in one all-reduce.
        A parameter without a gradient on some ranks counts as zero there; one without a
        gradient on every rank keeps none (as on one process, its optimiser skips it)."""
        if self.world == 1:
            return
        parameters = list(parameters)
        have = [p.grad is not None for p in parameters]
        have = torch.tensor(have, dtype=torch.int32, device=_device())
        torch.distributed.all_reduce(have)
        used = [p for p, n in zip(parameters, have.tolist()) if n]
        for p in used:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if not used:
            return
        flat = torch.cat([p.grad.reshape(-1) for p in used])
        torch.distributed.all_reduce(flat)
        flat /= self.world
        for p, g in zip(used, flat.split([p.numel() for p in used])):
            p.grad.copy_(g.view_as(p))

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


ONE = Ranks()


def _device() -> torch.device:
    """Where the process group's collectives take their tensors."""
    backend = torch.distributed.get_backend()
    return torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else "cpu"


def current() -> Ranks:
    """The ranks of the process group this process is in (:data:`ONE` outside one)."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return ONE
    return Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size())


def init_from_env(device: torch.device | str = "cpu") -> Ranks:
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
