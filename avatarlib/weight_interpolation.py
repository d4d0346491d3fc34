"""Skinning weights anywhere in canonical space from the body model's vertex weights.

AG3D and Fast-SNARF take canonical weights from the body model: the weights of the nearest
vertex, or an inverse-distance average over the k nearest (AG3D uses k = 10):

    w(x) = sum_i w_i / |x - v_i|  /  sum_i 1 / |x - v_i|      over the k nearest vertices v_i

Legend: ``N`` points, ``V`` vertices, ``J`` bones.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from ._checks import check_tensor


class VertexWeights:
    """A weights function built from vertices (V, 3) and their weights (V, J).

    Called as ``field(x (N, 3), batch=None) -> (N, J)``, the signature of a weights function of
    :mod:`avatarlib.snarf` (the batch index is ignored: one body for the whole batch). The
    neighbours come from a k-d tree (scipy); the weights are differentiable in x through the
    distances, with the neighbours held fixed.
    """

    def __init__(self, vertices: torch.Tensor, weights: torch.Tensor, k: int = 10):
        dims = {}
        check_tensor("vertices", vertices, ("V", 3), dims)
        check_tensor("weights", weights, ("V", "J"), dims)
        if not 1 <= k <= len(vertices):
            raise ValueError(f"k: expected 1 <= k <= {len(vertices)}, got {k}")
        self.vertices, self.weights, self.k = vertices, weights, k
        self.tree = cKDTree(vertices.detach().cpu().double().numpy())

    def __call__(self, x: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        check_tensor("x", x, ("N", 3))
        # a non-finite query (a diverging root search) gets some neighbours; its weights stay
        # non-finite through the distances below
        query = np.nan_to_num(x.detach().cpu().double().numpy(), posinf=0.0, neginf=0.0)
        idx = self.tree.query(query, k=self.k, workers=-1)[1].reshape(len(x), self.k)
        idx = torch.from_numpy(idx).to(x.device)
        d = (x[:, None] - self.vertices.to(x)[idx]).norm(dim=-1)             # (N, k)
        inv = 1.0 / d.clamp_min(1e-9)
        w = self.weights.to(x)[idx]                                          # (N, k, J)
        return (inv[..., None] * w).sum(1) / inv.sum(1, keepdim=True)


class WeightGrid:
    """AG3D's explicit canonical weights: :class:`VertexWeights` stored on a voxel grid over the
    body's bounding box (grown by ``scale`` about its centre) and read by trilinear interpolation
    (``align_corners=True``; outside the box, the nearest face's values). A lookup costs one
    ``grid_sample`` instead of a k-d tree query, which makes root finding cheap.

    resolution: (D, H, W) voxels along (z, y, x); AG3D uses 16 x 64 x 64 for SMPL.
    Called like :class:`VertexWeights`: ``grid(x (N, 3), batch=None) -> (N, J)``.
    """

    def __init__(self, vertices: torch.Tensor, weights: torch.Tensor, k: int = 10,
                 resolution: tuple = (16, 64, 64), scale: float = 1.2):
        field = VertexWeights(vertices, weights, k)
        lo, hi = vertices.min(0).values, vertices.max(0).values
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * scale
        self.lo, self.hi = centre - half, centre + half
        D, H, W = resolution
        axes = [torch.linspace(float(self.lo[i]), float(self.hi[i]), n)
                for i, n in ((2, D), (1, H), (0, W))]
        z, y, x = torch.meshgrid(*axes, indexing="ij")
        points = torch.stack([x, y, z], -1).reshape(-1, 3)
        self.grid = field(points).T.reshape(1, -1, D, H, W).contiguous()     # (1, J, D, H, W)

    def __call__(self, x: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        check_tensor("x", x, ("N", 3))
        u = (2 * (x - self.lo.to(x)) / (self.hi - self.lo).to(x) - 1).view(1, -1, 1, 1, 3)
        w = torch.nn.functional.grid_sample(self.grid.to(x), u, mode="bilinear",
                                            padding_mode="border", align_corners=True)
        return w.view(self.grid.shape[1], -1).T
