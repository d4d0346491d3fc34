"""Fast-SNARF (Chen et al. 2023): SNARF's correspondence search on a voxel grid.

SNARF evaluates its skinning MLP at every Broyden step of every candidate. Fast-SNARF makes a
step cost one trilinear lookup and a few 3x3 products:

1. **voxel skinning weights**: the canonical weights live on a grid over the canonical body's box
   (:class:`~avatarlib.fast_snarf.weight_grid.WeightGrid`; Fast-SNARF: 16 x 64 x 64, thin along
   depth), taken from the body model, from a skinning MLP evaluated at the nodes, or learned
   node by node (:class:`~avatarlib.fast_snarf.weight_grid.LearnedWeightGrid`);
2. **precomputed skinning**: for the current bones, every node stores its blended transform
   T(v) = sum_j w_j(v) A_j[:3, :4] (12 numbers). Blending is linear in w, so the trilinear
   interpolation of T *is* the blend of the trilinear weights: the search solves exactly
   SNARF's equation with the grid's weights as the skinning field,

       g(x_c) = T(x_c) [x_c; 1] - x_d = 0                             (SNARF Eq. 5)

3. **a fixed budget of steps for all candidates at once** (Fast-SNARF: 10). The official CUDA
   kernel runs one thread per candidate, and so does this one on the CPU
   (:mod:`avatarlib.fast_snarf.kernel`, C++ with OpenMP). Without it, one Broyden step of all
   active candidates is one compiled function (``torch.compile`` of :func:`advance`; plain
   PyTorch where no compiler is present, and with ``compile=False``, the reference), and
   finished candidates leave the active set once a quarter of it has finished.

A candidate is valid when its residual fell under ``cvg_thresh`` (1e-4), it never exceeded
``dvg_thresh`` (0.5) and it lies inside the grid's box; valid candidates within 1e-4 of an earlier
one are dropped (:func:`avatarlib.snarf.search.unique_candidates`). Unlike the official kernel, a
converged candidate keeps stepping until its residual is under ``polish`` (1e-6) or the budget ends:
with a residual of 1e-4 two seeds of one root can land 2e-4 apart, too far to be merged.

Gradients come from the implicit function theorem as in SNARF (Eq. 12-13), dx_c = -J^{-1} dg,
with J^{-1} either Broyden's own final estimate (Fast-SNARF, free) or the exact inverse of the
Jacobian of g at the root (``jacobian="exact"``).

Legend: ``B`` batch, ``N`` posed points, ``K`` seeds, ``M`` candidates, ``J`` bones,
``D, H, W`` grid size along z, y, x; 3x3 matrices flattened row-major to 9 numbers.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from .._checks import check_number, check_same, check_tensor
from ..snarf.search import (
    SNARF_SEED_BONES,
    Correspondences,
    implicit_step,
    inverse3,
    jacobian,
    seed_points,
    unique_candidates,
)
from . import kernel as fast_snarf_kernel
from .weight_grid import WeightGrid

#: Below this many active candidates a step runs eagerly (compiling for tiny sizes costs more).
_COMPILE_MIN_ROWS = 256
#: The active set is compacted when more than this share of it has finished.
_COMPACT = 0.25


class TransformGrid(NamedTuple):
    """The blended transforms of a pose at the nodes of a weight grid."""

    values: torch.Tensor  # (B, D, H, W, 12): sum_j w_j A_j[:3, :4] at each node, row-major
    lo: torch.Tensor  # (3,) the box's corner
    hi: torch.Tensor  # (3,) the opposite corner


class FastCorrespondences(NamedTuple):
    points: torch.Tensor  # (B, N, K, 3) canonical candidates
    valid: torch.Tensor  # (B, N, K) bool: converged, never diverged, inside the box
    residual: torch.Tensor  # (B, N, K) |g| at each candidate
    J_inv: torch.Tensor  # (B, N, K, 3, 3) Broyden's inverse Jacobian at each candidate
    steps: torch.Tensor  # (B, N, K) long: steps taken

    @property
    def correspondences(self) -> Correspondences:
        """The candidates as the SNARF search's :class:`~avatarlib.snarf.search.Correspondences`."""
        return Correspondences(self.points, self.valid, self.residual)


