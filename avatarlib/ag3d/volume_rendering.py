"""Volume rendering of a density field along rays (NeRF; EG3D's renderer, as AG3D uses it).

Along a ray with sorted sample depths t_1..t_N, densities sigma_i and values c_i (colour, normal,
features), EG3D composites N - 1 intervals by the midpoint rule:

    delta_i = t_{i+1} - t_i,  sigma_i' = (sigma_i + sigma_{i+1}) / 2,  c_i' likewise
    alpha_i = 1 - exp(-sigma_i' delta_i)
    T_i = prod_{j < i} (1 - alpha_j)                 (exclusive transmittance, T_1 = 1)
    w_i = T_i alpha_i,    C = sum_i w_i c_i' (+ (1 - sum_i w_i) on a white background)

so the weights sum to the ray's opacity, at most one. Samples: ``stratified_depths`` jitters a
uniform grid (EG3D jitters every sample by U[0, 1) of a step); ``importance_depths`` draws more
where the coarse weights are large, by inverting their piecewise-constant CDF after EG3D's blur
(max-pool then average-pool over neighbours, plus 0.01).

Legend: ``R`` rays, ``N`` samples per ray, ``C`` values per sample.

The tensors of one call share a device (random numbers are drawn by ``generator``, on the CPU
by default, and moved there); no rays (R = 0) give empty results.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch.nn import functional as F

from .._checks import check_device, check_number, check_same, check_tensor, has_values


class Composite(NamedTuple):
    values: torch.Tensor  # (R, C) the composited values (background added)
    opacity: torch.Tensor  # (R,) sum of the weights, in [0, 1]
    depth: torch.Tensor  # (R,) weighted mean interval midpoint (the far end where empty)
    weights: torch.Tensor  # (R, N - 1) interval weights


def stratified_depths(
    near: torch.Tensor, far: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(R, n) depths: n evenly spaced from near (R,) to far (R,), each moved by U[0, 1) of a
    step (EG3D's jitter; the last may pass ``far`` by up to a step). near <= far, both finite,
    of one dtype and device (a ray that misses has near = far)."""
    dims = {}
    check_tensor("near", near, ("R",), dims, finite=True)
    check_tensor("far", far, ("R",), dims, finite=True)
    check_same("far", far, near, "near")
    if n < 2:
        raise ValueError(f"n: expected >= 2, got {n}")
    if has_values(near) and not (far >= near).all():
        raise ValueError("far: expected far >= near on every ray")
    u = torch.linspace(0, 1, n, dtype=near.dtype, device=near.device)
    step = (far - near) / (n - 1)
    jitter = _rand(len(near), n, generator, near)
    return near[:, None] + (u * (n - 1) + jitter) * step[:, None]


def _rand(rows: int, n: int, generator, like: torch.Tensor) -> torch.Tensor:
    """U[0, 1) (rows, n) from ``generator`` (on its device), in like's dtype and on its device."""
    device = generator.device if generator is not None else "cpu"
    return torch.rand(rows, n, generator=generator, dtype=like.dtype, device=device).to(like.device)


def composite(
    depths: torch.Tensor,
    density: torch.Tensor,
    values: torch.Tensor,
    white_background: bool = False,
) -> Composite:
    """Composite sorted samples: depths (R, N), density (R, N) >= 0, values (R, N, C).

    Depths and densities are checked to be finite (a NaN would spread along the whole ray
    through the transmittance), densities to be non-negative (a negative one would make an
    opacity above one or below zero).
    """
    dims = {}
    check_tensor("depths", depths, ("R", "N"), dims, finite=True)
    check_tensor("density", density, ("R", "N"), dims, finite=True)
    check_tensor("values", values, ("R", "N", "C"), dims)
    check_device("density", density, depths, "depths")
    check_device("values", values, depths, "depths")
    if has_values(density) and (density < 0).any():
        raise ValueError(f"density: expected >= 0, got {float(density.min()):.4g}")
    if depths.shape[1] < 2:
        raise ValueError(f"depths: expected at least 2 samples per ray, got {depths.shape[1]}")
    delta = depths[:, 1:] - depths[:, :-1]
    if (delta < 0).any():
        raise ValueError("depths: expected sorted along each ray")
    mid = lambda a: (a[:, 1:] + a[:, :-1]) / 2
    alpha = 1 - torch.exp(-mid(density) * delta)
    transmittance = torch.cumprod(F.pad(1 - alpha + 1e-10, (1, 0), value=1.0), 1)[:, :-1]
    weights = alpha * transmittance
    opacity = weights.sum(1)
    out = (weights[..., None] * mid(values)).sum(1)
    if white_background:
        out = out + (1 - opacity)[:, None]
    depth = torch.where(
        opacity > 1e-8, (weights * mid(depths)).sum(1) / opacity.clamp_min(1e-8), depths[:, -1]
    )
    return Composite(out, opacity, depth, weights)


def sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(R, n) depths drawn from the piecewise-constant density with ``weights`` (R, M) on the
    intervals between ``bins`` (R, M + 1), by inverting its CDF.

    weights >= 0 and finite (all zero: uniform, each weight is raised by 1e-5), M >= 1, bins
    sorted along each ray, n >= 0.
    """
    dims = {}
    check_tensor("weights", weights, ("R", "M"), dims, finite=True)
    check_tensor("bins", bins, ("R", dims["M"] + 1), dims, finite=True)
    check_device("weights", weights, bins, "bins")
    check_number("n", n, 0, integer=True)
    if dims["M"] == 0:
        raise ValueError("weights: expected at least one interval per ray, got none")
    if has_values(weights) and (weights < 0).any():
        raise ValueError(f"weights: expected >= 0, got {float(weights.min()):.4g}")
    if has_values(bins) and (bins.diff(dim=1) < 0).any():
        raise ValueError("bins: expected sorted along each ray")
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(1, keepdim=True)
    cdf = F.pad(torch.cumsum(pdf, 1), (1, 0))  # (R, M + 1)
    cdf[:, -1] = 1.0
    u = _rand(len(bins), n, generator, bins)
    k = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[1] - 1)  # interval k - 1
    c0, c1 = cdf.gather(1, k - 1), cdf.gather(1, k)
    b0, b1 = bins.gather(1, k - 1), bins.gather(1, k)
    return b0 + (u - c0) / (c1 - c0).clamp_min(1e-8) * (b1 - b0)


def importance_depths(
    depths: torch.Tensor, weights: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(R, n) fine depths from coarse depths (R, N) and their interval weights (R, N - 1):
    EG3D's blur (max-pool 2, average-pool 2) plus 0.01, then :func:`sample_pdf` with each
    weight on its own interval (EG3D's code pairs them with the intervals between midpoints,
    half an interval off). No gradient flows through them."""
    dims = {}
    check_tensor("depths", depths, ("R", "N"), dims)
    check_tensor("weights", weights, ("R", dims["N"] - 1), dims)
    with torch.no_grad():
        w = F.max_pool1d(weights[:, None], 2, 1, padding=1)
        w = F.avg_pool1d(w, 2, 1)[:, 0] + 0.01  # (R, N - 1)
        return sample_pdf(depths, w, n, generator)


class Rendering(NamedTuple):
    composite: Composite
    evaluations: int  # points the field was evaluated at


def render_rays(
    field,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    coarse: int = 36,
    fine: int = 36,
    keep=None,
    white_background: bool = True,
    generator: torch.Generator | None = None,
) -> Rendering:
    """EG3D's two-pass renderer: ``coarse`` stratified samples, ``fine`` more by importance from
    the coarse weights, the field evaluated once per sample, all samples composited sorted.

    Args:
        field: points (M, 3) -> (density (M,), values (M, C)).
        origins: (R, 3) the rays' origins.
        directions: (R, 3) their directions.
        near: (R,) each ray's first depth.
        far: (R,) its last depth.
        coarse: stratified samples per ray, >= 2 (AG3D: 36).
        fine: importance samples per ray, >= 0 (AG3D: 36).
        keep: None, or points (M, 3) -> (M,) bool, the points worth evaluating (empty-space
            skipping: AG3D keeps points near the body); the others get density 0 and values 0
            without a call to the field.
        white_background: composite onto white (adds 1 - opacity) instead of black.
        generator: the samples' random stream (None: torch's global one).

    Returns:
        :class:`Rendering`: the :class:`Composite` (values (R, C), opacity (R,), depth (R,),
        weights (R, coarse + fine - 1)) and the number of points the field was evaluated at.
    """
    dims = {}
    check_tensor("origins", origins, ("R", 3), dims)
    check_tensor("directions", directions, ("R", 3), dims)
    check_tensor("near", near, ("R",), dims)
    check_tensor("far", far, ("R",), dims)
    check_device("directions", directions, origins, "origins")
    check_number("coarse", coarse, 2, integer=True)
    check_number("fine", fine, 0, integer=True)

    def evaluate(t):  # depths (R, n) -> (R, n), (R, n, C), count
        x = (origins[:, None] + t[..., None] * directions[:, None]).reshape(-1, 3)
        mask = (
            keep(x) if keep is not None else torch.ones(len(x), dtype=torch.bool, device=x.device)
        )
        check_tensor("keep", mask, (len(x),), floating=False)
        if mask.dtype != torch.bool:
            raise ValueError(f"keep: expected a bool mask, got dtype {mask.dtype}")
        count = int(mask.sum())
        density, values = field(x[mask])
        check_tensor("field (density)", density, (count,))
        check_tensor("field (values)", values, (count, "C"))
        d = density.new_zeros(len(x)).index_put((mask,), density)
        v = values.new_zeros(len(x), values.shape[-1]).index_put((mask,), values)
        return d.view(t.shape), v.view(*t.shape, values.shape[-1]), count

    t0 = stratified_depths(near, far, coarse, generator)
    d0, v0, n0 = evaluate(t0)
    weights = composite(t0, d0, v0).weights
    t1 = importance_depths(t0, weights, fine, generator)
    d1, v1, n1 = evaluate(t1)
    t, order = torch.cat([t0, t1], 1).sort(1)
    d = torch.cat([d0, d1], 1).gather(1, order)
    v = torch.cat([v0, v1], 1).gather(1, order[..., None].expand(-1, -1, v0.shape[-1]))
    return Rendering(composite(t, d, v, white_background), n0 + n1)
