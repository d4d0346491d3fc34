"""Checks of chapter 2, SNARF root finding."""

from __future__ import annotations

import functools

import torch

from avatarlib.snarf.aggregation import hard_max
from avatarlib.snarf.broyden import broyden
from avatarlib.snarf.search import implicit_step, seed_points
from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "scipy",
    "correspondences",
    "seed_points",
    "broyden",
    "implicit_points",
    "hard_max",
    "soft_blend",
    "skinning_jacobian",
)


def _random_bones(B: int = 2, J: int = 24, seed: int = 0) -> torch.Tensor:
    from avatarlib import axis_angle_to_matrix

    g = torch.Generator().manual_seed(seed)
    A = torch.eye(4, dtype=torch.float64).repeat(B, J, 1, 1)
    A[..., :3, :3] = axis_angle_to_matrix(torch.randn(B, J, 3, generator=g, dtype=torch.float64))
    A[..., :3, 3] = 0.3 * torch.randn(B, J, 3, generator=g, dtype=torch.float64)
    return A


def check_seeds(seeds) -> str:
    bones = _random_bones()
    g = torch.Generator().manual_seed(1)
    posed = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    for bones_k in ((0, 1, 2, 4, 5, 16, 17, 18, 19), (3, 7)):
        got = as_tensor(
            "seeds", call("seeds", seeds, posed, bones, bones_k), (2, 30, len(bones_k), 3)
        )
        want = seed_points(posed, bones, bones_k)
        (b, n, k), err = worst(got, want)
        if err > 1e-8:
            moved = (
                torch.einsum("ij,j->i", bones[b, bones_k[k], :3, :3], got[b, n, k])
                + bones[b, bones_k[k], :3, 3]
            )
            forward = (
                torch.einsum("ij,j->i", bones[b, bones_k[k], :3, :3], posed[b, n])
                + bones[b, bones_k[k], :3, 3]
            )
            if (moved - posed[b, n]).abs().max() < 1e-8:
                hint = (
                    " Moving your seed forward with that bone does give the posed point, so "
                    "the seed order is off: the last axis lists the seed bones in the order given."
                )
            elif (forward - got[b, n, k]).abs().max() < 1e-8:
                hint = (
                    " Your seed is A_k x_d: the posed point moved forward by the bone. A seed "
                    "undoes the bone: x_c = A_k^{-1} x_d."
                )
            else:
                hint = (
                    " A seed is the posed point moved back by one bone: x_c = A_k^{-1} x_d "
                    "(the full 4x4 inverse, translation included)."
                )
            raise CheckFailed(
                f"seed {k} (bone {bones_k[k]}) of point {n}, batch {b} is off by {err:.3g}.{hint}"
            )
    return "seeds of 30 points for 9 and for 2 bones match A_k^{-1} x_d"


def _reference_update(J_inv, dx, dg):
    J_dg = (J_inv @ dg[..., None])[..., 0]
    return (
        J_inv
        + (dx - J_dg)[..., None] * (dx[:, None, :] @ J_inv) / (dx * J_dg).sum(-1)[:, None, None]
    )


def check_broyden_update(broyden_update) -> str:
    g = torch.Generator().manual_seed(2)
    J_inv = torch.eye(3, dtype=torch.float64) + 0.3 * torch.randn(
        40, 3, 3, generator=g, dtype=torch.float64
    )
    dx, dg = (torch.randn(40, 3, generator=g, dtype=torch.float64) for _ in range(2))
    got = as_tensor(
        "broyden_update", call("broyden_update", broyden_update, J_inv.clone(), dx, dg), (40, 3, 3)
    )
    secant = ((got @ dg[..., None])[..., 0] - dx).norm(dim=-1)
    if secant.max() > 1e-8:
        i = int(secant.argmax())
        raise CheckFailed(
            f"the updated inverse Jacobian of row {i} does not map dg to dx (off by "
            f"{float(secant[i]):.3g}); the secant condition J_inv_new dg = dx must "
            "hold after the update"
        )
    (i,), err = worst(got, _reference_update(J_inv, dx, dg), item_dims=2)
    if err > 1e-8:
        raise CheckFailed(
            f"row {i} satisfies the secant condition but is not the good-Broyden "
            f"update (off by {err:.3g}): the correction is "
            "(dx - J_inv dg)(dx^T J_inv) / (dx^T J_inv dg)"
        )
    return "40 rank-one updates match good Broyden and satisfy the secant condition"


