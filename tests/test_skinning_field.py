"""The canonical skinning fields and their parts against explicit formulas: the hierarchical
softmax (hand-checked trees), SkinningField, the NeRF positional encoding, the IDR-style MLP
(numpy forward pass, geometric initialisation) and the vertex-weight field (numpy k-NN)."""

import copy
import math

import numpy as np
import pytest
import torch

from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.encoding import PositionalEncoding
from avatarlib.mlp import ImplicitMLP
from avatarlib.snarf.skinning_field import HierarchicalSoftmax, SkinningField
from data_synth.skeleton import DA_POSE, PARENTS

F64 = torch.float64


def sigmoid(x):
    return 1 / (1 + np.exp(-x))


# --------------------------------------------------------------------------- hierarchical softmax
def test_hierarchical_softmax_chain_by_hand(rng):
    # 0 -> 1 -> 2: joint 0 keeps sigmoid(a), joint 1 keeps sigmoid(b) of the rest, 2 the remainder
    soft = HierarchicalSoftmax([-1, 0, 1])
    assert soft.num_logits == 2
    logits = rng.normal(0, 2, (10, 2))
    a, b = sigmoid(logits[:, 0]), sigmoid(logits[:, 1])
    expected = np.stack([a, (1 - a) * b, (1 - a) * (1 - b)], 1)
    np.testing.assert_allclose(soft(torch.tensor(logits)).numpy(), expected, rtol=1e-12)


def test_hierarchical_softmax_branching_by_hand(rng):
    # 0 has children 1 and 2, 1 has child 3: logits (gate 0, gate 1, split 0 -> 1, split 0 -> 2)
    soft = HierarchicalSoftmax([-1, 0, 0, 1])
    assert soft.num_logits == 4
    logits = rng.normal(0, 2, (10, 4))
    g0, g1 = sigmoid(logits[:, 0]), sigmoid(logits[:, 1])
    e = np.exp(logits[:, 2:])
    to1, to2 = (1 - g0) * e[:, 0] / e.sum(1), (1 - g0) * e[:, 1] / e.sum(1)
    expected = np.stack([g0, to1 * g1, to2, to1 * (1 - g1)], 1)
    np.testing.assert_allclose(soft(torch.tensor(logits)).numpy(), expected, rtol=1e-12)


def test_hierarchical_softmax_smpl_tree_extreme_logits(rng):
    soft = HierarchicalSoftmax(PARENTS)
    # 19 joints with children, pelvis and spine3 have 3 children each
    assert soft.num_logits == 19 + 6
    logits = torch.tensor(rng.choice([-1e3, 1e3], (64, 25)) * rng.uniform(0.5, 1, (64, 25)))
    logits = torch.cat(
        [
            logits,
            torch.full((1, 25), 1e3),
            torch.full((1, 25), -1e3),
            torch.tensor(rng.normal(0, 30, (8, 25))),
        ]
    ).requires_grad_(True)
    for dtype in (F64, torch.float32):
        w = soft(logits.to(dtype))
        assert w.shape == (74, 24) and not torch.isnan(w).any() and (w >= 0).all()
        torch.testing.assert_close(w.sum(-1), torch.ones(74, dtype=dtype))
    # all gates open: everything stays at the root; all closed and even splits: a third to
    # each foot, a ninth to the head and each hand
    w = soft(logits).detach().numpy()
    np.testing.assert_allclose(w[64], np.eye(24)[0], atol=1e-12)
    expected = np.zeros(24)
    expected[[10, 11]], expected[[15, 22, 23]] = 1 / 3, 1 / 9
    np.testing.assert_allclose(w[65], expected, atol=1e-12)
    w = soft(logits)
    (w * torch.tensor(rng.normal(size=(74, 24)))).sum().backward()
    assert torch.isfinite(logits.grad).all()


def test_hierarchical_softmax_rejects_wrong_logits():
    with pytest.raises(ValueError, match="logits"):
        HierarchicalSoftmax(PARENTS)(torch.zeros(5, 24))


def test_hierarchical_field_moves_between_dtypes_and_modes():
    field = SkinningField(parents=PARENTS)
    field.eval()
    field.double()
    assert field(torch.zeros(3, 3, dtype=F64)).dtype == F64


# --------------------------------------------------------------------------- skinning field
def test_skinning_field_is_a_scaled_softmax_of_its_mlp(rng):
    torch.manual_seed(0)
    field = SkinningField(width=32, depth=3).double()
    x = torch.tensor(rng.normal(0, 0.5, (50, 3)))
    w = field(x)
    assert w.shape == (50, 24) and (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(50, dtype=F64))
    logits = 20 * field.mlp(x).detach().numpy()
    expected = np.exp(logits - logits.max(1, keepdims=True))
    np.testing.assert_allclose(
        w.detach().numpy(), expected / expected.sum(1, keepdims=True), rtol=1e-10, atol=1e-15
    )


def test_skinning_field_hierarchical_and_encoded():
    torch.manual_seed(0)
    x = torch.randn(20, 3)
    field = SkinningField(parents=PARENTS, width=32, depth=3)
    w = field(x)
    assert field.mlp.layers[-1].out_features == 25 and w.shape == (20, 24)
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(20))
    encoded = SkinningField(width=32, depth=3, frequencies=4)
    assert encoded.mlp.in_features == 3 * 9 and encoded(x).shape == (20, 24)


def test_skinning_field_conditioning():
    torch.manual_seed(0)
    field = SkinningField(width=32, depth=3, cond_features=8)
    x, cond = torch.randn(20, 3), torch.randn(20, 8)
    w = field(x, cond)
    assert w.shape == (20, 24)
    torch.testing.assert_close(w.sum(-1), torch.ones(20))
    assert not torch.allclose(w, field(x, cond + 1))  # the condition matters
    for bad in (None, torch.randn(20, 7), torch.randn(19, 8), torch.randn(20, 8, 1)):
        with pytest.raises(ValueError, match="cond"):
            field(x, bad)
    with pytest.raises(ValueError, match="x"):
        field(torch.randn(20, 2), cond)


