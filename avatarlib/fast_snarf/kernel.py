"""Fast-SNARF's search as one fused C++ loop per candidate, the CPU's counterpart of the
official CUDA kernel (``csrc/fast_snarf_search.cpp``, built by :mod:`avatarlib.extensions`).

:func:`avatarlib.fast_snarf.search.search` runs a Broyden step of all active candidates as one
compiled PyTorch function, and between steps gathers and scatters the active set in Python.
The kernel runs each candidate's whole loop (start, steps, stop tests) with its 24 numbers in
registers, the candidates spread over torch's threads: no per-step Python, no compaction, no
state written to memory between steps. Its arithmetic is :mod:`avatarlib.fast_snarf.search`'s, in
the same order, so the two agree to rounding (``tests/test_fast_snarf_kernel.py``).
"""

from __future__ import annotations

import torch

from .. import extensions


def search(
    values: torch.Tensor,
    targets: torch.Tensor,
    seeds: torch.Tensor,
    per_grid: int,
    lo: torch.Tensor,
    hi: torch.Tensor,
    spacing: torch.Tensor,
    steps: int,
    cvg_thresh: float,
    dvg_thresh: float,
    polish: float,
):
    """The kernel's search of M candidates, candidate m on grid ``m // per_grid``.

    Args:
        values: (G, D, H, W, 12) the transform grids, on the CPU.
        targets, seeds: (M, 3) each candidate's posed point and canonical start.
        per_grid: candidates per grid (N K).
        lo, hi, spacing: (3,) the grids' box and node spacing along x, y, z.
        steps, cvg_thresh, dvg_thresh, polish: as :func:`avatarlib.fast_snarf.search.search`'s.

    Returns:
        tuple: best iterate (M, 3), valid (M,) bool, best residual (M,), final inverse
        Jacobian (M, 9) and steps taken (M,) long; or None when the kernel is not available.
    """
    module = extensions.load()
    if module is None:
        return None
    return module.search(
        values, targets, seeds, per_grid, lo, hi, spacing, steps, cvg_thresh, dvg_thresh, polish
    )