def _problem():
    """Rows of g(x) = x + 0.3 sin(x) - c with known roots; row 18 diverges, row 19 gives NaN
    from the start, row 17 gives NaN from its third evaluation on (mid-run)."""
    g_ = torch.Generator().manual_seed(3)
    root = torch.randn(20, 3, generator=g_, dtype=torch.float64)
    c = root + 0.3 * torch.sin(root)
    seen = [0]  # evaluations of row 17

    def g(x, rows):
        out = x + 0.3 * torch.sin(x) - c[rows]
        out[rows == 18] = out[rows == 18] * 1e3  # diverges: residual above the threshold
        out[rows == 19] = float("nan")  # a broken row
        if (rows == 17).any():
            seen[0] += 1
            if seen[0] >= 3:
                out[rows == 17] = float("nan")  # breaks mid-run
        return out

    x0 = root + 0.2 * torch.randn(20, 3, generator=g_, dtype=torch.float64)
    J_inv0 = torch.eye(3, dtype=torch.float64).repeat(20, 1, 1) / 1.3
    return g, x0, J_inv0, root


def check_solve_broyden(solve_broyden) -> str:
    g, x0, J_inv0, root = _problem()
    calls = []

    def counted(x, rows):
        calls.append(len(rows))
        return g(x, rows)

    out = call("solve_broyden", solve_broyden, counted, x0, J_inv0, 50, 1e-8)
    if not isinstance(out, (tuple, list)) or len(out) != 2:
        raise CheckFailed("solve_broyden should return (x, valid)")
    # after the first call, rows 18 and 19 are never active again; one last call on every
    # row (a final residual) is allowed
    steps = calls[1:-1] if len(calls) > 1 and calls[-1] >= 20 else calls[1:]
    if any(n >= 20 for n in steps):
        step = 1 + next(i for i, n in enumerate(steps) if n >= 20)
        raise CheckFailed(
            f"call {step + 1} of g evaluated all 20 rows: after the first call, only the rows "
            "still active (not converged, not diverged, not NaN) should be evaluated again"
        )
    x = out[0]
    if isinstance(x, torch.Tensor) and torch.isnan(x).any():
        rows = torch.isnan(x).any(-1).nonzero()[:, 0].tolist()
        when = (
            "row 17's residual turns NaN at its third evaluation, mid-run"
            if rows == [17]
            else f"rows {rows}"
        )
        raise CheckFailed(
            f"solve_broyden returned NaN ({when}): a row whose residual becomes NaN must "
            "stop and keep its last finite iterate"
        )
    x = as_tensor("the roots", x, (20, 3))
    valid = out[1]
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool or valid.shape != (20,):
        raise CheckFailed("the validity flags should be a bool tensor of shape (20,)")
    if valid[17] or valid[18] or valid[19]:
        raise CheckFailed(
            "a row that diverges (18) or returns NaN (19 from the start, 17 from its third "
            "evaluation) must be flagged invalid"
        )
    if not valid[:17].all():
        raise CheckFailed(
            f"rows {(~valid[:17]).nonzero()[:, 0].tolist()} should converge from "
            "0.2 away on this smooth problem; are you updating J_inv every step?"
        )
    err = (x[:17] - root[:17]).norm(dim=-1)
    if err.max() > 1e-6:
        raise CheckFailed(
            f"row {int(err.argmax())} is flagged valid but is {float(err.max()):.3g}"
            " from the true root"
        )
    return (
        "17 roots found; the diverging row, the NaN row and the row that turns NaN mid-run "
        "flagged; only active rows evaluated"
    )


