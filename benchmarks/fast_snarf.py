"""fast_snarf: Fast-SNARF's voxel search against chapter 2's MLP search, same 10k posed points
and 9 seeds (goal: 50 x faster); agreement with chapter 2 on the same (grid) field; the grid's
price against the MLP at three resolutions; Broyden's implicit gradient against the exact one;
a training step of chapter 3's avatar and AG3D's generator step with each search, and AG3D's
seeds by their fused kernel and as PyTorch."""

from __future__ import annotations

import contextlib
import time
from typing import NamedTuple

import torch

from avatarlib.fast_snarf import search as fast_snarf
from avatarlib.fast_snarf.weight_grid import WeightGrid
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    correspondences,
    roots_found,
    seed_points,
    surface_points,
    unique_candidates,
)
from benchmarks import median_time

from .ag3d import step_parts
from .problems import fit_skinning_field, median, posed_stick_figure, warm_avatar


class Problem(NamedTuple):
    vertices: torch.Tensor  # (V, 3) the canonical body
    mlp: object  # the fitted skinning field as a weights function
    bones: torch.Tensor  # (1, 24, 4, 4)
    posed: torch.Tensor  # (1, N, 3)
    seeds: torch.Tensor  # (1, N, 9, 3)
    lo: torch.Tensor  # (3,) the grid's box
    hi: torch.Tensor  # (3,)


def _fast(p: Problem, grid: WeightGrid, compile: bool = True, kernel: bool = True):
    return fast_snarf.search(
        p.posed, fast_snarf.transform_grid(grid, p.bones), p.seeds, compile=compile, kernel=kernel
    )


def _search_times(p: Problem, grid: WeightGrid, repeats: int) -> dict:
    """The five searches, interleaved so that machine noise hits all."""
    runs = {
        "chapter 2, MLP": lambda: correspondences(p.posed, p.bones, p.mlp),
        "chapter 2, grid weights": lambda: correspondences(p.posed, p.bones, grid),
        "fast, plain PyTorch": lambda: _fast(p, grid, False),
        "fast, compiled steps": lambda: _fast(p, grid, True, kernel=False),
        "fast, fused kernel": lambda: _fast(p, grid, True),
    }
    times = {k: [] for k in runs}
    for _ in range(repeats):
        for name, run_search in runs.items():
            times[name].append(median_time(run_search, 1))
    return {k: median(v) for k, v in times.items()}


def _agreement(p: Problem, grid: WeightGrid) -> dict:
    """Chapter 2 on the grid's weights (roots inside the box) against the fast search."""
    ref = correspondences(p.posed, p.bones, grid)
    inside = ((ref.points >= p.lo) & (ref.points <= p.hi)).all(-1)
    ref = unique_candidates(ref._replace(valid=ref.valid & inside), 1e-4)
    result = unique_candidates(_fast(p, grid).correspondences, 1e-4)
    return {
        "fast_in_chapter2": roots_found(result, ref, 1e-4)[0],
        "chapter2_in_fast": roots_found(ref, result, 1e-4)[0],
        "fast_roots": int(result.valid.sum()),
        "chapter2_roots": int(ref.valid.sum()),
    }


def _grid_price(p: Problem) -> dict:
    """The fast search on grids of three resolutions against chapter 2 on the MLP."""
    truth = unique_candidates(correspondences(p.posed, p.bones, p.mlp), 1e-4)
    in_box = ((truth.points >= p.lo) & (truth.points <= p.hi)).all(-1)
    truth_in_box = truth._replace(valid=truth.valid & in_box)
    out = {"mlp_roots_outside_box": int((truth.valid & ~in_box).sum()), "grid_price": []}
    for resolution in ((8, 32, 32), (16, 64, 64), (32, 128, 128)):
        on_grid = WeightGrid.from_field(p.mlp, p.lo, p.hi, resolution)
        r = unique_candidates(_fast(p, on_grid).correspondences, 1e-4)
        share, d = roots_found(r, truth, 1e-3)
        d = d.clamp_max(1.0) * 1e3  # mm; 1 m where the MLP has no root at all
        out["grid_price"].append(
            {
                "resolution": resolution,
                "within_1mm": share,
                "within_1cm": (d < 10).double().mean().item(),
                "median_mm": d.median().item(),
                "p99_mm": d.quantile(0.99).item(),
                "mlp_roots_found": roots_found(truth_in_box, r, 1e-3)[0],
            }
        )
    return out


