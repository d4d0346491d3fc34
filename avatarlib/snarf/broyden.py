"""Broyden's method for many small root-finding problems at once (SNARF Sec. 3.3).

Solve g(x) = 0 for M independent 3-vectors. Each row keeps its own inverse Jacobian estimate and
takes the quasi-Newton step x <- x - J_inv g(x), then the "good Broyden" rank-one update

    J_inv <- J_inv + (dx - J_inv dg) (dx^T J_inv) / (dx^T J_inv dg)

Rows stop when their best residual is under ``cvg_thresh`` (converged) or their current
residual reaches ``dvg_thresh`` (diverged); only active rows are evaluated again. A row whose
iterate becomes non-finite stops, keeps its best finite iterate and is reported invalid; a row
whose start is not finite (or whose first residual is not) is invalid with residual inf and
keeps its start. No rows (M = 0) give an empty result.

Legend: ``M`` rows (points x seeds, flattened).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from .._checks import check_number, check_same, check_tensor


class BroydenResult(NamedTuple):
    x: torch.Tensor  # (M, 3) best iterate of each row
    residual: torch.Tensor  # (M,) |g(x)| at that iterate
    valid: torch.Tensor  # (M,) bool, residual < cvg_thresh
    steps: torch.Tensor  # (M,) long, steps taken by each row


def broyden(
    g: Callable,
    x0: torch.Tensor,
    J_inv0: torch.Tensor,
    max_steps: int = 50,
    cvg_thresh: float = 1e-5,
    dvg_thresh: float = 1.0,
    eps: float = 1e-6,
) -> BroydenResult:
    """Batched Broyden.

    g: callable (x (m, 3), rows (m,) long) -> residual (m, 3), evaluated on the listed rows only
    x0: (M, 3) initial guesses; J_inv0: (M, 3, 3) initial inverse Jacobians;
    max_steps >= 0, 0 < cvg_thresh < dvg_thresh
    """
    dims = {}
    check_tensor("x0", x0, ("M", 3), dims)
    check_tensor("J_inv0", J_inv0, ("M", 3, 3), dims)
    check_same("J_inv0", J_inv0, x0, "x0")
    check_number("max_steps", max_steps, 0, integer=True)
    check_number("cvg_thresh", cvg_thresh, 0, strict=True)
    check_number("dvg_thresh", dvg_thresh, cvg_thresh, strict=True)
    x, J_inv = x0.detach().clone(), J_inv0.detach().clone()
    rows = torch.arange(len(x), device=x.device)
    gx = check_tensor("g", g(x, rows), ("M", 3), dims)
    norm = gx.norm(dim=-1)
    finite = torch.isfinite(norm)
    best_x, best = x.clone(), torch.where(finite, norm, torch.full_like(norm, float("inf")))
    steps = torch.zeros(len(x), dtype=torch.long, device=x.device)
    active = finite & (norm >= cvg_thresh) & (norm < dvg_thresh)
    for _ in range(max_steps):
        idx = active.nonzero()[:, 0]
        if len(idx) == 0:
            break
        J, gi = J_inv[idx], gx[idx]
        dx = -(J @ gi[..., None])[..., 0]
        x_new = x[idx] + dx
        g_new = g(x_new, idx)
        dg = g_new - gi
        J_dg = (J @ dg[..., None])[..., 0]
        denom = (dx * J_dg).sum(-1)
        denom = torch.where(denom.abs() < eps, torch.where(denom < 0, -eps, eps), denom)
        J_inv[idx] = J + (dx - J_dg)[..., None] * (dx[:, None, :] @ J) / denom[:, None, None]
        x[idx], gx[idx] = x_new, g_new
        n = g_new.norm(dim=-1)
        ok = torch.isfinite(n) & torch.isfinite(x_new).all(-1)
        better = ok & (n < best[idx])
        best_x[idx[better]], best[idx[better]] = x_new[better], n[better]
        steps[idx] += 1
        active[idx] = ok & (best[idx] >= cvg_thresh) & (n < dvg_thresh)
    return BroydenResult(best_x, best, best < cvg_thresh, steps)
