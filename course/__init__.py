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


BODY_MODEL = "AVATAR_BODY_MODEL"  # an SMPL file for chapters 1 and 2 (course_body)


def course_body():
    """The body model of chapters 1 and 2: the SMPL file that ``AVATAR_BODY_MODEL`` names (an
    official ``.pkl``, read without chumpy, for those who hold SMPL's licence), or the world's
    stick figure when the variable is unset or empty.

    Those two chapters build on the body alone. Chapters 3 to 7 learn from the world's scans
    and pictures, which are made of the stick figure, so they keep it whatever the variable
    says; ``python -m pipeline train --scans DIR --body-model PKL`` (and ``ag3d --images``)
    train on your own data fitted with your SMPL.
    """
    from data_synth.body import load_body

    path = os.environ.get(BODY_MODEL, "")
    if path and not os.path.isfile(path):
        raise FileNotFoundError(
            f"{BODY_MODEL}={path}: no such file; unset it to use the world's stick figure"
        )
    if path:
        print(f"the body model of {path} ({BODY_MODEL})")
    return load_body(path or None)


def world_body():
    """The world's stick figure, the body of chapters 3 to 7, which learn from the world's
    scans and pictures; with ``AVATAR_BODY_MODEL`` set, one line saying why it is not that
    file (:func:`course_body`)."""
    from data_synth.body import stick_figure_body

    if os.environ.get(BODY_MODEL):
        print(
            f"{BODY_MODEL} is set, but this chapter learns from the world's scans and pictures, "
            "which are made of the stick figure, so it uses the stick figure; chapters 1 and 2 "
            "use your file, and python -m pipeline train --scans DIR --body-model PKL trains "
            "on your own scans"
        )
    return stick_figure_body()


def load_my_solutions(chapter: str, notebook=None, quiet: bool = False):
    """Your exercise functions of an earlier chapter (:mod:`course.my_solutions`)."""
    from course.my_solutions import load_my_solutions as load

    return load(chapter, notebook, quiet)
