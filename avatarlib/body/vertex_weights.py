"""The body's skinning weights anywhere in space, from its vertices' weights.

AG3D and Fast-SNARF take canonical weights from the body model: the weights of the nearest
vertex, or an inverse-distance average over the k nearest (AG3D uses k = 10):

    w(x) = sum_i w_i / |x - v_i|  /  sum_i 1 / |x - v_i|      over the k nearest vertices v_i

Legend: ``N`` points, ``V`` vertices, ``J`` bones, ``k`` neighbours.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from .._checks import check_tensor, check_weights

NEAREST = 1e-9  # distances clamped here: a point on a vertex takes its weights (to 1e-6)


def inverse_distance_average(distances: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_i values_i / d_i / sum_i 1 / d_i over the last neighbour axis: distances (..., k),
    values (..., k, J) -> (..., J); d_i clamped at :data:`NEAREST` (the fused seeds kernel,
    ``csrc/body_seeds.cpp``, clamps at the same)."""
    inv = 1.0 / distances.clamp_min(NEAREST)
    return (inv[..., None] * values).sum(-2) / inv.sum(-1, keepdim=True)


class VertexWeights:
    """A weights function built from vertices (V, 3) and their weights (V, J).

    Called as ``field(x (N, 3), batch=None) -> (N, J)``, the signature of a weights function of
    :mod:`avatarlib.snarf.search` (the batch index is ignored: one body for the whole batch). The
    neighbours come from a k-d tree (scipy); the weights are differentiable in x through the
    distances, with the neighbours held fixed. x may have any dtype and device (the tree is on
    the CPU): the result has x's. A NaN or infinite x gets non-finite weights (a root search then
    flags it); no points (N = 0) give (0, J).
    """

    def __init__(self, vertices: torch.Tensor, weights: torch.Tensor, k: int = 10):
        dims = {}
        check_tensor("vertices", vertices, ("V", 3), dims, finite=True)
        check_tensor("weights", weights, ("V", "J"), dims)
        check_weights("weights", weights)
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
        d = (x[:, None] - self.vertices.to(x)[idx]).norm(dim=-1)  # (N, k)
        return inverse_distance_average(d, self.weights.to(x)[idx])
