"""Meshes of a neural field: dense marching cubes and MISE (Occupancy Networks, Sec. 3.3).

Dense extraction evaluates the field at every node of a (R+1)^3 grid. MISE, multiresolution
isosurface extraction, evaluates a coarse grid (32^3 cells in SNARF and gDNA), marks the
*active* cells, those whose eight corners do not all lie on the same side of the level, and
subdivides only those and the cells within two of them (a thin part can hide between coarse
samples, and a margin of one cell can lose one), three times up to 256^3. Nodes it never evaluates
take the value interpolated from the coarser grid, whose sign is right away from the surface, so
marching cubes on the final grid finds the same surface as the dense grid at a fraction of the
evaluations.

Legend: ``N`` points, ``R`` cells per axis, ``V`` vertices, ``F`` faces.
A field is a callable (N, 3) -> (N,) whose level set is the surface (positive inside for
occupancy logits); it must give one value per point, and the grid's values must be finite
(a NaN would silently hide the surface).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from ._checks import check_number, check_tensor

Field = Callable[[torch.Tensor], torch.Tensor]


class Mesh(NamedTuple):
    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) int64
    evaluations: int  # field evaluations spent


class Grid(NamedTuple):
    values: torch.Tensor  # (R+1, R+1, R+1) field values at the nodes
    evaluated: torch.Tensor  # (R+1, R+1, R+1) bool, nodes where the field was evaluated
    active: list  # MISE: the (r, r, r) bool active cells of each coarser level
    evaluations: int


def _check_bounds(bounds) -> torch.Tensor:
    floats = torch.float32
    bounds = bounds.to(floats) if torch.is_tensor(bounds) else torch.tensor(bounds, dtype=floats)
    check_tensor("bounds", bounds, (2, 3))
    if not (bounds[1] > bounds[0]).all():
        raise ValueError(f"bounds: expected min < max on every axis, got {bounds.tolist()}")
    return bounds


def node_points(bounds, resolution: int, index: torch.Tensor) -> torch.Tensor:
    """(M, 3) positions of grid nodes given by their integer indices (M, 3); resolution >= 1."""
    bounds = _check_bounds(bounds)
    check_number("resolution", resolution, 1, integer=True)
    return bounds[0] + index.float() * ((bounds[1] - bounds[0]) / resolution)


def grid_points(bounds, resolution: int) -> torch.Tensor:
    """((R+1)^3, 3) the nodes of a grid of R >= 1 cells per axis over bounds (2, 3) = (min, max)."""
    check_number("resolution", resolution, 1, integer=True)
    bounds = _check_bounds(bounds)
    axis = torch.arange(resolution + 1, device=bounds.device)
    index = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return node_points(bounds, resolution, index)


def _evaluate(field: Field, points: torch.Tensor, chunk: int) -> torch.Tensor:
    check_number("chunk", chunk, 1, integer=True)
    out = [points.new_zeros(0)]
    with torch.no_grad():
        for p in points.split(chunk):
            values = field(p)
            if values.numel() != len(p):
                raise ValueError(
                    f"field: expected one value per point, got shape "
                    f"{tuple(values.shape)} for {len(p)} points"
                )
            out.append(values.reshape(-1).float())
    return torch.cat(out)


def dense_grid(field: Field, bounds, resolution: int, chunk: int = 65536) -> Grid:
    """The field at every node of the grid."""
    points = grid_points(bounds, resolution)
    n = resolution + 1
    values = _evaluate(field, points, chunk).view(n, n, n)
    return Grid(values, torch.ones_like(values, dtype=torch.bool), [], len(points))


def active_cells(values: torch.Tensor, level: float = 0.0) -> torch.Tensor:
    """(R, R, R) bool: cells whose eight corner values (R+1)^3 are not all on one side of level."""
    check_tensor("values", values, ("R1", "R1", "R1"))
    if len(values) < 2:
        raise ValueError(f"values: expected at least 2 nodes per axis, got {tuple(values.shape)}")
    inside = (values > level).float()[None, None]
    corners_inside = F.avg_pool3d(inside, 2, stride=1)[0, 0]  # fraction of corners inside
    return (corners_inside > 0) & (corners_inside < 1)


def mise(
    field: Field,
    bounds,
    resolution: int = 256,
    initial: int = 32,
    level: float = 0.0,
    chunk: int = 65536,
    margin: int = 2,
) -> Grid:
    """The grid of ``resolution`` cells per axis, refined from ``initial`` only where needed.

    Args:
        field: (N, 3) -> (N,) the field to mesh.
        bounds: (2, 3) the grid's box (min, max corners).
        resolution: cells per axis of the final grid; resolution / initial must be a power of
            two (SNARF and gDNA: 32 -> 256, three refinements).
        initial: cells per axis of the first, dense grid.
        level: the surface's level.
        chunk: points per field call, >= 1.
        margin: the cells within this many cells of an active cell are refined too, >= 0.

    Returns:
        :class:`Grid`: values and evaluated (R+1, R+1, R+1), the (r, r, r) active cells of
        each coarser level, and the number of field evaluations.
    """
    check_number("margin", margin, 0, integer=True)
    steps = int(round(np.log2(resolution / initial))) if resolution >= initial > 0 else -1
    if steps < 0 or initial * 2**steps != resolution:
        raise ValueError(
            f"resolution / initial: expected a power of two, got {resolution} / {initial}"
        )
    grid = dense_grid(field, bounds, initial, chunk)
    values, evaluated, evaluations, history = grid.values, grid.evaluated, grid.evaluations, []
    r = initial
    for _ in range(steps):
        active = active_cells(values, level)
        history.append(active)
        # neighbours too: the surface may pass between coarse samples near an active cell
        active = (
            F.max_pool3d(active.float()[None, None], 2 * margin + 1, stride=1, padding=margin)[0, 0]
            > 0
        )
        r *= 2
        values = F.interpolate(
            values[None, None], size=(r + 1,) * 3, mode="trilinear", align_corners=True
        )[0, 0]
        done = torch.zeros((r + 1,) * 3, dtype=torch.bool, device=values.device)
        done[::2, ::2, ::2] = evaluated
        fine = active.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
        corner = (
            F.max_pool3d(F.pad(fine.float(), (1, 1, 1, 1, 1, 1))[None, None], 2, stride=1)[0, 0] > 0
        )  # nodes of active fine cells
        todo = corner & ~done
        points = node_points(bounds, r, todo.nonzero())
        values[todo] = _evaluate(field, points, chunk)
        evaluated = done | todo
        evaluations += len(points)
    return Grid(values, evaluated, history, evaluations)


def marching_cubes(values: torch.Tensor, bounds, level: float = 0.0) -> tuple:
    """Vertices (V, 3) float32 and faces (F, 3) of the level set of grid values (R+1)^3.

    Faces are oriented for a field that is positive inside (occupancy logits): their normals
    point outwards. Where the level is not crossed (a constant grid, say) the mesh is empty:
    (0, 3) vertices and faces. NaN or infinite values are an error.
    """
    from skimage.measure import marching_cubes as skimage_marching_cubes

    bounds = _check_bounds(bounds)
    check_tensor("values", values, ("R1", "R1", "R1"), finite=True)
    if len(values) < 2:
        raise ValueError(f"values: expected at least 2 nodes per axis, got {tuple(values.shape)}")
    v = values.detach().cpu().numpy()
    if not (v.min() < level < v.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    spacing = ((bounds[1] - bounds[0]) / (values.shape[0] - 1)).tolist()
    verts, faces, _, _ = skimage_marching_cubes(v, level, spacing=spacing)
    # scikit-image orients faces for a field that grows outwards; ours grows inwards
    verts = (verts + bounds[0].cpu().numpy()).astype(np.float32)
    return verts, faces[:, ::-1].astype(np.int64).copy()


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple:
    """The connected component with the most faces (SNARF and gDNA drop floating pieces).

    vertices (V, 3), faces (F, 3) integer indices in [0, V) (numpy arrays); no faces: returned as
    they are. Degenerate faces count like the others.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces)
    if len(np.shape(vertices)) != 2 or np.shape(vertices)[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {tuple(np.shape(vertices))}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces: expected integer vertex indices, got dtype {faces.dtype}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"faces: expected vertex indices in [0, {len(vertices)}), got "
            f"{faces.min()} to {faces.max()}"
        )
    if len(faces) == 0:
        return vertices, faces
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix(
        (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2
    )
    _, label = connected_components(graph, directed=False)
    keep = label[faces[:, 0]] == np.bincount(label[faces[:, 0]]).argmax()
    used = np.unique(faces[keep])
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces[keep]]


