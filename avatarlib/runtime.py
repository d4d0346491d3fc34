"""The one process-wide setting avatarlib makes: denormal floats flushed to zero.

SNARF's and gDNA's MLPs use softplus with beta 100 (:mod:`avatarlib.mlp`); its tails and their
gradients underflow into denormal numbers, which x86 CPUs multiply tens of times slower than
normal ones, so a training step can take several times as long. Flushing them to zero changes
no result above 1e-38.

``import avatarlib`` calls :func:`flush_denormals` once, for the importing thread. The setting
belongs to a thread: a process started by fork keeps it, a new thread or spawned process calls
this function itself (the world's scan workers do).
"""

import torch


def flush_denormals() -> None:
    """Flush denormal floats to zero on this thread (``torch.set_flush_denormal(True)``)."""
    torch.set_flush_denormal(True)
