"""Checks of chapter 6, triplane volume rendering and AG3D.

Every piece's reference is written out independently of ``avatarlib``: bilinear interpolation
by hand, transmittance by its closed form, sampling checked against the distribution's own CDF,
ray bounds by the quadratic formula, inverse-distance weights with scipy's k-d tree. The
capstone is compared with the library's renderer (``avatarlib.ag3d.volume_rendering.render_rays``)
on the same random stream, with the library's pieces passed in (:data:`LIBRARY_PARTS`).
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
    # white_background=False: the composited colour alone (a black background, nothing added)
    black = as_tensor(
        "the composited values (white_background=False)",
        call("composite", composite, t, density, colour, False)[0],
        (2, 3),
    )
    if not torch.allclose(black, colour[:, 0] * want_opacity[:, None], atol=1e-6):
        hint = (
            " That adds the background anyway: with white_background=False return "
            "sum_i w_i c_i alone (a black background)."
            if torch.allclose(black, want_values, atol=1e-6)
            else " With white_background=False the colour is sum_i w_i c_i, nothing added."
        )
        raise CheckFailed(
            f"white_background=False: colour {black.tolist()}, expected "
            f"{(colour[:, 0] * want_opacity[:, None]).tolist()}.{hint}"
        )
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
    # uneven spacing, density and colour changing along the ray: the midpoint rule exactly
    d = torch.tensor([[0.0, 0.2, 0.7, 1.0], [0.5, 0.6, 1.4, 1.5]], dtype=torch.float64)
    s = torch.tensor([[0.0, 2.0, 1.0, 3.0], [1.0, 0.0, 4.0, 0.5]], dtype=torch.float64)
    c = torch.tensor(
        [
            [[0.1, 0.9], [0.8, 0.2], [0.3, 0.3], [1.0, 0.0]],
            [[0.5, 0.5], [0.0, 1.0], [0.9, 0.1], [0.2, 0.7]],
        ],
        dtype=torch.float64,
    )

    def by_hand(pick):  # pick(a, i) -> the value of interval i from its samples a[i], a[i + 1]
        colours, opacities = [], []
        for r in range(2):
            T, total, acc = 1.0, np.zeros(2), 0.0
            for i in range(3):
                a = 1 - math.exp(-pick(s[r].tolist(), i) * (d[r, i + 1] - d[r, i]).item())
                total += T * a * np.array([pick(c[r, :, k].tolist(), i) for k in range(2)])
                acc, T = acc + T * a, T * (1 - a)
            colours.append(total)
            opacities.append(acc)
        return torch.tensor(np.array(colours)), torch.tensor(opacities, dtype=torch.float64)

    got = call("composite", composite, d, s, c, False)
    got_c = as_tensor("the composited values", got[0], (2, 2))
    got_o = as_tensor("the opacity", got[1], (2,))
    want_c, want_o = by_hand(lambda a, i: (a[i] + a[i + 1]) / 2)
    if not (torch.allclose(got_c, want_c, atol=1e-6) and torch.allclose(got_o, want_o, atol=1e-6)):
        variants = {
            "the density and colour of each interval's first sample (a left-endpoint rule)": (
                lambda a, i: a[i]
            ),
            "the density and colour of each interval's last sample (a right-endpoint rule)": (
                lambda a, i: a[i + 1]
            ),
        }
        hint = ""
        for name, pick in variants.items():
            vc, vo = by_hand(pick)
            if torch.allclose(got_o, vo, atol=1e-6):
                hint = (
                    f" That uses {name}. EG3D's midpoint rule gives each interval the mean of "
                    "its two samples' density and colour."
                )
        if not hint:
            hint = (
                " Expected the midpoint rule on unevenly spaced samples: delta_i = t_{i+1} - "
                "t_i, each interval's density and colour the mean of its two ends."
            )
        raise CheckFailed(
            f"depths {d[0].tolist()} with densities {s[0].tolist()}: opacity "
            f"{got_o.tolist()}, colour {got_c.numpy().round(5).tolist()}; expected "
            f"{want_o.numpy().round(5).tolist()}, {want_c.numpy().round(5).tolist()}.{hint}"
        )
    return (
        "midpoint intervals, exclusive transmittance, white or black background; a slab gives "
        "exp(-sigma d)"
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
        normalised = as_tensor(
            "sample_pdf",
            call("sample_pdf", sample_pdf, bins, weights / weights.sum(1, keepdim=True), u),
            (2, 5),
        )
        if torch.allclose(normalised, torch.as_tensor(want), atol=1e-3):
            raise CheckFailed(
                f"ray {r}, u = {u[r, i].item()}: got {got[r, i].item():.4f}, expected "
                f"{want[r, i]:.4f}; with the same weights divided by their sum your samples "
                "are right. Normalise: pdf = weights / weights.sum(1, keepdim=True) (plus a "
                "small 1e-5 first), so that the CDF ends at 1."
            )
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


# ---------------------------------------------------------------------------------------------
# The capstone: EG3D's two-pass renderer assembled from the four pieces, passed in as ``parts``
# (a planted bug in one piece never fails the capstone: the check passes the library's).


def _library_sample_triplanes(planes, x, box):
    from avatarlib.ag3d.triplane import sample_triplanes

    return sample_triplanes(planes, x, box)


def _library_composite(depths, density, values, white_background):
    from avatarlib.ag3d.volume_rendering import composite

    out = composite(depths, density, values, white_background)
    return out.values, out.opacity, out.weights


def _library_sample_pdf(bins, weights, u):
    """The library's inverse CDF (``avatarlib.ag3d.volume_rendering.sample_pdf``) with the uniforms
    given, in the exercise's signature."""
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(1, keepdim=True)
    cdf = torch.nn.functional.pad(torch.cumsum(pdf, 1), (1, 0))
    cdf[:, -1] = 1.0
    k = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, cdf.shape[1] - 1)
    c0, c1 = cdf.gather(1, k - 1), cdf.gather(1, k)
    b0, b1 = bins.gather(1, k - 1), bins.gather(1, k)
    return b0 + (u - c0) / (c1 - c0).clamp_min(1e-8) * (b1 - b0)