def _gradient_error(p: Problem, grid: WeightGrid, g: torch.Generator) -> float:
    """The implicit gradient on the bones: Broyden's J_inv against the exact one (float64)."""
    grid64 = WeightGrid(grid.grid.double(), p.lo.double(), p.hi.double())
    bones64 = p.bones.double().requires_grad_(True)
    few = p.posed[:, :500].double()
    corr = fast_snarf.search(
        few, fast_snarf.transform_grid(grid64, bones64), p.seeds[:, :500].double(), compile=False
    )
    direction = torch.randn(corr.points.shape, generator=g, dtype=torch.float64)
    grads = {}
    for jacobian in ("exact", "broyden"):
        T = fast_snarf.transform_grid(grid64, bones64)
        x = fast_snarf.implicit_points(corr, few, T, jacobian)
        (grads[jacobian],) = torch.autograd.grad((x * direction).sum(), bones64)
    return ((grads["broyden"] - grads["exact"]).norm() / grads["exact"].norm()).item()


def _avatar_steps(vertices, g: torch.Generator, repeats: int) -> dict:
    """Chapter 3's avatar, one training step (4 scans x 562 points) with each deformer: SNARF's
    search on the MLP, the fast search on the MLP at a grid's nodes (every step), and on a
    learned weight grid (Fast-SNARF's voxel mode: no network at the nodes; its logits start at
    the MLP's weights, so the search meets the same field)."""
    from avatarlib.fast_snarf.weight_grid import LearnedWeightGrid
    from avatarlib.snarf.occupancy import occupancy_loss
    from avatarlib.snarf.sampling import sample_scans
    from avatarlib.snarf.search import SnarfSearch

    avatar, scans = warm_avatar()
    lo, hi = WeightGrid.box(vertices, 1.3)
    learned = LearnedWeightGrid(lo, hi, len(avatar.parents))
    with torch.no_grad():
        mlp_grid = WeightGrid.from_field(avatar.weights, lo, hi).grid
        learned.logits.copy_(mlp_grid.clamp_min(1e-6).log() / learned.scale)
    fast = fast_snarf.FastSnarf()
    deformers = {
        "snarf": SnarfSearch(),
        "fast, the MLP at the nodes": fast_snarf.FastSnarf((lo, hi)),
        "fast, a learned grid": lambda posed, bones, _mlp: fast(posed, bones, learned()),
    }
    steps = {name: [] for name in deformers}
    for _ in range(repeats):
        frames = torch.randint(len(scans), (4,), generator=g)
        x, inside = sample_scans(
            scans.near, scans.near_inside, scans.box, scans.box_inside, frames, 500
        )
        for name, deformer in deformers.items():
            avatar.deformer = deformer
            start = time.perf_counter()
            occupancy_loss(avatar(x, scans.bones[frames]).logits.clamp_min(-50), inside).backward()
            steps[name].append(time.perf_counter() - start)
    return {k: median(v) for k, v in steps.items()}


