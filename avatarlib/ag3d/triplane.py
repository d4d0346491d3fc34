"""Triplanes (EG3D, Chan et al. 2022) as AG3D uses them: three axis-aligned feature planes.

A point x in the cube of side ``box`` around the origin is projected onto the planes (x, y),
(x, z) and (z, y) (AG3D's order; EG3D's released code uses (z, x) for the third, its issue
#67), each plane is read by bilinear interpolation and the three features are **averaged**. A
small decoder turns the feature into a signed distance (positive inside, as in AG3D) and colour
features; the distance becomes a density by sigma = sigmoid(d / beta) / beta (StyleSDF's form,
beta learned, 0.1 at the start).

Legend: ``B`` batch, ``N`` points, ``C`` plane channels, ``R`` plane resolution, ``F`` colour
features.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_same, check_tensor
from ..distributed import ONE, Ranks

PLANES = ((0, 1), (0, 2), (2, 1))  # the coordinates read by each plane's (width, height) axes


def sample_triplanes(planes: torch.Tensor, x: torch.Tensor, box: float) -> torch.Tensor:
    """Mean feature (B, N, C) of planes (B, 3, C, R, R) at points x (B, N, 3).

    Coordinates are scaled by 2 / box into grid_sample's [-1, 1] (``align_corners=False``: the
    plane's outer edges are the cube's faces); points outside the cube read zeros, a point with
    a NaN coordinate reads NaN (the other points are unaffected).
    planes and x share one dtype and device; no points (N = 0) give (B, 0, C).
    """
    dims = {}
    check_tensor("planes", planes, ("B", 3, "C", "R", "R"), dims)
    check_tensor("x", x, ("B", "N", 3), dims)
    check_same("x", x, planes, "planes")
    if box <= 0:
        raise ValueError(f"box: expected > 0, got {box}")
    B, _, C, R, _ = planes.shape
    grid = torch.stack([x[..., list(axes)] for axes in PLANES], 1) * (2 / box)  # (B, 3, N, 2)
    out = F.grid_sample(
        planes.reshape(B * 3, C, R, R),
        grid.reshape(B * 3, 1, x.shape[1], 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )
    return out.view(B, 3, C, x.shape[1]).mean(1).transpose(1, 2)


class TriplaneDecoder(nn.Module):
    """Mean triplane features (..., C) -> signed distance (...,) and colour features (..., F).

    EG3D's OSGDecoder: one hidden layer of 64 with softplus; colours through a sigmoid widened by
    0.001 on each side (MipNeRF's clamp), the distance raw.
    """

    def __init__(self, channels: int = 32, colour_features: int = 3, hidden: int = 64):
        super().__init__()
        self.channels = channels
        self.net = nn.Sequential(
            nn.Linear(channels, hidden), nn.Softplus(), nn.Linear(hidden, 1 + colour_features)
        )

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_tensor("features", features, (..., self.channels))
        check_same("features", features, self.net[0].weight, "the decoder's weights")
        out = self.net(features)
        return out[..., 0], torch.sigmoid(out[..., 1:]) * (1 + 2e-3) - 1e-3


class SdfDensity(nn.Module):
    """sigma = sigmoid(d / beta) / beta, beta = |b| + floor learned (AG3D: floor 1e-4; d
    positive inside). Deep inside the density is 1 / beta; it falls to zero outside over a few
    beta. A floor near the sample spacing keeps a learned beta from making the surface thinner
    than the renderer can see."""

    def __init__(self, beta: float = 0.1, floor: float = 1e-4):
        super().__init__()
        self.beta = nn.Parameter(torch.tensor(float(beta) - floor))
        self.floor = floor

    @property
    def sharpness(self) -> torch.Tensor:
        """The current beta."""
        return self.beta.abs() + self.floor

    def forward(self, sdf: torch.Tensor) -> torch.Tensor:
        beta = self.sharpness
        return torch.sigmoid(sdf / beta) / beta


def eikonal_loss(gradients: torch.Tensor, ranks: Ranks = ONE) -> torch.Tensor:
    """Mean (|grad d| - 1)^2 of distance gradients (..., 3): zero for a true distance field,
    and zero (with a gradient) for no gradients at all. On several ``ranks``, this rank's share
    of the mean over all ranks' gradients (:meth:`~avatarlib.distributed.Ranks.mean_over`)."""
    check_tensor("gradients", gradients, (..., 3))
    return ranks.mean_over((gradients.norm(dim=-1) - 1).square())