def _library_ray_bounds(origin, directions, points, radius):
    from avatarlib.ag3d.model import body_ray_bounds

    return body_ray_bounds(origin, directions, points, radius)


class Parts:
    """The four pieces of the renderer, in the exercises' signatures: ``sample_triplanes``,
    ``composite``, ``sample_pdf``, ``body_ray_bounds``. ``Parts()`` holds the library's;
    ``Parts(sample_triplanes=..., ...)`` yours (chapter 6 builds one from your exercises)."""

    def __init__(
        self, sample_triplanes=None, composite=None, sample_pdf=None, body_ray_bounds=None
    ):
        self.sample_triplanes = sample_triplanes or _library_sample_triplanes
        self.composite = composite or _library_composite
        self.sample_pdf = sample_pdf or _library_sample_pdf
        self.body_ray_bounds = body_ray_bounds or _library_ray_bounds


LIBRARY_PARTS = Parts()


class _Watched(Parts):
    """The library's pieces, counting their calls; composite refuses unsorted depths."""

    def __init__(self):
        super().__init__()
        self.calls = dict.fromkeys(
            ("sample_triplanes", "composite", "sample_pdf", "body_ray_bounds"), 0
        )
        for name in self.calls:
            setattr(self, name, self._count(name, getattr(self, name)))

    def _count(self, name, function):
        def counted(*args):
            self.calls[name] += 1
            if name == "composite":
                depths = args[0]
                if isinstance(depths, torch.Tensor) and (depths.diff(dim=1) < 0).any():
                    raise CheckFailed(
                        "parts.composite got depths that are not sorted along each ray: sort "
                        "the coarse and fine depths together (torch.sort along dim 1), and "
                        "reorder the densities and colours by the same indices."
                    )
            return function(*args)

        return counted


def _capstone_reference(
    planes,
    decoder,
    box,
    origin,
    directions,
    points,
    radius,
    coarse,
    fine,
    generator,
    blur=True,
    reorder=True,
    white=True,
    parts=None,
):
    """The renderer written out here, with switches for the typical mistakes (for hints), on
    ``parts`` (None: the library's)."""
    parts = parts or LIBRARY_PARTS
    near, far, _ = parts.body_ray_bounds(origin, directions, points, radius)
    R = len(directions)

    def evaluate(t):
        x = origin + t[..., None] * directions[:, None]
        feats = parts.sample_triplanes(planes, x.reshape(1, -1, 3), box)[0]
        density, colour = decoder(feats, x.reshape(-1, 3))
        return density.view(t.shape), colour.view(*t.shape, -1)

    jitter = torch.rand(R, coarse, generator=generator, dtype=near.dtype)
    t0 = (
        near[:, None]
        + (torch.arange(coarse, dtype=near.dtype) + jitter) * ((far - near) / (coarse - 1))[:, None]
    )
    d0, c0 = evaluate(t0)
    w = parts.composite(t0, d0, c0, False)[2]
    if blur:
        w = torch.nn.functional.max_pool1d(w[:, None], 2, 1, padding=1)
        w = torch.nn.functional.avg_pool1d(w, 2, 1)[:, 0] + 0.01
    u = torch.rand(R, fine, generator=generator, dtype=near.dtype)
    t1 = parts.sample_pdf(t0, w, u)
    d1, c1 = evaluate(t1)
    t, order = torch.cat([t0, t1], 1).sort(1)
    d, c = torch.cat([d0, d1], 1), torch.cat([c0, c1], 1)
    if reorder:
        d, c = d.gather(1, order), c.gather(1, order[..., None].expand(-1, -1, c.shape[-1]))
    values, opacity, weights = parts.composite(t, d, c, white)
    mid = (t[:, 1:] + t[:, :-1]) / 2
    depth = torch.where(opacity > 1e-8, (weights * mid).sum(1) / opacity.clamp_min(1e-8), t[:, -1])
    return values, opacity, depth


