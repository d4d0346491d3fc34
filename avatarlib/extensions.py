"""The library's C++ kernels, one extension module built on first use.

- ``csrc/fast_snarf_search.cpp``: Fast-SNARF's search, one fused loop per candidate
  (:mod:`avatarlib.fast_snarf.kernel`);
- ``csrc/body_seeds.cpp``: AG3D's posed-space seeds, one fused loop per posed point
  (:meth:`avatarlib.ag3d.deformer.BodyDeformer.seeds`).

``torch.utils.cpp_extension`` compiles both files into one module (g++ with OpenMP and ninja,
about a minute; the seeds' file, on ATen's headers alone, compiles beside the search's in a
third of its time) in torch's extension folder (``TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``), and loads it from there afterwards. When it cannot be built (no
compiler, a failed build) :func:`load` warns once and returns None; the search then runs as
compiled PyTorch steps and the seeds as PyTorch.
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
NAME = "avatarlib_kernels"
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
                f"the fused C++ kernels could not be built ({type(error).__name__}: "
                f"{first[:200]}); the search runs as compiled PyTorch steps instead, AG3D's "
                f"seeds as PyTorch",
                RuntimeWarning,
                stacklevel=3,
            )
    return _loaded["module"]


def main() -> None:
    """Build the kernels now and say how long it took (``make install`` calls it)."""
    start = time.perf_counter()
    built = load() is not None
    print(
        f"the fused C++ kernels (Fast-SNARF's search, AG3D's seeds): "
        f"{'ready' if built else 'not built (see the warning)'} "
        f"in {time.perf_counter() - start:.1f} s"
    )