def _ag3d_steps(repeats: int) -> tuple[dict, dict]:
    """AG3D's generator step with chapter 2's search, the fast one's compiled steps and its
    fused kernel, the last also with the seeds as PyTorch (k-d tree) instead of their kernel,
    interleaved; and the seeds alone (:func:`_seeds_times`)."""
    from unittest import mock

    from avatarlib.ag3d import deformer as ag3d_deformer
    from avatarlib.ag3d.deformer import BodyDeformer
    from avatarlib.fast_snarf import kernel as fast_snarf_kernel
    from pipeline import ag3d

    model, _ = ag3d.load("normal")
    model.requires_grad_(True)
    _, disc = ag3d.build()
    data = ag3d.image_data(4)
    fast = model.deformer.with_search("fast")
    no_kernel = mock.patch.object(fast_snarf_kernel, "search", lambda *args: None)
    no_seeds_kernel = mock.patch.object(ag3d_deformer, "_kernel_runs", lambda *args: False)
    runs = {  # the deformer, and what the step runs inside
        "snarf": (model.deformer, contextlib.nullcontext()),
        "fast, compiled steps": (fast, no_kernel),
        "fast, fused kernel": (fast, contextlib.nullcontext()),
        "fast, fused kernel, PyTorch seeds": (fast, no_seeds_kernel),
    }
    steps = {name: [] for name in runs}
    for _ in range(repeats):
        for name, (deformer, context) in runs.items():
            model.deformer = deformer
            with context:
                steps[name].append(step_parts(model, disc, data, 1))
    # one step's searches, recorded: the posed points and bones their seeds are made for
    spy = mock.patch.object(
        BodyDeformer, "canonical", autospec=True, side_effect=BodyDeformer.canonical
    )
    with spy as canonical:
        step_parts(model, disc, data, 1)
    inputs = [call.args[1:] for call in canonical.call_args_list]
    parts = {
        name: {k: median([p[k] for p in parts]) for k in parts[0]} for name, parts in steps.items()
    }
    return parts, _seeds_times(fast, inputs, no_seeds_kernel, 3 * repeats)


def _seeds_times(deformer, inputs: list, no_seeds_kernel, repeats: int) -> dict:
    """AG3D's seeds of one generator step's posed points (inputs: each search's x (1, N, 3) and
    bones), by the fused kernel and as PyTorch, interleaved."""

    def seeds(context):
        with context:
            start = time.perf_counter()
            for x, bones in inputs:
                deformer.seeds(x, bones)
            return time.perf_counter() - start

    runs = {"fused kernel": contextlib.nullcontext(), "PyTorch": no_seeds_kernel}
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, context in runs.items():
            times[name].append(seeds(context))
    return {
        "calls": len(inputs),
        "points": sum(x.shape[1] for x, _ in inputs),
        "posed_vertices": deformer.posed_vertices(inputs[0][1]).shape[1],
        **{name: median(t) for name, t in times.items()},
    }


def _problem(points: int, fit_steps: int, g: torch.Generator) -> tuple[Problem, float]:
    """The MLP fitted to the body, and canonical surface samples skinned forward with it under a
    random pose, then moved by N(0, 1 cm); and the MLP's mean L1 weight error."""
    body, vertices, bones = posed_stick_figure()
    field, fit_error = fit_skinning_field(vertices, body.faces, body.weights, fit_steps)
    mlp = lambda x, batch: field(x)
    _, posed = surface_points(mlp, vertices, body.faces, bones, points, 3, 0.01, g)
    seeds = seed_points(posed, bones, SNARF_SEED_BONES)
    return Problem(vertices, mlp, bones, posed, seeds, *WeightGrid.box(vertices)), fit_error


def run(points: int = 10_000, fit_steps: int = 300, repeats: int = 5) -> dict:
    """Fast-SNARF's search against chapter 2's, on the same posed points and the same 9 seeds.

    The MLP: a SkinningField of SNARF's size fitted to the body's weights; the grid: that MLP
    at the nodes of a 16 x 64 x 64 grid over the body's box (x 1.2).
    Timed, interleaved: chapter 2 with the MLP (the baseline), chapter 2 with the grid's weights,
    the fast search uncompiled and compiled (precomputing the transforms included, seeds not).
    Agreement: chapter 2 on the grid's weights (roots inside the box) against the fast search,
    distinct roots within 1e-4 of each other. The grid's price: the fast search on grids of three
    resolutions against chapter 2 on the MLP, roots within 1 mm. The implicit gradient with
    Broyden's inverse Jacobian against the exact one (on the bones, float64). Then a training
    step of chapter 3's avatar (the MLP at the grid's nodes every step) and AG3D's generator
    step with each search (and the fused search with PyTorch seeds), and the seeds of one such
    step's searches by their kernel and as PyTorch.
    """
    g = torch.Generator().manual_seed(0)
    p, fit_error = _problem(points, fit_steps, g)
    out = {"points": points, "seeds": len(SNARF_SEED_BONES), "fit_l1": fit_error}
    with torch.no_grad():
        start = time.perf_counter()
        grid = WeightGrid.from_field(p.mlp, p.lo, p.hi)
        out["grid_fill_s"] = time.perf_counter() - start
        start = time.perf_counter()
        _fast(p, grid, kernel=False)
        out["first_compiled_call_s"] = time.perf_counter() - start
        out["candidate_steps"] = int(_fast(p, grid).steps.sum())
        out["times"] = _search_times(p, grid, repeats)
        out["agreement"] = _agreement(p, grid)
        out.update(_grid_price(p))
    out["gradient_relative_error"] = _gradient_error(p, grid, g)
    out["avatar_step_s"] = _avatar_steps(p.vertices, g, repeats)
    out["ag3d"], out["ag3d_seeds"] = _ag3d_steps(repeats)
    return out