def transform_grid(weights: WeightGrid, bones: torch.Tensor) -> TransformGrid:
    """Precompute sum_j w_j(v) A_j at every node v of ``weights`` for bones (B, J, 4, 4).

    One grid serves the whole batch, or one grid per batch element pairs with the bones.
    Differentiable in the grid (an MLP evaluated at the nodes) and in the bones.
    """
    G, J = weights.grid.shape[:2]
    dims = {"J": J}
    check_tensor("bones", bones, ("B", "J", 4, 4), dims)
    if G not in (1, dims["B"]):
        raise ValueError(
            f"weights: expected 1 grid or one per batch element ({dims['B']}), got {G}"
        )
    check_same("bones", bones, weights.grid, "the weight grid")
    A = bones[:, :, :3, :].reshape(len(bones), J, 12)
    values = torch.einsum("gjzyx,bjc->bzyxc" if G == 1 else "bjzyx,bjc->bzyxc", weights.grid, A)
    return TransformGrid(values, weights.lo, weights.hi)


def trilinear(
    values: torch.Tensor,
    x: torch.Tensor,
    offset: torch.Tensor,
    lo: torch.Tensor,
    spacing: torch.Tensor,
) -> torch.Tensor:
    """(M, C) trilinear interpolation of node values at points x (M, 3), by hand.

    values: (G, D, H, W, C) the node values of G grids; offset: (M,) long, the index of each
    point's grid's first node in the flattened values (g D H W);
    lo: (3,) the box corner, spacing (3,) the node spacing along x, y, z. Outside the box the
    nearest face's values are used (``grid_sample``'s ``padding_mode="border"``); a NaN
    coordinate reads the first node (rather than an index out of range).
    """
    size = torch.tensor(values.shape[-4:-1][::-1], dtype=x.dtype, device=x.device)  # W, H, D
    W, H = values.shape[-2], values.shape[-3]
    p = torch.minimum(((x - lo) / spacing).nan_to_num(0.0).clamp(min=0), size - 1)  # node index
    i = torch.minimum(p.floor(), size - 2)
    f = p - i  # (M, 3) in [0, 1]
    i = i.long()
    base = offset + i[:, 0] + W * (i[:, 1] + H * i[:, 2])
    flat = values.reshape(-1, values.shape[-1])
    out = 0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                weight = (
                    (f[:, 0] if dx else 1 - f[:, 0])
                    * (f[:, 1] if dy else 1 - f[:, 1])
                    * (f[:, 2] if dz else 1 - f[:, 2])
                )
                out = out + weight[:, None] * flat[base + dx + W * (dy + H * dz)]
    return out


def _grid_geometry(transforms: TransformGrid, x: torch.Tensor):
    B, D, H, W, _ = transforms.values.shape
    lo, hi = transforms.lo.to(x), transforms.hi.to(x)
    spacing = (hi - lo) / torch.tensor([W - 1, H - 1, D - 1], dtype=x.dtype, device=x.device)
    return lo, hi, spacing


def lookup(transforms: TransformGrid, x: torch.Tensor) -> torch.Tensor:
    """(B, M, 3, 4) the interpolated transforms at canonical points x (B, M, 3)."""
    check_tensor("x", x, (transforms.values.shape[0], "M", 3))
    check_same("x", x, transforms.values, "transforms.values")
    B, M, _ = x.shape
    D, H, W = transforms.values.shape[1:4]
    lo, _, spacing = _grid_geometry(transforms, x)
    offset = (torch.arange(B, device=x.device) * (D * H * W)).repeat_interleave(M)
    return trilinear(transforms.values, x.reshape(-1, 3), offset, lo, spacing).view(B, M, 3, 4)