def extract_mesh(
    field: Field,
    bounds,
    resolution: int = 256,
    method: str = "mise",
    level: float = 0.0,
    largest: bool = True,
    chunk: int = 65536,
) -> Mesh:
    """The mesh of the level set of ``field``, by MISE or a dense grid.

    Args:
        field: (N, 3) -> (N,) the field to mesh.
        bounds: (2, 3) the grid's box (min, max corners).
        resolution: cells per axis (with MISE, which starts at 32, a power of two >= 32).
        method: ``"mise"`` or ``"dense"``.
        level: the surface's level.
        largest: keep only the connected component with the most faces.
        chunk: points per field call, >= 1.

    Returns:
        :class:`Mesh`: vertices (V, 3) float32, faces (F, 3) int64 and the field evaluations.
    """
    if method not in ("mise", "dense"):
        raise ValueError(f"method: expected 'mise' or 'dense', got {method!r}")
    grid = (
        mise(field, bounds, resolution, level=level, chunk=chunk)
        if method == "mise"
        else dense_grid(field, bounds, resolution, chunk)
    )
    vertices, faces = marching_cubes(grid.values, bounds, level)
    if largest:
        vertices, faces = largest_component(vertices, faces)
    return Mesh(vertices, faces, grid.evaluations)


def field_normals(field: Field, points: torch.Tensor, chunk: int = 32768) -> torch.Tensor:
    """(N, 3) unit outward normals -grad f / |grad f| at points (N, 3), f positive inside.
    Where the gradient vanishes (or the field does not depend on the points) the normal is zero."""
    check_tensor("points", points, ("N", 3))
    check_number("chunk", chunk, 1, integer=True)
    out = []
    for part in points.split(chunk):
        with torch.enable_grad():
            x = part.detach().requires_grad_(True)
            y = field(x).sum()
            grad = torch.autograd.grad(y, x, allow_unused=True)[0] if y.requires_grad else None
            grad = torch.zeros_like(x) if grad is None else grad
        out.append(-F.normalize(grad, dim=-1))
    return torch.cat(out) if out else points.new_zeros(0, 3)
