"""Checks of chapter 7, Fast-SNARF voxel skinning.

Every reference here is written out independently of ``avatarlib``, point by point in numpy:
the blend of the bones at each node, trilinear interpolation from the eight corners,
``numpy.linalg.inv``, Broyden's update as in chapter 2, duplicates by pairwise distances.
The capstone's reference is the library's pipeline (``fast_snarf.search``,
``snarf.unique_candidates``, ``fast_snarf.implicit_points`` with the exact Jacobian), and the
pieces the student's capstone is given are the check's own, so that the capstone's grade does
not depend on the chapter's other exercises.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np
import torch

from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "fast_snarf",
    "grid_sample",
    "linalg",
    "inverse3",
    "transform_grid",
    "lookup",
    "unique_candidates",
    "WeightGrid",
)


def _random_bones(g: torch.Generator, B: int, J: int) -> torch.Tensor:
    bones = torch.eye(4, dtype=torch.float64).repeat(B, J, 1, 1)
    bones[..., :3, :] = bones[..., :3, :] + 0.3 * torch.randn(
        B, J, 3, 4, generator=g, dtype=torch.float64
    )
    return bones


def check_precompute(precompute_transforms) -> str:
    g = torch.Generator().manual_seed(0)
    J, D, H, W = 3, 2, 3, 4
    weights = torch.rand(J, D, H, W, generator=g, dtype=torch.float64)
    weights = weights / weights.sum(0)
    bones = _random_bones(g, 2, J)
    got = as_tensor(
        "precompute_transforms",
        call("precompute_transforms", precompute_transforms, weights, bones),
        (2, D, H, W, 12),
    )
    w, A = weights.numpy(), bones.numpy()
    want = np.zeros((2, D, H, W, 12))
    for b in range(2):
        for z in range(D):
            for y in range(H):
                for x in range(W):
                    blend = sum(w[j, z, y, x] * A[b, j, :3, :4] for j in range(J))
                    want[b, z, y, x] = blend.ravel()
    (b, z, y, x), err = worst(got, torch.as_tensor(want))
    if err > 1e-9:
        row, ref = got[b, z, y, x].numpy(), want[b, z, y, x]
        if np.allclose(row, ref.reshape(3, 4).T.ravel(), atol=1e-9):
            hint = (
                " That is column-major: store the three rows of the 3 x 4 blend one after another."
            )
        else:
            hint = " Expected sum_j w_j(node) A_j[:3, :4], one 3 x 4 blend per node and batch."
        raise CheckFailed(
            f"batch {b}, node (z, y, x) = {(z, y, x)}: got {row.round(4).tolist()},"
            f" expected {ref.round(4).tolist()}.{hint}"
        )
    return "sum_j w_j A_j[:3, :4] at every node, 12 numbers row by row"


def _trilinear(values: np.ndarray, p: np.ndarray, lo, hi) -> np.ndarray:
    """values (D, H, W, C) at one point p (3,), by hand from the eight corners."""
    D, H, W, _ = values.shape
    size = np.array([W, H, D])
    u = np.clip((p - lo) / (hi - lo) * (size - 1), 0, size - 1)  # node index along x, y, z
    i0 = np.clip(np.floor(u).astype(int), 0, size - 2)
    f = u - i0
    out = 0
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        ix, iy, iz = i0 + c
        out = out + np.prod(np.where(c, f, 1 - f)) * values[iz, iy, ix]
    return out


def check_interpolate(interpolate) -> str:
    g = torch.Generator().manual_seed(1)
    values = torch.randn(3, 4, 5, 2, generator=g, dtype=torch.float64)
    lo = torch.tensor([-1.0, -0.5, 0.2], dtype=torch.float64)
    hi = torch.tensor([1.0, 1.5, 0.8], dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(20, 3, generator=g, dtype=torch.float64)
    x[0] = lo  # a corner node
    x[1] = lo + (hi - lo) * torch.tensor([0.25, 2 / 3, 0.5], dtype=torch.float64)  # a node
    x[2] = hi + 0.3  # outside: the border
    x[3] = torch.tensor([0.0, -2.0, 0.5], dtype=torch.float64)  # outside along y only
    got = as_tensor("interpolate", call("interpolate", interpolate, values, x, lo, hi), (20, 2))
    V, X, L, Hh = values.numpy(), x.numpy(), lo.numpy(), hi.numpy()
    want = torch.as_tensor(np.stack([_trilinear(V, p, L, Hh) for p in X]))
    (i,), err = worst(got, want)
    if err > 1e-9:
        row = got[i].numpy()
        if i in (2, 3) and np.allclose(got[4:], want[4:], atol=1e-9):
            hint = (
                " Points outside the box should take the nearest face's values (clamp the "
                "node index, as grid_sample's padding_mode='border')."
            )
        elif np.allclose(row, values[0, 0, 0].numpy()) and i != 0:
            hint = " Every point got the first node: check the node index computation."
        else:
            swapped = _trilinear(V.transpose(2, 1, 0, 3), X[i, ::-1], L[::-1], Hh[::-1])
            if np.allclose(row, swapped, atol=1e-9):
                hint = " The axes are swapped: x indexes the last grid axis (W), z the first (D)."
            else:
                hint = (
                    " Expected the mix of the eight corners of the point's cell, corner "
                    "(i, j, k) weighted by the product of f or 1 - f along each axis, with "
                    "nodes at lo + (hi - lo) * n / (size - 1)."
                )
        raise CheckFailed(
            f"point {i} at {X[i].round(3).tolist()}: got {row.round(5).tolist()}, "
            f"expected {want[i].numpy().round(5).tolist()}.{hint}"
        )
    return "the eight corners of each point's cell, nodes on the box's faces, border outside"


def check_inverse(inverse_3x3) -> str:
    g = torch.Generator().manual_seed(2)
    A = torch.randn(40, 3, 3, generator=g, dtype=torch.float64)
    rot = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    A[0] = rot * torch.tensor([1.0, 1.3, 0.7], dtype=torch.float64)  # a blended rotation
    got = as_tensor("inverse_3x3", call("inverse_3x3", inverse_3x3, A), (40, 3, 3))
    want = torch.as_tensor(np.linalg.inv(A.numpy()))
    (i,), err = worst(got, want, item_dims=2)
    if err > 1e-8:
        row = got[i]
        if torch.allclose(row, A[i].T, atol=1e-8):
            hint = (
                " That is the transpose, the inverse of a rotation only. Fast-SNARF's CUDA "
                "kernel starts from it; a blend of rotations is not a rotation."
            )
        elif torch.allclose(row * torch.det(A[i]), want[i] * torch.det(A[i]) ** 2, atol=1e-6):
            hint = " Divide the adjugate by the determinant."
        elif torch.allclose(row.T, want[i], atol=1e-8):
            hint = " The adjugate is the transpose of the cofactor matrix."
        else:
            hint = " Expected adj(A) / det(A), the cofactors transposed."
        raise CheckFailed(
            f"matrix {i}: got {row.numpy().round(4).tolist()}, expected "
            f"{want[i].numpy().round(4).tolist()}.{hint}"
        )
    singular = torch.tensor(
        [[[1.0, 2, 3], [2, 4, 6], [0, 1, 1]], [[float("nan")] * 3] * 3], dtype=torch.float64
    )
    out = call("inverse_3x3", inverse_3x3, singular)
    if not isinstance(out, torch.Tensor) or not torch.equal(
        out, torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    ):
        raise CheckFailed(
            "a singular matrix and a matrix of NaN should give the identity (a safe "
            "first step), not infinity or NaN: test |det| > 1e-12 and finiteness"
        )
    return "adj(A) / det(A), the identity where A is singular"


def _transform_at(x: torch.Tensor) -> torch.Tensor:
    """A smooth non-linear (M, 3) -> (M, 3, 4) transform field, for the Broyden check."""
    a = torch.sin(x[:, :1] * 2) * 0.3
    T = torch.zeros(len(x), 3, 4, dtype=x.dtype)
    T[:, 0, 0], T[:, 1, 1], T[:, 2, 2] = 1 + a[:, 0], 1 - a[:, 0] / 2, 1.0
    T[:, 0, 1], T[:, 1, 0] = x[:, 2] * 0.2, -x[:, 2] * 0.2
    T[:, :, 3] = torch.cos(x) * 0.1
    return T


def _skin(x: np.ndarray) -> np.ndarray:
    T = _transform_at(torch.as_tensor(x)).numpy()
    return np.einsum("mij,mj->mi", T[:, :, :3], x) + T[:, :, 3]


def check_broyden_step(broyden_step) -> str:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(12, 3, generator=g, dtype=torch.float64) * 0.5
    target = torch.as_tensor(
        _skin((x + 0.05 * torch.randn(12, 3, generator=g, dtype=torch.float64)).numpy())
    )
    gx = torch.as_tensor(_skin(x.numpy())) - target
    J_inv = torch.eye(3, dtype=torch.float64).repeat(12, 1, 1) + 0.05 * torch.randn(
        12, 3, 3, generator=g, dtype=torch.float64
    )
    out = call(
        "broyden_step", broyden_step, x.clone(), gx.clone(), J_inv.clone(), target, _transform_at
    )
    if not isinstance(out, tuple) or len(out) != 3:
        raise CheckFailed(
            "broyden_step should return (x_new (M, 3), g_new (M, 3), J_inv_new (M, 3, 3))"
        )
    x_new = as_tensor("x_new", out[0], (12, 3))
    g_new = as_tensor("g_new", out[1], (12, 3))
    J_new = as_tensor("J_inv_new", out[2], (12, 3, 3))
    Jn, gn, xn, tn = J_inv.numpy(), gx.numpy(), x.numpy(), target.numpy()
    dx = -np.einsum("mij,mj->mi", Jn, gn)
    want_x = xn + dx
    want_g = _skin(want_x) - tn
    dg = want_g - gn
    J_dg = np.einsum("mij,mj->mi", Jn, dg)
    dxJ = np.einsum("mi,mij->mj", dx, Jn)
    want_J = (
        Jn
        + np.einsum("mi,mj->mij", dx - J_dg, dxJ) / np.einsum("mi,mi->m", dx, J_dg)[:, None, None]
    )
    (i,), err = worst(x_new, torch.as_tensor(want_x))
    if err > 1e-9:
        hint = (
            " The step goes against the residual: x_new = x - J_inv g."
            if np.allclose(x_new[i].numpy(), xn[i] - dx[i])
            else " Expected x_new = x - J_inv g (J_inv (M, 3, 3) times g (M, 3) per row)."
        )
        raise CheckFailed(
            f"row {i}: x_new {x_new[i].numpy().round(5).tolist()}, expected "
            f"{want_x[i].round(5).tolist()}.{hint}"
        )
    (i,), err = worst(g_new, torch.as_tensor(want_g))
    if err > 1e-9:
        raise CheckFailed(
            f"row {i}: g_new {g_new[i].numpy().round(5).tolist()}, expected "
            f"{want_g[i].round(5).tolist()}: the residual at x_new, "
            "T(x_new)[:, :3] x_new + T(x_new)[:, 3] - target"
        )
    (i,), err = worst(J_new, torch.as_tensor(want_J), item_dims=2)
    if err > 1e-8:
        bad = (
            Jn
            + np.einsum("mi,mj->mij", dx - J_dg, dg) / np.einsum("mi,mi->m", dg, dg)[:, None, None]
        )
        hint = (
            " That is the 'bad' Broyden update (dg^T in the numerator); SNARF uses the good "
            "one, (dx - J_inv dg) (dx^T J_inv) / (dx^T J_inv dg)."
            if np.allclose(J_new[i].numpy(), bad[i], atol=1e-8)
            else " Expected J_inv + (dx - J_inv dg) (dx^T J_inv) / (dx^T J_inv dg), chapter 2's "
            "update."
        )
        raise CheckFailed(
            f"row {i}: the updated inverse Jacobian differs from chapter 2's "
            f"Sherman-Morrison update (largest error {err:.2e}).{hint}"
        )
    return "x - J_inv g, the residual there, and the good Broyden update of J_inv"


def check_duplicates(drop_duplicates) -> str:
    g = torch.Generator().manual_seed(4)
    points = torch.randn(2, 6, 5, 3, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 6, 5, generator=g) > 0.2
    points[0, 0, 3] = points[0, 0, 1] + 0.5e-4  # a copy of candidate 1
    points[0, 0, 4] = points[0, 0, 1] - 0.3e-4  # and another
    valid[0, 0, 1:] = True
    points[1, 2, 2] = points[1, 2, 0] + 2e-4  # close, but farther than tol
    valid[1, 2] = True
    points[0, 3, 4] = points[0, 3, 2]  # a copy of an invalid candidate
    valid[0, 3, 2], valid[0, 3, 4] = False, True
    step = torch.tensor([0.7e-4, 0.0, 0.0], dtype=torch.float64)
    points[1, 4, 1] = points[1, 4, 0] + step  # a chain A ~ B ~ C: B near A, C near B,
    points[1, 4, 3] = points[1, 4, 0] + 2 * step  # and C 1.4e-4 from A
    valid[1, 4] = True
    got = call("drop_duplicates", drop_duplicates, points, valid.clone(), 1e-4)
    if not isinstance(got, torch.Tensor) or got.shape != valid.shape or got.dtype != torch.bool:
        raise CheckFailed(
            f"drop_duplicates should return a bool tensor of shape {tuple(valid.shape)}"
        )
    P, Vd = points.numpy(), valid.numpy()
    want = Vd.copy()
    for b, n in np.ndindex(2, 6):
        for k in range(5):
            for j in range(k):
                if Vd[b, n, j] and Vd[b, n, k] and np.linalg.norm(P[b, n, k] - P[b, n, j]) < 1e-4:
                    want[b, n, k] = False
    wrong = got.numpy() != want
    if wrong.any():
        b, n, k = (int(i) for i in np.argwhere(wrong)[0])
        if (got.numpy() & ~Vd).any():
            hint = " An invalid candidate came back valid: only ever switch candidates off."
        elif (b, n) == (0, 0) and not got[0, 0, 1]:
            hint = (
                " Keep the first copy of each root (the earliest seed) and drop the later "
                "ones; the official kernel keeps the last, this course the first."
            )
        elif (b, n) == (0, 3):
            hint = " An invalid candidate is not a root: it cannot make a valid one a duplicate."
        elif (b, n) == (1, 2):
            hint = " Candidates 2e-4 apart are two roots at tol 1e-4: compare the distance to tol."
        elif (b, n, k) == (1, 4, 3) and got[1, 4, 3]:
            hint = (
                " A chain A ~ B ~ C: candidate 3 is within tol of candidate 1, which was valid on "
                "input, so it goes, although candidate 1 goes too. Compare each candidate with "
                "every earlier candidate that was valid on input, not only with those still kept."
            )
        else:
            hint = ""
        raise CheckFailed(
            f"batch {b}, point {n}, candidate {k}: got valid={bool(got[b, n, k])},"
            f" expected {bool(want[b, n, k])}.{hint}"
        )
    return "each valid candidate within tol of an earlier valid one dropped, chains included"


# ---------------------------------------------------------------------------------------------
# the capstone: a training loss through the fast search


def _pieces(counts: dict, steps: int = 30, polish: float = 1e-12) -> SimpleNamespace:
    """The check's own pieces for the capstone (the library's, wrapped to the chapter's
    signatures), each counting its calls in ``counts``."""
    from avatarlib.fast_snarf import search as fast_snarf
    from avatarlib.snarf import search as snarf

    def counted(name, fn):
        def piece(*args):
            counts[name] = counts.get(name, 0) + 1
            return fn(*args)

        return piece

    def precompute(weights, bones):
        return torch.einsum("jzyx,bjrc->bzyxrc", weights, bones[:, :, :3, :]).flatten(-2)

    def interpolate(values, x, lo, hi):
        D, H, W = values.shape[:3]
        spacing = (hi - lo) / torch.tensor([W - 1, H - 1, D - 1], dtype=x.dtype)
        offset = torch.zeros(len(x), dtype=torch.long)
        return fast_snarf.trilinear(values[None], x, offset, lo, spacing)

    def search(posed, seeds, values, lo, hi):
        grid = fast_snarf.TransformGrid(values[None], lo, hi)
        c = fast_snarf.search(posed[None], grid, seeds[None], steps, polish=polish, compile=False)
        return c.points[0], c.valid[0]

    def duplicates(points, valid, tol):
        corr = snarf.Correspondences(points, valid, torch.zeros(valid.shape, dtype=points.dtype))
        return snarf.unique_candidates(corr, tol).valid

    return SimpleNamespace(
        precompute_transforms=counted("precompute_transforms", precompute),
        interpolate=counted("interpolate", interpolate),
        inverse_3x3=counted("inverse_3x3", snarf.inverse3),
        search=counted("search", search),
        drop_duplicates=counted("drop_duplicates", duplicates),
    )


def capstone_problem(seed: int = 5):
    """A tiny float64 problem: (posed (N, 3), bones (1, J, 4, 4), weights (J, D, H, W), lo, hi,
    seeds (N, K, 3), loss_fn). Three bones, a 4 x 6 x 6 grid of smooth weights, eight points,
    three seeds each: two near the root (one root found twice), one far."""
    from avatarlib.fast_snarf import search as fast_snarf

    g = torch.Generator().manual_seed(seed)
    J, D, H, W, N = 3, 4, 6, 6, 8
    lo = torch.tensor([-1.0, -1.0, -0.5], dtype=torch.float64)
    hi = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64)
    z, y, x = torch.meshgrid(
        *(
            torch.linspace(float(lo[i]), float(hi[i]), n, dtype=torch.float64)
            for i, n in ((2, D), (1, H), (0, W))
        ),
        indexing="ij",
    )
    nodes = torch.stack([x, y, z], -1)  # (D, H, W, 3)
    logits = nodes @ (2 * torch.randn(3, J, generator=g, dtype=torch.float64))
    weights = logits.softmax(-1).permute(3, 0, 1, 2).contiguous()  # (J, D, H, W)
    bones = torch.eye(4, dtype=torch.float64).repeat(1, J, 1, 1)
    axis = 0.3 * torch.randn(J, 3, generator=g, dtype=torch.float64)
    skew = torch.zeros(J, 3, 3, dtype=torch.float64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    bones[0, :, :3, :3] = torch.matrix_exp(skew - skew.transpose(1, 2))
    bones[0, :, :3, 3] = 0.1 * torch.randn(J, 3, generator=g, dtype=torch.float64)
    canonical = 0.5 * (2 * torch.rand(N, 3, generator=g, dtype=torch.float64) - 1) * (hi - lo) / 2
    values = torch.einsum("jzyx,bjrc->bzyxrc", weights, bones[:, :, :3, :]).flatten(-2)
    posed = fast_snarf.skin(fast_snarf.TransformGrid(values, lo, hi), canonical[None])[0]
    near = canonical[:, None] + 0.03 * torch.randn(N, 2, 3, generator=g, dtype=torch.float64)
    far = canonical[:, None] + 0.6 * torch.randn(N, 1, 3, generator=g, dtype=torch.float64)
    seeds = torch.cat([near, far], 1)  # (N, 3, 3)
    anchor = torch.randn(N, 3, 3, generator=g, dtype=torch.float64)

    def loss_fn(x_c, valid):
        """A smooth loss of the valid candidates (N, K, 3); invalid ones count nothing."""
        per = torch.sin(3 * x_c + anchor).sum(-1) + (x_c**2).sum(-1)
        return torch.where(valid, per, torch.zeros_like(per)).sum()

    return posed, bones, weights, lo, hi, seeds, loss_fn


def _capstone_reference(posed, bones, weights, lo, hi, seeds, loss_fn, steps=30, polish=1e-12):
    """The library's pipeline: (loss, bones' gradient, weights' gradient), and the loss and
    gradients of two typical mistakes (duplicates kept; the sign of the step flipped)."""
    from avatarlib.fast_snarf import search as fast_snarf
    from avatarlib.snarf import search as snarf

    bones, weights = bones.clone().requires_grad_(True), weights.clone().requires_grad_(True)
    grid = fast_snarf.TransformGrid(
        torch.einsum("jzyx,bjrc->bzyxrc", weights, bones[:, :, :3, :]).flatten(-2), lo, hi
    )
    with torch.no_grad():
        raw = fast_snarf.search(posed[None], grid, seeds[None], steps, polish=polish, compile=False)
    corr = snarf.unique_candidates(raw, 1e-4)
    x_c = fast_snarf.implicit_points(corr, posed[None], grid, "exact")[0]
    loss = loss_fn(x_c, corr.valid[0])
    grads = torch.autograd.grad(loss, (bones, weights), retain_graph=True)
    flipped = 2 * raw.points[0].detach() - x_c  # the same value, the gradient negated
    flipped_grads = torch.autograd.grad(loss_fn(flipped, corr.valid[0]), (bones, weights))
    with torch.no_grad():
        kept = loss_fn(raw.points[0], raw.valid[0])
    return loss.detach(), grads, kept, flipped_grads


def check_fast_search_loss(fast_search_loss) -> str:
    posed, bones, weights, lo, hi, seeds, loss_fn = capstone_problem()
    loss, (d_bones, d_weights), kept_loss, flipped = _capstone_reference(
        posed, bones, weights, lo, hi, seeds, loss_fn
    )
    counts = {}
    b = bones.clone().requires_grad_(True)
    w = weights.clone().requires_grad_(True)
    got = call(
        "fast_search_loss",
        fast_search_loss,
        posed,
        b,
        w,
        lo,
        hi,
        seeds,
        loss_fn,
        _pieces(counts),
    )
    got = as_tensor("fast_search_loss", got, ())
    value = float(got.detach())
    missing = [
        name
        for name in ("precompute_transforms", "search", "drop_duplicates", "inverse_3x3")
        if not counts.get(name)
    ]
    if missing:
        raise CheckFailed(
            f"fast_search_loss never called pieces.{missing[0]}: assemble the loss from the "
            "pieces it is given (pieces.precompute_transforms, pieces.search, "
            "pieces.drop_duplicates, pieces.interpolate, pieces.inverse_3x3), not from your "
            "own functions of this notebook, so that the capstone is graded on its own"
        )
    if abs(value - float(loss)) > 1e-8 * max(1.0, abs(float(loss))):
        if abs(value - float(kept_loss)) < 1e-8 * max(1.0, abs(float(kept_loss))):
            hint = (
                " That is the loss with every valid candidate, a root found by two seeds "
                "counted twice: drop the duplicates (pieces.drop_duplicates, tol 1e-4) first."
            )
        else:
            hint = (
                " Its value should be loss_fn at the roots the search found (x_c equals x* in "
                "value), with the candidates pieces.search and pieces.drop_duplicates call valid."
            )
        raise CheckFailed(f"loss {value:.8f}, expected {float(loss):.8f}.{hint}")
    if not got.requires_grad:
        raise CheckFailed(
            "the loss carries no gradient: compute the transforms with gradients "
            "(pieces.precompute_transforms outside torch.no_grad) and re-attach the roots, "
            "x_c = x* - J^-1 (g(x*) - g(x*).detach())"
        )
    grads = torch.autograd.grad(got, (b, w), allow_unused=True)
    for name, have, want, bad in (
        ("bones", grads[0], d_bones, flipped[0]),
        ("weights", grads[1], d_weights, flipped[1]),
    ):
        have = torch.zeros_like(want) if have is None else have
        error = float((have - want).norm() / want.norm())
        if error > 1e-6:
            if float(have.norm()) < 1e-12:
                hint = (
                    f" No gradient reaches the {name}: re-attach the roots by the implicit "
                    "function theorem, x_c = x* - J^-1 (g(x*) - g(x*).detach()), with g "
                    "computed from the transforms that carry gradients."
                )
            elif float((have - bad).norm() / want.norm()) < 1e-6:
                hint = (
                    " The gradient has the wrong sign: dx_c = -J^-1 dg, so x_c = x* - J^-1 "
                    "(g - g.detach())."
                )
            else:
                hint = (
                    " Expected dx_c = -J^-1 dg/dtheta, with J the exact Jacobian dg/dx at the "
                    "root (the transforms held fixed) and J^-1 from pieces.inverse_3x3."
                )
            raise CheckFailed(
                f"the gradient with respect to the {name} differs from the library's "
                f"(relative error {error:.1e}).{hint}"
            )
    return "the loss at the de-duplicated roots; the implicit gradients of the bones and weights"


EXERCISES = {
    "precompute": Exercise(
        "precompute",
        "precompute_transforms",
        2,
        check_precompute,
        _REFERENCE,
        "the blended transform at every voxel",
    ),
    "interpolate": Exercise(
        "interpolate",
        "interpolate",
        2,
        check_interpolate,
        _REFERENCE,
        "trilinear interpolation by hand",
    ),
    "inverse": Exercise(
        "inverse", "inverse_3x3", 2, check_inverse, _REFERENCE, "3 x 3 inverses by the adjugate"
    ),
    "broyden_step": Exercise(
        "broyden_step",
        "broyden_step",
        2,
        check_broyden_step,
        _REFERENCE,
        "one Broyden step on the precomputed transforms",
    ),
    "duplicates": Exercise(
        "duplicates", "drop_duplicates", 2, check_duplicates, _REFERENCE, "removing duplicate roots"
    ),
    "fast_search_loss": Exercise(
        "fast_search_loss",
        "fast_search_loss",
        3,
        check_fast_search_loss,
        _REFERENCE,
        "a training loss through your fast search (capstone)",
    ),
}

check = functools.partial(run_check, EXERCISES)
