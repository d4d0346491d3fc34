"""The stick-figure body model: SMPL layout, weights, regressor, a meaningful shape space."""

import numpy as np
import torch
import trimesh

from data_synth.anatomy import body_primitives
from data_synth.body import stick_figure_arrays
from data_synth.figure import Figure
from data_synth.sdf import Primitives
from data_synth.shape_space import SHAPE_NAMES
from data_synth.skeleton import DA_POSE, JOINT, PARENTS, REST_JOINTS


def test_smpl_layout(body):
    assert body.num_joints == 24 and body.num_betas == 10
    assert body.parents.tolist() == [-1, *PARENTS[1:].tolist()]
    assert 2000 <= len(body.v_template) <= 8000
    mesh = trimesh.Trimesh(body.v_template.numpy(), body.faces.numpy(), process=False)
    assert mesh.is_watertight and mesh.volume > 0


def test_weights_and_regressor(body):
    w, reg = body.weights.double(), body.J_regressor.double()
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(1), torch.ones(len(w), dtype=torch.float64))
    torch.testing.assert_close(reg.sum(1), torch.ones(24, dtype=torch.float64))
    np.testing.assert_allclose((reg @ body.v_template.double()).numpy(), REST_JOINTS, atol=1e-5)


def test_weights_are_smooth(body):
    """Across any mesh edge, the weights change by little (no seams where vertices tear)."""
    mesh = trimesh.Trimesh(body.v_template.numpy(), body.faces.numpy(), process=False)
    edges = torch.as_tensor(np.array(mesh.edges_unique))
    jump = (body.weights[edges[:, 0]] - body.weights[edges[:, 1]]).abs().sum(1)
    assert jump.max() < 0.8 and jump.mean() < 0.1


def test_vertices_follow_their_limb(body):
    """Finger vertices follow the hand, shin vertices the knee, and nothing else."""
    v, w = body.v_template, body.weights
    fingers = (v[:, 0] > 0.78).nonzero()[:, 0]
    assert w[fingers][:, [JOINT["left_wrist"], JOINT["left_hand"]]].sum(1).min() > 0.95
    shin = ((v[:, 0] > 0) & (v[:, 1] < -0.6) & (v[:, 1] > -0.8)).nonzero()[:, 0]
    assert w[shin][:, JOINT["left_knee"]].min() > 0.9


def _height(v):
    return (v[:, 1].max() - v[:, 1].min()).item()


def test_shape_parameters_mean_what_they_say(body):
    names = list(SHAPE_NAMES)
    zero = torch.zeros(1, 10)

    def shaped(name, value):
        b = zero.clone()
        b[0, names.index(name)] = value
        return body.shaped(b)

    v0, j0 = body.shaped(zero)
    assert _height(shaped("height", 2)[0][0]) > _height(v0[0]) + 0.1
    vol = lambda v: trimesh.Trimesh(v[0].numpy(), body.faces.numpy(), process=False).volume
    assert vol(shaped("girth", 2)[0]) > 1.3 * vol(v0)
    leg = lambda j: (j[0, JOINT["left_hip"], 1] - j[0, JOINT["left_ankle"], 1]).item()
    assert leg(shaped("leg_length", 2)[1]) > 1.15 * leg(j0)
    arm = lambda j: (j[0, JOINT["left_wrist"], 0] - j[0, JOINT["left_shoulder"], 0]).item()
    assert arm(shaped("arm_length", 2)[1]) > 1.15 * arm(j0)
    # linear: the displacement of 2 units is twice that of 1
    torch.testing.assert_close(shaped("girth", 2)[0] - v0, 2 * (shaped("girth", 1)[0] - v0))


def test_template_lies_on_the_figure_of_any_shape(body, rng):
    """The body model of shape beta and the nude figure of shape beta have the same surface."""
    a = stick_figure_arrays()
    for _ in range(3):
        betas = rng.normal(0, 1, 10)
        v = a["v_template"] + a["shapedirs"] @ betas
        joints = a["J_regressor"] @ v
        figure = Figure(
            Primitives.from_list(body_primitives()), betas, np.zeros((24, 3)), lambda b: joints
        )
        d = figure.sdf(torch.tensor(v, dtype=torch.float32)).abs()
        # blended shape displacements against rigid primitives differ near joints, by about a cm
        assert d.median() < 0.002 and d.quantile(0.99) < 0.015, (d.median(), d.quantile(0.99))


def test_da_pose_spreads_the_legs(body):
    out = body(torch.zeros(1, 10), torch.tensor(DA_POSE[None], dtype=torch.float32))
    ankle = out.joints[0, JOINT["left_ankle"]]
    assert ankle[0] > 0.3  # the left foot has moved out to the figure's left (+x)
