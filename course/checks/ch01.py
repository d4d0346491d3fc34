"""Checks of chapter 1, linear blend skinning.

Each check compares the student's function with avatarlib's on random and edge-case inputs
and, when they differ, says where and suggests the likely cause.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

import avatarlib
from course.checks.compare import as_tensor, call, worst
from course.exercises import CheckFailed, Exercise, run_check
from data_synth.skeleton import JOINT_NAMES, PARENTS, REST_JOINTS

_REFERENCE = (
    "avatarlib",
    "kornia",
    "scipy",
    "smplx",
    "Rotation",
    "axis_angle_to_matrix",
    "forward_kinematics",
    "lbs",
    "inverse_lbs",
    "blend_transforms",
)


def _axis_angles(n: int = 200) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    aa = torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.2
    aa[0] = 0.0  # zero rotation
    aa[1] = torch.tensor([1e-9, 0.0, 0.0], dtype=torch.float64)  # a tiny angle
    aa[2] = torch.tensor([0.0, np.pi, 0.0], dtype=torch.float64)  # half a turn
    aa[3] = torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64)
    return aa


def check_rodrigues(rodrigues) -> str:
    aa = _axis_angles()
    got = call("rodrigues", rodrigues, aa)
    if isinstance(got, torch.Tensor) and got.shape == (len(aa), 3, 3):
        bad = ~torch.isfinite(got.flatten(1)).all(-1)
        if bad.any() and bad[:2].any() and not bad[2:].any():
            raise CheckFailed(
                f"rotation {int(bad.nonzero()[0])} (axis-angle "
                f"{aa[int(bad.nonzero()[0])].tolist()}) is NaN: the angle is (nearly) zero "
                "there, and k = omega / theta divides by it. Keep theta away from 0 (clamp it) "
                "or treat small angles apart: R = I at theta = 0."
            )
    got = as_tensor("rodrigues", got, (len(aa), 3, 3))
    want = avatarlib.axis_angle_to_matrix(aa)
    if got.dtype != aa.dtype:
        raise CheckFailed(f"rodrigues should keep the input dtype ({aa.dtype}), got {got.dtype}")
    (i,), err = worst(got, want, item_dims=2)
    if err > 1e-6:
        hint = ""
        if (got[i] - want[i].T).abs().max() < 1e-6:
            hint = (
                " It is the transpose of the right answer: check the sign of the cross-"
                "product matrix K (K v = k x v)."
            )
        elif i < 2:
            hint = " The angle is (nearly) zero here: avoid dividing by it."
        raise CheckFailed(
            f"rotation {i} (axis-angle {aa[i].tolist()}) is off by {err:.2g}; "
            f"expected\n{want[i].numpy().round(4)}\ngot\n{got[i].numpy().round(4)}." + hint
        )
    return f"{len(aa)} rotations, the zero and tiny angles and half turns match kornia"


def _pose_inputs(batch: int = 3, seed: int = 2):
    g = torch.Generator().manual_seed(seed)
    pose = 0.5 * torch.randn(batch, 24, 3, generator=g, dtype=torch.float64)
    joints = torch.as_tensor(REST_JOINTS).expand(batch, -1, -1) + 0.01 * torch.randn(
        batch, 24, 3, generator=g, dtype=torch.float64
    )
    return avatarlib.axis_angle_to_matrix(pose), joints, torch.as_tensor(PARENTS)


def check_chain_transforms(chain_transforms) -> str:
    R, joints, parents = _pose_inputs()
    out = call("chain_transforms", chain_transforms, R, joints, parents)
    if not isinstance(out, (tuple, list)) or len(out) != 2:
        raise CheckFailed("chain_transforms should return two tensors: (posed joints, bones)")
    posed = as_tensor("the posed joints", out[0], (3, 24, 3))
    bones = as_tensor("the bones", out[1], (3, 24, 4, 4))
    want_posed, want_bones = avatarlib.forward_kinematics(R, joints, parents)
    err = (posed - want_posed).norm(dim=-1).amax(0)  # per joint, worst over the batch
    if err.max() > 1e-6:
        j = int((err > 1e-6).nonzero()[0])  # the first wrong joint in tree order
        p = int(parents[j])
        where = f"joint {j} ({JOINT_NAMES[j]}) is off by {float(err[j]):.3g} m"
        if j == 0:
            raise CheckFailed(where + ": the root's world transform is [R_0 | J_0].")
        raise CheckFailed(
            where + f" while its parent {p} ({JOINT_NAMES[p]}) is right: check "
            "the local offset J_j - J_parent and the order G_parent @ local."
        )
    (b, j), err = worst(bones, want_bones, item_dims=2)
    if err > 1e-6:
        hint = ""
        if (bones[b, j, :3, :3] - want_bones[b, j, :3, :3]).abs().max() < 1e-6:
            hint = " The rotation is right but not the translation: A_j = G_j [I | -J_j]."
        raise CheckFailed(f"bone {j} ({JOINT_NAMES[j]}) of pose {b} is off by {err:.3g}.{hint}")
    if (bones[..., 3, :] - torch.tensor([0, 0, 0, 1.0], dtype=bones.dtype)).abs().max() > 1e-9:
        raise CheckFailed("the last row of every bone transform should be [0, 0, 0, 1]")
    return "posed joints and bone transforms of 3 random poses match avatarlib"


def _skinning_inputs(seed: int = 3):
    R, joints, parents = _pose_inputs(2, seed)
    _, bones = avatarlib.forward_kinematics(R, joints, parents)
    g = torch.Generator().manual_seed(seed)
    points = 0.4 * torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    weights = torch.distributions.Dirichlet(torch.full((24,), 0.3, dtype=torch.float64)).sample(
        (2, 50)
    )
    return points, weights, bones


def check_skin(skin) -> str:
    points, weights, bones = _skinning_inputs()
    eye = torch.eye(4, dtype=torch.float64).expand(2, 24, 4, 4)
    same = as_tensor("skin", call("skin", skin, points, weights, eye), (2, 50, 3))
    if (same - points).abs().max() > 1e-9:
        raise CheckFailed(
            "with identity bone transforms, skin should return the points "
            "unchanged; check the homogeneous coordinate (the 4th entry is 1)"
        )
    got = as_tensor("skin", call("skin", skin, points, weights, bones), (2, 50, 3))
    want = avatarlib.lbs(points, weights, bones)
    (b, i), err = worst(got, want)
    if err > 1e-6:
        one_bone = torch.zeros_like(weights)
        one_bone[..., 5] = 1
        rigid = as_tensor("skin", call("skin", skin, points, one_bone, bones), (2, 50, 3))
        hint = (
            " With all the weight on one bone it is right, so the blending is wrong: blend "
            "the transforms, sum_j w_j A_j, then apply the blend to the point."
            if (rigid - avatarlib.lbs(points, one_bone, bones)).abs().max() < 1e-6
            else " Even a point moved by a single bone is wrong: apply A_j x = R_j x + t_j."
        )
        raise CheckFailed(f"point {i} of batch {b} is off by {err:.3g}.{hint}")
    return "100 points with random weights and poses match avatarlib's LBS"


def check_unskin(unskin) -> str:
    points, weights, bones = _skinning_inputs(4)
    posed = avatarlib.lbs(points, weights, bones)
    got = as_tensor("unskin", call("unskin", unskin, posed, weights, bones), (2, 50, 3))
    (b, i), err = worst(got, points)
    if err > 1e-6:
        raise CheckFailed(
            f"unskin(skin(x)) should give x back; point {i} of batch {b} is off "
            f"by {err:.3g}. Invert the blended transform (solve R y = x' - t), "
            "not each bone's."
        )
    return "unskin undoes skinning for 100 points"


def check_mesh_volume(mesh_volume) -> str:
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    for name, mesh in (("a 1 x 2 x 3 box", box), ("a sphere", sphere)):
        v = torch.as_tensor(mesh.vertices)[None].repeat(2, 1, 1)
        v[1] *= 2.0  # twice the size: eight times the volume
        f = torch.as_tensor(mesh.faces)
        got = as_tensor("mesh_volume", call("mesh_volume", mesh_volume, v, f), (2,))
        want = torch.tensor([mesh.volume, 8 * mesh.volume], dtype=torch.float64)
        if (got.double() - want).abs().max() > 1e-6 * want.max():
            hint = (
                " The sign is flipped: the faces wind counter-clockwise seen from outside."
                if (got.double() + want).abs().max() < 1e-6
                else " Sum the signed volumes of the tetrahedra (origin, a, b, c): a . (b x c) / 6."
            )
            raise CheckFailed(
                f"the volume of {name} should be {want.tolist()}, got {got.tolist()}.{hint}"
            )
    return "volumes of a box and a sphere at two sizes match trimesh"


EXERCISES = {
    "rodrigues": Exercise(
        "rodrigues", "rodrigues", 2, check_rodrigues, _REFERENCE, "axis-angle to rotation matrix"
    ),
    "chain": Exercise(
        "chain",
        "chain_transforms",
        3,
        check_chain_transforms,
        _REFERENCE,
        "forward kinematics on the kinematic tree",
    ),
    "skin": Exercise("skin", "skin", 2, check_skin, _REFERENCE, "linear blend skinning"),
    "unskin": Exercise(
        "unskin", "unskin", 2, check_unskin, _REFERENCE, "inverse skinning with known weights"
    ),
    "volume": Exercise(
        "volume",
        "mesh_volume",
        1,
        check_mesh_volume,
        _REFERENCE + ("trimesh",),
        "the volume of a closed mesh",
    ),
}

check = functools.partial(run_check, EXERCISES)
