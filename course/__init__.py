"""Course machinery: releasing student notebooks, check cells, grading. Kept out of avatarlib."""
import os


def fast_mode() -> bool:
    """True when ``AVATAR_FAST=1``: every notebook shrinks its training loops (CI runs this way)."""
    return os.environ.get("AVATAR_FAST", "0") not in ("", "0", "false", "False")


def setup_notebook() -> bool:
    """CPU settings for a chapter, called in its first cell, before torch is imported.

    - OpenMP threads that spin while they wait compete with the Jupyter kernel's own threads;
      on a 2-core machine that made training loops many times slower in a kernel than in a
      script. ``OMP_WAIT_POLICY=PASSIVE`` lets them sleep (it only works before torch loads).
    - Denormal floats flushed to zero (softplus with beta 100 produces them).
    - matplotlib's Agg backend when there is no display.

    returns: fast_mode()
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import matplotlib
    import torch

    torch.set_flush_denormal(True)
    if not os.environ.get("DISPLAY"):
        matplotlib.use("Agg")
    return fast_mode()