def _report_search(r: dict) -> None:
    base = r["times"]["chapter 2, MLP"]
    print(
        f"fast   {r['points']} posed points x {r['seeds']} seeds; the MLP fitted to the "
        f"body (mean L1 weight error {r['fit_l1']:.3f}); its 16x64x64 grid filled in "
        f"{1e3 * r['grid_fill_s']:.0f} ms; first compiled call "
        f"{r['first_compiled_call_s']:.1f} s"
    )
    steps = r["candidate_steps"]
    for name, t in r["times"].items():
        per_step = f", {1e9 * t / steps:.1f} ns per candidate-step" if "fast" in name else ""
        print(
            f"fast   search, {name}: {1e3 * t:.1f} ms ({base / t:.1f} x faster than chapter "
            f"2 with the MLP{per_step}; goal for the fused kernel: >= 50 x)"
        )
    a = r["agreement"]
    print(
        f"fast   agreement with chapter 2 on the grid's weights: "
        f"{100 * a['fast_in_chapter2']:.2f}% of the fast search's {a['fast_roots']} roots "
        f"within 1e-4 of chapter 2's, "
        f"{100 * a['chapter2_in_fast']:.2f}% of chapter 2's {a['chapter2_roots']} within "
        f"1e-4 of the fast search's (goal: >= 99% both ways)"
    )
    for p in r["grid_price"]:
        print(
            f"fast   grid {'x'.join(map(str, p['resolution']))} against the MLP: "
            f"{100 * p['within_1mm']:.1f}% of roots within 1 mm of the MLP's, "
            f"{100 * p['within_1cm']:.1f}% within 1 cm, median {p['median_mm']:.2f} mm, 99% "
            f"within {p['p99_mm']:.1f} mm; {100 * p['mlp_roots_found']:.1f}% of the "
            f"MLP's roots in the box found within 1 mm"
        )
    print(
        f"fast   (the MLP search also found {r['mlp_roots_outside_box']} roots outside the "
        f"grid's box, where the MLP extrapolates; the grid search rejects them)"
    )


def report(r: dict) -> None:
    _report_search(r)
    print(
        f"fast   implicit gradient (bones, 500 points): Broyden's inverse Jacobian against "
        f"the exact one, relative error {r['gradient_relative_error']:.2e}"
    )
    base = r["avatar_step_s"]["snarf"]
    for name, t in r["avatar_step_s"].items():
        print(
            f"fast   chapter 3's avatar, one training step (4 scans x 562 points), search "
            f"{name}: {t:.2f} s ({base / t:.2f} x SNARF's)"
        )
    base = r["ag3d"]["snarf"]
    for name, parts in r["ag3d"].items():
        print(
            f"fast   AG3D generator step, search {name}: step {parts['step']:.2f} s "
            f"({base['step'] / parts['step']:.2f} x chapter 2's), of which the search "
            f"{parts['deformation']:.2f} s ({base['deformation'] / parts['deformation']:.2f} x)"
        )
    seeds = r["ag3d_seeds"]
    print(
        f"fast   AG3D's seeds of one generator step ({seeds['calls']} searches, "
        f"{seeds['points']} posed points, {seeds['posed_vertices']} posed vertices): fused "
        f"kernel {1e3 * seeds['fused kernel']:.1f} ms, PyTorch (k-d tree) "
        f"{1e3 * seeds['PyTorch']:.1f} ms ({seeds['PyTorch'] / seeds['fused kernel']:.1f} x)"
    )
