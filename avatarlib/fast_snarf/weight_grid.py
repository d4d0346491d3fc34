"""Skinning weights on voxel grids: a lookup in place of a k-d tree query or a network.

:class:`WeightGrid` keeps weights on a voxel grid (from the body's vertex weights,
:class:`avatarlib.body.vertex_weights.VertexWeights`, or from any weights function such as an
MLP), :class:`LearnedWeightGrid` learns them node by node (Fast-SNARF's voxel mode).

Legend: ``N`` points, ``V`` vertices, ``J`` bones.
"""

from __future__ import annotations

import copy

import torch

from .._checks import check_index, check_number, check_tensor, check_weights
from ..body.vertex_weights import VertexWeights


def _check_box(lo, hi) -> None:
    check_tensor("lo", lo, (3,), finite=True)
    check_tensor("hi", hi, (3,), finite=True)
    if not (hi > lo).all():
        raise ValueError(
            f"lo, hi: expected lo < hi on every axis, got {lo.tolist()} and {hi.tolist()}"
        )


def _check_resolution(resolution) -> None:
    if len(resolution) != 3 or not all(int(n) == n >= 2 for n in resolution):
        raise ValueError(
            f"resolution: expected 3 node counts (D, H, W), each >= 2, got {tuple(resolution)}"
        )


