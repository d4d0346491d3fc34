"""Course machinery: releasing student notebooks, check cells, grading. Kept out of avatarlib."""

import os
import sys


def fast_mode() -> bool:
    """True when ``AVATAR_FAST=1``: every notebook shrinks its training loops (CI runs this way)."""
    return os.environ.get("AVATAR_FAST", "0") not in ("", "0", "false", "False")


def setup_notebook() -> bool:
    """CPU settings for a chapter, called in its first cell.

    - OpenMP's threads are left to spin briefly while they wait (its default): one kernel alone
      trains chapter 3's avatar at 0.23 s a step that way against 0.46 s with sleeping threads
      (``OMP_WAIT_POLICY=PASSIVE``), measured on 2 cores. Kernels side by side are the opposite
      case (two spinning kernels ran 5 times slower than two passive ones), so the grader,
      which runs two, sets ``PASSIVE`` for its kernels (:func:`course.execution.kernel_env`).
    - Denormal floats flushed to zero (:mod:`avatarlib.runtime`).
    - matplotlib's Agg backend in a script run without a display. A Jupyter kernel keeps its
      inline backend, which draws the figures into the notebook with no display at all (Agg
      there would show none).

    returns: fast_mode()
    """
    import matplotlib

    from avatarlib.runtime import flush_denormals

    flush_denormals()
    if not os.environ.get("DISPLAY") and "ipykernel" not in sys.modules:
        matplotlib.use("Agg")
    return fast_mode()


def load_my_solutions(chapter: str, notebook=None, quiet: bool = False):
    """Your exercise functions of an earlier chapter (:mod:`course.my_solutions`)."""
    from course.my_solutions import load_my_solutions as load

    return load(chapter, notebook, quiet)
