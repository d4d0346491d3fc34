"""Rotations, forward kinematics and LBS against independent references (scipy, float64 loops)."""

import copy

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarlib import axis_angle_to_matrix, blend_transforms, forward_kinematics, inverse_lbs, lbs
from data_synth.skeleton import PARENTS, REST_JOINTS


def numpy_fk(pose, joints, parents):
    """Reference forward kinematics in float64: world transforms chained joint by joint."""
    G = []
    for j in range(len(parents)):
        local = np.eye(4)
        local[:3, :3] = Rotation.from_rotvec(pose[j]).as_matrix()
        local[:3, 3] = joints[j] - (joints[parents[j]] if parents[j] >= 0 else 0)
        G.append(local if parents[j] < 0 else G[parents[j]] @ local)
    A = []
    for j, g in enumerate(G):
        a = g.copy()
        a[:3, 3] -= g[:3, :3] @ joints[j]
        A.append(a)
    return np.array([g[:3, 3] for g in G]), np.array(A)


def test_axis_angle_matches_scipy(rng):
    aa = rng.normal(0, 1.5, (100, 3))
    aa[0] = 0
    aa[1] = [1e-7, 0, 0]
    got = axis_angle_to_matrix(torch.tensor(aa)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(aa).as_matrix(), atol=1e-6)


def test_forward_kinematics_analytic_chain():
    # a 3-joint chain along x; rotating the root by 90 degrees about z puts it along y
    joints = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]], dtype=torch.float64)
    pose = torch.zeros(1, 3, 3, dtype=torch.float64)
    pose[0, 0, 2] = np.pi / 2
    pose[0, 1, 2] = np.pi / 2  # and the second joint bends back along -x
    posed, A = forward_kinematics(axis_angle_to_matrix(pose), joints, torch.tensor([-1, 0, 1]))
    np.testing.assert_allclose(posed[0].numpy(), [[0, 0, 0], [0, 1, 0], [-1, 1, 0]], atol=1e-12)
    # the bone transform of joint 1 maps its rest position to its posed position
    np.testing.assert_allclose(
        (A[0, 1, :3, :3] @ joints[0, 1] + A[0, 1, :3, 3]).numpy(), [0, 1, 0], atol=1e-12
    )


def test_forward_kinematics_matches_numpy(rng):
    pose = rng.normal(0, 0.5, (3, 24, 3))
    joints = REST_JOINTS + rng.normal(0, 0.01, (3, 24, 3))
    posed, A = forward_kinematics(
        axis_angle_to_matrix(torch.tensor(pose)), torch.tensor(joints), torch.tensor(PARENTS)
    )
    for b in range(3):
        ref_posed, ref_A = numpy_fk(pose[b], joints[b], PARENTS)
        np.testing.assert_allclose(posed[b].numpy(), ref_posed, atol=1e-12)
        np.testing.assert_allclose(A[b].numpy(), ref_A, atol=1e-12)


def test_lbs_matches_per_vertex_loop(rng):
    pose = rng.normal(0, 0.5, (2, 24, 3))
    points = rng.normal(0, 0.3, (2, 50, 3))
    weights = rng.dirichlet(np.full(24, 0.3), (2, 50))
    _, A = forward_kinematics(
        axis_angle_to_matrix(torch.tensor(pose)),
        torch.tensor(REST_JOINTS).expand(2, -1, -1),
        torch.tensor(PARENTS),
    )
    got = lbs(torch.tensor(points), torch.tensor(weights), A).numpy()
    A = A.numpy()
    for b in range(2):
        for i in range(50):
            T = sum(weights[b, i, j] * A[b, j] for j in range(24))
            np.testing.assert_allclose(got[b, i], T[:3, :3] @ points[b, i] + T[:3, 3], atol=1e-12)


def test_lbs_identity_and_shared_weights(rng):
    points = torch.tensor(rng.normal(size=(3, 20, 3)))
    weights = torch.tensor(rng.dirichlet(np.ones(24), 20))
    eye = torch.eye(4, dtype=torch.float64).expand(3, 24, 4, 4)
    torch.testing.assert_close(lbs(points, weights, eye), points)
    assert blend_transforms(weights, eye).shape == (3, 20, 3, 4)


def test_inverse_lbs_undoes_lbs(rng):
    pose = torch.tensor(rng.normal(0, 0.4, (2, 24, 3)))
    _, A = forward_kinematics(
        axis_angle_to_matrix(pose),
        torch.tensor(REST_JOINTS).expand(2, -1, -1),
        torch.tensor(PARENTS),
    )
    rest = torch.tensor(rng.normal(0, 0.3, (2, 40, 3)))
    weights = torch.tensor(rng.dirichlet(np.ones(24), (2, 40)))
    back = inverse_lbs(lbs(rest, weights, A), weights, A)
    torch.testing.assert_close(back, rest, atol=1e-10, rtol=0)


def test_body_model_matches_numpy_reference(body, rng):
    betas = rng.normal(0, 1, (2, 10))
    pose = rng.normal(0, 0.4, (2, 24, 3))
    out = body.double()(torch.tensor(betas), torch.tensor(pose), torch.tensor([[0.1, 0, 0]] * 2))
    body.float()
    v_t, S = body.v_template.double().numpy(), body.shapedirs.double().numpy()
    reg, W = body.J_regressor.double().numpy(), body.weights.double().numpy()
    for b in range(2):
        v = v_t + S @ betas[b]
        _, A = numpy_fk(pose[b], reg @ v, PARENTS)
        T = np.einsum("vj,jkl->vkl", W, A)
        ref = np.einsum("vkl,vl->vk", T[:, :3, :3], v) + T[:, :3, 3] + [0.1, 0, 0]
        np.testing.assert_allclose(out.vertices[b].numpy(), ref, atol=1e-6)


def test_relative_bones_carry_the_rest_body_into_the_pose(body, rng):
    # points that ride one bone each (one-hot weights) move rigidly, and rigid motions compose:
    # the T-pose points skinned into the Da-pose, then by the relative bones, land where the
    # body model's bones put them from the T-pose directly (blended weights do not compose so)
    from avatarlib.body.lbs import relative_bones
    from data_synth.skeleton import DA_POSE

    B = 3
    body = copy.deepcopy(body).double()
    betas = torch.tensor(rng.normal(0, 1, (B, 10)))
    poses = torch.tensor(rng.normal(0, 0.4, (B, 24, 3)))
    t_pose = body(betas, torch.zeros(B, 24, 3, dtype=torch.float64)).vertices
    one_hot = torch.nn.functional.one_hot(body.weights.argmax(1), 24).double()
    rest = body(betas, torch.tensor(DA_POSE).expand(B, -1, -1))
    posed = body(betas, poses)
    in_rest = lbs(t_pose, one_hot, rest.bones)
    moved = lbs(in_rest, one_hot, relative_bones(posed.bones, rest.bones))
    torch.testing.assert_close(moved, lbs(t_pose, one_hot, posed.bones), atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="rest: expected a batch of 1 or 3, got 2"):
        relative_bones(posed.bones, rest.bones[:2])
