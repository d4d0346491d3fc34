"""Skinning weights anywhere in canonical space from the body model's vertex weights.

AG3D and Fast-SNARF take canonical weights from the body model: the weights of the nearest
vertex, or an inverse-distance average over the k nearest (AG3D uses k = 10):

    w(x) = sum_i w_i / |x - v_i|  /  sum_i 1 / |x - v_i|      over the k nearest vertices v_i

Legend: ``N`` points, ``V`` vertices, ``J`` bones.
"""
from __future__ import annotations

import torch

from ._checks import check_tensor


class VertexWeights:
    """A weights function built from vertices (V, 3) and their weights (V, J).

    Called as ``field(x (N, 3), batch=None) -> (N, J)``, the signature of a weights function of
    :mod:`avatarlib.snarf` (the batch index is ignored: one body for the whole batch).
    """

    def __init__(self, vertices: torch.Tensor, weights: torch.Tensor, k: int = 10,
                 chunk: int = 8192):
        dims = {}
        check_tensor("vertices", vertices, ("V", 3), dims)
        check_tensor("weights", weights, ("V", "J"), dims)
        if not 1 <= k <= len(vertices):
            raise ValueError(f"k: expected 1 <= k <= {len(vertices)}, got {k}")
        self.vertices, self.weights, self.k, self.chunk = vertices, weights, k, chunk

    def __call__(self, x: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        check_tensor("x", x, ("N", 3))
        out = []
        vertices = self.vertices.to(x.dtype)
        for part in x.split(self.chunk):
            # cdist's matrix-product form picks the neighbours; its float32 distances are off by
            # up to 0.1 mm, so they are recomputed directly
            idx = torch.cdist(part, vertices).topk(self.k, largest=False).indices
            d = (part[:, None] - vertices[idx]).norm(dim=-1)
            inv = 1.0 / d.clamp_min(1e-9)
            w = self.weights.to(part.dtype)[idx]                            # (n, k, J)
            out.append((inv[..., None] * w).sum(1) / inv.sum(1, keepdim=True))
        return torch.cat(out) if out else x.new_zeros(0, self.weights.shape[1])