def _capstone_problem():
    """A tiny triplane field: a soft ball of radius 0.5 whose colour and density the planes
    modulate, three body points, a camera 3 m away, 14 rays (two miss the body)."""
    g = torch.Generator().manual_seed(6)
    planes = torch.randn(1, 3, 4, 8, 8, generator=g, dtype=torch.float64)
    mix = torch.randn(4, 3, generator=g, dtype=torch.float64)

    def decoder(features, x):
        inside = torch.sigmoid((0.5 - x.norm(dim=-1)) / 0.03)
        density = 20 * inside * torch.sigmoid(features[:, 0] + 1)
        return density, torch.sigmoid(features @ mix)

    points = torch.tensor(
        [[0.0, 0.0, 0.0], [0.3, 0.2, 0.0], [-0.2, -0.3, 0.1]], dtype=torch.float64
    )
    origin = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    targets = torch.cat(
        [
            torch.rand(12, 3, generator=g, dtype=torch.float64) * 0.8 - 0.4,
            torch.tensor([[1.5, 0.0, 0.0], [0.0, -1.6, 0.0]], dtype=torch.float64),
        ]
    )
    directions = torch.nn.functional.normalize(targets - origin, dim=-1)
    return planes, decoder, 2.0, origin, directions, points, 0.35, 8, 8


def check_capstone(render_triplane_rays) -> str:
    from avatarlib.ag3d.volume_rendering import render_rays

    problem = _capstone_problem()
    planes, decoder, box, origin, directions, points, radius, coarse, fine = problem
    parts = _Watched()
    out = call(
        "render_triplane_rays",
        render_triplane_rays,
        *problem,
        torch.Generator().manual_seed(11),
        parts,
    )
    if not isinstance(out, tuple) or len(out) != 3:
        raise CheckFailed(
            "render_triplane_rays should return (colour (R, K), opacity (R,), depth (R,))"
        )
    R = len(directions)
    colour = as_tensor("the colour", out[0], (R, 3))
    opacity = as_tensor("the opacity", out[1], (R,))
    depth = as_tensor("the depth", out[2], (R,))
    unused = [name for name, n in parts.calls.items() if n == 0]
    if unused:
        raise CheckFailed(
            f"parts.{unused[0]} was never called: build the renderer from the pieces in "
            "`parts` (parts.sample_triplanes, parts.composite, parts.sample_pdf, "
            "parts.body_ray_bounds), not from your own functions of this notebook."
        )
    # the library's renderer, on the same field, bounds and random stream
    near, far, _ = _library_ray_bounds(origin, directions, points, radius)

    def field(x):
        return decoder(_library_sample_triplanes(planes, x[None], box)[0], x)

    want = render_rays(
        field,
        origin.expand(R, 3),
        directions,
        near,
        far,
        coarse,
        fine,
        white_background=True,
        generator=torch.Generator().manual_seed(11),
    ).composite
    got = {"colour": colour, "opacity": opacity, "depth": depth}
    expected = {"colour": want.values, "opacity": want.opacity, "depth": want.depth}
    for name in ("opacity", "depth", "colour"):
        g_, w_ = got[name].reshape(R, -1), expected[name].reshape(R, -1)
        err = (g_ - w_).abs().amax(1)
        if err.max() <= 1e-6:
            continue
        r = int(err.argmax())

        def matches(**switch):
            v = _capstone_reference(*problem, torch.Generator().manual_seed(11), **switch)
            return all(
                torch.allclose(a.reshape(R, -1), b.reshape(R, -1), atol=1e-6)
                for a, b in zip(v, (colour, opacity, depth))
            )

        if matches(blur=False):
            hint = (
                " The fine samples follow the raw coarse weights: EG3D first blurs them "
                "(max-pool of 2 with padding 1, average-pool of 2, both stride 1) and adds "
                "0.01, so that a few samples land everywhere."
            )
        elif matches(reorder=False):
            hint = (
                " The depths were sorted but the densities and colours were not: gather them "
                "with the indices torch.sort returned."
            )
        elif matches(white=False):
            hint = " Composite the final samples on the white background (True)."
        elif name == "depth":
            hint = (
                " The depth is sum_i w_i m_i / opacity with m_i the interval midpoints, and "
                "the last depth of the ray where the opacity is below 1e-8."
            )
        else:
            hint = (
                " Check the order of the random draws: first torch.rand(R, coarse, "
                "generator=generator, dtype=near.dtype) for the jitter, then torch.rand(R, "
                "fine, ...) for sample_pdf; depths near + (k + jitter) (far - near) / "
                "(coarse - 1), k = 0 .. coarse - 1."
            )
        raise CheckFailed(
            f"ray {r}: {name} {g_[r].numpy().round(5).tolist()}, expected "
            f"{w_[r].numpy().round(5).tolist()} (the library's render_rays with the same "
            f"random stream).{hint}"
        )
    return "the library's two-pass render: stratified, importance-sampled, merged, composited"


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
    "capstone": Exercise(
        "capstone",
        "render_triplane_rays",
        3,
        check_capstone,
        _REFERENCE + ("render_rays", "stratified_depths", "importance_depths"),
        "(capstone) EG3D's two-pass renderer from your pieces",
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