def skin(transforms: TransformGrid, x: torch.Tensor) -> torch.Tensor:
    """(B, M, 3) T(x) [x; 1]: points x (B, M, 3) skinned by their interpolated transforms."""
    T = lookup(transforms, x)
    return (T[..., :3] @ x[..., None])[..., 0] + T[..., 3]


def _matvec(A: tuple, v: tuple) -> tuple:
    """A v for a 3x3 matrix given as 9 row-major columns (M,) and a vector as 3 columns."""
    return tuple(A[3 * r] * v[0] + A[3 * r + 1] * v[1] + A[3 * r + 2] * v[2] for r in range(3))


def broyden_step(x, g, J_inv, target, offset, values, lo, spacing):
    """One Broyden step for M candidates, written column by column so that ``torch.compile``
    fuses it into one loop (each candidate's numbers stay in registers).

    x, g, target: (M, 3) iterate, residual g(x), posed point; J_inv: (M, 9) inverse Jacobian
    estimate; offset, values, lo, spacing: the transform grid as :func:`trilinear` reads it.
    Returns the new x, g and J_inv:

        dx = -J_inv g,    x' = x + dx,    dg = g(x') - g
        J_inv' = J_inv + (dx - J_inv dg) (dx^T J_inv) / (dx^T J_inv dg)      ("good" Broyden)
    """
    J = J_inv.unbind(-1)
    dx = tuple(-c for c in _matvec(J, g.unbind(-1)))
    x_new = x + torch.stack(dx, -1)
    T = trilinear(values, x_new, offset, lo, spacing).unbind(-1)
    g_new = (
        torch.stack(_matvec(T[0:3] + T[4:7] + T[8:11], x_new.unbind(-1)), -1)
        + torch.stack(T[3::4], -1)
        - target
    )
    J_dg = _matvec(J, (g_new - g).unbind(-1))
    denom = dx[0] * J_dg[0] + dx[1] * J_dg[1] + dx[2] * J_dg[2]
    denom = torch.where(denom.abs() < 1e-12, 1e-12, denom)  # dx = 0: no update
    dx_J = tuple(dx[0] * J[c] + dx[1] * J[3 + c] + dx[2] * J[6 + c] for c in range(3))
    u = tuple((dx[r] - J_dg[r]) / denom for r in range(3))
    J_new = torch.stack([J[3 * r + c] + u[r] * dx_J[c] for r in range(3) for c in range(3)], -1)
    return x_new, g_new, J_new


# A candidate's state is one row of 24 numbers, so that compacting the active set is one gather.
_X, _G, _J, _TARGET, _BEST_X = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), slice(18, 21)
_BEST, _NORM, _STEPS = 21, 22, 23


def start(x, target, offset, values, lo, spacing):
    """Candidate states (M, 24) at seeds x (M, 3): the first inverse Jacobian is the inverse of
    the interpolated blended rotation."""
    T = trilinear(values, x, offset, lo, spacing).view(-1, 3, 4)
    g = (T[..., :3] * x[:, None, :]).sum(-1) + T[..., 3] - target
    norm = g.norm(dim=-1, keepdim=True)
    best = torch.where(torch.isfinite(norm), norm, torch.inf)
    return torch.cat(
        [x, g, inverse3(T[..., :3]).flatten(1), target, x, best, norm, torch.zeros_like(norm)], 1
    )


def finished(state, polish: float, dvg_thresh: float):
    """(M,) bool: candidates whose best residual is under ``polish`` or that diverged."""
    return (state[:, _BEST] < polish) | ~(state[:, _NORM] <= dvg_thresh)


