"""Where avatarlib computes: denormal floats flushed to zero, random draws on their generator's
device.

SNARF's and gDNA's MLPs use softplus with beta 100 (:mod:`avatarlib.mlp`); its tails and their
gradients underflow into denormal numbers, which x86 CPUs multiply tens of times slower than
normal ones, so a training step can take several times as long. Flushing them to zero changes
no result above 1e-38.

``import avatarlib`` calls :func:`flush_denormals` once, for the importing thread. The setting
belongs to a thread: a process started by fork keeps it, a new thread or spawned process calls
this function itself (the world's scan workers do).

A function that takes a ``torch.Generator`` draws on that generator's device
(:func:`draw_device`) and moves the numbers to its inputs' afterwards, so that one seed gives the
same draws whether the inputs are on the CPU or a GPU.
"""

from __future__ import annotations

import torch


def flush_denormals() -> None:
    """Flush denormal floats to zero on this thread (``torch.set_flush_denormal(True)``)."""
    torch.set_flush_denormal(True)


def draw_device(generator: torch.Generator | None, like: torch.Tensor) -> torch.device:
    """Where to draw: on the generator's device (the same numbers whatever device the points
    are on; they move there afterwards), or without one on the points' own."""
    return generator.device if generator is not None else like.device