# --------------------------------------------------------------------------- encoding
def test_positional_encoding_formula(rng):
    x = rng.normal(0, 2, (4, 5, 3))
    enc = PositionalEncoding(3, 6)
    assert enc.out_features == 3 * 13
    got = enc(torch.tensor(x)).numpy()
    expected = [x]
    for level in range(6):
        expected += [np.sin(2.0**level * x), np.cos(2.0**level * x)]
    np.testing.assert_allclose(got, np.concatenate(expected, -1), atol=1e-12)
    got32 = PositionalEncoding(3, 6)(torch.tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got32, np.concatenate(expected, -1), atol=1e-4)


def test_positional_encoding_identity_and_shapes():
    x = torch.randn(7, 2)
    assert torch.equal(PositionalEncoding(2, 0)(x), x)
    assert PositionalEncoding(2, 0).out_features == 2
    with pytest.raises(ValueError, match="x"):
        PositionalEncoding(3, 4)(torch.randn(7, 2))


# --------------------------------------------------------------------------- MLP
def numpy_mlp(mlp, x):
    """IDR forward pass from the weight-norm parameters (g, v): W = g v / |v| row by row."""
    h = x
    for i, layer in enumerate(mlp.layers):
        param = layer.parametrizations.weight
        g, v = param.original0.detach().numpy(), param.original1.detach().numpy()
        W = g * v / np.linalg.norm(v, axis=1, keepdims=True)
        if i in mlp.skips:
            h = np.concatenate([h, x], -1) / math.sqrt(2)
        h = h @ W.T + layer.bias.detach().numpy()
        if i < len(mlp.layers) - 1:
            h = np.logaddexp(0, 100 * h) / 100  # softplus, beta 100
    return h


def test_implicit_mlp_matches_numpy_forward(rng):
    torch.manual_seed(0)
    mlp = ImplicitMLP(3, 2, width=16, depth=5, skips=(2,)).double()
    x = rng.normal(0, 1, (30, 3))
    np.testing.assert_allclose(
        mlp(torch.tensor(x)).detach().numpy(), numpy_mlp(mlp, x), rtol=1e-10, atol=1e-12
    )
    with pytest.raises(ValueError, match="x"):
        mlp(torch.zeros(30, 4, dtype=F64))


def test_geometric_init_is_roughly_a_sphere_sdf():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    directions = torch.nn.functional.normalize(torch.randn(3000, 3, generator=g), dim=-1)
    inside = directions * 0.25 * torch.rand(3000, 1, generator=g)  # radius 0.5 sphere
    outside = directions * (0.8 + 0.7 * torch.rand(3000, 1, generator=g))
    for inside_positive, sign in ((False, 1.0), (True, -1.0)):
        torch.manual_seed(0)
        mlp = ImplicitMLP(
            3,
            1,
            width=128,
            depth=4,
            geometric_init=True,
            radius=0.5,
            inside_positive=inside_positive,
        )
        with torch.no_grad():
            f_in, f_out = sign * mlp(inside)[:, 0], sign * mlp(outside)[:, 0]
        assert (f_in < 0).double().mean() > 0.95 and (f_out > 0).double().mean() > 0.95
        # and its value is close to |x| - 0.5 on average
        sdf = torch.cat([inside, outside]).norm(dim=-1) - 0.5
        assert (torch.cat([f_in, f_out]) - sdf).abs().mean() < 0.2


# --------------------------------------------------------------------------- vertex weights
@pytest.fixture(scope="module")
def da_body(body):
    body = copy.deepcopy(body).double()
    out = body(torch.zeros(1, 10, dtype=F64), torch.tensor(DA_POSE)[None])
    return out.vertices[0], body.weights


def test_vertex_weights_match_numpy_knn(da_body, rng):
    V, W = da_body
    x = V[rng.choice(len(V), 200)].numpy() + rng.normal(0, 0.02, (200, 3))
    for k in (1, 4, 10):
        got = VertexWeights(V, W, k=k)(torch.tensor(x)).numpy()
        all_d = np.linalg.norm(x[:, None] - V.numpy()[None], axis=-1)  # brute force
        idx = np.argsort(all_d, 1)[:, :k]
        d = np.take_along_axis(all_d, idx, 1)
        expected = np.einsum("nk,nkj->nj", 1 / d, W.numpy()[idx]) / (1 / d).sum(1, keepdims=True)
        np.testing.assert_allclose(got, expected, atol=1e-10)
        np.testing.assert_allclose(got.sum(1), 1, atol=1e-12)
    # at a vertex the field is that vertex's weights
    np.testing.assert_allclose(VertexWeights(V, W)(V[:500]).numpy(), W[:500].numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="k"):
        VertexWeights(V, W, k=0)


def test_vertex_weights_float32_reproduce_vertex_weights(da_body):
    V, W = da_body
    got = VertexWeights(V.float(), W.float())(V.float())
    np.testing.assert_allclose(got.numpy(), W.numpy(), atol=1e-3)


def test_vertex_weights_of_a_non_finite_point_are_non_finite(da_body):
    V, W = da_body
    x = V[:3].clone()
    x[1] = float("nan")
    got = VertexWeights(V, W)(x)
    assert torch.isnan(got[1]).all()  # a diverged search row stays flagged
    np.testing.assert_allclose(got[[0, 2]].numpy(), W[[0, 2]].numpy(), atol=1e-6)
