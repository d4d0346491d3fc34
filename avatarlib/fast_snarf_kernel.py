"""Fast-SNARF's search as one fused C++ loop per candidate, the CPU's counterpart of the
official CUDA kernel (``csrc/fast_snarf_search.cpp``).

:func:`avatarlib.fast_snarf.search` runs a Broyden step of all active candidates as one
compiled PyTorch function, and between steps gathers and scatters the active set in Python.
The kernel runs each candidate's whole loop (start, steps, stop tests) with its 24 numbers in
registers, the candidates spread over torch's threads: no per-step Python, no compaction, no
state written to memory between steps. Its arithmetic is :mod:`avatarlib.fast_snarf`'s, in
the same order, so the two agree to rounding (``tests/test_fast_snarf_kernel.py``).

The extension is compiled on first use by ``torch.utils.cpp_extension`` (g++ with OpenMP and
ninja, about a minute) into torch's extension folder (``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``), and loaded from there afterwards. When it cannot be built (no
compiler, a failed build) :func:`load` warns once and returns None, and the search falls back
to the compiled PyTorch steps.
"""

from __future__ import annotations

import os
import sys
import time
import warnings

import torch

SOURCE = os.path.join(os.path.dirname(__file__), "csrc", "fast_snarf_search.cpp")
NAME = "avatar_fast_snarf_search"
_loaded: dict = {}


def _build():
    """Compile (or load the cached build of) the extension. pip's ninja lives beside this
    Python, which need not be on PATH (a virtual environment run without activating it)."""
    from torch.utils.cpp_extension import load as build

    here = os.path.dirname(sys.executable)
    if here not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
    return build(NAME, [SOURCE], extra_cflags=cflags(), extra_ldflags=["-fopenmp"], verbose=False)


def cflags() -> list[str]:
    """The compiler's flags: AVX2 where this CPU has it (1.14x on the benchmark's search, the
    same roots bit for bit, measured), never FMA, whose fused rounding would part the
    kernel's numbers from the PyTorch search's."""
    avx2 = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")
    return ["-O3", "-fopenmp"] + (["-mavx2"] if avx2 else [])


def load():
    """The extension module, built on first use; None (after one RuntimeWarning saying why)
    when it cannot be built."""
    if "module" not in _loaded:
        try:
            _loaded["module"] = _build()
        except Exception as error:  # no compiler, no ninja, a failed build, ...
            _loaded["module"] = None
            first = str(error).strip().splitlines()[0] if str(error).strip() else ""
            warnings.warn(
                f"the fused Fast-SNARF kernel could not be built ({type(error).__name__}: "
                f"{first[:200]}); the search runs as compiled PyTorch steps instead",
                RuntimeWarning,
                stacklevel=3,
            )
    return _loaded["module"]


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
        steps, cvg_thresh, dvg_thresh, polish: as :func:`avatarlib.fast_snarf.search`'s.

    Returns:
        tuple: best iterate (M, 3), valid (M,) bool, best residual (M,), final inverse
        Jacobian (M, 9) and steps taken (M,) long; or None when the kernel is not available.
    """
    module = load()
    if module is None:
        return None
    return module.search(
        values, targets, seeds, per_grid, lo, hi, spacing, steps, cvg_thresh, dvg_thresh, polish
    )


def main() -> None:
    """Build the kernel now and say how long it took (``make install`` calls it)."""
    start = time.perf_counter()
    built = load() is not None
    print(
        f"the fused Fast-SNARF kernel: {'ready' if built else 'not built (see the warning)'} "
        f"in {time.perf_counter() - start:.1f} s"
    )
