"""Fast-SNARF's search as one fused C++ loop per candidate, the CPU's counterpart of the
official CUDA kernel (``csrc/fast_snarf_search.cpp``); and AG3D's posed-space seeds as one fused
loop per posed point (``csrc/body_seeds.cpp``), in the same extension.

:func:`avatarlib.fast_snarf.search` runs a Broyden step of all active candidates as one
compiled PyTorch function, and between steps gathers and scatters the active set in Python.
The kernel runs each candidate's whole loop (start, steps, stop tests) with its 24 numbers in
registers, the candidates spread over torch's threads: no per-step Python, no compaction, no
state written to memory between steps. Its arithmetic is :mod:`avatarlib.fast_snarf`'s, in
the same order, so the two agree to rounding (``tests/test_fast_snarf_kernel.py``).

:meth:`avatarlib.ag3d_deformer.BodyDeformer.seeds` finds each posed point's nearest posed
vertices with a k-d tree (scipy), then blends, selects and inverts transforms as batched
PyTorch. The seeds kernel does it all per point: the nearest vertices by brute force (a few
hundred), the weights, the top two bones and the three 4 x 4 inverses (by the adjugate), with
no tensors in between; it agrees with the PyTorch seeds to rounding
(``tests/test_body_seeds_kernel.py``).

The extension, one module of both files, is compiled on first use by
``torch.utils.cpp_extension`` (g++ with OpenMP and ninja, about a minute; the seeds' file, on
ATen's headers alone, compiles beside the search's in a third of its time) into torch's
extension folder (``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``), and
loaded from there afterwards. When it cannot be built (no compiler, a failed build)
:func:`load` warns once and returns None, the search falls back to the compiled PyTorch steps
and the seeds to their PyTorch path.
"""

from __future__ import annotations

import os
import sys
import time
import warnings

import torch

SOURCES = [
    os.path.join(os.path.dirname(__file__), "csrc", name)
    for name in ("fast_snarf_search.cpp", "body_seeds.cpp")
]
NAME = "avatar_fast_snarf_search"
_loaded: dict = {}


def _build():
    """Compile (or load the cached build of) the extension. pip's ninja lives beside this
    Python, which need not be on PATH (a virtual environment run without activating it)."""
    from torch.utils.cpp_extension import load as build

    here = os.path.dirname(sys.executable)
    if here not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
    clear_stale_lock()
    return build(NAME, SOURCES, extra_cflags=cflags(), extra_ldflags=["-fopenmp"], verbose=False)


STALE_LOCK_S = 600  # a build takes about a minute; a lock this old was left by a stopped one


def clear_stale_lock() -> None:
    """Remove the build folder's lock file when it is older than :data:`STALE_LOCK_S`, with a
    warning naming it: a build that was killed leaves it behind, and torch's next build waits
    for it forever (every later import of the kernel hangs, silently)."""
    from torch.utils.cpp_extension import _get_build_directory

    lock = os.path.join(_get_build_directory(NAME, False), "lock")
    try:
        age = time.time() - os.path.getmtime(lock)
    except OSError:  # no lock: nothing to clear
        return
    if age > STALE_LOCK_S:
        warnings.warn(
            f"removing {lock}, left {age / 60:.0f} minutes ago by a build that was stopped "
            f"(torch would wait for it forever)",
            RuntimeWarning,
            stacklevel=2,
        )
        os.remove(lock)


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
                f"{first[:200]}); the search runs as compiled PyTorch steps instead, AG3D's "
                f"seeds as PyTorch",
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


def body_seeds(
    x: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, bones: torch.Tensor, k: int
):
    """The kernel's seeds of AG3D's deformer (:meth:`~avatarlib.ag3d_deformer.BodyDeformer.
    seeds`), all tensors of one dtype on the CPU.

    Args:
        x: (B, N, 3) posed points.
        posed: (B, P, 3) the posed vertices searched for each point's k nearest.
        weights: (P, J) their skinning weights.
        bones: (B, J, 4, 4) bone transforms.
        k: the nearest vertices averaged, 1 <= k <= P.

    Returns:
        (B, N, 3, 3): x moved back by the inverse of its blended transform, then by those of its
        two most-weighted bones; or None when the kernel is not available.
    """
    module = load()
    if module is None:
        return None
    return module.body_seeds(x, posed, weights, bones, k)


def main() -> None:
    """Build the kernels now and say how long it took (``make install`` calls it)."""
    start = time.perf_counter()
    built = load() is not None
    print(
        f"the fused Fast-SNARF kernels (search, AG3D's seeds): "
        f"{'ready' if built else 'not built (see the warning)'} "
        f"in {time.perf_counter() - start:.1f} s"
    )
