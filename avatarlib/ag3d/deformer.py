"""AG3D's deformer: posed points to canonical points with the body model's canonical weights.

AG3D's canonical skinning weights are not learned: each canonical point takes the
inverse-distance average of the weights of its 10 nearest body-model vertices, stored on a voxel
grid (:class:`avatarlib.fast_snarf.weight_grid.WeightGrid`). A posed point x_d is sent back by
SNARF's root finding (:mod:`avatarlib.snarf.search`), g(x_c) = sum_j w_j(x_c) A_j x_c - x_d = 0
(SNARF Eq. 5). Among its canonical candidates AG3D keeps the one where the field is most inside
(the largest signed distance).

Two of AG3D's shortcuts make this affordable:

* **empty-space skipping**: only points within ``threshold`` of a subset of the posed body's
  vertices (every ``every``-th; AG3D: every 10th, 0.15 m in its supp. Sec. 1.1, 0.12 m in its
  released code) are searched and evaluated; the rest are empty;
* **seeds from posed space**: instead of one seed per bone (SNARF's nine), the search starts from
  the posed point moved back by its posed-space weights (inverse LBS with the inverse-distance
  weights of the nearest posed vertices, AG3D's disabled ``smpl_nn`` route) and by the rigid
  transforms of its two most-weighted bones. Where the posed-space weights are right, the first
  seed is already the answer; where they are wrong (between legs in a skirt, where the nearest
  vertices belong to the other leg), the search corrects it.

``search="fast"`` swaps SNARF's search for Fast-SNARF's (:mod:`avatarlib.fast_snarf.search`) on the
same grid and seeds: 10 steps, divergence at 0.5 m, a root valid only inside the grid.

Legend: ``B`` batch, ``N`` posed points, ``K`` seeds (3), ``V`` body vertices, ``J`` bones.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from scipy.spatial import cKDTree

from .. import extensions
from .._checks import check_same, check_tensor
from ..body.lbs import lbs
from ..body.vertex_weights import inverse_distance_average
from ..fast_snarf import search as fast_snarf
from ..fast_snarf.weight_grid import WeightGrid
from ..snarf.search import Correspondences, correspondences, unique_candidates


def _nearest(x: torch.Tensor, points: torch.Tensor, k: int, bound: float = float("inf")):
    """Distances and indices (B, N, k) of the k nearest of points (B, P, 3) to x (B, N, 3), by
    a k-d tree (scipy); beyond ``bound``: inf."""
    d, idx = zip(
        *(
            cKDTree(p.detach().cpu().numpy()).query(
                q.detach().cpu().numpy(),
                k=[*range(1, k + 1)],
                distance_upper_bound=bound,
                workers=-1,
            )
            for q, p in zip(x, points)
        )
    )
    d = torch.as_tensor(np.stack(d), dtype=x.dtype, device=x.device)
    return d, torch.as_tensor(np.stack(idx), device=x.device).clamp_max(points.shape[1] - 1)


def _kernel_runs(x: torch.Tensor, bones: torch.Tensor) -> bool:
    """Whether the seeds' fused kernel takes x (B, N, 3) and bones (B, J, 4, 4): both float32 or
    both float64 on the CPU, and no gradient asked of the seeds."""
    grad = torch.is_grad_enabled() and (x.requires_grad or bones.requires_grad)
    cpu = x.device.type == bones.device.type == "cpu"
    floating = x.dtype == bones.dtype and x.dtype in (torch.float32, torch.float64)
    return cpu and floating and not grad


def _check_search(search: str) -> None:
    if search not in ("snarf", "fast"):
        raise ValueError(f"search: expected 'snarf' or 'fast', got {search!r}")


class BodyDeformer:
    """Canonical correspondences of posed points under bones, for one canonical body.

    Args:
        vertices, weights: (V, 3), (V, J) the canonical body mesh and its skinning weights.
        k: the nearest vertices averaged for a grid node's weights and a point's posed-space
            weights.
        threshold, every: empty-space skipping, the distance to every ``every``-th posed
            vertex.
        resolution: (D, H, W) the weight grid.
        max_steps: the SNARF search's budget of steps; cvg_thresh: |g| at a root.
        search: ``"snarf"`` (SNARF's Broyden) or ``"fast"`` (Fast-SNARF's).
    """

    def __init__(
        self,
        vertices: torch.Tensor,
        weights: torch.Tensor,
        k: int = 10,
        threshold: float = 0.12,
        every: int = 10,
        resolution: tuple = (16, 64, 64),
        max_steps: int = 20,
        cvg_thresh: float = 1e-4,
        search: str = "snarf",
    ):
        dims = {}
        check_tensor("vertices", vertices, ("V", 3), dims)
        check_tensor("weights", weights, ("V", "J"), dims)
        _check_search(search)
        if threshold <= 0 or every < 1:
            raise ValueError(f"threshold, every: expected > 0 and >= 1, got {threshold}, {every}")
        self.vertices, self.weights = vertices.detach(), weights.detach()
        self.field = WeightGrid.from_body(self.vertices, self.weights, k, resolution)
        self.k, self.threshold, self.every = k, threshold, every
        self.max_steps, self.cvg_thresh, self.search = max_steps, cvg_thresh, search

    def with_search(self, search: str) -> BodyDeformer:
        """A deformer on the same grid, seeds and thresholds with another search."""
        _check_search(search)
        other = copy.copy(self)
        other.search = search
        return other

    def posed_vertices(self, bones: torch.Tensor) -> torch.Tensor:
        """(B, V / every, 3) the skipping subset of the body's vertices, posed by bones
        (B, J, 4, 4)."""
        check_tensor("bones", bones, ("B", self.weights.shape[1], 4, 4))
        sub = slice(None, None, self.every)
        points = self.vertices[sub].to(bones).expand(len(bones), -1, -1)
        return lbs(points, self.weights[sub].to(bones), bones)

    def near_body(self, x: torch.Tensor, posed_vertices: torch.Tensor) -> torch.Tensor:
        """(B, N) bool: posed points x (B, N, 3) within ``threshold`` of a posed vertex."""
        d, _ = _nearest(x, posed_vertices, 1, self.threshold)
        return d[..., 0] < self.threshold

    def seeds(self, x: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, 3) starting points of x (B, N, 3): inverse LBS by posed-space weights,
        then the rigid inverses of the two most-weighted bones. On the CPU without gradients
        (the searches take none through their seeds) by the fused kernel
        (``csrc/body_seeds.cpp``, :mod:`avatarlib.extensions`), else, or without the kernel, as
        PyTorch."""
        posed = self.posed_vertices(bones)
        k, weights = min(self.k, posed.shape[1]), self.weights[:: self.every].to(x)
        if _kernel_runs(x, bones) and (kernels := extensions.load()) is not None:
            return kernels.body_seeds(x, posed, weights, bones, k)
        d, idx = _nearest(x, posed, k)
        w = inverse_distance_average(d, weights[idx])  # (B, N, J)
        top = w.topk(2, -1).indices  # (B, N, 2)
        one_hot = w.new_zeros(*top.shape, w.shape[-1])
        one_hot.scatter_(-1, top[..., None], 1)
        weights = torch.cat([w[:, :, None], one_hot], 2)  # (B, N, 3, J)
        T = torch.linalg.inv(torch.einsum("bnkj,bjrc->bnkrc", weights, bones))
        return (T[..., :3, :3] @ x[:, :, None, :, None])[..., 0] + T[..., :3, 3]

    def canonical(self, x: torch.Tensor, bones: torch.Tensor) -> Correspondences:
        """Canonical candidates (B, N, 3, 3) of posed points x (B, N, 3), duplicates invalid."""
        dims = {}
        check_tensor("x", x, ("B", "N", 3), dims)
        check_tensor("bones", bones, ("B", self.weights.shape[1], 4, 4), dims)
        check_same("x", x, bones, "bones")
        seeds = self.seeds(x, bones)
        if self.search == "fast":
            self.field = self.field.to(bones)  # moved once to the bones' device and dtype
            fast = fast_snarf.search(
                x, fast_snarf.transform_grid(self.field, bones), seeds, cvg_thresh=self.cvg_thresh
            )
            return unique_candidates(fast.correspondences)
        corr = correspondences(
            x, bones, self.field, max_steps=self.max_steps, cvg_thresh=self.cvg_thresh, seeds=seeds
        )
        return unique_candidates(corr)
