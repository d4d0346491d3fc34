"""Surface normals under skinning, and gDNA's blend of predicted and coarse normals.

A point moves with the blended transform A = sum_j w_j A_j; a tangent vector t moves with its
3 x 3 part M, and a normal n must stay orthogonal to every moved tangent, so it moves with the
inverse transpose (gDNA's deformer, ``(sum_j w_j R_j)^-T n``):

    n' = M^-T n / |M^-T n|

For rigid bones and a single bone M is a rotation and M^-T = M; blending makes the difference.

Legend: ``B`` batch, ``N`` points, ``J`` bones.
"""

from __future__ import annotations

import torch
from torch.nn.functional import normalize

from ._checks import check_number, check_same, check_tensor, has_values
from .body.lbs import blend_transforms

BACKGROUND = 1.0  # the value of a normal map off the figure, in every channel (gDNA's val_pad)


def figure_of(maps: torch.Tensor) -> torch.Tensor:
    """(B, H, W) bool: the pixels of normal maps (B, 3, H, W) that are not the background."""
    return (maps != BACKGROUND).any(1)


def skin_normals(normals: torch.Tensor, weights: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Unit posed normals (B, N, 3) of rest-pose normals (B, N, 3) with weights (B, N, J) or
    (N, J) under bones (B, J, 4, 4). A zero normal stays zero; a singular blended transform is
    an error naming the point (the weights are checked as in :func:`avatarlib.body.lbs.lbs`)."""
    dims = {}
    check_tensor("normals", normals, ("B", "N", 3), dims)
    check_same("normals", normals, bones, "bones")
    M = blend_transforms(weights, bones)[..., :3]  # (B, N, 3, 3)
    if M.shape[:2] != normals.shape[:2]:
        raise ValueError(
            f"normals: expected the batch and points of the weights "
            f"{tuple(M.shape[:2])}, got {tuple(normals.shape[:2])}"
        )
    # M^-T n solves M^T y = n
    moved, info = torch.linalg.solve_ex(M.transpose(-1, -2), normals[..., None])
    if has_values(info) and (info != 0).any():
        b, n = (int(i) for i in (info != 0).nonzero()[0])
        raise ValueError(
            f"weights: expected an invertible blended transform at every point, "
            f"got a singular one at point {n} of batch {b}"
        )
    return normalize(moved[..., 0], dim=-1)


def aggregate_normals(
    predicted: torch.Tensor, coarse: torch.Tensor, sigma: float = 0.2
) -> torch.Tensor:
    """gDNA supp. Eq. 11: the predicted normal where it agrees with the coarse one, the coarse
    normal where it does not; unit vectors (..., 3) in (one shape, dtype and device), unit
    vectors (..., 3) out; sigma > 0.

        n_bar = g n + (1 - g) n_coarse,    g = exp(-(1 - n . n_coarse)^2 / (8 sigma^2))
    """
    check_tensor("predicted", predicted, (..., 3))
    check_tensor("coarse", coarse, (..., 3))
    if coarse.shape != predicted.shape:
        raise ValueError(
            f"coarse: expected the shape of predicted {tuple(predicted.shape)}, "
            f"got {tuple(coarse.shape)}"
        )
    check_same("coarse", coarse, predicted, "predicted")
    check_number("sigma", sigma, 0, strict=True)
    g = torch.exp(-((1 - (predicted * coarse).sum(-1, keepdim=True)) ** 2) / (8 * sigma**2))
    return normalize(g * predicted + (1 - g) * coarse, dim=-1)
