"""Metrics of reconstructed shapes: IoU of occupancy, Chamfer distance, normal consistency,
and the share of a rendered mesh's pixels that show its inside.

SNARF reports the IoU of inside / outside predictions on points uniform in the bounding box and
on points near the surface (the harder number: box points are mostly far outside). Between two
meshes, points sampled on each are matched to the nearest point of the other:

    Chamfer(A, B) = 1/2 (mean_a min_b |a - b| + mean_b min_a |a - b|)
    normal consistency = 1/2 (mean_a |n_a . n_b(a)| + mean_b |n_b . n_a(b)|)

with b(a) the nearest point of B to a (the convention of custom-humans' evaluation of gDNA).

A closed mesh with its faces wound outward shows only front faces to any camera; a pixel whose
nearest face points away from the camera sees the mesh's inside, through a tear or a fold
(LBS pulling a skirt between the legs, say): :func:`backfacing_share` counts them.

Legend: ``N``, ``M`` points.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ._checks import check_index, check_number, check_same, check_tensor
from .rasterize import rasterize, view_rotation


def iou(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """Intersection over union of two inside masks of the same shape (bool); two empty masks
    (nothing inside either) score 1."""
    check_tensor("predicted", predicted, (...,), floating=False)
    check_tensor("target", target, (...,), floating=False)
    if predicted.shape != target.shape:
        raise ValueError(
            f"predicted: expected the shape of target {tuple(target.shape)}, got "
            f"{tuple(predicted.shape)}"
        )
    predicted, target = predicted.bool(), target.bool()
    union = (predicted | target).sum().item()
    return (predicted & target).sum().item() / union if union else 1.0


def nearest(
    points: torch.Tensor, reference: torch.Tensor, chunk: int = 4096
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (N,) from each point (N, 3) to the nearest reference point (M, 3), and its index.

    Both share one dtype and device and are finite; M >= 1; no points (N = 0) give empty results.
    """
    dims = {}
    check_tensor("points", points, ("N", 3), dims)
    check_tensor("reference", reference, ("M", 3), dims)
    check_same("points", points, reference, "reference")
    check_tensor("points", points, ("N", 3), finite=True)
    check_tensor("reference", reference, ("M", 3), finite=True)
    check_number("chunk", chunk, 1, integer=True)
    if len(reference) == 0:
        raise ValueError("reference: expected at least one point, got none")
    dist, index = [], []
    for part in points.split(chunk):
        idx = torch.cdist(part, reference).argmin(-1)
        # cdist's matrix-product form is off by ~1e-4 in float32; recompute the distance exactly
        dist.append((part - reference[idx]).norm(dim=-1))
        index.append(idx)
    if not dist:
        return points.new_zeros(0), torch.zeros(0, dtype=torch.long)
    return torch.cat(dist), torch.cat(index)


class SurfaceDistances(NamedTuple):
    chamfer: float  # symmetric mean distance (metres)
    normal_consistency: float  # in [0, 1], 1 when the matched normals agree
    f_score: float  # harmonic mean of the fractions within ``threshold``


