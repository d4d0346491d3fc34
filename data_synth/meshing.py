"""Watertight meshes of a signed distance function by narrow-band marching cubes.

The distance is evaluated on a coarse grid first, then on grids twice as fine, each time only at
the nodes whose value interpolated from the previous grid lies within a band around zero; the
other nodes keep the interpolated value, whose sign is right away from the surface. Marching
cubes (scikit-image) sees exact values wherever the surface can pass.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from skimage.measure import marching_cubes


def _grid(lo, shape, step):
    axes = [lo[i] + step * torch.arange(shape[i], dtype=torch.float32) for i in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def extract_mesh(sdf, lo, hi, step: float, levels: int = 3, band: float = 1.5):
    """Mesh of ``{sdf < 0}`` inside the box ``[lo, hi]``.

    Args:
        sdf: callable (N, 3) -> (N,).
        lo: (3,) the box's low corner.
        hi: (3,) its high corner.
        step: the finest grid's spacing.
        levels: number of grids (the coarsest has spacing ``step * 2 ** (levels - 1)``).
        band: nodes within ``band`` coarser cells of the surface are evaluated exactly.

    Returns:
        tuple: vertices (V, 3) float64, faces (F, 3) int64.
    """
    factor = 2 ** (levels - 1)
    lo = torch.as_tensor(lo, dtype=torch.float32) - 2 * step * factor
    hi = torch.as_tensor(hi, dtype=torch.float32) + 2 * step * factor
    n = ((hi - lo) / (step * factor)).ceil().long() + 1
    values = sdf(_grid(lo, n, step * factor).reshape(-1, 3)).reshape(*n.tolist())
    for level in range(1, levels):
        spacing = step * factor / 2**level
        n = (n - 1) * 2 + 1
        values = F.interpolate(
            values[None, None], size=tuple(n.tolist()), mode="trilinear", align_corners=True
        )[0, 0]
        near = values.abs() < band * 2 * spacing
        values[near] = sdf(_grid(lo, n, spacing)[near])
    values[0], values[-1], values[:, 0], values[:, -1] = (1.0,) * 4
    values[:, :, 0], values[:, :, -1] = 1.0, 1.0
    verts, faces, _, _ = marching_cubes(values.numpy(), level=0.0, spacing=(step,) * 3)
    return verts + lo.numpy().astype(np.float64), faces.astype(np.int64)
