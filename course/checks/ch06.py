"""Checks of chapter 6, triplane volume rendering and AG3D.

Every reference here is written out independently of ``avatarlib``: bilinear interpolation by
hand, transmittance by its closed form, sampling checked against the distribution's own CDF,
ray bounds by the quadratic formula, inverse-distance weights with scipy's k-d tree.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check

_REFERENCE = (
    "avatarlib",
    "sample_triplanes",
    "composite",
    "sample_pdf",
    "body_ray_bounds",
    "VertexWeights",
    "WeightGrid",
    "cKDTree",
)


def _bilinear(plane: np.ndarray, u: float, v: float) -> np.ndarray:
    """plane (C, R, R) at grid_sample coordinates (u, v) in [-1, 1], align_corners=False,
    zeros outside, written out by hand."""
    R = plane.shape[-1]
    px, py = (u + 1) * R / 2 - 0.5, (v + 1) * R / 2 - 0.5  # pixel-centre coordinates
    x0, y0 = math.floor(px), math.floor(py)
    out = np.zeros(plane.shape[0])
    for dx in (0, 1):
        for dy in (0, 1):
            x, y = x0 + dx, y0 + dy
            weight = (1 - abs(px - x)) * (1 - abs(py - y))
            if 0 <= x < R and 0 <= y < R:
                out += weight * plane[:, y, x]
    return out


def triplanes_reference(planes, x, box, axes=((0, 1), (0, 2), (2, 1)), reduce=np.mean):
    """(B, N, C) the planes (B, 3, C, R, R) read by hand at points x (B, N, 3), combined by
    ``reduce`` (numpy arrays)."""
    B, N = x.shape[:2]
    out = np.zeros((B, N, planes.shape[2]))
    for b in range(B):
        for n in range(N):
            p = x[b, n] * 2 / box
            out[b, n] = reduce(
                [_bilinear(planes[b, k], p[i], p[j]) for k, (i, j) in enumerate(axes)], axis=0
            )
    return out


def check_triplanes(sample_triplanes) -> str:
    g = torch.Generator().manual_seed(0)
    planes = torch.randn(2, 3, 4, 6, 6, generator=g, dtype=torch.float64)
    x = (torch.rand(2, 9, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.9
    x[0, 0] = torch.tensor([0.95, 0.2, -0.3])  # near a face of the cube
    x[1, 0] = torch.tensor([1.3, 0.0, 0.0])  # outside: zeros on two planes
    box = 1.6
    got = as_tensor(
        "sample_triplanes", call("sample_triplanes", sample_triplanes, planes, x, box), (2, 9, 4)
    )
    P, X = planes.numpy(), x.numpy()
    want = torch.as_tensor(triplanes_reference(P, X, box))
    (b, n), err = worst(got, want)
    if err > 1e-6:
        row = got[b, n].numpy()
        ref = lambda **kw: triplanes_reference(P[b : b + 1], X[b : b + 1, n : n + 1], **kw)[0, 0]
        if np.allclose(row, ref(box=box, reduce=np.sum), atol=1e-6):
            hint = " That is the sum over the planes; AG3D's code averages them (the mean)."
        elif np.allclose(row, ref(box=box, axes=((0, 1), (0, 2), (2, 0))), atol=1e-6):
            hint = (
                " The third plane reads (z, x): that is EG3D's released bug (its issue #67). "
                "AG3D's planes are (x, y), (x, z) and (z, y)."
            )
        elif np.allclose(row, ref(box=box, axes=((1, 0), (2, 0), (1, 2))), atol=1e-6):
            hint = (
                " The coordinates are swapped: grid_sample's last dimension is (width, "
                "height), so the first coordinate of each pair indexes the plane's columns."
            )
        elif np.allclose(row, ref(box=2.0), atol=1e-6):
            hint = " Scale the points by 2 / box so that the cube of side box fills [-1, 1]."
        else:
            hint = (
                " Expected grid_sample with mode 'bilinear', padding_mode 'zeros' and "
                "align_corners=False on each plane, then the mean of the three."
            )
        raise CheckFailed(
            f"batch {b}, point {n} at {X[b, n].round(3).tolist()}: got "
            f"{row.round(5).tolist()}, expected "
            f"{want[b, n].numpy().round(5).tolist()}"
            f" (a hand-written bilinear lookup).{hint}"
        )
    return "the mean of three bilinear lookups on (x, y), (x, z), (z, y), zeros outside the cube"


def check_composite(composite) -> str:
    # a constant slab: density sigma between depths 1 and 2, nothing elsewhere
    t = torch.linspace(0, 3, 301, dtype=torch.float64)[None].repeat(2, 1)
    sigma = torch.tensor([0.7, 3.0], dtype=torch.float64)
    inside = (t > 1) & (t < 2)
    density = torch.where(inside, sigma[:, None], torch.zeros_like(t))
    colour = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64).expand(2, 301, 3).clone()
    out = call("composite", composite, t, density, colour, True)
    if not isinstance(out, tuple) or len(out) != 3:
        raise CheckFailed("composite should return (values (R, C), opacity (R,), weights (R, N-1))")
    values = as_tensor("the composited values", out[0], (2, 3))
    opacity = as_tensor("the opacity", out[1], (2,))
    weights = as_tensor("the weights", out[2], (2, 300))
    if (weights < -1e-12).any():
        raise CheckFailed("weights must be non-negative: w_i = T_i alpha_i with alpha_i in [0, 1]")
    if not torch.allclose(weights.sum(1), opacity, atol=1e-9):
        raise CheckFailed("the opacity should be the sum of the weights along each ray")
    # the midpoint rule sees the slab's two edge intervals at half density: 0.99 of a unit
    length = 0.99
    want_opacity = 1 - torch.exp(-sigma * length)
    if not torch.allclose(opacity, want_opacity, atol=1e-6):
        got = opacity.tolist()
        if torch.allclose(opacity, 1 - torch.exp(-sigma * 1.0), atol=1e-6) or torch.allclose(
            opacity, 1 - torch.exp(-sigma * 0.98), atol=1e-6
        ):
            hint = (
                " Use the midpoint rule of EG3D: each interval's density is the mean of its "
                "two samples' (so the slab's edges count half)."
            )
        elif (opacity > 1).any():
            hint = " The opacity passed 1: the transmittance must multiply (1 - alpha_j)."
        else:
            hint = (
                " Expected T = prod_{j<i} (1 - alpha_j), alpha_i = 1 - exp(-sigma_i delta_i), "
                "w_i = T_i alpha_i."
            )
        raise CheckFailed(
            f"a slab of density {sigma.tolist()} and thickness 1 gave opacity "
            f"{got}, expected 1 - exp(-sigma d) = {want_opacity.tolist()}.{hint}"
        )
    want_values = colour[:, 0] * want_opacity[:, None] + (1 - want_opacity)[:, None]
    if not torch.allclose(values, want_values, atol=1e-6):
        if torch.allclose(values, colour[:, 0] * want_opacity[:, None], atol=1e-6):
            hint = " Add the white background: (1 - opacity) to every channel."
        else:
            hint = " Composite the interval values, each the mean of its two samples'."
        raise CheckFailed(f"colour {values.tolist()}, expected {want_values.tolist()}.{hint}")
    # exclusive transmittance: the first interval's weight is its own alpha
    d = torch.tensor([[0.0, 0.5, 1.0, 1.5]], dtype=torch.float64)
    s = torch.tensor([[2.0, 2.0, 2.0, 2.0]], dtype=torch.float64)
    w = as_tensor("the weights", call("composite", composite, d, s, s[..., None], False)[2], (1, 3))
    alpha = 1 - math.exp(-1.0)
    want = torch.tensor(
        [[alpha, alpha * (1 - alpha), alpha * (1 - alpha) ** 2]], dtype=torch.float64
    )
    if not torch.allclose(w, want, atol=1e-6):
        hint = (
            " The transmittance is exclusive: T_1 = 1, T_i = prod over j < i only."
            if torch.allclose(w, want * (1 - alpha), atol=1e-6)
            else ""
        )
        raise CheckFailed(
            f"three intervals of alpha {alpha:.4f}: weights {w.tolist()}, "
            f"expected {want.tolist()}.{hint}"
        )
    return (
        "midpoint intervals, exclusive transmittance, white background; a slab gives exp(-sigma d)"
    )


def check_sample_pdf(sample_pdf) -> str:
    bins = torch.tensor([[0.0, 1.0, 2.0, 4.0], [0.0, 0.5, 1.0, 1.5]], dtype=torch.float64)
    weights = torch.tensor([[1.0, 3.0, 4.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    u = torch.tensor(
        [[0.0, 0.0625, 0.25, 0.5, 0.9999], [0.1, 0.5, 0.9, 0.3, 0.7]], dtype=torch.float64
    )
    got = as_tensor("sample_pdf", call("sample_pdf", sample_pdf, bins, weights, u), (2, 5))
    # the inverse of the piecewise-linear CDF through (bins, cumsum(weights) / sum)
    want = np.stack(
        [
            np.interp(
                u[r].numpy(),
                np.concatenate([[0], np.cumsum(weights[r].numpy())]) / weights[r].sum().item(),
                bins[r].numpy(),
            )
            for r in range(2)
        ]
    )
    (r, i), err = worst(got[..., None], torch.as_tensor(want)[..., None])
    if err > 1e-3:
        hint = (
            " Draw inside the interval by linear interpolation of the CDF, not at its edge."
            if np.isclose(got[r, i].item(), bins[r].numpy(), atol=1e-6).any()
            else " Normalise the weights to a pdf, cumulate to a CDF starting at 0, find the "
            "interval where the CDF passes u, and interpolate."
        )
        raise CheckFailed(
            f"ray {r}, u = {u[r, i].item()}: got {got[r, i].item():.4f}, expected "
            f"{want[r, i]:.4f} (the inverse CDF).{hint}"
        )
    g = torch.Generator().manual_seed(1)
    many = torch.rand(1, 20000, generator=g, dtype=torch.float64)
    x = as_tensor(
        "sample_pdf", call("sample_pdf", sample_pdf, bins[:1], weights[:1], many), (1, 20000)
    )[0]
    counts = torch.stack(
        [((x >= a) & (x < b)).double().mean() for a, b in zip(bins[0, :-1], bins[0, 1:])]
    )
    if not torch.allclose(counts, weights[0] / weights[0].sum(), atol=0.02):
        raise CheckFailed(
            f"20000 draws fell in the three intervals with frequencies "
            f"{counts.tolist()}, expected {(weights[0] / 8).tolist()}"
        )
    return "the inverse CDF of the piecewise-constant density; frequencies match the weights"


def check_ray_bounds(body_ray_bounds) -> str:
    g = torch.Generator().manual_seed(2)
    centres = torch.tensor(
        [[0.0, 0.0, -4.0], [0.3, 0.1, -5.0], [0.0, 0.1, 0.2]], dtype=torch.float64
    )  # the last one holds the camera
    radius = 0.4
    axes = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    spread = torch.cat(
        [
            torch.randn(40, 2, generator=g, dtype=torch.float64) * 0.08,
            -torch.ones(40, 1, dtype=torch.float64),
        ],
        1,
    )
    dirs = torch.nn.functional.normalize(torch.cat([axes, spread]), dim=-1)
    origin = torch.zeros(3, dtype=torch.float64)
    out = call("body_ray_bounds", body_ray_bounds, origin, dirs, centres, radius)
    if not isinstance(out, tuple) or len(out) != 3:
        raise CheckFailed("body_ray_bounds should return (near (R,), far (R,), hit (R,))")
    near, far = (as_tensor(n, v, (43,)) for n, v in zip(("near", "far"), out[:2]))
    hit = out[2]
    if not isinstance(hit, torch.Tensor) or hit.dtype != torch.bool or hit.shape != (43,):
        raise CheckFailed("hit should be a (R,) bool tensor")
    want_near = torch.full((43,), float("inf"), dtype=torch.float64)
    want_far = torch.full((43,), float("-inf"), dtype=torch.float64)
    for c in centres:  # |t d - c|^2 = r^2: t = d.c -+ sqrt(...)
        b = dirs @ c
        disc = b**2 - (c @ c - radius**2)
        ok = (disc > 0) & (b + disc.clamp_min(0).sqrt() > 0)  # crossed in front
        root = disc.clamp_min(0).sqrt()
        want_near = torch.where(ok, torch.minimum(want_near, b - root), want_near)
        want_far = torch.where(ok, torch.maximum(want_far, b + root), want_far)
    want_hit = torch.isfinite(want_near)
    want_near = want_near.clamp_min(0)
    if not torch.equal(hit, want_hit):
        i = int((hit != want_hit).nonzero()[0])
        raise CheckFailed(
            f"ray {i} (direction {dirs[i].numpy().round(3).tolist()}): hit "
            f"{bool(hit[i])}, expected {bool(want_hit[i])}. A ray hits when some "
            "point in front of the camera lies within the radius of the ray."
        )
    for name, got, want in (("near", near, want_near), ("far", far, want_far)):
        err = (got - want)[want_hit].abs()
        if err.max() > 1e-6:
            i = int(want_hit.nonzero()[int(err.argmax())])
            hint = (
                " A camera inside a sphere starts at near = 0."
                if name == "near" and want[i] == 0
                else ""
            )
            raise CheckFailed(
                f"ray {i}: {name} {got[i].item():.5f}, expected "
                f"{want[i].item():.5f}: the {'first' if name == 'near' else 'last'}"
                " crossing of any sphere, s -+ sqrt(r^2 - perp^2) with s the "
                f"depth of the point.{hint}"
            )
    # spheres behind the camera do not count
    behind = call("body_ray_bounds", body_ray_bounds, origin, -dirs[:2], centres[:2], radius)
    if not isinstance(behind, tuple) or len(behind) != 3 or bool(behind[2][0]):
        raise CheckFailed(
            "a ray looking away from every sphere (they are all behind the "
            "camera) should miss: count only crossings at t > 0"
        )
    return "near and far crossings of the union of spheres, hits where some sphere is crossed"


def check_idw(idw_weights) -> str:
    g = torch.Generator().manual_seed(3)
    vertices = torch.randn(60, 3, generator=g, dtype=torch.float64)
    weights = torch.softmax(torch.randn(60, 5, generator=g, dtype=torch.float64) * 2, -1)
    x = torch.randn(25, 3, generator=g, dtype=torch.float64)
    x[0] = vertices[7]  # on a vertex
    for k in (10, 3):
        got = as_tensor(
            f"idw_weights(k={k})",
            call("idw_weights", idw_weights, x, vertices, weights, k),
            (25, 5),
        )
        d, idx = cKDTree(vertices.numpy()).query(x.numpy(), k=k)
        inv = 1 / np.maximum(d, 1e-9)
        want = torch.as_tensor(
            (inv[..., None] * weights.numpy()[idx]).sum(1) / inv.sum(1, keepdims=True)
        )
        (i,), err = worst(got, want)
        if err > 1e-5:
            inv2 = 1 / np.maximum(d, 1e-9) ** 2
            squared = (inv2[..., None] * weights.numpy()[idx]).sum(1) / inv2.sum(1, keepdims=True)
            row = got[i].numpy()
            if np.allclose(row, squared[i], atol=1e-5):
                hint = " That weighs by 1 / d^2; AG3D's average weighs by 1 / d."
            elif not np.isclose(row.sum(), 1, atol=1e-5):
                hint = " Divide by the sum of the 1 / d weights: the result must sum to one."
            else:
                hint = f" Average over the {k} nearest vertices only, each weighted by 1 / d."
            raise CheckFailed(
                f"k = {k}, point {i}: got {row.round(5).tolist()}, expected "
                f"{want[i].numpy().round(5).tolist()}.{hint}"
            )
    if not torch.isfinite(got[0]).all():
        raise CheckFailed("a point on a vertex gave NaN: clamp the distance away from 0")
    return "sum_i w_i / d_i / sum_i 1 / d_i over the k nearest body vertices"


EXERCISES = {
    "triplanes": Exercise(
        "triplanes", "sample_triplanes", 2, check_triplanes, _REFERENCE, "the triplane lookup"
    ),
    "composite": Exercise(
        "composite",
        "composite",
        2,
        check_composite,
        _REFERENCE,
        "the volume rendering equation, discretised",
    ),
    "sample_pdf": Exercise(
        "sample_pdf",
        "sample_pdf",
        2,
        check_sample_pdf,
        _REFERENCE,
        "importance sampling by the inverse CDF",
    ),
    "ray_bounds": Exercise(
        "ray_bounds",
        "body_ray_bounds",
        2,
        check_ray_bounds,
        _REFERENCE,
        "ray bounds around the body, for empty-space skipping",
    ),
    "idw": Exercise(
        "idw",
        "idw_weights",
        2,
        check_idw,
        _REFERENCE,
        "canonical skinning weights from the body model",
    ),
}

check = functools.partial(run_check, EXERCISES)
