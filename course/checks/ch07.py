"""Checks of chapter 7, Fast-SNARF voxel skinning.

Every reference here is written out independently of ``avatarlib``, point by point in numpy:
the blend of the bones at each node, trilinear interpolation from the eight corners,
``numpy.linalg.inv``, Broyden's update as in chapter 2, duplicates by pairwise distances.
"""

from __future__ import annotations

import functools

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
        else:
            hint = ""
        raise CheckFailed(
            f"batch {b}, point {n}, candidate {k}: got valid={bool(got[b, n, k])},"
            f" expected {bool(want[b, n, k])}.{hint}"
        )
    return "each valid candidate within tol of an earlier valid one dropped"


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
}

check = functools.partial(run_check, EXERCISES)
