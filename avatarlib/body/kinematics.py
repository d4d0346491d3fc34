"""Forward kinematics on a kinematic tree (SMPL paper, Eq. 3-4).

Legend: ``B`` batch, ``J`` joints.

Each joint ``j`` has a parent ``p(j)`` with ``p(j) < j`` (the root has ``-1``), a rest position
``J_j`` and a local rotation ``R_j``. The world transform of joint ``j`` chains the local
transforms from the root:

    G_j = G_{p(j)} [R_j | J_j - J_{p(j)}]          (root: [R_0 | J_0])

and the *bone transform* that skinning applies moves a rest-pose point with joint ``j``:

    A_j = G_j [I | -J_j]
"""

from __future__ import annotations

import functools

import kornia
import torch

from .._checks import check_device, check_rotations, check_same, check_tensor


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from axis-angle vectors (Rodrigues' formula, computed by kornia).

    axis_angle: (..., 3) -> (..., 3, 3). The zero vector gives the identity; a non-finite
    vector gives a non-finite matrix, the others are unaffected (:func:`forward_kinematics`
    rejects non-finite rotations).
    """
    check_tensor("axis_angle", axis_angle, (..., 3))
    flat = axis_angle.reshape(-1, 3)
    return kornia.geometry.conversions.axis_angle_to_rotation_matrix(flat).reshape(
        *axis_angle.shape[:-1], 3, 3
    )


def tree_levels(parents: torch.Tensor) -> list[torch.Tensor]:
    """Group joints by depth in the tree, so that each level can be chained in one batched step.

    parents: (J,) with parents[0] == -1 and parents[j] < j.  Returns a list of index tensors.
    """
    return [
        torch.tensor(level, device=parents.device) for level in _levels(tuple(parents.tolist()))
    ]


@functools.lru_cache(maxsize=16)
def _levels(parents: tuple) -> tuple:
    """Joint indices per depth (the root excluded), computed once per tree."""
    if not parents:
        raise ValueError("parents: expected at least one joint (the root), got none")
    if parents[0] != -1:
        raise ValueError(f"parents: expected -1 for the root (joint 0), got {parents[0]}")
    depth = [0] * len(parents)
    for j, p in enumerate(parents):
        if j == 0:
            continue
        if not 0 <= p < j:
            raise ValueError(
                f"parents: joint {j} has parent {p}; expected 0 <= parent < {j} "
                "(joints must be ordered parents first)"
            )
        depth[j] = depth[p] + 1
    return tuple(
        tuple(j for j, d in enumerate(depth) if d == level) for level in range(1, max(depth) + 1)
    )


def forward_kinematics(rotations: torch.Tensor, joints: torch.Tensor, parents: torch.Tensor):
    """Posed joints and bone transforms.

    rotations: (B, J, 3, 3) local joint rotations
    joints:    (B, J, 3) rest-pose joint positions
    parents:   (J,) parent index of each joint, -1 for the root, parents first
    returns:   posed joints (B, J, 3), bone transforms A (B, J, 4, 4) with A_j = G_j [I | -J_j]

    The rotations must be rotations (R^T R = I within 1e-3, det R = 1): a scaled, sheared or
    reflected matrix would scale the whole subtree below its joint and break the rigid bones
    that skinning and its inverse assume, so it is an error, as are NaN or infinite values.
    rotations and joints share one dtype; all three share one device.
    """
    dims = {}
    check_tensor("rotations", rotations, ("B", "J", 3, 3), dims, finite=True)
    check_tensor("joints", joints, ("B", "J", 3), dims, finite=True)
    check_tensor("parents", parents, ("J",), dims, floating=False)
    check_same("joints", joints, rotations, "rotations")
    check_device("parents", parents, rotations, "rotations")
    check_rotations("rotations", rotations)
    B, J = joints.shape[:2]
    offsets = joints.clone()
    offsets[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype, device=joints.device)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = offsets
    local[..., 3, 3] = 1
    world = local.clone()
    for level in tree_levels(parents):
        world[:, level] = world[:, parents[level]] @ local[:, level]
    posed_joints = world[..., :3, 3]
    bones = world.clone()
    bones[..., :3, 3] = posed_joints - (world[..., :3, :3] @ joints[..., None])[..., 0]
    return posed_joints, bones