def surface_distances(
    points_a: torch.Tensor,
    normals_a: torch.Tensor,
    points_b: torch.Tensor,
    normals_b: torch.Tensor,
    threshold: float = 0.01,
) -> SurfaceDistances:
    """Chamfer, normal consistency and F-score between two sampled surfaces.

    All four tensors are on one device and of one dtype.

    Args:
        points_a: (N, 3) finite points of the first surface, N >= 1.
        normals_a: (N, 3) their unit normals (within 1e-3).
        points_b: (M, 3) finite points of the second surface, M >= 1.
        normals_b: (M, 3) their unit normals (within 1e-3).
        threshold: the F-score's distance in metres, > 0.

    Returns:
        :class:`SurfaceDistances`: chamfer (metres), normal_consistency in [0, 1] and f_score,
        floats.
    """
    dims = {}
    check_tensor("points_a", points_a, ("N", 3), dims, finite=True)
    check_tensor("normals_a", normals_a, ("N", 3), dims)
    check_tensor("points_b", points_b, ("M", 3), dims, finite=True)
    check_tensor("normals_b", normals_b, ("M", 3), dims)
    for name, x in (("normals_a", normals_a), ("points_b", points_b), ("normals_b", normals_b)):
        check_same(name, x, points_a, "points_a")
    for name, x in (("points_a", points_a), ("points_b", points_b)):
        if len(x) == 0:
            raise ValueError(f"{name}: expected at least one point, got none")
    for name, n in (("normals_a", normals_a), ("normals_b", normals_b)):
        length = n.norm(dim=-1)
        if not ((length - 1).abs() <= 1e-3).all():
            raise ValueError(
                f"{name}: expected unit vectors, got lengths from "
                f"{float(length.min()):.4g} to {float(length.max()):.4g}"
            )
    check_number("threshold", threshold, 0, strict=True)
    d_ab, i_ab = nearest(points_a, points_b)
    d_ba, i_ba = nearest(points_b, points_a)
    cos_ab = (normals_a * normals_b[i_ab]).sum(-1).abs()
    cos_ba = (normals_b * normals_a[i_ba]).sum(-1).abs()
    precision = (d_ab < threshold).float().mean().item()
    recall = (d_ba < threshold).float().mean().item()
    f = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return SurfaceDistances(
        0.5 * (d_ab.mean() + d_ba.mean()).item(), 0.5 * (cos_ab.mean() + cos_ba.mean()).item(), f
    )


def mesh_distances(
    mesh_a, mesh_b, samples: int = 20000, seed: int = 0, threshold: float = 0.01
) -> SurfaceDistances:
    """:func:`surface_distances` between two trimesh meshes, area-uniform samples on each.

    Each mesh needs faces and a positive, finite area (zero-area faces alone cannot be
    sampled; NaN vertices make the area NaN).

    Args:
        mesh_a: the first ``trimesh.Trimesh``.
        mesh_b: the second.
        samples: points sampled on each mesh, >= 1.
        seed: the first mesh's sampling seed (the second's is ``seed + 1``).
        threshold: the F-score's distance in metres, > 0.

    Returns:
        :class:`SurfaceDistances`, as :func:`surface_distances`.
    """
    import trimesh

    check_number("samples", samples, 1, integer=True)
    out = []
    for i, mesh in enumerate((mesh_a, mesh_b)):
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh_{'ab'[i]}: expected a non-empty trimesh.Trimesh")
        if not 0 < mesh.area < float("inf"):
            raise ValueError(
                f"mesh_{'ab'[i]}: expected a positive, finite surface area, got {mesh.area}"
            )
        points, face = trimesh.sample.sample_surface(mesh, samples, seed=seed + i)
        out += [
            torch.as_tensor(np.asarray(points), dtype=torch.float32),
            torch.as_tensor(np.asarray(mesh.face_normals[face]), dtype=torch.float32),
        ]
    return surface_distances(*out, threshold=threshold)


def backfacing_share(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    azimuths,
    resolution: int = 128,
    extent: float = 2.2,
    centre=(0.0, 0.0),
) -> tuple[int, int]:
    """Pixels of a mesh seen from several azimuths whose visible face points away from the
    camera (its normal, by the faces' winding, has camera z < 0).

    Args:
        vertices: (V, 3) the mesh, faces wound counter-clockwise seen from outside.
        faces: (F, 3) long.
        azimuths: the views (radians about y, :func:`avatarlib.rasterize.view_rotation`).
        resolution, extent, centre: the orthographic camera of
            :func:`avatarlib.rasterize.rasterize`.

    Returns:
        (backfacing, seen): pixel counts over all views; their ratio is the share. Counts
        rather than the ratio, so that many meshes add up.
    """
    check_tensor("vertices", vertices, ("V", 3))
    check_tensor("faces", faces, ("F", 3), floating=False)
    check_index("faces", faces, len(vertices), "vertex indices")
    back = seen = 0
    for azimuth in azimuths:
        v = vertices @ view_rotation(float(azimuth)).T.to(vertices)
        fragments = rasterize(v, faces, resolution, extent, centre)
        corners = v[faces[fragments.face[fragments.mask]]]  # (M, 3, 3)
        normals = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        back += int((normals[:, 2] < 0).sum())
        seen += len(normals)
    return back, seen
