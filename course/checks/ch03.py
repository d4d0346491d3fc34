"""Checks of chapter 3, occupancy networks and an animatable avatar."""

from __future__ import annotations

import functools

import torch

from avatarlib.body.kinematics import axis_angle_to_matrix
from avatarlib.encoding import PositionalEncoding
from avatarlib.meshing import active_cells
from avatarlib.snarf.aggregation import hard_max
from avatarlib.snarf.avatar import SnarfAvatar, joint_weight_targets
from avatarlib.snarf.occupancy import OccupancyNetwork, occupancy_loss
from avatarlib.snarf.search import SnarfSearch, skin_rows
from avatarlib.snarf.skinning_field import SkinningField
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
# the capstone may not reach the library's posed occupancy either
_CAPSTONE_REFERENCE = _REFERENCE + (
    "SnarfAvatar",
    "hard_max",
    "soft_blend",
    "occupancy_loss",
    "SnarfSearch",
    "correspondences",
    "implicit_points",
)
EMPTY = -50.0  # the logit of a posed point without a valid candidate (train_avatar's clamp)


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


def _capstone_problem(seed: int):
    """Small float64 networks, random bones (24 joints), posed points that have roots, labels."""
    from data_synth.skeleton import PARENTS

    g = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        occ = OccupancyNetwork(frequencies=2, width=32, depth=3, skips=()).double()
        field = SkinningField(parents=PARENTS.tolist(), width=16, depth=2).double()
    B, N = 2, 30
    bones = torch.eye(4, dtype=torch.float64).repeat(B, 24, 1, 1)
    angles = 0.3 * torch.randn(B, 24, 3, generator=g, dtype=torch.float64)
    bones[..., :3, :3] = axis_angle_to_matrix(angles)
    bones[..., :3, 3] = 0.05 * torch.randn(B, 24, 3, generator=g, dtype=torch.float64)
    canonical = 0.6 * (torch.rand(B, N, 3, generator=g, dtype=torch.float64) - 0.5)
    rows = torch.zeros(N, dtype=torch.long)
    with torch.no_grad():
        posed = torch.stack(
            [
                skin_rows(canonical[b], lambda x, _: field(x), bones[b : b + 1], rows)
                for b in range(B)
            ]
        )
    labels = torch.rand(B, N, generator=g) < 0.5
    return occ, field, bones, posed, labels


def _library_search(posed, bones, weights):
    """The library's search (chapter 2's, repeated roots dropped): candidates (B, N, K, 3) with
    the implicit gradient, and valid (B, N, K)."""
    corr, points = SnarfSearch()(posed, bones, lambda x, batch: weights(x))
    return points, corr.valid


def _harder_search(posed, bones, weights):
    """The library's search plus two made-up candidates per point (near the root, with the
    root's gradient), valid or not at random, and no valid candidate at all for the last 4
    points: a test of the mask, the maximum and the empty value."""
    points, valid = _library_search(posed, bones, weights)
    g = torch.Generator().manual_seed(7)
    B, N = valid.shape[:2]
    first = points[:, :, :1]
    offsets = 0.15 * torch.randn(B, N, 2, 3, generator=g, dtype=points.dtype)
    points = torch.cat([first, first + offsets], 2)
    valid = torch.cat([valid[:, :, :1], torch.rand(B, N, 2, generator=g) < 0.6], 2)
    valid[:, -4:] = False
    return points, valid


def _library_loss(occ, field, bones, posed, labels, search):
    """The library's posed BCE with the hard maximum, as train_avatar computes it."""
    if search is _library_search:
        from data_synth.skeleton import PARENTS

        avatar = SnarfAvatar(PARENTS, occ, field)
        logits = avatar(posed, bones, "hard").logits.clamp_min(EMPTY)
    else:
        points, valid = search(posed, bones, field)
        values = torch.zeros(valid.shape, dtype=points.dtype).masked_scatter(
            valid, occ(points[valid])
        )
        logits = hard_max(values, valid, EMPTY)
    return occupancy_loss(logits, labels)


