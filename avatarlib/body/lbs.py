"""Linear blend skinning and its inverse (SMPL paper, Eq. 2; SNARF Eq. 1).

Legend: ``B`` batch, ``N`` points, ``J`` bones.

A point ``x`` with skinning weights ``w`` (non-negative, summing to one) moves with the blend of
the bone transforms:

    x' = (sum_j w_j A_j) x

The blended transform is affine, so for known weights the inverse is one 3x3 solve per point.

The weights are checked (finite, non-negative, rows summing to one within 1e-3) and so are the
bones (finite); points are not: skinning works point by point, so a NaN or infinite point gives
a non-finite posed point and leaves the others as they are. All arguments share one dtype and
one device; empty batches (B = 0 or N = 0) give empty results.
"""

from __future__ import annotations

import torch

from .._checks import check_same, check_tensor, check_weights, has_values


def _blend(weights: torch.Tensor, bones: torch.Tensor, dims: dict) -> torch.Tensor:
    check_tensor("bones", bones, ("B", "J", 4, 4), dims, finite=True)
    if isinstance(weights, torch.Tensor) and weights.dim() == 2:
        check_tensor("weights", weights, ("N", "J"), dims)
    else:
        check_tensor("weights", weights, ("B", "N", "J"), dims)
    check_same("weights", weights, bones, "bones")
    check_weights("weights", weights)
    weights = weights.expand(dims["B"], -1, -1)
    B, J = bones.shape[:2]
    # one matrix product over the bones: (B, N, J) @ (B, J, 12)
    return (weights @ bones[..., :3, :].reshape(B, J, 12)).reshape(B, dims["N"], 3, 4)


def blend_transforms(weights: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Per-point blended transform ``sum_j w_j A_j``.

    weights: (B, N, J) or (N, J) shared by the batch
    bones:   (B, J, 4, 4)
    returns: (B, N, 3, 4), the top three rows of the blended transform
    """
    return _blend(weights, bones, {})


def lbs(points: torch.Tensor, weights: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Forward skinning of arbitrary points.

    points:  (B, N, 3) rest-pose points
    weights: (B, N, J) or (N, J)
    bones:   (B, J, 4, 4) bone transforms from :func:`forward_kinematics`
    returns: (B, N, 3) posed points
    """
    check_tensor("points", points, ("B", "N", 3), dims := {})
    T = _blend(weights, bones, dims)
    check_same("points", points, bones, "bones")
    return (T[..., :3] @ points[..., None])[..., 0] + T[..., 3]


def inverse_lbs(posed: torch.Tensor, weights: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Rest-pose points from posed points whose skinning weights are known.

    posed:   (B, N, 3)
    weights: (B, N, J) or (N, J), the weights of the *rest* points (as in backward skinning)
    bones:   (B, J, 4, 4)
    returns: (B, N, 3) with lbs(returned, weights, bones) == posed

    A singular blended transform (bones that cancel out) is an error naming the point.
    """
    check_tensor("posed", posed, ("B", "N", 3), dims := {})
    T = _blend(weights, bones, dims)
    check_same("posed", posed, bones, "bones")
    rest, info = torch.linalg.solve_ex(T[..., :3], posed - T[..., 3])
    if has_values(info) and (info != 0).any():
        b, n = (int(i) for i in (info != 0).nonzero()[0])
        raise ValueError(
            f"weights: expected an invertible blended transform at every point, "
            f"got a singular one at point {n} of batch {b}"
        )
    return rest


def relative_bones(bones: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """The transforms that carry a rest body's points into a pose: bones A_j(rest)^-1.

    bones:   (B, J, 4, 4) the body model's bones in the pose (:class:`~avatarlib.body.model.
             BodyOutput`'s, rest pose to world)
    rest:    (B, J, 4, 4) or (1, J, 4, 4) its bones in the rest pose (SNARF's and AG3D's
             canonical Da-pose)
    returns: (B, J, 4, 4), the bones :func:`lbs` applies to the rest body's points
    """
    check_tensor("bones", bones, ("B", "J", 4, 4), dims := {}, finite=True)
    check_tensor("rest", rest, ("R", "J", 4, 4), dims, finite=True)
    check_same("rest", rest, bones, "bones")
    if len(rest) not in (1, len(bones)):
        raise ValueError(f"rest: expected a batch of 1 or {len(bones)}, got {len(rest)}")
    return bones @ torch.linalg.inv(rest)
