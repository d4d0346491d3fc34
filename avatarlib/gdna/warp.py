"""gDNA's warping field: from the canonical body of size beta to the shape-neutral body.

gDNA models clothing and identity in a space where every body has the mean size: a canonical
point x_c of a subject with shape beta is moved there by a learned residual (gDNA supp. Sec.
1.2, deformer.py)

    x_n = x_c + d(x_c, beta / 10)

and d learns only from the body model: the subject's canonical vertices must land on the mean
shape's (the warp loss, weight 10; a mean over vertices and coordinates, as torch's MSE):

    L_warp = mean_v,i ( v_beta + d(v_beta, beta / 10) - v_0 )_i^2

Legend: ``B`` batch, ``N`` points, ``V`` vertices, ``K`` shape parameters.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_same, check_tensor
from ..mlp import ImplicitMLP


class WarpField(nn.Module):
    """(x (B, N, 3), betas (B, K)) -> warped points (B, N, 3); gDNA's is 4 x 128.

    The last layer starts at zero, so the untrained warp is the identity.
    """

    def __init__(self, num_betas: int = 10, width: int = 128, depth: int = 4):
        super().__init__()
        self.num_betas = num_betas
        self.mlp = ImplicitMLP(3 + num_betas, 3, width, depth, weight_norm=False)
        with torch.no_grad():
            self.mlp.layers[-1].weight.zero_()
            self.mlp.layers[-1].bias.zero_()

    def forward(self, x: torch.Tensor, betas: torch.Tensor) -> torch.Tensor:
        dims = {}
        check_tensor("x", x, ("B", "N", 3), dims)
        check_tensor("betas", betas, ("B", self.num_betas), dims)
        check_same("betas", betas, x, "x")
        cond = (betas / 10)[:, None].expand(-1, x.shape[1], -1)
        h = torch.cat([x, cond], -1).reshape(-1, 3 + self.num_betas)
        return x + self.mlp(h).view(x.shape)


def warp_loss(
    warp: WarpField, vertices: torch.Tensor, neutral: torch.Tensor, betas: torch.Tensor
) -> torch.Tensor:
    """gDNA's warp loss: vertices (B, V, 3) of bodies of shape betas (B, K) in the canonical
    pose, warped, against the mean-shape body's vertices neutral (V, 3) (mean squared error)."""
    dims = {}
    check_tensor("vertices", vertices, ("B", "V", 3), dims)
    check_tensor("neutral", neutral, ("V", 3), dims)
    return (warp(vertices, betas) - neutral).square().mean()


def warp_error(
    warp: WarpField, vertices: torch.Tensor, neutral: torch.Tensor, betas: torch.Tensor
) -> torch.Tensor:
    """How far the warp leaves bodies from the neutral one: the mean Euclidean distance (m)
    between the warped vertices (B, V, 3) of bodies of shape betas (B, K) and the neutral body's
    vertices (V, 3). A scalar tensor, without gradients."""
    dims = {}
    check_tensor("vertices", vertices, ("B", "V", 3), dims)
    check_tensor("neutral", neutral, ("V", 3), dims)
    with torch.no_grad():
        return (warp(vertices, betas) - neutral).norm(dim=-1).mean()
