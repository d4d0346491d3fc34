"""Wrong shapes and dtypes at public entry points raise ValueError naming the argument and both
shapes."""
import numpy as np
import pytest
import torch

from avatarlib import BodyModel, axis_angle_to_matrix, blend_transforms, forward_kinematics
from avatarlib import inverse_lbs, lbs

R = torch.eye(3).expand(2, 24, 3, 3)
J = torch.zeros(2, 24, 3)
P = torch.tensor([-1] + [0] * 23)
A = torch.eye(4).expand(2, 24, 4, 4)
X = torch.zeros(2, 10, 3)
W = torch.full((10, 24), 1 / 24)


def body_call(body, **kw):
    args = dict(betas=torch.zeros(2, 10), pose=torch.zeros(2, 24, 3))
    args.update(kw)
    return lambda: body(**args)


CASES = [
    ("axis_angle", lambda b: lambda: axis_angle_to_matrix(torch.zeros(5, 4)), "(..., 3)"),
    ("axis_angle", lambda b: lambda: axis_angle_to_matrix(np.zeros((5, 3))), "torch.Tensor"),
    ("rotations", lambda b: lambda: forward_kinematics(R[:, :, :2], J, P), "(B, J, 3, 3)"),
    ("joints", lambda b: lambda: forward_kinematics(R, J[:1], P), "(B=2, J=24, 3)"),
    ("parents", lambda b: lambda: forward_kinematics(R, J, P[:5]), "(J=24)"),
    ("parents", lambda b: lambda: forward_kinematics(R, J, P.float()), "integer"),
    ("parents", lambda b: lambda: forward_kinematics(R, J, torch.tensor([-1] + [3] * 23)),
     "parent"),
    ("weights", lambda b: lambda: blend_transforms(W[:, :5], A), "(N, J=24)"),
    ("bones", lambda b: lambda: lbs(X, W, A[..., :3, :]), "(B=2, J, 4, 4)"),
    ("points", lambda b: lambda: lbs(X[..., :2], W, A), "(B, N, 3)"),
    ("points", lambda b: lambda: lbs(X.double(), W, A), "dtype"),
    ("weights", lambda b: lambda: lbs(X, W[:3], A), "(N=10, J=24)"),
    ("posed", lambda b: lambda: inverse_lbs(X[0], W, A), "(B, N, 3)"),
    ("pose", lambda b: body_call(b, pose=torch.zeros(2, 23, 3)), "(B, 24, 3)"),
    ("pose", lambda b: body_call(b, pose=torch.zeros(2, 24, 3, dtype=torch.float64)), "dtype"),
    ("betas", lambda b: body_call(b, betas=torch.zeros(3, 10)), "(B=2, K)"),
    ("betas", lambda b: body_call(b, betas=torch.zeros(2, 11)), "at most 10"),
    ("betas", lambda b: body_call(b, betas=torch.zeros(2, 10, dtype=torch.long)), "floating"),
    ("transl", lambda b: body_call(b, transl=torch.zeros(2, 2)), "(B=2, 3)"),
    ("weights", lambda b: lambda: BodyModel(b.v_template, b.shapedirs, b.J_regressor,
                                            b.weights[:, :5], b.parents, b.faces), "(V="),
]


@pytest.mark.parametrize("name,make,expected", CASES, ids=[f"{c[0]}-{i}" for i, c in
                                                            enumerate(CASES)])
def test_clear_error(body, name, make, expected):
    with pytest.raises(ValueError) as info:
        make(body)()
    message = str(info.value)
    assert message.startswith(name + ":"), message
    assert expected in message, message


def test_message_shows_received_shape():
    with pytest.raises(ValueError, match=r"got \(2, 10, 2\)"):
        lbs(X[..., :2], W, A)


def test_snarf_and_aggregation_inputs():
    from avatarlib.aggregation import hard_max, soft_blend
    from avatarlib.skinning_field import SkinningField
    from avatarlib.snarf import correspondences

    values = torch.zeros(1, 4, 9)
    for fn in (hard_max, soft_blend):
        with pytest.raises(ValueError, match="valid: expected a bool tensor"):
            fn(values, torch.ones(1, 4, 9, dtype=torch.long))
    with pytest.raises(ValueError, match="cond: this field has no conditioning"):
        SkinningField()(torch.zeros(3, 3), torch.zeros(3, 2))
    empty = correspondences(torch.zeros(1, 0, 3), A[:1], lambda x, b: W[: len(x)])
    assert empty.points.shape == (1, 0, 9, 3) and empty.valid.dtype == torch.bool
