"""The fused C++ search kernel against the plain PyTorch search (the reference), and its
fallback when it cannot be built."""

import warnings

import pytest
import torch
from test_fast_snarf import toy_roots, world  # noqa: F401  (the fixture)

from avatarlib import extensions
from avatarlib.fast_snarf import search as fast_snarf
from avatarlib.fast_snarf.search import lookup, search, transform_grid
from avatarlib.fast_snarf.weight_grid import WeightGrid
from avatarlib.snarf.search import SNARF_SEED_BONES, seed_points

needs_kernel = pytest.mark.skipif(
    extensions.load() is None, reason="the kernel cannot be built here (see its warning)"
)


def assert_same_search(reference, fused, tolerance=1e-6):
    assert torch.equal(reference.valid, fused.valid)
    both = reference.valid
    assert ((reference.points - fused.points).norm(dim=-1)[both] <= tolerance).all()
    assert torch.equal(reference.steps, fused.steps)
    torch.testing.assert_close(fused.J_inv[both], reference.J_inv[both], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fused.residual[both], reference.residual[both], rtol=0, atol=1e-7)


@needs_kernel
@pytest.mark.float_compare  # the C++ kernel against PyTorch's ops, on either of their paths
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_kernel_finds_the_plain_searchs_roots(world, dtype):  # noqa: F811
    xd, bones, grid = world["xd"].to(dtype), world["bones"].to(dtype), world["grid"]
    grid = WeightGrid(grid.grid.to(dtype), grid.lo.to(dtype), grid.hi.to(dtype))
    T, seeds = transform_grid(grid, bones), seed_points(xd, bones, SNARF_SEED_BONES)
    plain, fused = search(xd, T, seeds, compile=False), search(xd, T, seeds)
    assert fused.points.dtype == dtype and plain.valid.sum() > 1000
    assert_same_search(plain, fused)


@needs_kernel
def test_nan_outside_and_singular_candidates_are_handled_as_the_plain_search_does():
    T, xc, xd = toy_roots(40)
    xd[0, 0] = float("nan")  # a NaN posed point
    outside = torch.tensor([1.2, 0.0, 0.0])  # a root outside the box: converges, not valid
    To = lookup(T, outside[None, None])[0, 0]
    xd[0, 1] = To[:, :3] @ outside + To[:, 3]
    seeds = torch.stack([xc + 0.05, xc + 5.0, xc + float("inf")], 2)  # near, far, infinite
    seeds[0, 1, 0] = outside + 0.01
    plain, fused = search(xd, T, seeds, compile=False), search(xd, T, seeds)
    assert_same_search(plain, fused)
    assert not fused.valid[0, 0].any() and not fused.valid[0, 1, 0]
    assert fused.residual[0, 1, 0] < 1e-4 and not fused.valid[..., 1:].any()
    # a singular grid: every transform zero, the first inverse Jacobian is the identity
    zero = T._replace(values=torch.zeros_like(T.values))
    plain, fused = search(xd, zero, seeds, compile=False), search(xd, zero, seeds)
    assert_same_search(plain, fused)
    unmoved = fused.steps == 0  # diverged at the seed (|x_d| > 0.5): J^-1 the identity
    assert unmoved.sum() > 10 and (fused.J_inv[unmoved] == torch.eye(3)).all()
    assert torch.equal(fused.points[unmoved], seeds[unmoved])
    empty = search(xd[:, :0], T, seeds[:, :0])
    assert empty.points.shape == (1, 0, 3, 3) and empty.valid.shape == (1, 0, 3)


@pytest.mark.slow
def test_without_the_kernel_the_compiled_search_runs_after_one_warning(world, monkeypatch):  # noqa: F811
    xd, bones, grid = world["xd"], world["bones"], world["grid"]
    T, seeds = transform_grid(grid, bones), seed_points(xd, bones, SNARF_SEED_BONES)
    compiled = search(xd, T, seeds, kernel=False)

    def no_compiler():
        raise RuntimeError("Error building extension 'avatarlib_kernels': g++ not found")

    monkeypatch.setattr(extensions, "_build", no_compiler)
    monkeypatch.setattr(extensions, "_loaded", {})
    with pytest.warns(RuntimeWarning, match="kernels could not be built .*g.. not found"):
        fallback = search(xd, T, seeds)
    assert torch.equal(fallback.valid, compiled.valid)
    assert torch.equal(fallback.points, compiled.points)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, then quietly compiled
        search(xd, T, seeds)
    monkeypatch.setattr(fast_snarf, "_compiled", {"failed": True})  # no torch.compile either
    plain = search(xd, T, seeds)
    assert torch.equal(plain.valid, search(xd, T, seeds, compile=False).valid)


def test_a_lock_left_by_a_stopped_build_is_removed_with_a_warning(tmp_path, monkeypatch):
    """torch's build waits forever on the lock a killed build leaves; an old one is removed
    (and named), a fresh one, a build under way, is kept."""
    import os
    import time

    from torch.utils.cpp_extension import _get_build_directory

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    lock = os.path.join(_get_build_directory(extensions.NAME, False), "lock")
    open(lock, "w").close()
    extensions.clear_stale_lock()
    assert os.path.exists(lock)  # fresh: a build may hold it
    old = time.time() - extensions.STALE_LOCK_S - 60
    os.utime(lock, (old, old))
    with pytest.warns(RuntimeWarning, match="left 11 minutes ago by a build that was stopped"):
        extensions.clear_stale_lock()
    assert not os.path.exists(lock)
    extensions.clear_stale_lock()  # none: nothing to do