def advance(state, offset, values, lo, spacing, polish: float, dvg_thresh: float):
    """One :func:`broyden_step` of the unfinished candidate states (M, 24): the new states (the
    best iterate kept, finished candidates left as they are) and which are finished now."""
    x, g, J_inv = broyden_step(
        state[:, _X], state[:, _G], state[:, _J], state[:, _TARGET], offset, values, lo, spacing
    )
    norm = g.norm(dim=-1, keepdim=True)
    best = state[:, _BEST : _BEST + 1]
    better = norm < best  # False where norm is NaN
    new = torch.cat(
        [
            x,
            g,
            J_inv,
            state[:, _TARGET],
            torch.where(better, x, state[:, _BEST_X]),
            torch.where(better, norm, best),
            norm,
            state[:, _STEPS:] + 1,
        ],
        1,
    )
    new = torch.where(finished(state, polish, dvg_thresh)[:, None], state, new)
    return new, finished(new, polish, dvg_thresh)


_compiled = {}


def _compiled_call(name: str, fn, compile: bool, rows: int, *args):
    """fn(*args), compiled (once per process) if wanted, possible and worth it."""
    if not compile or rows < _COMPILE_MIN_ROWS or _compiled.get("failed"):
        return fn(*args)
    try:
        if name not in _compiled:
            _compiled[name] = torch.compile(fn, dynamic=True)
        return _compiled[name](*args)
    except Exception as error:  # no C++ compiler, an unsupported platform, ...
        _compiled["failed"] = True
        first = str(error).splitlines()[0] if str(error) else ""
        warnings.warn(
            f"torch.compile of the Fast-SNARF search failed ({type(error).__name__}: "
            f"{first}); running it uncompiled from now on",
            RuntimeWarning,
            stacklevel=3,
        )
        return fn(*args)


def search(
    posed: torch.Tensor,
    transforms: TransformGrid,
    seeds: torch.Tensor,
    steps: int = 10,
    cvg_thresh: float = 1e-4,
    dvg_thresh: float = 0.5,
    polish: float = 1e-6,
    compile: bool = True,
    kernel: bool = True,
) -> FastCorrespondences:
    """Fast-SNARF's Broyden search from seeds for posed points.

    Each candidate takes at most ``steps`` steps; it stops once its best residual is under
    ``polish`` or its residual is over ``dvg_thresh``. It is valid if its best residual is under
    ``cvg_thresh``, it did not diverge and it lies in the grid's box. The first inverse Jacobian
    is the inverse of the interpolated blended rotation at the seed. No gradients (see
    :func:`implicit_points`). A NaN or infinite posed point or seed gives an invalid candidate;
    empty batches (B = 0 or N = 0) give empty results.

    Args:
        posed: (B, N, 3) posed points.
        transforms: the pose's :class:`TransformGrid` (:func:`transform_grid`).
        seeds: (B, N, K, 3) canonical starting points.
        steps: the budget of steps of each candidate.
        cvg_thresh, dvg_thresh, polish: thresholds on |g|, 0 < polish <= cvg_thresh < dvg_thresh.
        compile: run fast: on the CPU the fused C++ kernel (with ``kernel``), else each step
            fused by ``torch.compile`` (the first call compiles); each falls back to the next
            with one warning when it cannot be built. False: plain PyTorch steps, the
            reference the others are tested against.
        kernel: use the fused kernel (:mod:`avatarlib.fast_snarf.kernel`) when compiling.

    Returns:
        the :class:`FastCorrespondences` of the B N K candidates.
    """
    dims = {}
    check_tensor("posed", posed, ("B", "N", 3), dims)
    check_tensor("seeds", seeds, ("B", "N", "K", 3), dims)
    check_tensor("transforms.values", transforms.values, ("B", "D", "H", "W", 12), dims)
    check_same("seeds", seeds, posed, "posed")
    check_same("transforms.values", transforms.values, posed, "posed")
    if not 0 < polish <= cvg_thresh < dvg_thresh:
        raise ValueError(
            f"polish, cvg_thresh, dvg_thresh: expected 0 < polish <= cvg_thresh < "
            f"dvg_thresh, got {polish}, {cvg_thresh} and {dvg_thresh}"
        )
    check_number("steps", steps, 0, integer=True)
    B, N, K = seeds.shape[:3]
    M = B * N * K
    with torch.no_grad():
        values = transforms.values.detach()
        lo, hi, spacing = _grid_geometry(transforms, posed)
        D, H, W = values.shape[1:4]
        target = posed[:, :, None].expand(-1, -1, K, -1).reshape(M, 3)
        fused = None
        if compile and kernel and values.device.type == "cpu":
            fused = fast_snarf_kernel.search(
                values, target, seeds.reshape(M, 3), N * K, lo, hi, spacing, steps,
                cvg_thresh, dvg_thresh, polish,
            )  # fmt: skip
        if fused is not None:
            best_x, valid, best, J_inv, taken = fused
            return FastCorrespondences(
                best_x.view(B, N, K, 3),
                valid.view(B, N, K),
                best.view(B, N, K),
                J_inv.view(B, N, K, 3, 3),
                taken.view(B, N, K),
            )
        offset = (torch.arange(B, device=posed.device) * (D * H * W)).repeat_interleave(N * K)
        grid = (values, lo, spacing)
        state = _compiled_call(
            "start", start, compile, M, seeds.reshape(M, 3), target, offset, *grid
        )
        final, rows = state, torch.arange(M, device=posed.device)
        for step in range(steps):
            state, done = _compiled_call(
                "advance", advance, compile, len(rows), state, offset, *grid, polish, dvg_thresh
            )
            if done.all():
                break
            if step < steps - 1 and done.sum() > len(rows) * _COMPACT:
                final[rows[done]] = state[done]
                keep = ~done
                state, rows, offset = state[keep], rows[keep], offset[keep]
        final[rows] = state
        best_x, best = final[:, _BEST_X], final[:, _BEST]
        inside = ((best_x >= lo) & (best_x <= hi)).all(-1)
        valid = (best < cvg_thresh) & (final[:, _NORM] <= dvg_thresh) & inside
    return FastCorrespondences(
        best_x.reshape(B, N, K, 3),
        valid.view(B, N, K),
        best.view(B, N, K),
        final[:, _J].reshape(B, N, K, 3, 3),
        final[:, _STEPS].long().view(B, N, K),
    )


