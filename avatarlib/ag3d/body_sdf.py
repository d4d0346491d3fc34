"""The body model's signed distance in canonical space: AG3D's geometric prior.

AG3D's field is the SMPL body's signed distance plus a learned residual, so that even the first,
untrained generator renders a body and the GAN only learns how clothing and hair depart from it.
The distance is precomputed on a voxel grid and read by trilinear interpolation. Here it is built
from the body mesh itself: the distance to the nearest of many points sampled on the surface,
positive inside (AG3D's sign), signed by that point's face normal next to the surface and by a
flood fill of the grid elsewhere (a face normal gives the wrong sign near edges and tips, as at
the fingers). AG3D sets the prior to -1e8 beyond 0.1 m; here it is clamped to -``band``.

Legend: ``N`` points, ``V`` vertices, ``F`` faces.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage
import torch
from scipy.spatial import cKDTree
from torch.nn import functional as F

from .._checks import check_device, check_index, check_number, check_tensor


def sample_surface(
    vertices: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
):
    """n points (n, 3) uniformly by area on a triangle mesh, and their face normals (n, 3).

    vertices (V, 3) finite, faces (F, 3) indices in [0, V) on their device; the mesh needs a
    positive area (zero-area faces are never sampled, but cannot all be); n >= 0."""
    check_tensor("vertices", vertices, ("V", 3), finite=True)
    check_tensor("faces", faces, ("F", 3), floating=False)
    check_device("faces", faces, vertices, "vertices")
    check_index("faces", faces, len(vertices), "vertex indices")
    check_number("n", n, 0, integer=True)
    tri = vertices[faces]  # (F, 3, 3)
    cross = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = cross.norm(dim=-1)
    if not area.sum() > 0:
        raise ValueError(
            f"faces: expected a mesh with a positive area, got {len(faces)} faces "
            f"of total area {float(area.sum() / 2):.3g}"
        )
    face = torch.multinomial(area, n, replacement=True, generator=generator)
    u, v = torch.rand(2, n, 1, generator=generator)
    flip = (u + v) > 1
    u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
    t = tri[face]
    points = t[:, 0] + u * (t[:, 1] - t[:, 0]) + v * (t[:, 2] - t[:, 0])
    return points, cross[face] / area[face, None].clamp_min(1e-12)


class BodySdf:
    """Signed distance (positive inside) of a closed body mesh, on a voxel grid.

    The grid reaches two voxels beyond the band around the mesh's box, so that its boundary is
    outside the band everywhere. Called as ``sdf(x (N, 3)) -> (N,)``; outside the grid the value
    is -band.
    """

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        step: float = 0.02,
        band: float = 0.2,
        samples: int = 400_000,
    ):
        """Build the grid.

        Args:
            vertices: (V, 3) the canonical body's vertices.
            faces: (F, 3) its triangles (a closed mesh).
            step: voxel size in metres, > 0.
            band: distances are clamped to [-band, band], > 0.
            samples: surface points sampled for the nearest-point search (seeded, so the grid
                is deterministic).
        """
        dims = {}
        check_tensor("vertices", vertices, ("V", 3), dims, finite=True)
        check_tensor("faces", faces, ("F", 3), dims, floating=False)
        check_index("faces", faces, len(vertices), "vertex indices")
        if step <= 0 or band <= 0:
            raise ValueError(f"step, band: expected > 0, got {step}, {band}")
        vertices = vertices.detach().float()
        margin = band + 2 * step
        self.lo = vertices.min(0).values - margin
        self.hi = vertices.max(0).values + margin
        size = ((self.hi - self.lo) / step).ceil().long() + 1  # voxels along x, y, z
        self.hi = self.lo + (size - 1) * step
        axes = [
            torch.linspace(float(self.lo[i]), float(self.hi[i]), int(size[i])) for i in (2, 1, 0)
        ]
        z, y, x = torch.meshgrid(*axes, indexing="ij")
        grid_points = torch.stack([x, y, z], -1).reshape(-1, 3)
        points, normals = sample_surface(
            vertices, faces.long(), samples, torch.Generator().manual_seed(0)
        )
        # beyond the band the search gives up (k-d trees are slow far from the data)
        dist, idx = cKDTree(points.double().numpy()).query(
            grid_points.double().numpy(), distance_upper_bound=band, workers=-1
        )
        # the sign: within a voxel of the surface, from the nearest sample's normal (reliable
        # there); elsewhere by flood fill, the voxels that the surface's shell of voxels cuts
        # off from the grid's boundary (all of it beyond the band) being inside
        shape = tuple(size.flip(0).tolist())
        shell = torch.from_numpy(dist < step)
        idx = torch.from_numpy(idx).clamp_max(len(points) - 1)
        facing = ((grid_points - points[idx]) * normals[idx]).sum(-1) < 0
        parts, _ = scipy.ndimage.label(~shell.view(shape).numpy())
        border = np.unique(
            np.concatenate(
                [parts[[0, -1]].ravel(), parts[:, [0, -1]].ravel(), parts[:, :, [0, -1]].ravel()]
            )
        )
        enclosed = torch.from_numpy((~np.isin(parts, border) & (parts > 0)).ravel())
        inside = torch.where(shell, facing, enclosed)
        d = torch.from_numpy(dist).float().clamp_max(band)
        d = torch.where(inside, d, -d)
        self.band, self.step = band, step
        self.grid = d.view(1, 1, *shape)  # (1, 1, D, H, W)

    def gradient(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) central differences over one voxel at points x (N, 3): the gradient of the
        distance smoothed over a voxel. The trilinear field's own gradient jumps at every voxel
        face, which would draw the voxel layers into the rendered normal maps as bands."""
        h = self.step
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        offsets = torch.cat([eye, -eye]) * h  # (6, 3)
        d = self(x.detach().repeat_interleave(6, 0) + offsets.repeat(len(x), 1)).view(-1, 6)
        return (d[:, :3] - d[:, 3:]) / (2 * h)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        check_tensor("x", x, ("N", 3))
        u = (2 * (x - self.lo.to(x)) / (self.hi - self.lo).to(x) - 1).view(1, -1, 1, 1, 3)
        d = F.grid_sample(
            self.grid.to(x) + self.band,
            u,
            mode="bilinear",
            padding_mode="zeros",
            align_corners=True,
        )
        return d.view(-1) - self.band