def check_implicit_root(implicit_root) -> str:
    """g(x; s) = s * x + 0.3 sin(x) - c, root x*(s); dx*/ds = -x / (s + 0.3 cos x)."""
    g_ = torch.Generator().manual_seed(4)
    c = torch.randn(10, 3, generator=g_, dtype=torch.float64)
    s = torch.tensor(1.5, dtype=torch.float64, requires_grad=True)
    x = c.clone()
    for _ in range(60):  # Newton, per coordinate
        x = x - (1.5 * x + 0.3 * torch.sin(x) - c) / (1.5 + 0.3 * torch.cos(x))
    x = x.detach()
    J_inv = torch.diag_embed(1.0 / (1.5 + 0.3 * torch.cos(x)))
    xd = s * x + 0.3 * torch.sin(x)  # the "skinned" root, differentiable in s
    out = as_tensor("implicit_root", call("implicit_root", implicit_root, x, J_inv, xd), (10, 3))
    if (out - x).abs().max() > 1e-12:
        raise CheckFailed(
            "implicit_root must return the root itself in value: the correction "
            "term is zero in value (xd - xd.detach()) and only carries gradients"
        )
    if not out.requires_grad:
        raise CheckFailed("the result carries no gradient: keep xd's graph in the correction")
    (grad,) = torch.autograd.grad(out.sum(), s)
    want = (-x / (1.5 + 0.3 * torch.cos(x))).sum()
    if abs(float(grad - want)) > 1e-8 * max(1.0, abs(float(want))):
        hint = (
            " The sign is flipped: dx*/dtheta = -J^{-1} dg/dtheta."
            if abs(float(grad + want)) < 1e-8 * max(1.0, abs(float(want)))
            else ""
        )
        raise CheckFailed(
            f"the gradient of the roots is {float(grad):.6g}, the implicit function"
            f" theorem gives {float(want):.6g}.{hint}"
        )
    return "the value is the root and the gradient matches the implicit function theorem"


def check_max_over_candidates(max_over_candidates) -> str:
    g = torch.Generator().manual_seed(5)
    values = torch.randn(2, 40, 9, generator=g)
    valid = torch.rand(2, 40, 9, generator=g) < 0.4
    valid[0, :5] = False  # points without any valid candidate
    got = call("max_over_candidates", max_over_candidates, values, valid, -100.0)
    if isinstance(got, torch.Tensor) and got.shape == (2, 40):
        bad = ~torch.isfinite(got)
        if bad.any() and not (bad & valid.any(-1)).any():
            b, n = (int(i) for i in bad.nonzero()[0])
            raise CheckFailed(
                f"point {n} of batch {b} has no valid candidate and got {float(got[b, n])}: "
                "return `empty` where no candidate is valid (the maximum of nothing is -inf)"
            )
    got = as_tensor("max_over_candidates", got, (2, 40))
    want = hard_max(values, valid, -100.0)
    (b, n), err = worst(got[..., None], want[..., None])
    if err > 1e-6:
        hint = (
            " This point has no valid candidate: return `empty` there."
            if not valid[b, n].any()
            else " Ignore invalid candidates: they are not correspondences."
        )
        raise CheckFailed(
            f"point {n} of batch {b}: expected {float(want[b, n]):.4g}, got "
            f"{float(got[b, n]):.4g}.{hint}"
        )
    return "the maximum over valid candidates, and `empty` where there is none"


EXERCISES = {
    "seeds": Exercise(
        "seeds", "seeds", 2, check_seeds, _REFERENCE, "seeds from the inverse bone transforms"
    ),
    "update": Exercise(
        "update",
        "broyden_update",
        2,
        check_broyden_update,
        _REFERENCE,
        "the good-Broyden rank-one update",
    ),
    "broyden": Exercise(
        "broyden",
        "solve_broyden",
        3,
        check_solve_broyden,
        _REFERENCE,
        "batched Broyden with validity",
    ),
    "implicit": Exercise(
        "implicit", "implicit_root", 2, check_implicit_root, _REFERENCE, "implicit differentiation"
    ),
    "aggregate": Exercise(
        "aggregate",
        "max_over_candidates",
        1,
        check_max_over_candidates,
        _REFERENCE,
        "hard maximum over candidates",
    ),
}

check = functools.partial(run_check, EXERCISES)


def _reference_broyden(g, x0, J_inv0, max_steps=50, cvg_thresh=1e-5):
    result = broyden(g, x0, J_inv0, max_steps=max_steps, cvg_thresh=cvg_thresh)
    return result.x, result.valid


def _reference_implicit(x_opt, J_inv, xd):  # the posed points are fixed: target = xd's value
    return implicit_step(x_opt, xd, xd.detach(), J_inv)


# The reference behind each exercise's signature: what course.load_my_solutions("ch02") gives a
# later chapter in place of a function of yours that does not pass its check.
REFERENCE = {
    "seeds": seed_points,
    "broyden_update": _reference_update,
    "solve_broyden": _reference_broyden,
    "implicit_root": _reference_implicit,
    "max_over_candidates": hard_max,
}