def exact_jacobian(transforms: TransformGrid, x: torch.Tensor) -> torch.Tensor:
    """(B, M, 3, 3) the exact Jacobian dg/dx_c at canonical points x (B, M, 3): the blended
    rotation plus the variation of the interpolated transform (3 backward passes)."""
    return jacobian(lambda p: skin(transforms._replace(values=transforms.values.detach()), p), x)


def implicit_points(
    corr: FastCorrespondences,
    posed: torch.Tensor,
    transforms: TransformGrid,
    jacobian: str = "broyden",
) -> torch.Tensor:
    """(B, N, K, 3) the candidates, differentiable by the implicit function theorem.

    The value equals ``corr.points``; the gradient dx_c = -J^{-1} dg flows into the transform
    grid (so the weights and the bones) and the posed points. jacobian: ``"broyden"`` reuses
    the search's final inverse Jacobian (Fast-SNARF), ``"exact"`` inverts the exact Jacobian at
    the root. Invalid candidates keep no gradient.
    """
    if jacobian not in ("broyden", "exact"):
        raise ValueError(f"jacobian: expected 'broyden' or 'exact', got {jacobian!r}")
    dims = {}
    check_tensor("corr.points", corr.points, ("B", "N", "K", 3), dims)
    check_tensor("corr.J_inv", corr.J_inv, ("B", "N", "K", 3, 3), dims)
    check_tensor("posed", posed, ("B", "N", 3), dims)
    check_same("posed", posed, transforms.values, "transforms.values")
    B, N, K, _ = corr.points.shape
    x = corr.points.detach().reshape(B, N * K, 3)
    J_inv = (
        corr.J_inv.reshape(B, N * K, 3, 3)
        if jacobian == "broyden"
        else inverse3(exact_jacobian(transforms, x))
    )
    target = posed[:, :, None].expand(-1, -1, K, -1).reshape(B, N * K, 3)
    moved = implicit_step(x, skin(transforms, x), target, J_inv)
    return torch.where(corr.valid.reshape(B, N * K, 1), moved, x).view(B, N, K, 3)


