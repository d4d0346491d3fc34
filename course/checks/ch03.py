"""Checks of chapter 3, occupancy networks and an animatable avatar."""

from __future__ import annotations

import functools

import torch

from avatarlib.encoding import PositionalEncoding
from avatarlib.meshing import active_cells
from avatarlib.snarf_avatar import joint_weight_targets
from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "skimage",
    "PositionalEncoding",
    "active_cells",
    "mise",
    "joint_weight_targets",
    "training_points",
    "near_surface_points",
    "box_points",
    "iou",
)


def check_encode(encode) -> str:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20, 3, generator=g, dtype=torch.float64)
    for L in (4, 0, 2):
        want = PositionalEncoding(3, L).double()(x)
        got = as_tensor(f"encode(x, {L})", call("encode", encode, x, L), tuple(want.shape))
        (n, c), err = worst(got, want, item_dims=0)
        if err > 1e-9:
            if L and torch.allclose(
                got[:, 3:],
                want[:, 3:].unflatten(1, (L, 2, 3)).transpose(1, 2).flatten(1),
                atol=1e-9,
            ):
                hint = " You list every sine, then every cosine; interleave them per frequency."
            elif c < 3:
                hint = " The raw input comes first, unchanged."
            else:
                hint = (
                    " Frequency l scales x by 2^l (no pi), and gives sin(2^l x) then "
                    "cos(2^l x), each for the three coordinates."
                )
            raise CheckFailed(
                f"with {L} frequencies, feature {c} of point {n} is off by {err:.3g}.{hint}"
            )
    return "features match gamma(x) = (x, sin(2^l x), cos(2^l x)) for 0, 2 and 4 frequencies"


