"""Z-buffer rasterisation of triangle meshes, orthographic or pinhole, in plain PyTorch.

The camera looks down -z and the nearest surface is the one with the largest z. Orthographic:
a vertex (x, y, z) lands on the pixel of (x, y), the image spanning ``extent`` metres square
around ``centre`` (x, y). Pinhole: (x, y, z) lands at focal (x, y) / -z from the image centre,
and attributes are interpolated perspective-correctly. Row 0 is the top. Every face is tested
against the pixel centres of its bounding box, so the cost grows with the faces' size in pixels;
faces are grouped by that size.

Faces index the vertices (checked, on the vertices' device). Degenerate faces are not drawn:
zero-area faces, faces with a NaN or infinite corner; no faces give an empty image (face -1,
depth -inf everywhere).

Legend: ``V`` vertices, ``F`` faces, ``H`` = ``W`` image side.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._checks import check_device, check_index, check_number, check_tensor


class Fragments(NamedTuple):
    face: torch.Tensor  # (H, W) long, the visible face, -1 on the background
    barycentric: torch.Tensor  # (H, W, 3) its barycentric coordinates at the pixel centre
    depth: torch.Tensor  # (H, W) z of the visible surface, -inf on the background

    @property
    def mask(self) -> torch.Tensor:
        """(H, W) bool, True where a face is seen."""
        return self.face >= 0

    def interpolate(self, values: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """Per-vertex values (V, C) at the seen pixels: (M, C), M = mask.sum(), row-major; faces
        (F, 3) those rasterised."""
        if not isinstance(values, torch.Tensor) or values.dim() != 2:
            raise ValueError(
                f"values: expected shape (V, C), got "
                f"{tuple(getattr(values, 'shape', ())) or type(values).__name__}"
            )
        check_tensor("faces", faces, ("F", 3), floating=False)
        check_index("faces", faces, len(values), "vertex indices")
        check_index("face", self.face[self.mask], len(faces), "face indices")
        corners = values[faces[self.face[self.mask]]]  # (M, 3, C)
        return (self.barycentric[self.mask][..., None] * corners).sum(1)


def view_rotation(azimuth: float) -> torch.Tensor:
    """(3, 3) camera axes of a view that turns the subject about y by ``azimuth`` radians
    (camera point = R @ world point); azimuth 0 looks at the front (+z) of the subject."""
    c, s = math.cos(azimuth), math.sin(azimuth)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pixel_centres(resolution: int, extent: float, centre=(0.0, 0.0)) -> torch.Tensor:
    """(H, W, 2) x, y of every pixel centre, row 0 at the top; resolution >= 1, extent > 0."""
    check_number("resolution", resolution, 1, integer=True)
    check_number("extent", extent, 0, strict=True)
    step = extent / resolution
    offsets = (torch.arange(resolution, dtype=torch.float32) + 0.5) * step - extent / 2
    y, x = torch.meshgrid(centre[1] - offsets, centre[0] + offsets, indexing="ij")
    return torch.stack([x, y], -1)


def rasterize(
    vertices: torch.Tensor, faces: torch.Tensor, resolution: int, extent: float, centre=(0.0, 0.0)
) -> Fragments:
    """Orthographic: the visible face, barycentric coordinates and depth (camera z) at every
    pixel centre of the ``extent``-metre square around ``centre``. Either winding is accepted.

    Args:
        vertices: (V, 3) in camera axes.
        faces: (F, 3) long vertex indices.
        resolution: pixels per side, >= 1.
        extent: the square's side in metres, > 0.
        centre: (x, y) of the square's centre in camera axes.

    Returns:
        :class:`Fragments`: face (H, W) long (-1 on the background), barycentric (H, W, 3) and
        depth (H, W) (-inf on the background), H = W = resolution.
    """
    _check(vertices, faces, resolution)
    if extent <= 0:
        raise ValueError(f"extent: expected > 0, got {extent}")
    v = vertices.detach().float()
    step = extent / resolution
    # pixel coordinates: column u from the left, row r from the top, centres at k + 0.5
    u = (v[:, 0] - centre[0] + extent / 2) / step - 0.5
    r = (centre[1] + extent / 2 - v[:, 1]) / step - 0.5
    face, bary, z = _rasterize_screen(torch.stack([u, r], -1)[faces], v[faces, 2], resolution)
    return Fragments(face, bary, z)


def rasterize_perspective(
    vertices: torch.Tensor, faces: torch.Tensor, resolution: int, focal: float, near: float = 1e-3
) -> Fragments:
    """Pinhole camera at the origin looking down -z, principal point at the image centre: the
    visible face, perspective-correct barycentric coordinates and depth (camera z, negative in
    front of the camera) at every pixel centre.

    Args:
        vertices: (V, 3) in camera axes.
        faces: (F, 3) long vertex indices.
        resolution: pixels per side, >= 1.
        focal: the focal length in pixels, > 0.
        near: faces with a corner closer than this to the camera plane are skipped, > 0.

    Returns:
        :class:`Fragments`: face (H, W) long (-1 on the background), barycentric (H, W, 3) and
        depth (H, W) (-inf on the background), H = W = resolution.
    """
    _check(vertices, faces, resolution)
    check_number("focal", focal, 0, strict=True)
    check_number("near", near, 0, strict=True)
    v = vertices.detach().float()
    distance = -v[:, 2]
    kept = torch.where((distance[faces] > near).all(1))[0]
    faces = faces[kept]
    d = distance.clamp_min(near)
    u = focal * v[:, 0] / d + resolution / 2 - 0.5
    r = -focal * v[:, 1] / d + resolution / 2 - 0.5
    # 1 / distance is linear in screen space: interpolate it, then correct the weights
    face, bary, inverse = _rasterize_screen(
        torch.stack([u, r], -1)[faces], 1 / d[faces], resolution
    )
    seen = face >= 0
    corners = 1 / d[faces[face[seen]]]  # (M, 3)
    bary[seen] = bary[seen] * corners / inverse[seen, None]
    depth = torch.where(seen, -1 / inverse, torch.full_like(inverse, float("-inf")))
    original = torch.cat([kept, kept.new_tensor([-1])])[face]  # face -1 reads the -1
    return Fragments(original, bary, depth)


def pixel_rays(
    resolution: int, focal: float, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """(H, W, 3) unit directions in camera axes through every pixel centre of the pinhole
    camera of :func:`rasterize_perspective`; resolution >= 1, focal > 0."""
    check_number("resolution", resolution, 1, integer=True)
    check_number("focal", focal, 0, strict=True)
    k = (torch.arange(resolution, dtype=dtype, device=device) + 0.5 - resolution / 2) / focal
    y, x = torch.meshgrid(-k, k, indexing="ij")
    return torch.nn.functional.normalize(torch.stack([x, y, -torch.ones_like(x)], -1), dim=-1)


def _check(vertices, faces, resolution):
    check_tensor("vertices", vertices, ("V", 3))
    check_tensor("faces", faces, ("F", 3), floating=False)
    check_device("faces", faces, vertices, "vertices")
    check_index("faces", faces, len(vertices), "vertex indices")
    if resolution < 1:
        raise ValueError(f"resolution: expected >= 1, got {resolution}")


def _rasterize_screen(tri: torch.Tensor, key: torch.Tensor, resolution: int):
    """Faces (F, 3, 2) in pixel coordinates, a per-corner key (F, 3) that grows towards the
    camera and is linear in screen space: (H, W) face (-1 where none), (H, W, 3) screen
    barycentric coordinates, (H, W) the key of the nearest surface (-inf where none)."""
    lo = tri.amin(1).ceil().long().clamp_min(0)
    hi = tri.amax(1).floor().long().clamp_max(resolution - 1)
    size = (hi - lo + 1).clamp_min(0).amax(1)  # (F,) box side
    pixels = resolution * resolution  # the buffers, on the faces' device and in their dtype
    nearest = key.new_full((pixels,), float("-inf"))
    best_face = torch.full((pixels,), -1, dtype=torch.long, device=tri.device)
    best_bary = tri.new_zeros(pixels, 3)
    hits = []
    for side in size.unique().tolist():
        if side == 0:
            continue
        f = torch.where(size == side)[0]
        grid = torch.arange(side, device=tri.device)
        du, dr = torch.meshgrid(grid, grid, indexing="xy")
        pu = lo[f, 0, None] + du.reshape(1, -1)  # (Fs, S^2)
        pr = lo[f, 1, None] + dr.reshape(1, -1)
        a, b, c = (tri[f, i, None] for i in range(3))  # (Fs, 1, 2)
        p = torch.stack([pu, pr], -1).to(tri.dtype)
        area = _edge(a, b, c)  # (Fs, 1)
        w = torch.stack([_edge(b, c, p), _edge(c, a, p), _edge(a, b, p)], -1)
        w = w / torch.where(area.abs() < 1e-12, torch.ones_like(area), area)[..., None]
        inside = (
            (w >= -1e-6).all(-1)
            & (pu <= hi[f, 0, None])
            & (pr <= hi[f, 1, None])
            & (area.abs() >= 1e-12)
        )
        k = inside.nonzero(as_tuple=True)
        hits.append((pr[k] * resolution + pu[k], f[k[0]], w[k], (w[k] * key[f[k[0]]]).sum(-1)))
    if hits:
        pixel, face, bary, value = (torch.cat(t) for t in zip(*hits))
        nearest.scatter_reduce_(0, pixel, value, "amax")
        front = value >= nearest[pixel]
        best_face[pixel[front]] = face[front]
        best_bary[pixel[front]] = bary[front]
    shape = (resolution, resolution)
    return best_face.view(shape), best_bary.view(*shape, 3), nearest.view(shape)


def _edge(a: torch.Tensor, b: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Twice the signed area of (a, b, p); (..., 2) -> (...)."""
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        p[..., 0] - a[..., 0]
    )