class FastSnarf:
    """Fast-SNARF as a deformer: ``deformer(posed, bones, weights) -> (corr, points)``, the
    same call as :class:`avatarlib.snarf.search.SnarfSearch` (SNARF's search).

    weights: a :class:`WeightGrid` (the body model's weights, or a learned grid's current
    ones: :class:`~avatarlib.fast_snarf.weight_grid.LearnedWeightGrid`), or a weights function
    (M, 3), (M,) -> (M, J) such as a skinning MLP, evaluated at the nodes of a grid at every call
    (Fast-SNARF's ``mlp`` mode).

    Args:
        box: (lo, hi) the grid's box, needed for a weights function.
        resolution: (D, H, W) the grid of a weights function.
        per_subject: evaluate a weights function once per batch element (a field conditioned
            on each subject's code, as in gDNA) rather than once for the whole batch.
        seed_bones: the bones whose rigid inverses seed the search (SNARF's nine).
        steps, cvg_thresh, dvg_thresh, polish, compile: :func:`search`.
        jacobian: the implicit gradient's inverse Jacobian, ``"broyden"`` or ``"exact"``.
    """

    def __init__(
        self,
        box: tuple | None = None,
        resolution: tuple = (16, 64, 64),
        per_subject: bool = False,
        seed_bones=SNARF_SEED_BONES,
        steps: int = 10,
        cvg_thresh: float = 1e-4,
        dvg_thresh: float = 0.5,
        polish: float = 1e-6,
        jacobian: str = "broyden",
        compile: bool = True,
    ):
        if jacobian not in ("broyden", "exact"):
            raise ValueError(f"jacobian: expected 'broyden' or 'exact', got {jacobian!r}")
        self.box, self.resolution, self.per_subject = box, tuple(resolution), per_subject
        self.seed_bones, self.steps, self.polish = tuple(seed_bones), steps, polish
        self.cvg_thresh, self.dvg_thresh = cvg_thresh, dvg_thresh
        self.jacobian, self.compile = jacobian, compile

    def grid(self, weights, count: int) -> WeightGrid:
        """The weight grid of a :class:`WeightGrid` or a weights function (see the class)."""
        if isinstance(weights, WeightGrid):
            return weights
        if self.box is None:
            raise ValueError(
                "box: a FastSnarf given a weights function needs the box (lo, hi) "
                "of its grid; WeightGrid.box(canonical_vertices) gives the body's"
            )
        lo, hi = self.box
        return WeightGrid.from_field(
            weights, lo, hi, self.resolution, count if self.per_subject else 1
        )

    def __call__(
        self, posed: torch.Tensor, bones: torch.Tensor, weights, seeds: torch.Tensor | None = None
    ):
        """Candidates of posed points (B, N, 3) under bones (B, J, 4, 4): the de-duplicated
        :class:`~avatarlib.snarf.search.Correspondences` and the points (B, N, K, 3), carrying the
        implicit gradient when gradients are enabled. seeds: (B, N, K, 3) instead of the bones'."""
        dims = {}
        check_tensor("posed", posed, ("B", "N", 3), dims)
        check_tensor("bones", bones, ("B", "J", 4, 4), dims)
        check_same("posed", posed, bones, "bones")
        transforms = transform_grid(self.grid(weights, dims["B"]), bones)
        seeds = seed_points(posed, bones, self.seed_bones) if seeds is None else seeds
        fast = search(
            posed,
            transforms,
            seeds,
            self.steps,
            self.cvg_thresh,
            self.dvg_thresh,
            self.polish,
            self.compile,
        )
        fast = unique_candidates(fast, 1e-4)
        points = (
            implicit_points(fast, posed, transforms, self.jacobian)
            if torch.is_grad_enabled()
            else fast.points
        )
        return fast.correspondences, points