def check_posed_occupancy_loss(posed_occupancy_loss) -> str:
    for seed, search in ((0, _library_search), (1, _harder_search)):
        occ, field, bones, posed, labels = _capstone_problem(seed)
        occupancy, weights = (lambda x: occ(x)), (lambda x: field(x))
        largest = lambda values, valid, empty: hard_max(values, valid, empty)
        got = call(
            "posed_occupancy_loss",
            posed_occupancy_loss,
            occupancy,
            weights,
            bones,
            posed,
            labels,
            search,
            largest,
        )
        got = as_tensor("posed_occupancy_loss", got, ())
        want = _library_loss(occ, field, bones, posed, labels, search)
        case = "the library's search" if seed == 0 else "a search with invalid candidates"
        got_value, want_value = float(got.detach()), float(want.detach())
        if abs(got_value - want_value) > 1e-8:
            points, valid = search(posed, bones, field)
            with torch.no_grad():
                values = occ(points.reshape(-1, 3)).view(valid.shape)
                every = occupancy_loss(values.amax(-1), labels)
                logits = hard_max(values, valid, EMPTY)
                summed = torch.nn.functional.binary_cross_entropy_with_logits(
                    logits, labels.double(), reduction="sum"
                )
                huge = occupancy_loss(hard_max(values, valid, -1e4), labels)
            if abs(got_value - float(every)) < 1e-8:
                hint = (
                    " That is the loss of the largest logit over every candidate, converged or"
                    " not: take the maximum over the valid candidates only."
                )
            elif abs(got_value - float(summed)) < 1e-6:
                hint = " That is the sum over the points; the loss is their mean."
            elif abs(got_value - float(huge)) < 1e-6:
                hint = (
                    f" Points without a valid candidate should get the logit {EMPTY:g} (pass it"
                    " as `empty`), not -1e4."
                )
            else:
                hint = (
                    " The loss is the mean binary cross-entropy of the posed logits (the largest"
                    f" logit over valid candidates, {EMPTY:g} where there is none) against the"
                    " labels."
                )
            raise CheckFailed(
                f"with {case}: loss {got_value:.8g}, expected {want_value:.8g}.{hint}"
            )
        nets = {"occupancy network": occ, "skinning field": field}
        params = [p for net in nets.values() for p in net.parameters()]
        if not got.requires_grad:
            raise CheckFailed(
                f"with {case}: the loss has no gradient; do not compute it under torch.no_grad()"
                " or from detached values"
            )
        got_grads = torch.autograd.grad(got, params, allow_unused=True)
        want_grads = torch.autograd.grad(want, params)
        start = 0
        for name, net in nets.items():
            n = len(list(net.parameters()))
            mine = [
                torch.zeros_like(w) if g is None else g
                for g, w in zip(got_grads[start : start + n], want_grads[start : start + n])
            ]
            theirs = want_grads[start : start + n]
            start += n
            err = max(float((a - b).abs().max()) for a, b in zip(mine, theirs))
            scale = max(float(b.abs().max()) for b in theirs)
            if err > 1e-6 * max(scale, 1e-3):
                if all(float(a.abs().max()) == 0 for a in mine):
                    hint = (
                        " Your loss gives it no gradient at all: the candidates must keep the"
                        " implicit gradient the search gives them (do not detach them)."
                        if name == "skinning field"
                        else " Your loss gives it no gradient at all."
                    )
                else:
                    hint = " Evaluate the occupancy network at the candidates the search returns."
                raise CheckFailed(
                    f"with {case}: the loss matches, but its gradient w.r.t. the {name}'s "
                    f"parameters is off by {err:.3g} (largest entry {scale:.3g}).{hint}"
                )
    return (
        "the posed BCE and its gradients w.r.t. both networks match the library's, with the "
        "library's search and with invalid candidates"
    )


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
    "posed_loss": Exercise(
        "posed_loss",
        "posed_occupancy_loss",
        3,
        check_posed_occupancy_loss,
        _CAPSTONE_REFERENCE,
        "the posed occupancy loss on your chapter-2 search (capstone)",
    ),
}

check = functools.partial(run_check, EXERCISES)
