"""Ray marching an occupancy field to its surface (DVR, Niemeyer et al. 2020, as gDNA uses it).

Each ray is sampled at ``steps`` uniform depths between ``near`` and ``far``; the first sample
pair that goes from outside (logit <= level) to inside brackets the surface, and ``secant``
secant steps refine the depth in the bracket. gDNA: orthographic rays, 128 steps over a depth
of 2, 8 secant steps, logit level 0; posed points farther than 0.1 from the body model's
vertices are not evaluated (they are set to -1000), which makes most samples free.

Legend: ``R`` rays, ``T`` samples per ray.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from .._checks import check_device, check_number, check_tensor

OccupancyFn = Callable[[torch.Tensor], torch.Tensor]  # points (N, 3) -> logits (N,)


class RayHits(NamedTuple):
    depth: torch.Tensor  # (R,) distance along the ray to the surface (far where no hit)
    hit: torch.Tensor  # (R,) bool
    points: torch.Tensor  # (R, 3) the surface points (origin + depth * direction)


def raymarch(
    occupancy: OccupancyFn,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: float,
    far: float,
    steps: int = 128,
    secant: int = 8,
    level: float = 0.0,
    chunk: int = 65536,
) -> RayHits:
    """The first surface crossing of every ray.

    A ray along which the occupancy is NaN (a NaN origin, say) finds no crossing there. No rays
    (R = 0) give empty results.

    Args:
        occupancy: points (N, 3) -> logits (N,), one per point (evaluated without gradients).
        origins: (R, 3) the rays' origins.
        directions: (R, 3) their unit directions.
        near: the first sample's depth, < far.
        far: the last sample's depth (gDNA: far - near = 2).
        steps: T, uniform samples per ray, >= 2 (gDNA: 128).
        secant: secant steps refining the depth in the bracket, >= 0 (gDNA: 8).
        level: the surface's logit (gDNA: 0).
        chunk: points per occupancy call, >= 1.

    Returns:
        :class:`RayHits`: depth (R,) (far where no hit), hit (R,) bool and points (R, 3).
    """
    dims = {}
    check_tensor("origins", origins, ("R", 3), dims)
    check_tensor("directions", directions, ("R", 3), dims)
    check_device("directions", directions, origins, "origins")
    if steps < 2 or secant < 0 or not far > near:
        raise ValueError(
            f"steps, secant, near, far: expected >= 2, >= 0, near < far, got "
            f"{steps}, {secant}, {near}, {far}"
        )
    check_number("chunk", chunk, 1, integer=True)

    def evaluate(x: torch.Tensor) -> torch.Tensor:
        values = occupancy(x)
        if values.numel() != len(x):
            raise ValueError(
                f"occupancy: expected one logit per point, got shape "
                f"{tuple(values.shape)} for {len(x)} points"
            )
        return values.reshape(-1)

    def field(t: torch.Tensor) -> torch.Tensor:  # depths (R, T) -> logits (R, T)
        x = (origins[:, None] + t[..., None] * directions[:, None]).reshape(-1, 3)
        with torch.no_grad():
            values = torch.cat([evaluate(c) for c in x.split(chunk)] + [x.new_zeros(0)])
        return values.view(t.shape) - level

    R = len(origins)
    t = torch.linspace(near, far, steps, device=origins.device).expand(R, -1)
    f = field(t)
    crossing = (f[:, :-1] <= 0) & (f[:, 1:] > 0)  # (R, T - 1)
    hit = crossing.any(1)
    first = crossing.float().argmax(1)  # 0 where no hit
    rows = torch.arange(R, device=origins.device)
    t0, t1 = t[rows, first], t[rows, first + 1]
    f0, f1 = f[rows, first], f[rows, first + 1]
    for _ in range(secant):
        tm = t0 - f0 * (t1 - t0) / (f1 - f0).where(hit, torch.ones_like(f0))
        fm = field(tm[:, None])[:, 0]
        inside = fm > 0
        t1, f1 = torch.where(inside, tm, t1), torch.where(inside, fm, f1)
        t0, f0 = torch.where(inside, t0, tm), torch.where(inside, f0, fm)
    depth = torch.where(
        hit,
        t0 - f0 * (t1 - t0) / (f1 - f0).where(hit, torch.ones_like(f0)),
        torch.full_like(t0, far),
    )
    return RayHits(depth, hit, origins + depth[:, None] * directions)


def near_points_only(
    occupancy: OccupancyFn, anchors: torch.Tensor, radius: float = 0.1, empty: float = -1000.0
) -> OccupancyFn:
    """gDNA's shortcut: the occupancy evaluated only at points within ``radius`` of one of the
    anchors (P, 3) (every 10th posed body vertex), ``empty`` elsewhere; P >= 1, radius > 0."""
    check_tensor("anchors", anchors, ("P", 3))
    if len(anchors) == 0:
        raise ValueError("anchors: expected at least one point, got none")
    check_number("radius", radius, 0, strict=True)

    def masked(x: torch.Tensor) -> torch.Tensor:
        near = torch.cdist(x, anchors).amin(1) < radius
        out = x.new_full((len(x),), empty)
        if near.any():
            out[near] = occupancy(x[near])
        return out

    return masked
