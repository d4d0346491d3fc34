"""Training points for occupancy networks (SNARF and gDNA).

Most points lie near the surface, where the decision is hard: surface samples moved by
N(0, sigma^2), sigma = 0.01 m. A few (one eighth as many) are uniform in the bounding box, so the
network also learns that far-away space is empty.

Legend: ``S`` surface samples, ``T`` scans, ``P`` stored points per scan, ``B`` batch, ``N``
points per scan.
"""

from __future__ import annotations

import torch

from .._checks import check_device, check_index, check_number, check_tensor
from ..runtime import draw_device


def _check_count(name: str, n) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"{name}: expected a number of points (int >= 0), got {n!r}")


def near_surface_points(
    surface: torch.Tensor, n: int, sigma: float = 0.01, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(n, 3) random surface samples (S, 3), each moved by N(0, sigma^2) per axis; sigma >= 0."""
    check_tensor("surface", surface, ("S", 3))
    _check_count("n", n)
    check_number("sigma", sigma, 0)
    if len(surface) == 0:
        raise ValueError("surface: expected at least one point, got none")
    device = draw_device(generator, surface)
    pick = torch.randint(len(surface), (n,), generator=generator, device=device)
    noise = torch.randn(n, 3, generator=generator, dtype=surface.dtype, device=device)
    return surface[pick.to(surface.device)] + sigma * noise.to(surface.device)


def box_points(
    bounds: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(n, 3) points uniform in the box bounds (2, 3) = (min, max), min <= max."""
    check_tensor("bounds", bounds, (2, 3), finite=True)
    _check_count("n", n)
    if not (bounds[0] <= bounds[1]).all():
        raise ValueError(f"bounds: expected min <= max on every axis, got {bounds.tolist()}")
    u = torch.rand(
        n, 3, generator=generator, dtype=bounds.dtype, device=draw_device(generator, bounds)
    )
    return bounds[0] + u.to(bounds.device) * (bounds[1] - bounds[0])


def training_points(
    surface: torch.Tensor,
    bounds: torch.Tensor,
    n: int,
    sigma: float = 0.01,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """n near-surface points, then n // 8 box points (SNARF's 2000 + 250).

    Args:
        surface: (S, 3) surface samples, S >= 1.
        bounds: (2, 3) the box, (min, max), min <= max.
        n: near-surface points, an int >= 0 (SNARF: 2000).
        sigma: the near-surface points' N(0, sigma^2) offset per axis, >= 0.
        generator: the random stream (None: torch's global one).

    Returns:
        (n + n // 8, 3) points.
    """
    return torch.cat(
        [near_surface_points(surface, n, sigma, generator), box_points(bounds, n // 8, generator)]
    )


def sample_scans(
    near: torch.Tensor,
    near_inside: torch.Tensor,
    box: torch.Tensor,
    box_inside: torch.Tensor,
    frames: torch.Tensor,
    n: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A training batch from stored labelled points of T scans: for each of the B ``frames``,
    n near-surface and n // 8 box points with their labels. The stored tensors are on one
    device.

    Args:
        near: (T, P, 3) near-surface points, P >= 1.
        near_inside: (T, P) bool, their labels.
        box: (T, Q, 3) box points, Q >= 1.
        box_inside: (T, Q) bool, their labels.
        frames: (B,) scan indices in [0, T).
        n: near-surface points per scan.
        generator: the random stream (None: torch's global one).

    Returns:
        tuple: points (B, n + n // 8, 3) and inside (B, n + n // 8) bool.
    """
    dims = {}
    check_tensor("near", near, ("T", "P", 3), dims)
    check_tensor("near_inside", near_inside, ("T", "P"), dims, floating=False)
    check_tensor("box", box, ("T", "Q", 3), dims)
    check_tensor("box_inside", box_inside, ("T", "Q"), dims, floating=False)
    check_tensor("frames", frames, ("B",), floating=False)
    for name, x in (("near_inside", near_inside), ("box", box), ("box_inside", box_inside)):
        check_device(name, x, near, "near")
    check_index("frames", frames, dims["T"], "scan indices")
    if dims["P"] == 0 or dims["Q"] == 0:
        raise ValueError(
            f"near, box: expected at least one stored point per scan, got "
            f"{dims['P']} and {dims['Q']}"
        )
    _check_count("n", n)
    device = draw_device(generator, near)
    i = torch.randint(dims["P"], (len(frames), n), generator=generator, device=device)
    j = torch.randint(dims["Q"], (len(frames), n // 8), generator=generator, device=device)
    i, j = i.to(near.device), j.to(near.device)
    f = frames.to(near.device)[:, None]
    return (
        torch.cat([near[f, i], box[f, j]], 1),
        torch.cat([near_inside[f, i], box_inside[f, j]], 1),
    )