class WeightGrid:
    """Skinning weights on a voxel grid, read by trilinear interpolation (``align_corners=True``;
    outside the box, the nearest face's values). A lookup costs one ``grid_sample`` instead of a
    k-d tree query or a network, which makes root finding cheap (AG3D, Fast-SNARF).

    grid: (G, J, D, H, W) weights at the nodes, D, H, W along z, y, x; G = 1 (one body for the
    whole batch) or one grid per batch element. lo, hi: (3,) the box's opposite corners.
    Called like :class:`VertexWeights`: ``grid(x (N, 3), batch=None) -> (N, J)``, the row of
    ``batch`` (N,) choosing the grid. The node weights are checked to be skinning weights
    (non-negative, summing to one over J). A NaN or infinite x reads the values of a node on the
    grid at its border (``grid_sample``'s border padding): finite weights summing to one, which a
    root search then rejects through the point's non-finite residual.
    """

    def __init__(self, grid: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
        check_tensor("grid", grid, ("G", "J", "D", "H", "W"))
        _check_box(lo, hi)
        if min(grid.shape[2:]) < 2:
            raise ValueError(f"grid: expected at least 2 nodes per axis, got {tuple(grid.shape)}")
        check_weights("grid", grid, dim=1)
        self.grid, self.lo, self.hi = grid, lo, hi

    @staticmethod
    def box(vertices: torch.Tensor, scale: float = 1.2) -> tuple:
        """(lo, hi): the bounding box of vertices (V, 3) grown by ``scale`` about its centre
        (Fast-SNARF's ``global_scale`` 1.2)."""
        lo, hi = vertices.min(0).values, vertices.max(0).values
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * scale
        return centre - half, centre + half

    @staticmethod
    def nodes(lo: torch.Tensor, hi: torch.Tensor, resolution: tuple) -> torch.Tensor:
        """(D H W, 3) the grid's nodes, x fastest, then y, then z; resolution: (D, H, W), each
        at least 2."""
        _check_resolution(resolution)
        D, H, W = resolution
        axes = [torch.linspace(float(lo[i]), float(hi[i]), n) for i, n in ((2, D), (1, H), (0, W))]
        z, y, x = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([x, y, z], -1).reshape(-1, 3).to(lo)

    @classmethod
    def from_body(
        cls,
        vertices: torch.Tensor,
        weights: torch.Tensor,
        k: int = 10,
        resolution: tuple = (16, 64, 64),
        scale: float = 1.2,
    ) -> WeightGrid:
        """AG3D's weights: :class:`VertexWeights` at the nodes of a grid over the body's box.

        Args:
            vertices: (V, 3) the canonical body's vertices.
            weights: (V, J) their skinning weights.
            k: the nearest vertices blended at each node (:class:`VertexWeights`).
            resolution: (D, H, W) nodes, each >= 2 (AG3D and Fast-SNARF: 16 x 64 x 64 for SMPL).
            scale: the grid spans the vertices' box enlarged by this factor about its centre.

        Returns:
            :class:`WeightGrid` with one grid (1, J, D, H, W).
        """
        lo, hi = cls.box(vertices, scale)
        values = VertexWeights(vertices, weights, k)(cls.nodes(lo, hi, resolution))
        return cls(values.T.reshape(1, -1, *resolution).contiguous(), lo, hi)

    @classmethod
    def from_field(
        cls,
        weights_fn,
        lo: torch.Tensor,
        hi: torch.Tensor,
        resolution: tuple = (16, 64, 64),
        count: int = 1,
    ) -> WeightGrid:
        """A weights function, such as a skinning MLP, evaluated at the nodes (Fast-SNARF's
        ``mlp`` mode, recomputed every training step). Differentiable in the function's
        parameters.

        Args:
            weights_fn: points (M, 3), batch rows (M,) -> weights (M, J).
            lo: (3,) one corner of the box.
            hi: (3,) the opposite corner.
            resolution: (D, H, W) nodes, each >= 2 (Fast-SNARF: 16 x 64 x 64 for SMPL).
            count: G, the batch rows 0 .. count - 1 evaluated, one grid each.

        Returns:
            :class:`WeightGrid` with grids (G, J, D, H, W).
        """
        nodes = cls.nodes(lo, hi, resolution)
        batch = torch.arange(count, device=nodes.device).repeat_interleave(len(nodes))
        values = weights_fn(nodes.repeat(count, 1), batch)  # (count D H W, J)
        return cls(
            values.view(count, -1, values.shape[-1])
            .transpose(1, 2)
            .reshape(count, -1, *resolution),
            lo,
            hi,
        )

    def to(self, like: torch.Tensor) -> WeightGrid:
        """This grid in the device and dtype of ``like`` (itself when it is there already)."""
        if (self.grid.device, self.grid.dtype) == (like.device, like.dtype):
            return self
        moved = copy.copy(self)
        moved.grid, moved.lo, moved.hi = (t.to(like) for t in (self.grid, self.lo, self.hi))
        return moved

    def __call__(self, x: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        check_tensor("x", x, ("N", 3))
        J, G = self.grid.shape[1], self.grid.shape[0]
        u = 2 * (x - self.lo.to(x)) / (self.hi - self.lo).to(x) - 1
        grid = self.grid.to(x)
        if G == 1:
            w = torch.nn.functional.grid_sample(
                grid,
                u.view(1, -1, 1, 1, 3),
                mode="bilinear",
                padding_mode="border",
                align_corners=True,
            )
            return w.view(J, -1).T
        if batch is None:
            raise ValueError(
                f"batch: this grid holds {G} sets of weights; pass the batch index "
                "(N,) of each point"
            )
        check_tensor("batch", batch, (len(x),), floating=False)
        check_index("batch", batch, G, "grid indices")
        out = x.new_zeros(len(x), J)
        for b in torch.unique(batch).tolist():
            sel = (batch == b).nonzero()[:, 0]
            w = torch.nn.functional.grid_sample(
                grid[b : b + 1],
                u[sel].view(1, -1, 1, 1, 3),
                mode="bilinear",
                padding_mode="border",
                align_corners=True,
            )
            out = out.index_put((sel,), w.view(J, -1).T)
        return out


class LearnedWeightGrid(torch.nn.Module):
    """Fast-SNARF's ``voxel`` mode: the weights themselves are learned, one logit per bone and
    node, ``w = softmax(scale * v)`` at each node, kept smooth by :meth:`tv_loss`.

    Calling it gives the current :class:`WeightGrid`, differentiable in the logits (pass it to
    :class:`avatarlib.fast_snarf.search.FastSnarf`).
    """

    def __init__(
        self,
        lo: torch.Tensor,
        hi: torch.Tensor,
        num_bones: int = 24,
        resolution: tuple = (16, 64, 64),
        scale: float = 20.0,
        init: float = 0.001,
    ):
        """Build the logits.

        Args:
            lo: (3,) one corner of the box.
            hi: (3,) the opposite corner.
            num_bones: J, >= 1.
            resolution: (D, H, W) nodes, each >= 2.
            scale: the logits' factor before the softmax (Fast-SNARF: 20).
            init: every logit's initial value, so the weights start uniform (Fast-SNARF: 0.001).
        """
        super().__init__()
        _check_box(lo, hi)
        _check_resolution(resolution)
        check_number("num_bones", num_bones, 1, integer=True)
        self.register_buffer("lo", lo.detach().clone())
        self.register_buffer("hi", hi.detach().clone())
        self.logits = torch.nn.Parameter(torch.full((1, num_bones, *resolution), init))
        self.scale = scale

    def forward(self) -> WeightGrid:
        return WeightGrid(torch.softmax(self.scale * self.logits, 1), self.lo, self.hi)

    def tv_loss(self) -> torch.Tensor:
        """Total variation of the weights: the mean squared difference between neighbouring
        nodes, summed over the three axes (a smoothness prior where no data reaches)."""
        w = torch.softmax(self.scale * self.logits, 1)
        return sum(w.diff(dim=axis).square().mean() for axis in (2, 3, 4))