def check_sample_points(sample_points) -> str:
    g = torch.Generator().manual_seed(1)
    bounds = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 1.5, 0.5]])
    centre = torch.tensor([[0.2, 0.3, 0.1]])
    n = 16000
    out = as_tensor(
        "sample_points",
        call("sample_points", sample_points, centre, n, 0.01, bounds, g),
        (n + n // 8, 3),
    )
    near, box = out[:n], out[n:]
    spread, shift = near.std(0), (near.mean(0) - centre[0]).abs().max()
    if (spread - 0.01).abs().max() > 0.001 or shift > 0.001:
        raise CheckFailed(
            f"near-surface points around a single surface point should have mean "
            f"= that point and standard deviation 0.01 per axis; got a shift of "
            f"{shift:.3g} and deviations {[round(float(s), 4) for s in spread]}. "
            "Are the n near points first, and the noise N(0, sigma^2)?"
        )
    if ((box < bounds[0]) | (box > bounds[1])).any():
        raise CheckFailed(
            "some of the last n // 8 points lie outside the bounds: they should be "
            "uniform in the box (min + u (max - min), u uniform in [0, 1])"
        )
    want_mean, want_std = bounds.mean(0), (bounds[1] - bounds[0]) / 12**0.5
    if ((box.mean(0) - want_mean).abs() > 0.05 * (bounds[1] - bounds[0])).any() or (
        (box.std(0) - want_std).abs() > 0.05 * want_std
    ).any():
        raise CheckFailed(
            "the box points are not uniform in the box: their mean and spread "
            f"{box.mean(0).tolist()}, {box.std(0).tolist()} should be "
            f"{want_mean.tolist()}, {want_std.tolist()}"
        )
    two = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near = call("sample_points", sample_points, two, 4000, 0.01, bounds, g)[:4000]
    share = (near[:, 0] > 0.5).float().mean()
    if not 0.4 < share < 0.6:
        raise CheckFailed(
            f"with two surface points, {share:.0%} of near points are around the "
            "second: pick surface points at random, each equally likely"
        )
    return "n near points with N(0, sigma^2) offsets, then n // 8 uniform box points"


def check_active_cells(active) -> str:
    g = torch.Generator().manual_seed(2)
    axis = torch.linspace(-1, 1, 7, dtype=torch.float64)
    ball = 0.8 - torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij")).norm(dim=0)
    noise = torch.randn(7, 7, 7, generator=g, dtype=torch.float64)
    for values, level in ((ball, 0.0), (noise, 0.0), (noise, 0.5)):  # a ball has cells inside
        got = call("find_active_cells", active, values, level)
        if not isinstance(got, torch.Tensor) or got.shape != (6, 6, 6):
            raise CheckFailed(
                f"find_active_cells of a 7^3 grid should return a (6, 6, 6) tensor "
                f"(one per cell), got {getattr(got, 'shape', type(got).__name__)}"
            )
        if got.dtype != torch.bool:
            raise CheckFailed(f"find_active_cells should return a bool tensor, got {got.dtype}")
        want = active_cells(values, level)
        if not torch.equal(got, want):
            i, j, k = (got != want).nonzero()[0].tolist()
            corners = (values[i : i + 2, j : j + 2, k : k + 2] > level).flatten().tolist()
            raise CheckFailed(
                f"cell ({i}, {j}, {k}) at level {level}: expected "
                f"{bool(want[i, j, k])}, got {bool(got[i, j, k])}; its corners "
                f"inside: {corners}. A cell "
                "is active when its 8 corners are neither all inside nor all "
                "outside"
            )
    return "cells with corners on both sides of the level, in a ball and in noise"


def check_joint_targets(joint_targets) -> str:
    g = torch.Generator().manual_seed(3)
    for parents in ([-1, 0, 1, 1, 3], [-1, 0, 0, 1, 2]):
        joints = torch.randn(len(parents), 3, generator=g, dtype=torch.float64)
        out = call("joint_targets", joint_targets, joints, parents)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise CheckFailed("joint_targets should return (points, targets)")
        J = len(parents)
        want_p, want_t = joint_weight_targets(joints, parents)
        points = as_tensor("the points", out[0], tuple(want_p.shape))
        targets = as_tensor("the targets", out[1], tuple(want_t.shape))
        for row in range(len(want_p)):
            if not torch.allclose(points[row], want_p[row]) or not torch.allclose(
                targets[row].double(), want_t[row]
            ):
                kind = (
                    f"joint {row}, one-hot on its own bone"
                    if row < J
                    else f"child joint {row - J + 1}, one-hot on its parent's bone "
                    f"{parents[row - J + 1]}"
                )
                raise CheckFailed(
                    f"parents {parents}: row {row} should be {kind}: point "
                    f"{want_p[row].tolist()}, target {want_t[row].tolist()}"
                )
    return "every joint on its own bone, then every child joint on its parent's bone"


def check_iou(iou) -> str:
    g = torch.Generator().manual_seed(4)
    a, b = torch.rand(2, 500, generator=g) < 0.4, torch.rand(2, 500, generator=g) < 0.5
    want = ((a & b).sum() / (a | b).sum()).item()
    got = call("intersection_over_union", iou, a, b)
    got = float(got)
    if abs(got - want) > 1e-6:
        raise CheckFailed(
            f"expected {want:.4f}, got {got:.4f}: |A and B| / |A or B|, counted over all points"
        )
    empty = torch.zeros(10, dtype=torch.bool)
    got = float(call("intersection_over_union", iou, empty, empty))
    if got != 1.0:
        raise CheckFailed(f"two empty masks agree perfectly: IoU 1.0, got {got}")
    return "intersection over union, and 1.0 for two empty masks"


EXERCISES = {
    "encode": Exercise("encode", "encode", 2, check_encode, _REFERENCE, "NeRF positional encoding"),
    "sample": Exercise(
        "sample",
        "sample_points",
        2,
        check_sample_points,
        _REFERENCE,
        "near-surface and box training points",
    ),
    "active": Exercise(
        "active", "find_active_cells", 2, check_active_cells, _REFERENCE, "MISE's active cells"
    ),
    "targets": Exercise(
        "targets",
        "joint_targets",
        2,
        check_joint_targets,
        _REFERENCE,
        "bootstrapping targets of the joint weights",
    ),
    "iou": Exercise(
        "iou", "intersection_over_union", 1, check_iou, _REFERENCE, "intersection over union"
    ),
}

check = functools.partial(run_check, EXERCISES)
