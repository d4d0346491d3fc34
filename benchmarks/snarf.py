"""snarf: SNARF's correspondence search (batched Broyden) against a naive batched Newton method
that recomputes the exact Jacobian by autograd at every step, on the same problem and to the
same threshold; then posed points per second for 10k points, 9 and 24 seeds."""

from __future__ import annotations

import time

import torch

from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    correspondences,
    seed_points,
    skin_rows,
    skinning_jacobian,
    surface_points,
)
from benchmarks import median_time

from .problems import fit_skinning_field, median, posed_stick_figure


def newton_correspondences(
    posed,
    bones,
    weights_fn,
    seed_bones,
    max_steps: int = 50,
    cvg_thresh: float = 1e-5,
    dvg_thresh: float = 1.0,
):
    """The baseline: batched Newton from the same seeds, the exact Jacobian recomputed by autograd
    (``skinning_jacobian``) and solved at every step, active rows only, the same stopping rules
    and best-iterate bookkeeping as :func:`avatarlib.snarf.broyden.broyden`.

    Returns the best iterates (B, N, K, 3) and whether they converged (B, N, K)."""
    B, N, K = posed.shape[0], posed.shape[1], len(seed_bones)
    with torch.no_grad():
        x = seed_points(posed, bones, seed_bones).reshape(-1, 3).clone()
        target = posed[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
        batch = torch.arange(B).repeat_interleave(N * K)
        gx = skin_rows(x, weights_fn, bones, batch) - target
        norm = gx.norm(dim=-1)
        finite = torch.isfinite(norm)
        best = torch.where(finite, norm, torch.full_like(norm, float("inf")))
        best_x = x.clone()
        active = finite & (norm >= cvg_thresh) & (norm < dvg_thresh)
        for _ in range(max_steps):
            idx = active.nonzero()[:, 0]
            if len(idx) == 0:
                break
            J = skinning_jacobian(x[idx], weights_fn, bones, batch[idx])
            dx, info = torch.linalg.solve_ex(J, gx[idx])
            x_new = x[idx] - dx
            g_new = skin_rows(x_new, weights_fn, bones, batch[idx]) - target[idx]
            n = g_new.norm(dim=-1)
            ok = torch.isfinite(n) & torch.isfinite(x_new).all(-1) & (info == 0)
            x[idx], gx[idx] = x_new, g_new
            better = ok & (n < best[idx])
            best_x[idx[better]], best[idx[better]] = x_new[better], n[better]
            active[idx] = ok & (best[idx] >= cvg_thresh) & (n < dvg_thresh)
    return best_x.view(B, N, K, 3), (best < cvg_thresh).view(B, N, K)


def _recovered(candidates, valid, canonical) -> float:
    """The share of posed points with a valid candidate within 1e-4 of the true canonical point."""
    near = (candidates[0] - canonical[:, None]).norm(dim=-1) < 1e-4
    return (near & valid[0]).any(-1).double().mean().item()


class _Counted:
    """A field as a weights function that counts the rows it evaluates."""

    def __init__(self, field):
        self.field, self.rows = field, 0

    def __call__(self, x, batch):
        self.rows += len(x)
        return self.field(x)


def _compare(name: str, fn: _Counted, problem, bones, repeats: int) -> dict:
    """Broyden against Newton on one field, interleaved so that machine noise hits both."""
    canonical, posed = problem
    seeds = SNARF_SEED_BONES
    runs = {
        "broyden": lambda: correspondences(posed, bones, fn, seeds),
        "newton": lambda: newton_correspondences(posed, bones, fn, seeds),
    }
    times, evaluated = {"broyden": [], "newton": []}, {}
    for _ in range(repeats):
        for method, run_method in runs.items():
            fn.rows = 0
            times[method].append(median_time(run_method, 1))
            evaluated[method] = fn.rows
    corr = runs["broyden"]()
    newton_points, newton_valid = runs["newton"]()
    t_broyden, t_newton = median(times["broyden"]), median(times["newton"])
    return {
        "field": name,
        "points": posed.shape[1],
        "seeds": len(seeds),
        "broyden_s": t_broyden,
        "newton_s": t_newton,
        "ratio": t_broyden / t_newton,
        "broyden_recovered": _recovered(corr.points, corr.valid, canonical),
        "newton_recovered": _recovered(newton_points, newton_valid, canonical),
        "broyden_rows": evaluated["broyden"],
        "newton_rows": evaluated["newton"],
    }


def _throughput(name: str, fn, problem, bones, seeds) -> dict:
    canonical, posed = problem
    start = time.perf_counter()
    corr = correspondences(posed, bones, fn, seeds)
    seconds = time.perf_counter() - start
    return {
        "field": name,
        "seeds": len(seeds),
        "points": posed.shape[1],
        "seconds": seconds,
        "points_per_s": posed.shape[1] / seconds,
        "recovered": _recovered(corr.points, corr.valid, canonical),
        "valid_per_point": corr.valid.sum(-1).double().mean().item(),
    }


def run(
    points: int = 2000, throughput_points: int = 10_000, fit_steps: int = 300, repeats: int = 3
) -> dict:
    """Broyden (``correspondences``) against batched Newton, and search throughput.

    Two canonical fields: a SkinningField of SNARF's size (width 128, depth 4) fitted for
    ``fit_steps`` steps to the stick figure's weights, and the body's own weights as
    ``VertexWeights`` with k = 4 (a k-d tree lookup per query: slower per point, so it gets a
    fifth of the points, and the throughput runs use the fitted field).
    Posed points: canonical surface samples skinned forward with the field under a random pose
    (spread 0.5), so each has a known true correspondence; "recovered" means a valid candidate
    within 1e-4 of it. Both solvers stop at |g| < 1e-5, diverge at |g| >= 1, 50 steps at most.
    """
    body, vertices, bones = posed_stick_figure()
    start = time.perf_counter()
    field, fit_error = fit_skinning_field(vertices, body.faces, body.weights, fit_steps)
    out = {"fit_steps": fit_steps, "fit_seconds": time.perf_counter() - start, "fit_l1": fit_error}
    fields = (
        ("SkinningField 128x4 fitted", _Counted(field), points),
        ("VertexWeights k=4", _Counted(VertexWeights(vertices, body.weights, k=4)), points // 5),
    )
    out["comparisons"] = [
        _compare(name, fn, surface_points(fn, vertices, body.faces, bones, n, 1), bones, repeats)
        for name, fn, n in fields
    ]
    mlp = lambda x, batch: field(x)
    problem = surface_points(mlp, vertices, body.faces, bones, throughput_points, 2)
    out["throughput"] = [
        _throughput(fields[0][0], mlp, problem, bones, seeds)
        for seeds in (SNARF_SEED_BONES, tuple(range(24)))
    ]
    return out


def report(r: dict) -> None:
    print(
        f"snarf  field: SkinningField 128x4 fitted {r['fit_steps']} steps to the body "
        f"weights ({r['fit_seconds']:.1f} s, mean L1 weight error {r['fit_l1']:.3f})"
    )
    for c in r["comparisons"]:
        print(
            f"snarf  {c['field']}, {c['points']} points x {c['seeds']} seeds, |g| < 1e-5: "
            f"Broyden {1e3 * c['broyden_s']:.0f} ms, Newton (exact Jacobian by autograd "
            f"each step) {1e3 * c['newton_s']:.0f} ms, ratio {c['ratio']:.2f} (goal <= 1); "
            f"recovered {100 * c['broyden_recovered']:.2f}% vs "
            f"{100 * c['newton_recovered']:.2f}%; field rows evaluated "
            f"{c['broyden_rows']} vs {c['newton_rows']}"
        )
    for t in r["throughput"]:
        print(
            f"snarf  {t['field']}, {t['points']} points x {t['seeds']} seeds: "
            f"{t['seconds']:.2f} s, {t['points_per_s']:.0f} points/s; recovered "
            f"{100 * t['recovered']:.2f}%, {t['valid_per_point']:.1f} valid candidates "
            f"per point"
        )
