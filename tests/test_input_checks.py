"""The bad-input table: every public entry point of avatarlib tried with what goes wrong in
practice (wrong shapes, dtypes and devices, empty batches, NaN and infinite values, unnormalised
skinning weights, non-rotations, degenerate meshes, out-of-range parameters).

Each row is a call and what it must do:

* ``Raises(name, text)``: a ValueError whose message starts with ``name:`` and contains ``text``
  (what was expected: the shape, the dtype, the device, the range);
* ``Gives(check)``: the documented behaviour; ``check(result)`` asserts on the result (its shape,
  its validity mask, or a value computed independently).

A tensor on the ``meta`` device stands in for "another device" (say, the GPU). Inputs are tiny:
the whole table runs in seconds.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import pytest
import torch

from avatarlib import (
    BodyModel,
    adversarial,
    axis_angle_to_matrix,
    blend_transforms,
    encoding,
    forward_kinematics,
    frechet,
    inverse_lbs,
    lbs,
    meshing,
    normals,
    rasterize,
    training,
)
from avatarlib import shape_metrics as metrics
from avatarlib.ag3d import triplane
from avatarlib.ag3d import volume_rendering as vr
from avatarlib.ag3d.body_sdf import BodySdf, sample_surface
from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.ag3d.discriminator import crop
from avatarlib.ag3d.generator import SuperResolution, TriplaneGenerator
from avatarlib.ag3d.model import body_ray_bounds
from avatarlib.ag3d.training import AG3DRecipe, ImageData, train_ag3d
from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.discriminator import Discriminator
from avatarlib.fast_snarf import search as fast_snarf
from avatarlib.fast_snarf.weight_grid import LearnedWeightGrid, WeightGrid
from avatarlib.gdna import latent_codes, raymarch
from avatarlib.gdna.coarse import CoarseModel, fit_scan, train_coarse
from avatarlib.gdna.detail import (
    DetailRecipe,
    NormalField,
    SurfaceCache,
    cosine_loss,
    render_normal_maps,
    train_detail,
)
from avatarlib.gdna.generator import ShapeGenerator, sample_volume
from avatarlib.gdna.warp import WarpField, warp_loss
from avatarlib.mlp import ImplicitMLP
from avatarlib.snarf import aggregation, broyden, occupancy, sampling
from avatarlib.snarf import search as snarf
from avatarlib.snarf.avatar import PoseOccupancy, SnarfAvatar, bone_points, train_avatar
from avatarlib.snarf.skinning_field import HierarchicalSoftmax, SkinningField, fit_to_body

META = torch.device("meta")
NAN, INF = float("nan"), float("inf")
F64 = torch.float64


class Raises(NamedTuple):
    name: str  # the argument the message starts with
    text: str  # what it says was expected
    error: type = ValueError


class Gives(NamedTuple):
    check: Callable  # asserts on the call's result


def case(id: str, call: Callable, expect) -> pytest.param:
    return pytest.param(call, expect, id=id)


def meta(x: torch.Tensor) -> torch.Tensor:
    return x.to(META)


def mask(*shape, value: bool = True) -> torch.Tensor:
    return torch.full(shape, value, dtype=torch.bool)


def with_nan(x: torch.Tensor, index, value: float = NAN) -> torch.Tensor:
    x = x.clone()
    x[index] = value
    return x


@functools.cache
def body() -> BodyModel:
    from data_synth.body import stick_figure_body

    return stick_figure_body()


def body_call(**kw):
    args = dict(betas=torch.zeros(2, 10), pose=torch.zeros(2, 24, 3))
    args.update(kw)
    return lambda: body()(**args)


def body_arrays(**kw):
    b = body()
    args = dict(
        v_template=b.v_template,
        shapedirs=b.shapedirs,
        J_regressor=b.J_regressor,
        weights=b.weights,
        parents=b.parents,
        faces=b.faces,
    )
    args.update(kw)
    return lambda: BodyModel(**args)


def close(want, atol=1e-6):
    """A check: the result equals ``want`` (a tensor or a number)."""

    def check(got):
        torch.testing.assert_close(
            torch.as_tensor(got), torch.as_tensor(want), atol=atol, rtol=0, equal_nan=True
        )

    return Gives(check)


def holds(predicate):
    """A check: ``predicate(result)`` is true."""

    def check(got):
        assert predicate(got), got

    return Gives(check)


def shapes(*want):
    """A check: the result (a tensor or a tuple of them) has these shapes."""

    def check(got):
        got = got if isinstance(got, tuple) else (got,)
        assert tuple(tuple(t.shape) for t in got[: len(want)]) == want, [t.shape for t in got]

    return Gives(check)


# ---------------------------------------------------------------- shared tiny inputs
R = torch.eye(3).expand(2, 24, 3, 3)
J = torch.zeros(2, 24, 3)
P = torch.tensor([-1] + [0] * 23)
A = torch.eye(4).expand(2, 24, 4, 4)
X = torch.zeros(2, 10, 3)
W = torch.full((10, 24), 1 / 24)
G = torch.Generator().manual_seed(0)
RAND_POINTS = torch.randn(2, 10, 3, generator=G)
RAND_WEIGHTS = torch.softmax(torch.randn(10, 24, generator=G), -1)
_, RAND_BONES = forward_kinematics(
    axis_angle_to_matrix(0.3 * torch.randn(2, 24, 3, generator=G)),
    torch.randn(2, 24, 3, generator=G),
    P,
)
ROT_Z = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
HALF_TURN = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))  # bone 1 turned by pi about z


def root_only_check(got):
    """One joint at J = (1, 2, 3) turned by R: it stays at J, and A = [R | J - R J]."""
    joint = torch.tensor([1.0, 2, 3])
    torch.testing.assert_close(got[0], joint.view(1, 1, 3))
    torch.testing.assert_close(got[1][0, 0, :3, :3], ROT_Z)
    torch.testing.assert_close(got[1][0, 0, :3, 3], joint - ROT_Z @ joint)


def two_bones(second=HALF_TURN):
    return torch.stack([torch.eye(4), second])[None]  # (1, 2, 4, 4)


def uniform_weights(x, batch):
    return torch.full((len(x), 24), 1 / 24)


def nan_row_check(fn, x, row):
    """A check: row ``row`` of the result is all NaN, the others equal fn of the clean rows."""
    clean = torch.cat([x[:row], x[row + 1 :]])

    def check(got):
        assert torch.isnan(got[row]).all()
        torch.testing.assert_close(torch.cat([got[:row], got[row + 1 :]]), fn(clean))

    return Gives(check)


def corr_nan_check(got):
    clean = snarf.correspondences(RAND_POINTS[:1, 1:], A[:1], uniform_weights)
    assert not got.valid[0, 0].any()  # the NaN point: none valid
    assert torch.equal(got.valid[:, 1:], clean.valid)
    torch.testing.assert_close(got.points[:, 1:], clean.points)


def broyden_nan_check(got):
    assert got.valid.tolist() == [False, True]
    assert got.residual[0] == INF  # keeps its start
    torch.testing.assert_close(got.x[0], torch.tensor([NAN, 0, 0]), equal_nan=True)
    torch.testing.assert_close(got.x[1], torch.full((3,), 0.1))


# the toy grid of the Fast-SNARF cases: two bones on 3 x 3 x 3 nodes over [-1, 1]^3
LO, HI = -torch.ones(3), torch.ones(3)
_w1 = torch.sigmoid(2 * WeightGrid.nodes(LO, HI, (3, 3, 3))[:, 0])
TOY_GRID = WeightGrid(torch.stack([1 - _w1, _w1]).reshape(1, 2, 3, 3, 3), LO, HI)
TOY_BONES = torch.eye(4).expand(1, 2, 4, 4)
TOY_T = fast_snarf.transform_grid(TOY_GRID, TOY_BONES)


def search(posed, seeds=None, **kw):
    seeds = posed[:, :, None] if seeds is None else seeds
    return lambda: fast_snarf.search(posed, TOY_T, seeds, compile=False, **kw)


def fast_nan_check(got):
    assert got.valid[0, :, 0].tolist() == [False, True]
    torch.testing.assert_close(got.points[0, 1, 0], torch.tensor([0.1, 0.2, 0.0]))


def vertex_weights():
    g = torch.Generator().manual_seed(1)
    return VertexWeights(
        torch.rand(6, 3, generator=g), torch.softmax(torch.randn(6, 4, generator=g), -1), k=3
    )


VW = vertex_weights()
GRID2 = WeightGrid(torch.softmax(torch.randn(2, 4, 2, 2, 2, generator=G), 1), LO, HI)
SURFACE = torch.rand(5, 3, generator=G)
BOUNDS = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
SPHERE = lambda x: 0.5 - x.norm(dim=-1)  # (positive inside)


def scans(**kw):
    args = dict(
        near=torch.rand(2, 5, 3),
        near_inside=torch.ones(2, 5, dtype=torch.bool),
        box=torch.rand(2, 4, 3),
        box_inside=torch.zeros(2, 4, dtype=torch.bool),
        frames=torch.tensor([0, 1]),
        n=8,
    )
    args.update(kw)
    return lambda: sampling.sample_scans(**args)


TRI_V = np.array(
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5], [5, 5, 6.0]], np.float32
)
TRI_F = np.array([[0, 1, 2], [3, 4, 5], [3, 4, 6], [3, 5, 6]])


def two_components_check(got):
    vertices, faces = got
    np.testing.assert_array_equal(vertices, TRI_V[3:])  # the three-face piece
    np.testing.assert_array_equal(faces, TRI_F[1:] - 3)


UNIT = torch.nn.functional.normalize(torch.randn(5, 3, generator=G), dim=-1)
PTS = torch.rand(5, 3, generator=G)


def trimesh_box():
    import trimesh

    return trimesh.creation.box()


def trimesh_of(vertices, faces):
    import trimesh

    return trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)


FEATURES = torch.randn(6, 4, generator=G, dtype=F64)
DEPTHS = torch.linspace(0, 1, 4).expand(2, 4)
ORIGINS = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
DOWN = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])


def constant_field(x):
    return torch.ones(len(x)), torch.ones(len(x), 2)


def render(**kw):
    args = dict(
        field=constant_field,
        origins=ORIGINS,
        directions=DOWN,
        near=torch.ones(2),
        far=torch.full((2,), 3.0),
        coarse=4,
        fine=4,
        generator=torch.Generator().manual_seed(0),
    )
    args.update(kw)
    return lambda: vr.render_rays(**args)


def pdf_uniform_check(got):
    assert got.shape == (2, 50) and (got >= 0).all() and (got <= 1).all()


def empty_render_check(got):
    assert got.evaluations == 0
    torch.testing.assert_close(got.composite.opacity, torch.zeros(2))
    torch.testing.assert_close(got.composite.values, torch.ones(2, 2))  # white background


PLANES = torch.rand(1, 3, 2, 4, 4, generator=G)


def triplane_nan_check(got):
    x = torch.tensor([[[0.1, 0.2, 0.0]]])
    assert torch.isnan(got[0, 0]).all()
    torch.testing.assert_close(got[:, 1:], triplane.sample_triplanes(PLANES, x, 1.0))


def raymarch_nan_check(got):
    assert got.hit.tolist() == [False, True]
    assert got.depth[0] == 4.0  # far, where nothing is hit
    torch.testing.assert_close(got.depth[1], torch.tensor(1.5), atol=1e-4, rtol=0)


TRI = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, 0.5, 0.0]])
FACE = torch.tensor([[0, 1, 2]])


def nothing_drawn(got):
    assert not got.mask.any() and (got.face == -1).all() and (got.depth == -INF).all()


def nan_corner_check(got):
    alone = rasterize.rasterize(TRI, FACE, 8, 2.0)
    assert torch.equal(got.face, alone.face)  # the NaN face (1) is never seen


def opposite_check(got):
    torch.testing.assert_close(got, UNIT, atol=1e-5, rtol=0)


CODES = latent_codes.LatentCodes(3, 2)
MODEL = torch.nn.Linear(1, 1)


def fit(loss=lambda step: (MODEL.weight.sum(), {}), **kw):
    args = dict(
        model=MODEL,
        optimiser=torch.optim.SGD(MODEL.parameters(), 0.1),
        loss_fn=loss,
        steps=2,
        progress=False,
    )
    args.update(kw)
    return lambda: training.fit(**args)


def unchanged_check(got):
    assert got == [] and torch.equal(MODEL.weight, MODEL_WEIGHT)


MODEL_WEIGHT = MODEL.weight.detach().clone()
SKIN = SkinningField(4, width=8, depth=2, cond_features=2)
SKIN24 = SkinningField(24, width=8, depth=2)
OCC = occupancy.OccupancyNetwork(frequencies=0, width=8, depth=2, skips=())
SOFTMAX = HierarchicalSoftmax([-1, 0, 0])
NORMAL_FIELD = NormalField(code_dim=4, feature_dim=2, width=8, depth=2, frequencies=0)
CACHE = SurfaceCache(
    torch.tensor([0]),
    torch.tensor([0]),
    torch.tensor([0, 2]),
    torch.tensor([0, 3]),
    torch.zeros(2, 3),
    torch.zeros(2, 2),
    torch.tensor([[0.0, 0.0, 1.0]] * 2),
    torch.eye(3).expand(2, 3, 3),
    2,
)
GEN = ShapeGenerator(8, (4, 4), (1, 2, 2))
DISC = Discriminator(8, (4, 4))
TRIGEN = TriplaneGenerator(
    latent_dim=4, w_dim=4, channels=2, resolution=8, widths=(4, 4), pose_dim=3
)
PARENTS3 = [-1, 0, 0]


def tiny_avatar(cond: int = 0):
    return SnarfAvatar(
        PARENTS3,
        occupancy.OccupancyNetwork(0, 8, 2, (), cond_features=cond),
        SkinningField(3, PARENTS3, width=8, depth=2),
        seed_bones=(0,),
    )


AVATAR = tiny_avatar()


def coarse_model(**kw):
    args = dict(
        parents=PARENTS3,
        bounds=BOUNDS,
        code_dim=8,
        generator=GEN,
        occupancy=occupancy.OccupancyNetwork(0, 8, 2, (), cond_features=4),
        skinning=SkinningField(3, width=8, depth=2, cond_features=8),
        warp=WarpField(10, 8, 2),
        seed_bones=(0,),
    )
    args.update(kw)
    return CoarseModel(**args)


COARSE = coarse_model()
SCANS = SimpleNamespace(near=torch.zeros(3, 4, 3))


def images(rgb=torch.zeros(2, 3, 8, 8)):
    return ImageData(
        rgb,
        torch.zeros(2, 3, 4, 4),
        torch.eye(4).expand(2, 3, 4, 4),
        torch.eye(4).expand(2, 4, 4),
        torch.zeros(2, 1),
        torch.zeros(2, 2),
    )


def scan_fit(**kw):
    args = dict(
        model=COARSE,
        z0=torch.zeros(2, 8),
        points=torch.zeros(5, 3),
        inside=mask(5),
        bones_fn=lambda betas: torch.eye(4).expand(len(betas), 3, 4, 4),
    )
    args.update(kw)
    return lambda: fit_scan(**args)


DEFORMER_V = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
DEFORMER = BodyDeformer(
    DEFORMER_V, torch.eye(4)[:, :2].softmax(-1), k=2, every=1, resolution=(2, 2, 2)
)
SDF = BodySdf(TRI * 2, torch.tensor([[0, 1, 2], [0, 2, 1]]), step=0.25, band=0.5, samples=200)

CASES = [
    # ------------------------------------------------------------ axis_angle_to_matrix
    case(
        "axis_angle-wrong-shape",
        lambda: axis_angle_to_matrix(torch.zeros(5, 4)),
        Raises("axis_angle", "(..., 3)"),
    ),
    case(
        "axis_angle-numpy",
        lambda: axis_angle_to_matrix(np.zeros((5, 3))),
        Raises("axis_angle", "torch.Tensor"),
    ),
    case(
        "axis_angle-integer",
        lambda: axis_angle_to_matrix(torch.zeros(5, 3, dtype=torch.long)),
        Raises("axis_angle", "floating-point"),
    ),
    case("axis_angle-empty", lambda: axis_angle_to_matrix(torch.zeros(0, 3)), shapes((0, 3, 3))),
    case(
        "axis_angle-zero-is-identity",
        lambda: axis_angle_to_matrix(torch.zeros(2, 3)),
        close(torch.eye(3).expand(2, 3, 3)),
    ),
    case(
        "axis_angle-nan-row-alone",
        lambda: axis_angle_to_matrix(torch.tensor([[NAN, 0, 0], [0.0, 0, 0.5]])),
        nan_row_check(axis_angle_to_matrix, torch.tensor([[NAN, 0, 0], [0.0, 0, 0.5]]), 0),
    ),
    # ------------------------------------------------------------ forward_kinematics
    case(
        "fk-rotations-wrong-shape",
        lambda: forward_kinematics(R[:, :, :2], J, P),
        Raises("rotations", "(B, J, 3, 3)"),
    ),
    case(
        "fk-joints-wrong-batch",
        lambda: forward_kinematics(R, J[:1], P),
        Raises("joints", "(B=2, J=24, 3)"),
    ),
    case(
        "fk-parents-wrong-length",
        lambda: forward_kinematics(R, J, P[:5]),
        Raises("parents", "(J=24)"),
    ),
    case(
        "fk-parents-float",
        lambda: forward_kinematics(R, J, P.float()),
        Raises("parents", "integer"),
    ),
    case(
        "fk-parents-not-ordered",
        lambda: forward_kinematics(R, J, torch.tensor([-1] + [3] * 23)),
        Raises("parents", "joint 1 has parent 3; expected 0 <= parent < 1"),
    ),
    case(
        "fk-parents-root-not-minus-one",
        lambda: forward_kinematics(R, J, torch.tensor([5] + [0] * 23)),
        Raises("parents", "expected -1 for the root (joint 0), got 5"),
    ),
    case(
        "fk-no-joints",
        lambda: forward_kinematics(R[:, :0], J[:, :0], P[:0]),
        Raises("parents", "expected at least one joint"),
    ),
    case(
        "fk-rotations-integer",
        lambda: forward_kinematics(R.long(), J, P),
        Raises("rotations", "floating-point"),
    ),
    case(
        "fk-joints-float64",
        lambda: forward_kinematics(R, J.double(), P),
        Raises("joints", "expected dtype torch.float32 (that of rotations), got torch.float64"),
    ),
    case(
        "fk-joints-wrong-device",
        lambda: forward_kinematics(R, meta(J), P),
        Raises("joints", "expected device cpu (that of rotations), got meta"),
    ),
    case(
        "fk-parents-wrong-device",
        lambda: forward_kinematics(R, J, meta(P)),
        Raises("parents", "expected device cpu (that of rotations), got meta"),
    ),
    case(
        "fk-joints-nan",
        lambda: forward_kinematics(R, with_nan(J, (1, 3, 0)), P),
        Raises("joints", "contains NaN or infinite values"),
    ),
    case(
        "fk-rotations-inf",
        lambda: forward_kinematics(with_nan(R, (0, 2, 0, 0), INF), J, P),
        Raises("rotations", "contains NaN or infinite values"),
    ),
    case(
        "fk-rotations-scaled",
        lambda: forward_kinematics(2 * R, J, P),
        Raises("rotations", "expected rotation matrices (R^T R = I, det R = 1)"),
    ),
    case(
        "fk-rotations-reflection",
        lambda: forward_kinematics(
            torch.diag(torch.tensor([1.0, 1, -1])).expand(2, 24, 3, 3), J, P
        ),
        Raises("rotations", "det R = -1"),
    ),
    case(
        "fk-empty-batch",
        lambda: forward_kinematics(R[:0], J[:0], P),
        shapes((0, 24, 3), (0, 24, 4, 4)),
    ),
    case(
        "fk-root-only",
        lambda: forward_kinematics(
            ROT_Z[None, None], torch.tensor([[[1.0, 2, 3]]]), torch.tensor([-1])
        ),
        Gives(root_only_check),
    ),
    # ------------------------------------------------------------ blend_transforms, lbs
    case(
        "blend-weights-wrong-bones",
        lambda: blend_transforms(W[:, :5], A),
        Raises("weights", "(N, J=24)"),
    ),
    case(
        "blend-weights-not-summing-to-one",
        lambda: blend_transforms(with_nan(W, (3, 0), 0.5), A),
        Raises("weights", "summing to 1 over the bones, got a sum of 1.458 at index 3"),
    ),
    case(
        "blend-empty-batch-shared-weights",
        lambda: blend_transforms(W, A[:0]),
        shapes((0, 10, 3, 4)),
    ),
    case(
        "lbs-bones-wrong-shape", lambda: lbs(X, W, A[..., :3, :]), Raises("bones", "(B=2, J, 4, 4)")
    ),
    case("lbs-points-wrong-shape", lambda: lbs(X[..., :2], W, A), Raises("points", "(B, N, 3)")),
    case(
        "lbs-points-received-shape",
        lambda: lbs(X[..., :2], W, A),
        Raises("points", "got (2, 10, 2)"),
    ),
    case(
        "lbs-points-float64",
        lambda: lbs(X.double(), W, A),
        Raises("points", "expected dtype torch.float32 (that of bones)"),
    ),
    case("lbs-weights-wrong-points", lambda: lbs(X, W[:3], A), Raises("weights", "(N=10, J=24)")),
    case("lbs-weights-integer", lambda: lbs(X, W.long(), A), Raises("weights", "floating-point")),
    case(
        "lbs-weights-float64",
        lambda: lbs(X, W.double(), A),
        Raises("weights", "expected dtype torch.float32 (that of bones), got torch.float64"),
    ),
    case(
        "lbs-points-wrong-device",
        lambda: lbs(meta(X), W, A),
        Raises("points", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "lbs-weights-wrong-device",
        lambda: lbs(X, meta(W), A),
        Raises("weights", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "lbs-bones-wrong-device",
        lambda: lbs(X, W, meta(A)),
        Raises("weights", "expected device meta (that of bones), got cpu"),
    ),
    case(
        "lbs-weights-doubled",
        lambda: lbs(X, 2 * W, A),
        Raises("weights", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "lbs-weights-negative",
        lambda: lbs(X, with_nan(with_nan(W, (0, 0), -0.5), (0, 1), 0.5 + 2 / 24), A),  # sum 1
        Raises("weights", "expected non-negative weights, got -0.5"),
    ),
    case(
        "lbs-weights-nan",
        lambda: lbs(X, with_nan(W, (2, 2)), A),
        Raises("weights", "contains NaN or infinite values"),
    ),
    case(
        "lbs-bones-inf",
        lambda: lbs(X, W, with_nan(A, (1, 4, 0, 3), INF)),
        Raises("bones", "contains NaN or infinite values"),
    ),
    case("lbs-no-points", lambda: lbs(X[:, :0], W[:0], A), shapes((2, 0, 3))),
    case("lbs-empty-batch", lambda: lbs(X[:0], W, A[:0]), shapes((0, 10, 3))),
    case(
        "lbs-nan-point-alone",
        lambda: lbs(with_nan(RAND_POINTS, (0, 4, 1)), RAND_WEIGHTS, RAND_BONES)[0],
        nan_row_check(
            lambda p: lbs(p[None], torch.cat([RAND_WEIGHTS[:4], RAND_WEIGHTS[5:]]), RAND_BONES[:1])[
                0
            ],
            RAND_POINTS[0],
            4,
        ),
    ),
    # ------------------------------------------------------------ inverse_lbs
    case(
        "inverse_lbs-posed-wrong-shape",
        lambda: inverse_lbs(X[0], W, A),
        Raises("posed", "(B, N, 3)"),
    ),
    case(
        "inverse_lbs-posed-wrong-device",
        lambda: inverse_lbs(meta(X), W, A),
        Raises("posed", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "inverse_lbs-singular-blend",
        lambda: inverse_lbs(
            torch.zeros(1, 2, 3), torch.tensor([[1.0, 0.0], [0.5, 0.5]]), two_bones()
        ),
        Raises("weights", "singular one at point 1 of batch 0"),
    ),
    case("inverse_lbs-no-points", lambda: inverse_lbs(X[:, :0], W[:0], A), shapes((2, 0, 3))),
    case(
        "inverse_lbs-undoes-lbs",
        lambda: inverse_lbs(lbs(RAND_POINTS, RAND_WEIGHTS, RAND_BONES), RAND_WEIGHTS, RAND_BONES),
        close(RAND_POINTS, atol=1e-4),
    ),
    # ------------------------------------------------------------ BodyModel
    case(
        "body-pose-missing-joint",
        body_call(pose=torch.zeros(2, 23, 3)),
        Raises("pose", "(B, 24, 3)"),
    ),
    case(
        "body-pose-float64",
        body_call(pose=torch.zeros(2, 24, 3, dtype=F64)),
        Raises("pose", "expected dtype torch.float32 (that of the model)"),
    ),
    case(
        "body-pose-wrong-device",
        body_call(pose=meta(torch.zeros(2, 24, 3))),
        Raises("pose", "expected device cpu (that of the model), got meta"),
    ),
    case(
        "body-pose-nan",
        body_call(pose=with_nan(torch.zeros(2, 24, 3), (1, 5, 2))),
        Raises("pose", "contains NaN or infinite values"),
    ),
    case(
        "body-betas-wrong-batch", body_call(betas=torch.zeros(3, 10)), Raises("betas", "(B=2, K)")
    ),
    case("body-betas-too-many", body_call(betas=torch.zeros(2, 11)), Raises("betas", "at most 10")),
    case(
        "body-betas-integer",
        body_call(betas=torch.zeros(2, 10, dtype=torch.long)),
        Raises("betas", "floating"),
    ),
    case(
        "body-betas-inf",
        body_call(betas=with_nan(torch.zeros(2, 10), (0, 0), INF)),
        Raises("betas", "contains NaN or infinite values"),
    ),
    case(
        "body-betas-wrong-device",
        body_call(betas=meta(torch.zeros(2, 10))),
        Raises("betas", "expected device cpu (that of the model), got meta"),
    ),
    case(
        "body-transl-wrong-shape", body_call(transl=torch.zeros(2, 2)), Raises("transl", "(B=2, 3)")
    ),
    case(
        "body-transl-nan",
        body_call(transl=with_nan(torch.zeros(2, 3), (0, 1))),
        Raises("transl", "contains NaN or infinite values"),
    ),
    case(
        "body-transl-wrong-device",
        body_call(transl=meta(torch.zeros(2, 3))),
        Raises("transl", "expected device cpu (that of the model), got meta"),
    ),
    case(
        "body-empty-batch",
        body_call(betas=torch.zeros(0, 10), pose=torch.zeros(0, 24, 3)),
        holds(
            lambda out: (
                out.vertices.shape == (0, len(body().v_template), 3)
                and out.bones.shape == (0, 24, 4, 4)
            )
        ),
    ),
    case(
        "body-init-weights-wrong-bones",
        body_arrays(weights=body().weights[:, :5]),
        Raises("weights", "(V="),
    ),
    case(
        "body-init-weights-unnormalised",
        body_arrays(weights=2 * body().weights),
        Raises("weights", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "body-init-faces-out-of-range",
        body_arrays(faces=body().faces + 1),
        Raises("faces", f"expected vertex indices in [0, {len(body().v_template)})"),
    ),
    # ------------------------------------------------------------ snarf.correspondences
    case(
        "snarf-posed-wrong-device",
        lambda: snarf.correspondences(meta(X), A, uniform_weights),
        Raises("posed", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "snarf-bones-wrong-joints",
        lambda: snarf.correspondences(X, A[:, :, :3], uniform_weights),
        Raises("bones", "(B=2, J, 4, 4)"),
    ),
    case(
        "snarf-bones-nan",
        lambda: snarf.correspondences(X, with_nan(A, (0, 0, 0, 0)), uniform_weights),
        Raises("bones", "contains NaN or infinite values"),
    ),
    case(
        "snarf-bones-singular-seed",
        lambda: snarf.correspondences(X, with_nan(A, (1, 4), 0.0), uniform_weights),
        Raises("bones", "expected invertible seed bones, got a singular bone 4 in batch 1"),
    ),
    case(
        "snarf-seeds-float64",
        lambda: snarf.correspondences(
            X, A, uniform_weights, seeds=torch.zeros(2, 10, 9, 3, dtype=F64)
        ),
        Raises("seeds", "expected dtype torch.float32 (that of posed)"),
    ),
    case(
        "snarf-seeds-wrong-points",
        lambda: snarf.correspondences(X, A, uniform_weights, seeds=torch.zeros(2, 4, 9, 3)),
        Raises("seeds", "(B=2, N=10, K, 3)"),
    ),
    case(
        "snarf-seed-bones-out-of-range",
        lambda: snarf.correspondences(X, A, uniform_weights, seed_bones=(0, 24)),
        Raises("seed_bones", "expected indices in [0, 24)"),
    ),
    case(
        "snarf-seed-bones-none",
        lambda: snarf.correspondences(X, A, uniform_weights, seed_bones=()),
        Raises("seed_bones", "expected indices in [0, 24)"),
    ),
    case(
        "snarf-init-unknown",
        lambda: snarf.correspondences(X, A, uniform_weights, init="newton"),
        Raises("init", "expected 'rotation' or 'exact'"),
    ),
    case(
        "snarf-max-steps-negative",
        lambda: snarf.correspondences(X, A, uniform_weights, max_steps=-1),
        Raises("max_steps", "expected >= 0, got -1"),
    ),
    case(
        "snarf-max-steps-fraction",
        lambda: snarf.correspondences(X, A, uniform_weights, max_steps=2.5),
        Raises("max_steps", "expected an integer >= 0"),
    ),
    case(
        "snarf-cvg-thresh-zero",
        lambda: snarf.correspondences(X, A, uniform_weights, cvg_thresh=0.0),
        Raises("cvg_thresh", "expected > 0"),
    ),
    case(
        "snarf-dvg-below-cvg",
        lambda: snarf.correspondences(X, A, uniform_weights, cvg_thresh=0.1, dvg_thresh=0.01),
        Raises("dvg_thresh", "expected > 0.1"),
    ),
    case(
        "snarf-chunk-zero",
        lambda: snarf.correspondences(X, A, uniform_weights, chunk=0),
        Raises("chunk", "expected >= 1"),
    ),
    case(
        "snarf-weights-fn-wrong-bones",
        lambda: snarf.correspondences(X, A, lambda x, b: uniform_weights(x, b)[:, :5]),
        Raises("weights_fn", "expected shape (180, 24), got (180, 5)"),
    ),
    case(
        "snarf-no-points",
        lambda: snarf.correspondences(X[:, :0], A, uniform_weights),
        shapes((2, 0, 9, 3), (2, 0, 9), (2, 0, 9)),
    ),
    case(
        "snarf-empty-batch",
        lambda: snarf.correspondences(X[:0], A[:0], uniform_weights),
        shapes((0, 10, 9, 3), (0, 10, 9), (0, 10, 9)),
    ),
    case(
        "snarf-nan-point-invalid",
        lambda: snarf.correspondences(with_nan(RAND_POINTS[:1], (0, 0, 2)), A[:1], uniform_weights),
        Gives(corr_nan_check),
    ),
    case(
        "snarf-inf-point-invalid",
        lambda: snarf.correspondences(
            with_nan(RAND_POINTS[:1], (0, 0, 2), INF), A[:1], uniform_weights
        ),
        Gives(corr_nan_check),
    ),
    case(
        "snarf-search-max-steps-negative",
        lambda: snarf.SnarfSearch(max_steps=-1)(X, A, uniform_weights),
        Raises("max_steps", "expected >= 0"),
    ),
    case(
        "snarf-unique-valid-not-bool",
        lambda: snarf.unique_candidates(
            snarf.Correspondences(
                torch.zeros(1, 2, 3, 3), torch.ones(1, 2, 3), torch.zeros(1, 2, 3)
            )
        ),
        Raises("corr.valid", "expected an integer or bool tensor"),
    ),
    case(
        "snarf-unique-tol-zero",
        lambda: snarf.unique_candidates(
            snarf.Correspondences(
                torch.zeros(1, 2, 3, 3), torch.ones(1, 2, 3, dtype=torch.bool), torch.zeros(1, 2, 3)
            ),
            tol=0.0,
        ),
        Raises("tol", "expected > 0"),
    ),
    case(
        "snarf-unique-drops-repeats",
        lambda: (
            snarf.unique_candidates(
                snarf.Correspondences(
                    torch.tensor([[[[0.0, 0, 0], [1e-4, 0, 0], [1.0, 0, 0]]]]),
                    torch.ones(1, 1, 3, dtype=torch.bool),
                    torch.zeros(1, 1, 3),
                )
            ).valid
        ),
        holds(lambda valid: valid.tolist() == [[[True, False, True]]]),
    ),
    case(
        "snarf-implicit-posed-wrong-points",
        lambda: snarf.implicit_points(
            snarf.Correspondences(
                torch.zeros(1, 4, 2, 3), torch.ones(1, 4, 2, dtype=torch.bool), torch.zeros(1, 4, 2)
            ),
            torch.zeros(1, 3, 3),
            A[:1],
            uniform_weights,
        ),
        Raises("posed", "(B=1, N=4, 3)"),
    ),
    # ------------------------------------------------------------ broyden
    case(
        "broyden-x0-integer",
        lambda: broyden.broyden(
            lambda x, r: x, torch.zeros(2, 3).long(), torch.eye(3).expand(2, 3, 3)
        ),
        Raises("x0", "floating-point"),
    ),
    case(
        "broyden-J-inv0-wrong-rows",
        lambda: broyden.broyden(lambda x, r: x, torch.zeros(2, 3), torch.eye(3).expand(3, 3, 3)),
        Raises("J_inv0", "(M=2, 3, 3)"),
    ),
    case(
        "broyden-J-inv0-float64",
        lambda: broyden.broyden(
            lambda x, r: x, torch.zeros(2, 3), torch.eye(3, dtype=F64).expand(2, 3, 3)
        ),
        Raises("J_inv0", "expected dtype torch.float32 (that of x0)"),
    ),
    case(
        "broyden-J-inv0-wrong-device",
        lambda: broyden.broyden(
            lambda x, r: x, torch.zeros(2, 3), meta(torch.eye(3).expand(2, 3, 3))
        ),
        Raises("J_inv0", "expected device cpu (that of x0), got meta"),
    ),
    case(
        "broyden-g-wrong-shape",
        lambda: broyden.broyden(
            lambda x, r: x[:, :2], torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3)
        ),
        Raises("g", "expected shape (M=2, 3), got (2, 2)"),
    ),
    case(
        "broyden-max-steps-negative",
        lambda: broyden.broyden(
            lambda x, r: x, torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), max_steps=-1
        ),
        Raises("max_steps", "expected >= 0"),
    ),
    case(
        "broyden-dvg-below-cvg",
        lambda: broyden.broyden(
            lambda x, r: x,
            torch.zeros(2, 3),
            torch.eye(3).expand(2, 3, 3),
            cvg_thresh=1.0,
            dvg_thresh=1.0,
        ),
        Raises("dvg_thresh", "expected > 1.0"),
    ),
    case(
        "broyden-no-rows",
        lambda: broyden.broyden(lambda x, r: x, torch.zeros(0, 3), torch.zeros(0, 3, 3)),
        shapes((0, 3), (0,), (0,), (0,)),
    ),
    case(
        "broyden-nan-start-invalid",
        lambda: broyden.broyden(
            lambda x, r: x - 0.1,
            torch.tensor([[NAN, 0, 0], [0.0, 0, 0]]),
            torch.eye(3).expand(2, 3, 3),
        ),
        Gives(broyden_nan_check),
    ),
    # ------------------------------------------------------------ aggregation
    case(
        "hard_max-valid-not-bool",
        lambda: aggregation.hard_max(torch.zeros(1, 4, 9), torch.ones(1, 4, 9).long()),
        Raises("valid", "expected a bool tensor"),
    ),
    case(
        "soft_blend-valid-not-bool",
        lambda: aggregation.soft_blend(torch.zeros(1, 4, 9), torch.ones(1, 4, 9).long()),
        Raises("valid", "expected a bool tensor"),
    ),
    case(
        "hard_max-values-wrong-shape",
        lambda: aggregation.hard_max(torch.zeros(1, 4), torch.ones(1, 4, dtype=torch.bool)),
        Raises("values", "(B, N, K)"),
    ),
    case(
        "soft_blend-valid-wrong-shape",
        lambda: aggregation.soft_blend(torch.zeros(1, 4, 9), mask(1, 4, 8)),
        Raises("valid", "(B=1, N=4, K=9)"),
    ),
    case(
        "hard_max-valid-wrong-device",
        lambda: aggregation.hard_max(torch.zeros(1, 4, 9), meta(mask(1, 4, 9))),
        Raises("valid", "expected device cpu (that of values), got meta"),
    ),
    case(
        "hard_max-no-candidates",
        lambda: aggregation.hard_max(torch.zeros(1, 4, 0), mask(1, 4, 0)),
        close(torch.full((1, 4), -1e4)),
    ),
    case(
        "soft_blend-no-candidates",
        lambda: aggregation.soft_blend(torch.zeros(1, 4, 0), mask(1, 4, 0)),
        close(torch.full((1, 4), -1e4)),
    ),
    case(
        "hard_max-nan-at-invalid-ignored",
        lambda: aggregation.hard_max(
            torch.tensor([[[0.5, NAN, 2.0]]]), torch.tensor([[[True, False, False]]])
        ),
        close(torch.tensor([[0.5]])),
    ),
    case(
        "soft_blend-nan-at-invalid-ignored",
        lambda: aggregation.soft_blend(
            torch.tensor([[[0.5, NAN, 2.0]]]), torch.tensor([[[True, False, True]]])
        ),
        close(
            aggregation.soft_blend(
                torch.tensor([[[0.5, 2.0]]]), torch.ones(1, 1, 2, dtype=torch.bool)
            )
        ),
    ),
    case(
        "soft_blend-no-valid-candidate",
        lambda: aggregation.soft_blend(
            torch.zeros(1, 2, 3), mask(1, 2, 3, value=False), empty=-7.0
        ),
        close(torch.full((1, 2), -7.0)),
    ),
    # ------------------------------------------------------------ SkinningField, softmax
    case(
        "skinning-cond-given-without-conditioning",
        lambda: SkinningField()(torch.zeros(3, 3), torch.zeros(3, 2)),
        Raises("cond", "this field has no conditioning"),
    ),
    case(
        "skinning-cond-missing",
        lambda: SKIN(torch.zeros(3, 3)),
        Raises("cond", "expected a torch.Tensor of shape (N, 2), got NoneType"),
    ),
    case(
        "skinning-cond-wrong-points",
        lambda: SKIN(torch.zeros(3, 3), torch.zeros(2, 2)),
        Raises("cond", "(N=3, 2)"),
    ),
    case(
        "skinning-cond-wrong-device",
        lambda: SKIN(torch.zeros(3, 3), meta(torch.zeros(3, 2))),
        Raises("cond", "expected device cpu (that of x), got meta"),
    ),
    case(
        "skinning-x-float64",
        lambda: SKIN24(torch.zeros(3, 3, dtype=F64)),
        Raises("x", "expected dtype torch.float32 (that of the network's weights)"),
    ),
    case(
        "skinning-x-wrong-device",
        lambda: SKIN24(meta(torch.zeros(3, 3))),
        Raises("x", "expected device cpu (that of the network's weights), got meta"),
    ),
    case(
        "skinning-x-integer",
        lambda: SKIN24(torch.zeros(3, 3, dtype=torch.long)),
        Raises("x", "floating-point"),
    ),
    case("skinning-x-wrong-shape", lambda: SKIN24(torch.zeros(3, 2)), Raises("x", "(N, 3)")),
    case("skinning-no-points", lambda: SKIN24(torch.zeros(0, 3)), shapes((0, 24))),
    case(
        "softmax-logits-wrong-count", lambda: SOFTMAX(torch.zeros(5, 2)), Raises("logits", "(N, 3)")
    ),
    case(
        "softmax-extreme-logits-still-normalised",
        lambda: SOFTMAX(torch.tensor([[1e4, -1e4, 1e4], [-1e4, 1e4, -1e4]])),
        close(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])),
    ),
    case(
        "fit_to_body-weights-unnormalised",
        lambda: fit_to_body(SKIN24, TRI, FACE, torch.ones(3, 24), steps=1),
        Raises("weights", "summing to 1 over the bones, got a sum of 24"),
    ),
    case(
        "fit_to_body-faces-out-of-range",
        lambda: fit_to_body(SKIN24, TRI, FACE + 1, torch.full((3, 24), 1 / 24), steps=1),
        Raises("faces", "expected vertex indices in [0, 3), got 1 to 3"),
    ),
    case(
        "fit_to_body-steps-negative",
        lambda: fit_to_body(SKIN24, TRI, FACE, torch.full((3, 24), 1 / 24), steps=-1),
        Raises("steps", "expected >= 0"),
    ),
    # ------------------------------------------------------------ VertexWeights
    case(
        "vertex_weights-k-too-large",
        lambda: VertexWeights(torch.rand(4, 3), torch.full((4, 2), 0.5), k=5),
        Raises("k", "expected 1 <= k <= 4, got 5"),
    ),
    case(
        "vertex_weights-weights-unnormalised",
        lambda: VertexWeights(torch.rand(4, 3), torch.ones(4, 2), k=2),
        Raises("weights", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "vertex_weights-vertices-nan",
        lambda: VertexWeights(with_nan(torch.rand(4, 3), (0, 0)), torch.full((4, 2), 0.5), k=2),
        Raises("vertices", "contains NaN or infinite values"),
    ),
    case("vertex_weights-x-wrong-shape", lambda: VW(torch.zeros(2, 2)), Raises("x", "(N, 3)")),
    case("vertex_weights-no-points", lambda: VW(torch.zeros(0, 3)), shapes((0, 4))),
    case(
        "vertex_weights-nan-point-alone",
        lambda: VW(torch.tensor([[0.5, 0.5, 0.5], [NAN, 0, 0]])),
        nan_row_check(VW, torch.tensor([[0.5, 0.5, 0.5], [NAN, 0, 0]]), 1),
    ),
    case(
        "vertex_weights-x-float64-gives-float64",
        lambda: VW(torch.rand(3, 3, dtype=F64)).dtype,
        holds(lambda dtype: dtype == F64),
    ),
    # ------------------------------------------------------------ WeightGrid, LearnedWeightGrid
    case(
        "weight_grid-lo-above-hi",
        lambda: WeightGrid(TOY_GRID.grid, HI, LO),
        Raises("lo, hi", "expected lo < hi on every axis"),
    ),
    case(
        "weight_grid-lo-nan",
        lambda: WeightGrid(TOY_GRID.grid, with_nan(LO, 1), HI),
        Raises("lo", "contains NaN or infinite values"),
    ),
    case(
        "weight_grid-one-node",
        lambda: WeightGrid(TOY_GRID.grid[:, :, :1], LO, HI),
        Raises("grid", "expected at least 2 nodes per axis"),
    ),
    case(
        "weight_grid-unnormalised",
        lambda: WeightGrid(2 * TOY_GRID.grid, LO, HI),
        Raises("grid", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "weight_grid-grid-wrong-shape",
        lambda: WeightGrid(TOY_GRID.grid[0], LO, HI),
        Raises("grid", "(G, J, D, H, W)"),
    ),
    case(
        "weight_grid-batch-missing",
        lambda: GRID2(torch.zeros(2, 3)),
        Raises("batch", "this grid holds 2 sets of weights"),
    ),
    case(
        "weight_grid-batch-out-of-range",
        lambda: GRID2(torch.zeros(2, 3), torch.tensor([0, 5])),
        Raises("batch", "expected grid indices in [0, 2), got 0 to 5"),
    ),
    case(
        "weight_grid-batch-wrong-length",
        lambda: GRID2(torch.zeros(2, 3), torch.tensor([0])),
        Raises("batch", "expected shape (2), got (1)"),
    ),
    case(
        "weight_grid-batch-float",
        lambda: GRID2(torch.zeros(2, 3), torch.zeros(2)),
        Raises("batch", "expected an integer or bool tensor"),
    ),
    case(
        "weight_grid-nan-point-reads-valid-weights",
        lambda: TOY_GRID(torch.tensor([[NAN, 0, 0], [0, INF, 0]])),
        holds(lambda w: torch.isfinite(w).all() and torch.allclose(w.sum(1), torch.ones(2))),
    ),
    case(
        "weight_grid-nodes-resolution-one",
        lambda: WeightGrid.nodes(LO, HI, (1, 4, 4)),
        Raises("resolution", "expected 3 node counts (D, H, W), each >= 2"),
    ),
    case(
        "weight_grid-from-body-resolution-two-axes",
        lambda: WeightGrid.from_body(torch.rand(4, 3), torch.full((4, 2), 0.5), 2, (4, 4)),
        Raises("resolution", "expected 3 node counts"),
    ),
    case(
        "learned_grid-resolution-one",
        lambda: LearnedWeightGrid(LO, HI, 2, (2, 1, 2)),
        Raises("resolution", "each >= 2, got (2, 1, 2)"),
    ),
    case(
        "learned_grid-lo-above-hi",
        lambda: LearnedWeightGrid(HI, LO, 2, (2, 2, 2)),
        Raises("lo, hi", "expected lo < hi"),
    ),
    case(
        "learned_grid-no-bones",
        lambda: LearnedWeightGrid(LO, HI, 0, (2, 2, 2)),
        Raises("num_bones", "expected >= 1"),
    ),
    # ------------------------------------------------------------ fast_snarf
    case(
        "fast-transform-bones-wrong-joints",
        lambda: fast_snarf.transform_grid(TOY_GRID, torch.eye(4).expand(1, 3, 4, 4)),
        Raises("bones", "(B, J=2, 4, 4)"),
    ),
    case(
        "fast-transform-bones-wrong-device",
        lambda: fast_snarf.transform_grid(TOY_GRID, meta(TOY_BONES)),
        Raises("bones", "expected device cpu (that of the weight grid), got meta"),
    ),
    case(
        "fast-transform-bones-float64",
        lambda: fast_snarf.transform_grid(TOY_GRID, TOY_BONES.double()),
        Raises("bones", "expected dtype torch.float32 (that of the weight grid)"),
    ),
    case(
        "fast-transform-grids-for-another-batch",
        lambda: fast_snarf.transform_grid(
            WeightGrid(TOY_GRID.grid.expand(2, -1, -1, -1, -1), LO, HI),
            TOY_BONES.expand(3, -1, -1, -1),
        ),
        Raises("weights", "expected 1 grid or one per batch element (3), got 2"),
    ),
    case(
        "fast-lookup-x-wrong-batch",
        lambda: fast_snarf.lookup(TOY_T, torch.zeros(2, 4, 3)),
        Raises("x", "(1, M, 3)"),
    ),
    case(
        "fast-lookup-x-wrong-device",
        lambda: fast_snarf.lookup(TOY_T, meta(torch.zeros(1, 4, 3))),
        Raises("x", "expected device cpu (that of transforms.values), got meta"),
    ),
    case(
        "fast-lookup-x-float64",
        lambda: fast_snarf.lookup(TOY_T, torch.zeros(1, 4, 3, dtype=F64)),
        Raises("x", "expected dtype torch.float32 (that of transforms.values)"),
    ),
    case(
        "fast-search-steps-negative",
        search(torch.zeros(1, 2, 3), steps=-1),
        Raises("steps", "expected >= 0, got -1"),
    ),
    case(
        "fast-search-thresholds-out-of-order",
        search(torch.zeros(1, 2, 3), cvg_thresh=1.0),
        Raises("polish, cvg_thresh, dvg_thresh", "expected 0 < polish <= cvg_thresh < dvg_thresh"),
    ),
    case(
        "fast-search-seeds-wrong-points",
        search(torch.zeros(1, 2, 3), torch.zeros(1, 3, 1, 3)),
        Raises("seeds", "(B=1, N=2, K, 3)"),
    ),
    case(
        "fast-search-seeds-wrong-device",
        search(torch.zeros(1, 2, 3), meta(torch.zeros(1, 2, 1, 3))),
        Raises("seeds", "expected device cpu (that of posed), got meta"),
    ),
    case(
        "fast-search-no-points",
        search(torch.zeros(1, 0, 3)),
        shapes((1, 0, 1, 3), (1, 0, 1), (1, 0, 1), (1, 0, 1, 3, 3), (1, 0, 1)),
    ),
    case(
        "fast-search-nan-point-invalid",
        search(torch.tensor([[[NAN, 0, 0], [0.1, 0.2, 0.0]]])),
        Gives(fast_nan_check),
    ),
    case(
        "fast-search-inf-seed-invalid",
        search(
            torch.tensor([[[0.3, 0, 0], [0.1, 0.2, 0.0]]]),
            torch.tensor([[[[INF, 0, 0]], [[0.1, 0.2, 0.0]]]]),
        ),
        Gives(fast_nan_check),
    ),
    case(
        "fast-inverse3-singular-and-nan-give-identity",
        lambda: fast_snarf.inverse3(
            torch.stack([torch.zeros(3, 3), torch.full((3, 3), NAN), 2 * torch.eye(3)])
        ),
        close(torch.stack([torch.eye(3), torch.eye(3), torch.eye(3) / 2])),
    ),
    case(
        "fast-implicit-jacobian-unknown",
        lambda: fast_snarf.implicit_points(None, None, TOY_T, jacobian="inverse"),
        Raises("jacobian", "expected 'broyden' or 'exact'"),
    ),
    case(
        "fast-deformer-jacobian-unknown",
        lambda: fast_snarf.FastSnarf(jacobian="inverse"),
        Raises("jacobian", "expected 'broyden' or 'exact'"),
    ),
    case(
        "fast-deformer-weights-fn-without-box",
        lambda: fast_snarf.FastSnarf(compile=False)(X, A, uniform_weights),
        Raises("box", "needs the box (lo, hi)"),
    ),
    case(
        "fast-deformer-posed-wrong-device",
        lambda: fast_snarf.FastSnarf(seed_bones=(0,), compile=False)(
            meta(torch.zeros(1, 2, 3)), TOY_BONES, TOY_GRID
        ),
        Raises("posed", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "fast-deformer-steps-negative",
        lambda: fast_snarf.FastSnarf(seed_bones=(0,), steps=-1, compile=False)(
            torch.zeros(1, 2, 3), TOY_BONES, TOY_GRID
        ),
        Raises("steps", "expected >= 0"),
    ),
    case(
        "fast-deformer-no-points",
        lambda: fast_snarf.FastSnarf(seed_bones=(0, 1), compile=False)(
            torch.zeros(1, 0, 3), TOY_BONES, TOY_GRID
        )[1],
        shapes((1, 0, 2, 3)),
    ),
    # ------------------------------------------------------------ sampling
    case(
        "near_surface-n-negative",
        lambda: sampling.near_surface_points(SURFACE, -1),
        Raises("n", "expected a number of points (int >= 0), got -1"),
    ),
    case(
        "near_surface-n-fraction",
        lambda: sampling.near_surface_points(SURFACE, 2.5),
        Raises("n", "expected a number of points"),
    ),
    case(
        "near_surface-no-surface",
        lambda: sampling.near_surface_points(SURFACE[:0], 3),
        Raises("surface", "expected at least one point"),
    ),
    case(
        "near_surface-sigma-negative",
        lambda: sampling.near_surface_points(SURFACE, 3, sigma=-1),
        Raises("sigma", "expected >= 0, got -1"),
    ),
    case(
        "near_surface-surface-integer",
        lambda: sampling.near_surface_points(SURFACE.long(), 3),
        Raises("surface", "floating-point"),
    ),
    case("near_surface-none", lambda: sampling.near_surface_points(SURFACE, 0), shapes((0, 3))),
    case(
        "near_surface-sigma-zero-are-surface-points",
        lambda: sampling.near_surface_points(SURFACE[:1], 4, sigma=0.0),
        close(SURFACE[:1].expand(4, 3)),
    ),
    case(
        "box-bounds-flipped",
        lambda: sampling.box_points(BOUNDS.flip(0), 3),
        Raises("bounds", "expected min <= max on every axis"),
    ),
    case(
        "box-bounds-nan",
        lambda: sampling.box_points(with_nan(BOUNDS, (1, 1)), 3),
        Raises("bounds", "contains NaN or infinite values"),
    ),
    case(
        "box-bounds-wrong-shape",
        lambda: sampling.box_points(BOUNDS.T, 3),
        Raises("bounds", "expected shape (2, 3), got (3, 2)"),
    ),
    case("box-none", lambda: sampling.box_points(BOUNDS, 0), shapes((0, 3))),
    case(
        "training_points-none", lambda: sampling.training_points(SURFACE, BOUNDS, 0), shapes((0, 3))
    ),
    case(
        "scans-frame-out-of-range",
        scans(frames=torch.tensor([0, 3])),
        Raises("frames", "expected scan indices in [0, 2), got 0 to 3"),
    ),
    case(
        "scans-frame-negative",
        scans(frames=torch.tensor([-1, 0])),
        Raises("frames", "expected scan indices in [0, 2), got -1 to 0"),
    ),
    case(
        "scans-frames-bool",
        scans(frames=torch.tensor([True, False])),
        Raises("frames", "expected an integer tensor of scan indices"),
    ),
    case(
        "scans-frames-float",
        scans(frames=torch.tensor([0.0, 1.0])),
        Raises("frames", "expected an integer or bool tensor"),
    ),
    case(
        "scans-no-stored-points",
        scans(near=torch.rand(2, 0, 3), near_inside=torch.ones(2, 0, dtype=torch.bool)),
        Raises("near, box", "expected at least one stored point per scan"),
    ),
    case(
        "scans-labels-wrong-shape",
        scans(near_inside=torch.ones(2, 4, dtype=torch.bool)),
        Raises("near_inside", "(T=2, P=5)"),
    ),
    case(
        "scans-labels-wrong-device",
        scans(near_inside=meta(torch.ones(2, 5, dtype=torch.bool))),
        Raises("near_inside", "expected device cpu (that of near), got meta"),
    ),
    case(
        "scans-no-frames", scans(frames=torch.zeros(0, dtype=torch.long)), shapes((0, 9, 3), (0, 9))
    ),
    # ------------------------------------------------------------ meshing
    case(
        "grid_points-resolution-zero",
        lambda: meshing.grid_points(BOUNDS, 0),
        Raises("resolution", "expected >= 1, got 0"),
    ),
    case(
        "grid_points-resolution-fraction",
        lambda: meshing.grid_points(BOUNDS, 2.5),
        Raises("resolution", "expected an integer >= 1"),
    ),
    case(
        "grid_points-bounds-flat",
        lambda: meshing.grid_points(torch.zeros(2, 3), 2),
        Raises("bounds", "expected min < max on every axis"),
    ),
    case(
        "grid_points-bounds-wrong-shape",
        lambda: meshing.grid_points(torch.zeros(3), 2),
        Raises("bounds", "expected shape (2, 3)"),
    ),
    case(
        "dense-field-not-one-value-per-point",
        lambda: meshing.dense_grid(lambda x: x, BOUNDS, 2),
        Raises("field", "expected one value per point, got shape (27, 3) for 27 points"),
    ),
    case(
        "dense-chunk-zero",
        lambda: meshing.dense_grid(SPHERE, BOUNDS, 2, chunk=0),
        Raises("chunk", "expected >= 1"),
    ),
    case(
        "active-values-not-cubic",
        lambda: meshing.active_cells(torch.zeros(3, 3, 4)),
        Raises("values", "(R1, R1, R1)"),
    ),
    case(
        "active-one-node",
        lambda: meshing.active_cells(torch.zeros(1, 1, 1)),
        Raises("values", "expected at least 2 nodes per axis"),
    ),
    case(
        "mise-not-power-of-two",
        lambda: meshing.mise(SPHERE, BOUNDS, 12, 8),
        Raises("resolution / initial", "expected a power of two"),
    ),
    case(
        "mise-margin-negative",
        lambda: meshing.mise(SPHERE, BOUNDS, 8, 4, margin=-1),
        Raises("margin", "expected >= 0"),
    ),
    case(
        "marching-nan-value",
        lambda: meshing.marching_cubes(with_nan(torch.zeros(3, 3, 3), (1, 1, 1)), BOUNDS),
        Raises("values", "contains NaN or infinite values"),
    ),
    case(
        "marching-constant-grid-is-empty",
        lambda: meshing.marching_cubes(torch.ones(3, 3, 3), BOUNDS),
        holds(lambda mesh: mesh[0].shape == (0, 3) and mesh[1].shape == (0, 3)),
    ),
    case(
        "marching-level-outside-values-is-empty",
        lambda: meshing.marching_cubes(torch.rand(3, 3, 3), BOUNDS, level=2.0),
        holds(lambda mesh: mesh[1].shape == (0, 3)),
    ),
    case(
        "largest-faces-out-of-range",
        lambda: meshing.largest_component(TRI_V, TRI_F + 1),
        Raises("faces", "expected vertex indices in [0, 7), got 1 to 7"),
    ),
    case(
        "largest-faces-negative",
        lambda: meshing.largest_component(TRI_V, TRI_F - 1),
        Raises("faces", "expected vertex indices in [0, 7), got -1"),
    ),
    case(
        "largest-faces-float",
        lambda: meshing.largest_component(TRI_V, TRI_F.astype(float)),
        Raises("faces", "expected integer vertex indices"),
    ),
    case(
        "largest-faces-wrong-shape",
        lambda: meshing.largest_component(TRI_V, TRI_F[:, :2]),
        Raises("faces", "expected shape (F, 3)"),
    ),
    case(
        "largest-no-faces",
        lambda: meshing.largest_component(TRI_V, TRI_F[:0]),
        holds(lambda got: got[0] is TRI_V and len(got[1]) == 0),
    ),
    case(
        "largest-keeps-the-bigger-piece",
        lambda: meshing.largest_component(TRI_V, TRI_F),
        Gives(two_components_check),
    ),
    case(
        "extract-method-unknown",
        lambda: meshing.extract_mesh(SPHERE, BOUNDS, 4, "marching"),
        Raises("method", "expected 'mise' or 'dense'"),
    ),
    case(
        "extract-nothing-inside-is-empty",
        lambda: meshing.extract_mesh(lambda x: -x.norm(dim=-1) - 1, BOUNDS, 4, "dense"),
        holds(lambda mesh: mesh.vertices.shape == (0, 3) and mesh.evaluations == 125),
    ),
    case(
        "normals-points-wrong-shape",
        lambda: meshing.field_normals(SPHERE, torch.zeros(2, 2)),
        Raises("points", "(N, 3)"),
    ),
    case(
        "normals-no-points",
        lambda: meshing.field_normals(SPHERE, torch.zeros(0, 3)),
        shapes((0, 3)),
    ),
    case(
        "normals-constant-field-gives-zero",
        lambda: meshing.field_normals(lambda x: torch.zeros(len(x)), torch.rand(2, 3)),
        close(torch.zeros(2, 3)),
    ),
    case(
        "normals-chunk-zero",
        lambda: meshing.field_normals(SPHERE, torch.rand(2, 3), chunk=0),
        Raises("chunk", "expected >= 1"),
    ),
    # ------------------------------------------------------------ metrics
    case(
        "iou-shapes-differ",
        lambda: metrics.iou(torch.ones(3, dtype=torch.bool), torch.ones(4, dtype=torch.bool)),
        Raises("predicted", "expected the shape of target (4,)"),
    ),
    case(
        "iou-float-mask",
        lambda: metrics.iou(torch.ones(3), torch.ones(3, dtype=torch.bool)),
        Raises("predicted", "expected an integer or bool tensor"),
    ),
    case(
        "iou-nothing-inside-either",
        lambda: metrics.iou(torch.zeros(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool)),
        close(1.0),
    ),
    case(
        "iou-empty-masks",
        lambda: metrics.iou(torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.bool)),
        close(1.0),
    ),
    case(
        "nearest-no-reference",
        lambda: metrics.nearest(PTS, PTS[:0]),
        Raises("reference", "expected at least one point"),
    ),
    case(
        "nearest-points-wrong-device",
        lambda: metrics.nearest(meta(PTS), PTS),
        Raises("points", "expected device cpu (that of reference), got meta"),
    ),
    case(
        "nearest-points-float64",
        lambda: metrics.nearest(PTS.double(), PTS),
        Raises("points", "expected dtype torch.float32 (that of reference)"),
    ),
    case(
        "nearest-points-nan",
        lambda: metrics.nearest(with_nan(PTS, (2, 0)), PTS),
        Raises("points", "contains NaN or infinite values"),
    ),
    case(
        "nearest-reference-inf",
        lambda: metrics.nearest(PTS, with_nan(PTS, (2, 0), INF)),
        Raises("reference", "contains NaN or infinite values"),
    ),
    case(
        "nearest-chunk-zero",
        lambda: metrics.nearest(PTS, PTS, chunk=0),
        Raises("chunk", "expected >= 1"),
    ),
    case("nearest-no-points", lambda: metrics.nearest(PTS[:0], PTS), shapes((0,), (0,))),
    case(
        "surface-no-points",
        lambda: metrics.surface_distances(PTS[:0], UNIT[:0], PTS, UNIT),
        Raises("points_a", "expected at least one point"),
    ),
    case(
        "surface-normals-not-unit",
        lambda: metrics.surface_distances(PTS, 3 * UNIT, PTS, UNIT),
        Raises("normals_a", "expected unit vectors, got lengths from 3 to 3"),
    ),
    case(
        "surface-normals-wrong-count",
        lambda: metrics.surface_distances(PTS, UNIT, PTS, UNIT[:4]),
        Raises("normals_b", "(M=5, 3)"),
    ),
    case(
        "surface-points-nan",
        lambda: metrics.surface_distances(PTS, UNIT, with_nan(PTS, 1), UNIT),
        Raises("points_b", "contains NaN or infinite values"),
    ),
    case(
        "surface-points-wrong-device",
        lambda: metrics.surface_distances(PTS, UNIT, meta(PTS), UNIT),
        Raises("points_b", "expected device cpu (that of points_a), got meta"),
    ),
    case(
        "surface-threshold-zero",
        lambda: metrics.surface_distances(PTS, UNIT, PTS, UNIT, 0.0),
        Raises("threshold", "expected > 0"),
    ),
    case(
        "mesh-empty",
        lambda: metrics.mesh_distances(trimesh_of(TRI_V, TRI_F[:0]), trimesh_box(), 10),
        Raises("mesh_a", "expected a non-empty trimesh.Trimesh"),
    ),
    case(
        "mesh-not-a-mesh",
        lambda: metrics.mesh_distances(trimesh_box(), (TRI_V, TRI_F), 10),
        Raises("mesh_b", "expected a non-empty trimesh.Trimesh"),
    ),
    case(
        "mesh-zero-area-faces",
        lambda: metrics.mesh_distances(
            trimesh_of([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]), trimesh_box(), 10
        ),
        Raises("mesh_a", "expected a positive, finite surface area, got 0"),
    ),
    case(
        "mesh-nan-vertex",
        lambda: metrics.mesh_distances(
            trimesh_box(), trimesh_of([[0, 0, 0], [1, 0, 0], [NAN, 1, 0]], [[0, 1, 2]]), 10
        ),
        Raises("mesh_b", "expected a positive, finite surface area, got nan"),
    ),
    case(
        "mesh-samples-zero",
        lambda: metrics.mesh_distances(trimesh_box(), trimesh_box(), 0),
        Raises("samples", "expected >= 1"),
    ),
    # ------------------------------------------------------------ frechet
    case(
        "frechet-nan",
        lambda: frechet.frechet_distance(with_nan(FEATURES, (0, 0)), FEATURES),
        Raises("a", "contains NaN or infinite values"),
    ),
    case(
        "frechet-features-differ",
        lambda: frechet.frechet_distance(FEATURES, FEATURES[:, :3]),
        Raises("b", "(M, D=4)"),
    ),
    case(
        "frechet-one-sample",
        lambda: frechet.frechet_distance(FEATURES[:1], FEATURES),
        Raises("a, b", "expected at least 2 samples each, got 1 and 6"),
    ),
    case(
        "frechet-wrong-device",
        lambda: frechet.frechet_distance(FEATURES, meta(FEATURES)),
        Raises("b", "expected device cpu (that of a), got meta"),
    ),
    case(
        "frechet-same-set-is-zero",
        lambda: frechet.frechet_distance(FEATURES, FEATURES),
        close(0.0, atol=1e-9),
    ),
    case(
        "frechet-float32-computed-in-float64",
        lambda: frechet.frechet_distance(FEATURES, FEATURES.flip(0)[:4].float()),
        close(frechet.frechet_distance(FEATURES, FEATURES.flip(0)[:4].float().double()), atol=0),
    ),
    case(
        "features-two-channels",
        lambda: frechet.FeatureNet()(torch.zeros(1, 2, 32, 32)),
        Raises("images", "(B, 3, H, W)"),
    ),
    case(
        "features-float64",
        lambda: frechet.FeatureNet()(torch.zeros(1, 3, 32, 32, dtype=F64)),
        Raises("images", "expected dtype torch.float32 (that of the network's weights)"),
    ),
    case(
        "features-wrong-device",
        lambda: frechet.FeatureNet()(meta(torch.zeros(1, 3, 32, 32))),
        Raises("images", "expected device cpu (that of the network's weights), got meta"),
    ),
    case(
        "features-too-small-for-a-std",
        lambda: frechet.FeatureNet()(torch.rand(1, 3, 16, 16)),
        Raises("images", "expected enough pixels for 4 stride-2 layers to leave at least 2"),
    ),
    case(
        "features-no-images",
        lambda: frechet.FeatureNet()(torch.zeros(0, 3, 32, 32)),
        shapes((0, 352)),
    ),
    # ------------------------------------------------------------ volume rendering
    case(
        "stratified-one-sample",
        lambda: vr.stratified_depths(torch.zeros(2), torch.ones(2), 1),
        Raises("n", "expected >= 2"),
    ),
    case(
        "stratified-far-before-near",
        lambda: vr.stratified_depths(torch.ones(2), torch.zeros(2), 4),
        Raises("far", "expected far >= near on every ray"),
    ),
    case(
        "stratified-far-wrong-device",
        lambda: vr.stratified_depths(torch.zeros(2), meta(torch.ones(2)), 4),
        Raises("far", "expected device cpu (that of near), got meta"),
    ),
    case(
        "stratified-near-nan",
        lambda: vr.stratified_depths(torch.tensor([NAN, 0]), torch.ones(2), 4),
        Raises("near", "contains NaN or infinite values"),
    ),
    case(
        "stratified-no-rays",
        lambda: vr.stratified_depths(torch.zeros(0), torch.zeros(0), 4),
        shapes((0, 4)),
    ),
    case(
        "stratified-missed-ray-stays-at-near",
        lambda: vr.stratified_depths(torch.full((2,), 0.5), torch.full((2,), 0.5), 4),
        close(torch.full((2, 4), 0.5)),
    ),
    case(
        "composite-unsorted",
        lambda: vr.composite(DEPTHS.flip(1), DEPTHS, torch.ones(2, 4, 1)),
        Raises("depths", "expected sorted along each ray"),
    ),
    case(
        "composite-one-sample",
        lambda: vr.composite(DEPTHS[:, :1], DEPTHS[:, :1], torch.ones(2, 1, 1)),
        Raises("depths", "expected at least 2 samples per ray"),
    ),
    case(
        "composite-negative-density",
        lambda: vr.composite(DEPTHS, -torch.ones(2, 4), torch.ones(2, 4, 1)),
        Raises("density", "expected >= 0, got -1"),
    ),
    case(
        "composite-nan-density",
        lambda: vr.composite(DEPTHS, with_nan(DEPTHS, (0, 2)), torch.ones(2, 4, 1)),
        Raises("density", "contains NaN or infinite values"),
    ),
    case(
        "composite-density-wrong-device",
        lambda: vr.composite(DEPTHS, meta(DEPTHS), torch.ones(2, 4, 1)),
        Raises("density", "expected device cpu (that of depths), got meta"),
    ),
    case(
        "composite-values-wrong-samples",
        lambda: vr.composite(DEPTHS, DEPTHS, torch.ones(2, 3, 1)),
        Raises("values", "(R=2, N=4, C)"),
    ),
    case(
        "composite-no-rays",
        lambda: vr.composite(DEPTHS[:0], DEPTHS[:0], torch.ones(0, 4, 1)),
        shapes((0, 1), (0,), (0,), (0, 3)),
    ),
    case(
        "composite-empty-space",
        lambda: vr.composite(DEPTHS, torch.zeros(2, 4), torch.zeros(2, 4, 1), True),
        holds(
            lambda c: (
                torch.equal(c.opacity, torch.zeros(2))  # nothing seen,
                and torch.equal(c.depth, DEPTHS[:, -1])  # the far end,
                and torch.equal(c.values, torch.ones(2, 1))
            )
        ),
    ),  # white
    case(
        "pdf-negative-weights",
        lambda: vr.sample_pdf(DEPTHS, -torch.ones(2, 3), 5),
        Raises("weights", "expected >= 0, got -1"),
    ),
    case(
        "pdf-unsorted-bins",
        lambda: vr.sample_pdf(DEPTHS.flip(1), torch.ones(2, 3), 5),
        Raises("bins", "expected sorted along each ray"),
    ),
    case(
        "pdf-no-intervals",
        lambda: vr.sample_pdf(DEPTHS[:, :1], torch.zeros(2, 0), 5),
        Raises("weights", "expected at least one interval per ray"),
    ),
    case(
        "pdf-bins-wrong-count",
        lambda: vr.sample_pdf(DEPTHS, torch.ones(2, 2), 5),
        Raises("bins", "(R=2, 3)"),
    ),
    case(
        "pdf-n-negative",
        lambda: vr.sample_pdf(DEPTHS, torch.ones(2, 3), -1),
        Raises("n", "expected >= 0"),
    ),
    case(
        "pdf-weights-wrong-device",
        lambda: vr.sample_pdf(DEPTHS, meta(torch.ones(2, 3)), 5),
        Raises("weights", "expected device cpu (that of bins), got meta"),
    ),
    case(
        "pdf-zero-weights-stay-in-the-bins",
        lambda: vr.sample_pdf(DEPTHS, torch.zeros(2, 3), 50),
        Gives(pdf_uniform_check),
    ),
    case("pdf-no-samples", lambda: vr.sample_pdf(DEPTHS, torch.ones(2, 3), 0), shapes((2, 0))),
    case(
        "importance-weights-wrong-count",
        lambda: vr.importance_depths(DEPTHS, torch.ones(2, 4), 5),
        Raises("weights", "(R=2, 3)"),
    ),
    case("render-coarse-one", render(coarse=1), Raises("coarse", "expected >= 2")),
    case("render-fine-negative", render(fine=-1), Raises("fine", "expected >= 0")),
    case(
        "render-directions-wrong-rays",
        render(directions=DOWN[:1]),
        Raises("directions", "(R=2, 3)"),
    ),
    case("render-near-wrong-rays", render(near=torch.ones(3)), Raises("near", "(R=2)")),
    case(
        "render-directions-wrong-device",
        render(directions=meta(DOWN)),
        Raises("directions", "expected device cpu (that of origins), got meta"),
    ),
    case(
        "render-field-density-wrong-shape",
        render(field=lambda x: (torch.ones(len(x), 1), torch.ones(len(x), 2))),
        Raises("field (density)", "expected shape (8), got (8, 1)"),
    ),
    case(
        "render-keep-float",
        render(keep=lambda x: torch.ones(len(x))),
        Raises("keep", "expected an integer or bool tensor"),
    ),
    case(
        "render-keep-integer",
        render(keep=lambda x: torch.ones(len(x), dtype=torch.long)),
        Raises("keep", "expected a bool mask"),
    ),
    case(
        "render-no-rays",
        render(origins=ORIGINS[:0], directions=DOWN[:0], near=torch.ones(0), far=torch.ones(0)),
        holds(lambda r: r.composite.values.shape == (0, 2)),
    ),
    case(
        "render-no-fine-samples",
        render(fine=0),
        holds(lambda r: r.composite.values.shape == (2, 2) and r.evaluations == 8),
    ),
    case(
        "render-nothing-kept",
        render(keep=lambda x: torch.zeros(len(x), dtype=torch.bool)),
        Gives(empty_render_check),
    ),
    # ------------------------------------------------------------ triplanes
    case(
        "triplane-planes-not-square",
        lambda: triplane.sample_triplanes(torch.zeros(1, 3, 2, 4, 5), torch.zeros(1, 2, 3), 1.0),
        Raises("planes", "(B, 3, C, R, R)"),
    ),
    case(
        "triplane-x-wrong-batch",
        lambda: triplane.sample_triplanes(PLANES, torch.zeros(2, 2, 3), 1.0),
        Raises("x", "(B=1, N, 3)"),
    ),
    case(
        "triplane-box-zero",
        lambda: triplane.sample_triplanes(PLANES, torch.zeros(1, 2, 3), 0.0),
        Raises("box", "expected > 0"),
    ),
    case(
        "triplane-x-float64",
        lambda: triplane.sample_triplanes(PLANES, torch.zeros(1, 2, 3, dtype=F64), 1.0),
        Raises("x", "expected dtype torch.float32 (that of planes)"),
    ),
    case(
        "triplane-x-wrong-device",
        lambda: triplane.sample_triplanes(PLANES, meta(torch.zeros(1, 2, 3)), 1.0),
        Raises("x", "expected device cpu (that of planes), got meta"),
    ),
    case(
        "triplane-no-points",
        lambda: triplane.sample_triplanes(PLANES, torch.zeros(1, 0, 3), 1.0),
        shapes((1, 0, 2)),
    ),
    case(
        "triplane-empty-batch",
        lambda: triplane.sample_triplanes(PLANES[:0], torch.zeros(0, 5, 3), 1.0),
        shapes((0, 5, 2)),
    ),
    case(
        "triplane-outside-reads-zero",
        lambda: triplane.sample_triplanes(PLANES, torch.full((1, 1, 3), 5.0), 1.0),
        close(torch.zeros(1, 1, 2)),
    ),
    case(
        "triplane-nan-point-alone",
        lambda: triplane.sample_triplanes(
            PLANES, torch.tensor([[[NAN, 0, 0], [0.1, 0.2, 0.0]]]), 1.0
        ),
        Gives(triplane_nan_check),
    ),
    case(
        "decoder-features-wrong-channels",
        lambda: triplane.TriplaneDecoder(2, 3, 8)(torch.zeros(4, 3)),
        Raises("features", "(..., 2)"),
    ),
    case(
        "decoder-features-float64",
        lambda: triplane.TriplaneDecoder(2, 3, 8)(torch.zeros(4, 2, dtype=F64)),
        Raises("features", "expected dtype torch.float32 (that of the decoder's weights)"),
    ),
    case(
        "eikonal-wrong-shape",
        lambda: triplane.eikonal_loss(torch.zeros(4, 2)),
        Raises("gradients", "(..., 3)"),
    ),
    case(
        "eikonal-no-gradients-is-zero",
        lambda: triplane.eikonal_loss(torch.zeros(0, 3)),
        close(torch.tensor(0.0)),
    ),
    # ------------------------------------------------------------ raymarch
    case(
        "raymarch-one-step",
        lambda: raymarch.raymarch(SPHERE, ORIGINS, DOWN, 0.0, 4.0, steps=1),
        Raises("steps, secant, near, far", "expected >= 2, >= 0, near < far"),
    ),
    case(
        "raymarch-near-after-far",
        lambda: raymarch.raymarch(SPHERE, ORIGINS, DOWN, 4.0, 1.0),
        Raises("steps, secant, near, far", "near < far"),
    ),
    case(
        "raymarch-chunk-zero",
        lambda: raymarch.raymarch(SPHERE, ORIGINS, DOWN, 0.0, 4.0, chunk=0),
        Raises("chunk", "expected >= 1"),
    ),
    case(
        "raymarch-directions-wrong-device",
        lambda: raymarch.raymarch(SPHERE, ORIGINS, meta(DOWN), 0.0, 4.0),
        Raises("directions", "expected device cpu (that of origins), got meta"),
    ),
    case(
        "raymarch-directions-wrong-rays",
        lambda: raymarch.raymarch(SPHERE, ORIGINS, DOWN[:1], 0.0, 4.0),
        Raises("directions", "(R=2, 3)"),
    ),
    case(
        "raymarch-occupancy-not-one-per-point",
        lambda: raymarch.raymarch(lambda x: x, ORIGINS, DOWN, 0.0, 4.0),
        Raises("occupancy", "expected one logit per point"),
    ),
    case(
        "raymarch-no-rays",
        lambda: raymarch.raymarch(SPHERE, ORIGINS[:0], DOWN[:0], 0.0, 4.0),
        shapes((0,), (0,), (0, 3)),
    ),
    case(
        "raymarch-all-on-another-device-stays-there",
        lambda: raymarch.raymarch(SPHERE, meta(ORIGINS), meta(DOWN), 0.0, 4.0),
        holds(lambda hits: all(t.device == META for t in hits)),
    ),
    case(
        "raymarch-nan-origin-misses",
        lambda: raymarch.raymarch(SPHERE, with_nan(ORIGINS, (0, 0)), DOWN, 0.0, 4.0),
        Gives(raymarch_nan_check),
    ),
    case(
        "near_points-no-anchors",
        lambda: raymarch.near_points_only(SPHERE, torch.zeros(0, 3)),
        Raises("anchors", "expected at least one point"),
    ),
    case(
        "near_points-radius-zero",
        lambda: raymarch.near_points_only(SPHERE, torch.zeros(1, 3), 0.0),
        Raises("radius", "expected > 0"),
    ),
    case(
        "near_points-far-points-are-empty",
        lambda: raymarch.near_points_only(SPHERE, torch.zeros(1, 3), 0.5)(
            torch.tensor([[0.1, 0, 0], [3.0, 0, 0]])
        ),
        close(torch.tensor([0.4, -1000.0])),
    ),
    # ------------------------------------------------------------ rasterize
    case(
        "rasterize-faces-float",
        lambda: rasterize.rasterize(TRI, FACE.float(), 8, 2.0),
        Raises("faces", "expected an integer or bool tensor"),
    ),
    case(
        "rasterize-faces-out-of-range",
        lambda: rasterize.rasterize(TRI, FACE + 1, 8, 2.0),
        Raises("faces", "expected vertex indices in [0, 3), got 1 to 3"),
    ),
    case(
        "rasterize-faces-negative",
        lambda: rasterize.rasterize(TRI, FACE - 1, 8, 2.0),
        Raises("faces", "expected vertex indices in [0, 3), got -1 to 1"),
    ),
    case(
        "rasterize-faces-wrong-device",
        lambda: rasterize.rasterize(TRI, meta(FACE), 8, 2.0),
        Raises("faces", "expected device cpu (that of vertices), got meta"),
    ),
    case(
        "rasterize-vertices-wrong-shape",
        lambda: rasterize.rasterize(TRI[:, :2], FACE, 8, 2.0),
        Raises("vertices", "(V, 3)"),
    ),
    case(
        "rasterize-resolution-zero",
        lambda: rasterize.rasterize(TRI, FACE, 0, 2.0),
        Raises("resolution", "expected >= 1"),
    ),
    case(
        "rasterize-extent-zero",
        lambda: rasterize.rasterize(TRI, FACE, 8, 0.0),
        Raises("extent", "expected > 0"),
    ),
    case(
        "rasterize-no-faces",
        lambda: rasterize.rasterize(TRI, FACE[:0], 8, 2.0),
        Gives(nothing_drawn),
    ),
    case(
        "rasterize-zero-area-face-not-drawn",
        lambda: rasterize.rasterize(
            torch.tensor([[-0.5, 0, 0], [0, 0, 0], [0.5, 0, 0]]), FACE, 8, 2.0
        ),
        Gives(nothing_drawn),
    ),
    case(
        "rasterize-nan-corner-not-drawn",
        lambda: rasterize.rasterize(
            torch.cat([TRI, torch.tensor([[NAN, 0, 0.5]])]),
            torch.tensor([[0, 1, 2], [0, 1, 3]]),
            8,
            2.0,
        ),
        Gives(nan_corner_check),
    ),
    case(
        "perspective-focal-zero",
        lambda: rasterize.rasterize_perspective(TRI, FACE, 8, 0.0),
        Raises("focal", "expected > 0"),
    ),
    case(
        "perspective-near-zero",
        lambda: rasterize.rasterize_perspective(TRI, FACE, 8, 4.0, 0.0),
        Raises("near", "expected > 0"),
    ),
    case(
        "perspective-face-behind-camera-not-drawn",
        lambda: rasterize.rasterize_perspective(TRI + torch.tensor([0, 0, 2.0]), FACE, 8, 4.0),
        Gives(nothing_drawn),
    ),
    case(
        "interpolate-values-wrong-shape",
        lambda: rasterize.rasterize(TRI, FACE, 8, 2.0).interpolate(torch.zeros(3), FACE),
        Raises("values", "expected shape (V, C), got (3,)"),
    ),
    case(
        "interpolate-faces-beyond-values",
        lambda: rasterize.rasterize(TRI, FACE, 8, 2.0).interpolate(torch.zeros(2, 1), FACE),
        Raises("faces", "expected vertex indices in [0, 2)"),
    ),
    case(
        "pixel_centres-resolution-zero",
        lambda: rasterize.pixel_centres(0, 1.0),
        Raises("resolution", "expected >= 1"),
    ),
    case(
        "pixel_centres-extent-negative",
        lambda: rasterize.pixel_centres(4, -1.0),
        Raises("extent", "expected > 0"),
    ),
    case(
        "pixel_rays-focal-zero",
        lambda: rasterize.pixel_rays(4, 0.0),
        Raises("focal", "expected > 0"),
    ),
    # ------------------------------------------------------------ normals
    case(
        "skin_normals-normals-wrong-device",
        lambda: normals.skin_normals(meta(torch.zeros(1, 2, 3)), torch.eye(2), two_bones()),
        Raises("normals", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "skin_normals-weights-for-other-points",
        lambda: normals.skin_normals(torch.zeros(1, 2, 3), torch.full((3, 2), 0.5), two_bones()),
        Raises("normals", "expected the batch and points of the weights (1, 3), got (1, 2)"),
    ),
    case(
        "skin_normals-weights-unnormalised",
        lambda: normals.skin_normals(torch.zeros(1, 2, 3), torch.ones(2, 2), two_bones()),
        Raises("weights", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "skin_normals-singular-blend",
        lambda: normals.skin_normals(
            torch.ones(1, 2, 3), torch.tensor([[1.0, 0.0], [0.5, 0.5]]), two_bones()
        ),
        Raises("weights", "singular one at point 1 of batch 0"),
    ),
    case(
        "skin_normals-zero-normal-stays-zero",
        lambda: normals.skin_normals(torch.zeros(1, 2, 3), torch.eye(2), two_bones()),
        close(torch.zeros(1, 2, 3)),
    ),
    case(
        "skin_normals-no-points",
        lambda: normals.skin_normals(torch.zeros(1, 0, 3), torch.zeros(0, 2), two_bones()),
        shapes((1, 0, 3)),
    ),
    case(
        "aggregate-coarse-wrong-shape",
        lambda: normals.aggregate_normals(UNIT, UNIT[:4]),
        Raises("coarse", "expected the shape of predicted (5, 3)"),
    ),
    case(
        "aggregate-coarse-wrong-device",
        lambda: normals.aggregate_normals(UNIT, meta(UNIT)),
        Raises("coarse", "expected device cpu (that of predicted), got meta"),
    ),
    case(
        "aggregate-coarse-float64",
        lambda: normals.aggregate_normals(UNIT, UNIT.double()),
        Raises("coarse", "expected dtype torch.float32 (that of predicted)"),
    ),
    case(
        "aggregate-sigma-zero",
        lambda: normals.aggregate_normals(UNIT, UNIT, 0.0),
        Raises("sigma", "expected > 0"),
    ),
    case(
        "aggregate-opposite-normal-gives-coarse",
        lambda: normals.aggregate_normals(-UNIT, UNIT),
        Gives(opposite_check),
    ),
    # ------------------------------------------------------------ latent codes
    case(
        "codes-none", lambda: latent_codes.LatentCodes(0), Raises("num_codes, dim", "expected >= 1")
    ),
    case(
        "codes-index-float",
        lambda: CODES(torch.zeros(2)),
        Raises("index", "expected an integer or bool tensor"),
    ),
    case(
        "codes-index-bool-mask",
        lambda: CODES(torch.tensor([True, False, True])),
        Raises("index", "expected an integer tensor of scan indices, got dtype torch.bool"),
    ),
    case(
        "codes-index-out-of-range",
        lambda: CODES(torch.tensor([0, 3])),
        Raises("index", "expected scan indices in [0, 3), got 0 to 3"),
    ),
    case(
        "codes-index-negative",
        lambda: CODES(torch.tensor([-1])),
        Raises("index", "expected scan indices in [0, 3), got -1 to -1"),
    ),
    case(
        "codes-index-wrong-device",
        lambda: CODES(meta(torch.tensor([0]))),
        Raises("index", "expected device cpu (that of the codes), got meta"),
    ),
    case("codes-no-index", lambda: CODES(torch.zeros(0, dtype=torch.long)), shapes((0, 2))),
    case(
        "codes-regulariser-no-index-is-zero",
        lambda: CODES.regulariser(torch.zeros(0, dtype=torch.long)),
        close(torch.tensor(0.0)),
    ),
    case("codes-sample-negative", lambda: CODES.sample(-1), Raises("n", "expected >= 0")),
    case(
        "codes-sample-scale-negative",
        lambda: CODES.sample(2, scale=-1.0),
        Raises("scale", "expected >= 0"),
    ),
    case("codes-sample-none", lambda: CODES.sample(0), shapes((0, 2))),
    case(
        "codes-one-code-has-no-spread",
        lambda: latent_codes.LatentCodes(1, 2).gaussian()[1],
        close(torch.zeros(2)),
    ),
    # ------------------------------------------------------------ training
    case("fit-steps-negative", fit(steps=-1), Raises("steps", "expected >= 0")),
    case("fit-every-zero", fit(every=0), Raises("every", "expected >= 1")),
    case("fit-clip-zero", fit(clip=0.0), Raises("clip", "expected > 0")),
    case(
        "fit-nan-loss-stops",
        fit(loss=lambda step: (MODEL.weight.sum() * NAN, {})),
        Raises("step 0", "the loss is nan", FloatingPointError),
    ),
    case("fit-no-steps-changes-nothing", fit(steps=0), Gives(unchanged_check)),
    case(
        "schedule-warmup-negative",
        lambda: training.cosine_schedule(torch.optim.SGD(MODEL.parameters(), 0.1), 10, -1),
        Raises("warmup", "expected >= 0"),
    ),
    case(
        "schedule-final-above-one",
        lambda: training.cosine_schedule(torch.optim.SGD(MODEL.parameters(), 0.1), 10, 0, 1.5),
        Raises("final", "expected in [0, 1], got 1.5"),
    ),
    # ------------------------------------------------------------ encoding, occupancy, MLP
    case(
        "encoding-frequencies-negative",
        lambda: encoding.PositionalEncoding(3, -1),
        Raises("frequencies", "expected >= 0"),
    ),
    case(
        "encoding-no-inputs",
        lambda: encoding.PositionalEncoding(0, 2),
        Raises("in_features", "expected >= 1"),
    ),
    case(
        "encoding-x-wrong-size",
        lambda: encoding.PositionalEncoding(3, 2)(torch.zeros(4, 2)),
        Raises("x", "(..., 3)"),
    ),
    case(
        "encoding-x-integer",
        lambda: encoding.PositionalEncoding(3, 2)(torch.zeros(4, 3).long()),
        Raises("x", "floating-point"),
    ),
    case(
        "encoding-no-frequencies-is-identity",
        lambda: encoding.PositionalEncoding(3, 0)(PTS),
        close(PTS, atol=0),
    ),
    case(
        "encoding-no-points",
        lambda: encoding.PositionalEncoding(3, 4)(torch.zeros(0, 3)),
        shapes((0, 27)),
    ),
    case(
        "occupancy_loss-labels-float",
        lambda: occupancy.occupancy_loss(torch.zeros(3), torch.zeros(3)),
        Raises("inside", "expected an integer or bool tensor"),
    ),
    case(
        "occupancy_loss-labels-wrong-shape",
        lambda: occupancy.occupancy_loss(torch.zeros(3), torch.zeros(4, dtype=torch.bool)),
        Raises("inside", "expected the shape of logits (3,)"),
    ),
    case(
        "occupancy_loss-labels-wrong-device",
        lambda: occupancy.occupancy_loss(torch.zeros(3), meta(torch.zeros(3, dtype=torch.bool))),
        Raises("inside", "expected device cpu (that of logits), got meta"),
    ),
    case(
        "occupancy_loss-no-points-is-zero",
        lambda: occupancy.occupancy_loss(torch.zeros(0), torch.zeros(0, dtype=torch.bool)),
        close(torch.tensor(0.0)),
    ),
    case(
        "occupancy_loss-extreme-logits-finite",
        lambda: occupancy.occupancy_loss(torch.tensor([1e4, -1e4]), torch.tensor([True, True])),
        close(torch.tensor(5e3)),
    ),
    case(
        "occupancy-x-float64",
        lambda: OCC(torch.zeros(2, 3, dtype=F64)),
        Raises("x", "expected dtype torch.float32 (that of the network's weights)"),
    ),
    case(
        "occupancy-cond-without-conditioning",
        lambda: OCC(torch.zeros(2, 3), torch.zeros(2, 1)),
        Raises("cond", "this field has no conditioning"),
    ),
    case("mlp-no-layers", lambda: ImplicitMLP(3, 2, 8, 0), Raises("depth", "expected >= 1")),
    case(
        "mlp-x-wrong-width",
        lambda: ImplicitMLP(3, 2, 8, 2)(torch.zeros(2, 4)),
        Raises("x", "(N, 3)"),
    ),
    case(
        "mlp-x-wrong-device",
        lambda: ImplicitMLP(3, 2, 8, 2)(meta(torch.zeros(2, 3))),
        Raises("x", "expected device cpu (that of the network's weights), got meta"),
    ),
    # ------------------------------------------------------------ warp, generator
    case(
        "warp-betas-wrong-count",
        lambda: WarpField(10, 8, 2)(torch.zeros(1, 4, 3), torch.zeros(1, 9)),
        Raises("betas", "(B=1, 10)"),
    ),
    case(
        "warp-betas-float64",
        lambda: WarpField(10, 8, 2)(torch.zeros(1, 4, 3), torch.zeros(1, 10, dtype=F64)),
        Raises("betas", "expected dtype torch.float32 (that of x)"),
    ),
    case(
        "warp_loss-neutral-wrong-vertices",
        lambda: warp_loss(
            WarpField(10, 8, 2), torch.zeros(1, 4, 3), torch.zeros(3, 3), torch.zeros(1, 10)
        ),
        Raises("neutral", "(V=4, 3)"),
    ),
    case("generator-code-wrong-size", lambda: GEN(torch.zeros(2, 7)), Raises("z", "(B, 8)")),
    case(
        "generator-code-float64",
        lambda: GEN(torch.zeros(2, 8, dtype=F64)),
        Raises("z", "expected dtype torch.float32 (that of the generator's weights)"),
    ),
    case(
        "generator-channels-too-few",
        lambda: ShapeGenerator(8, (4,)),
        Raises("channels, start", "expected at least 2 channel counts"),
    ),
    case(
        "volume-bounds-flat",
        lambda: sample_volume(torch.rand(1, 2, 2, 2, 2), torch.zeros(1, 3, 3), torch.zeros(2, 3)),
        Raises("bounds", "expected min < max on every axis"),
    ),
    case(
        "volume-x-float64",
        lambda: sample_volume(torch.rand(1, 2, 2, 2, 2), torch.zeros(1, 3, 3, dtype=F64), BOUNDS),
        Raises("x", "expected dtype torch.float32 (that of volume)"),
    ),
    case(
        "volume-no-points",
        lambda: sample_volume(torch.rand(1, 2, 2, 2, 2), torch.zeros(1, 0, 3), BOUNDS),
        shapes((1, 0, 2)),
    ),
    # ------------------------------------------------------------ adversarial, discriminator
    case(
        "gan-generator-no-images",
        lambda: adversarial.generator_loss(torch.zeros(0)),
        Raises("fake_logits", "expected at least one image"),
    ),
    case(
        "gan-discriminator-no-real-images",
        lambda: adversarial.discriminator_loss(torch.zeros(0), torch.zeros(2)),
        Raises("real_logits", "expected at least one image"),
    ),
    case(
        "gan-logits-wrong-shape",
        lambda: adversarial.generator_loss(torch.zeros(2, 1)),
        Raises("fake_logits", "expected shape (B), got (2, 1)"),
    ),
    case(
        "gan-r1-every-zero",
        lambda: adversarial.r1_weight(0, every=0),
        Raises("every, gamma", "expected >= 1 and >= 0"),
    ),
    case(
        "gan-r1-real-wrong-shape",
        lambda: adversarial.r1_penalty(DISC, torch.zeros(8, 8)),
        Raises("real", "(B, C, H, W)"),
    ),
    case(
        "discriminator-resolution-not-power-of-two",
        lambda: Discriminator(12),
        Raises("resolution", "expected a power of two >= 8, got 12"),
    ),
    case(
        "discriminator-images-wrong-size",
        lambda: DISC(torch.zeros(2, 3, 16, 16)),
        Raises("images", "(B, 3, 8, 8)"),
    ),
    case(
        "discriminator-images-float64",
        lambda: DISC(torch.zeros(2, 3, 8, 8, dtype=F64)),
        Raises("images", "expected dtype torch.float32 (that of the discriminator's weights)"),
    ),
    case(
        "discriminator-condition-missing",
        lambda: Discriminator(8, (4, 4), condition_dim=2)(torch.zeros(2, 3, 8, 8)),
        Raises("condition", "expected a torch.Tensor of shape (B, 2), got NoneType"),
    ),
    case(
        "ag3d_generator-resolution-not-power-of-two",
        lambda: TriplaneGenerator(resolution=12),
        Raises("resolution", "expected a power of two"),
    ),
    case(
        "ag3d_generator-pose-missing",
        lambda: TRIGEN(torch.zeros(2, 4)),
        Raises("pose", "expected a torch.Tensor of shape (B, 3)"),
    ),
    case(
        "ag3d_generator-pose-wrong-device",
        lambda: TRIGEN(torch.zeros(2, 4), meta(torch.zeros(2, 3))),
        Raises("pose", "expected device cpu (that of z), got meta"),
    ),
    case(
        "ag3d_generator-code-float64",
        lambda: TRIGEN(torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64)),
        Raises("z", "expected dtype torch.float32 (that of the generator's weights)"),
    ),
    case(
        "superres-features-wrong-channels",
        lambda: SuperResolution(4, 4, 4)(torch.zeros(1, 3, 4, 4), torch.zeros(1, 4)),
        Raises("features", "(B, 4, r, r)"),
    ),
    # ------------------------------------------------------------ body prior
    case(
        "sample_surface-zero-area",
        lambda: sample_surface(torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), FACE, 5),
        Raises("faces", "expected a mesh with a positive area"),
    ),
    case(
        "sample_surface-no-faces",
        lambda: sample_surface(TRI, FACE[:0], 5),
        Raises("faces", "expected a mesh with a positive area, got 0 faces"),
    ),
    case(
        "sample_surface-faces-out-of-range",
        lambda: sample_surface(TRI, FACE + 2, 5),
        Raises("faces", "expected vertex indices in [0, 3), got 2 to 4"),
    ),
    case(
        "sample_surface-vertices-nan",
        lambda: sample_surface(with_nan(TRI, (2, 0)), FACE, 5),
        Raises("vertices", "contains NaN or infinite values"),
    ),
    case(
        "sample_surface-n-negative",
        lambda: sample_surface(TRI, FACE, -1),
        Raises("n", "expected >= 0"),
    ),
    case(
        "sample_surface-points-lie-on-the-face",
        lambda: sample_surface(TRI, FACE, 20)[0][:, 2],
        close(torch.zeros(20)),
    ),
    case(
        "body_sdf-step-zero",
        lambda: BodySdf(TRI, FACE, step=0.0),
        Raises("step, band", "expected > 0"),
    ),
    case(
        "body_sdf-faces-out-of-range",
        lambda: BodySdf(TRI, FACE + 1),
        Raises("faces", "expected vertex indices in [0, 3)"),
    ),
    case("body_sdf-x-wrong-shape", lambda: SDF(torch.zeros(2, 2)), Raises("x", "(N, 3)")),
    case(
        "body_sdf-far-point-is-minus-band",
        lambda: SDF(torch.tensor([[10.0, 0, 0]])),
        close(torch.tensor([-0.5])),
    ),
    # ------------------------------------------------------------ body deformer, AG3D helpers
    case(
        "deformer-search-unknown",
        lambda: BodyDeformer(DEFORMER_V, torch.full((4, 2), 0.5), search="mlp"),
        Raises("search", "expected 'snarf' or 'fast'"),
    ),
    case(
        "deformer-threshold-zero",
        lambda: BodyDeformer(DEFORMER_V, torch.full((4, 2), 0.5), threshold=0.0),
        Raises("threshold, every", "expected > 0 and >= 1"),
    ),
    case(
        "deformer-weights-unnormalised",
        lambda: BodyDeformer(DEFORMER_V, torch.ones(4, 2), resolution=(2, 2, 2)),
        Raises("weights", "summing to 1 over the bones, got a sum of 2"),
    ),
    case(
        "deformer-x-wrong-device",
        lambda: DEFORMER.canonical(meta(torch.zeros(1, 3, 3)), torch.eye(4).expand(1, 2, 4, 4)),
        Raises("x", "expected device cpu (that of bones), got meta"),
    ),
    case(
        "deformer-bones-wrong-joints",
        lambda: DEFORMER.canonical(torch.zeros(1, 3, 3), torch.eye(4).expand(1, 3, 4, 4)),
        Raises("bones", "(B=1, 2, 4, 4)"),
    ),
    case(
        "ray_bounds-radius-zero",
        lambda: body_ray_bounds(torch.zeros(3), DOWN, torch.zeros(4, 3), 0.0),
        Raises("radius", "expected > 0"),
    ),
    case(
        "ray_bounds-origin-wrong-shape",
        lambda: body_ray_bounds(torch.zeros(1, 3), DOWN, torch.zeros(4, 3), 0.1),
        Raises("origin", "expected shape (3)"),
    ),
    case(
        "crop-window-too-large",
        lambda: crop(torch.zeros(1, 3, 8, 8), torch.zeros(1, 2), 3.0, 4),
        Raises("window, size", "expected in (0, 2] and >= 1"),
    ),
    case(
        "crop-centres-wrong-device",
        lambda: crop(torch.zeros(1, 3, 8, 8), meta(torch.zeros(1, 2)), 0.5, 4),
        Raises("centres", "expected device cpu (that of images), got meta"),
    ),
    # ------------------------------------------------------------ SNARF avatar, gDNA, detail
    case(
        "avatar-aggregate-unknown",
        lambda: AVATAR(torch.zeros(1, 2, 3), torch.eye(4).expand(1, 3, 4, 4), aggregate="mean"),
        Raises("aggregate", "expected 'soft' or 'hard'"),
    ),
    case(
        "avatar-bones-wrong-joints",
        lambda: AVATAR(torch.zeros(1, 2, 3), torch.eye(4).expand(1, 24, 4, 4)),
        Raises("bones", "(B=1, 3, 4, 4)"),
    ),
    case(
        "avatar-bones-wrong-device",
        lambda: AVATAR(torch.zeros(1, 2, 3), meta(torch.eye(4).expand(1, 3, 4, 4))),
        Raises("bones", "expected device cpu (that of posed), got meta"),
    ),
    case(
        "avatar-poses-missing-when-conditioned",
        lambda: tiny_avatar(cond=2)(torch.zeros(1, 2, 3), torch.eye(4).expand(1, 3, 4, 4)),
        Raises("poses", "this avatar's occupancy is pose-conditioned"),
    ),
    case(
        "avatar-no-points",
        lambda: AVATAR(torch.zeros(1, 0, 3), torch.eye(4).expand(1, 3, 4, 4)).logits,
        shapes((1, 0)),
    ),
    case(
        "bone_points-joints-wrong-shape",
        lambda: bone_points(torch.zeros(3, 2), PARENTS3),
        Raises("joints", "(J, 3)"),
    ),
    case(
        "pose_onet-poses-wrong-joints",
        lambda: PoseOccupancy(3, frequencies=0, width=8, depth=2, skips=())(
            torch.zeros(1, 2, 3), torch.zeros(1, 4, 3)
        ),
        Raises("poses", "(B=1, 3, 3)"),
    ),
    case(
        "coarse-bounds-wrong-shape",
        lambda: coarse_model(bounds=torch.zeros(3)),
        Raises("bounds", "(2, 3)"),
    ),
    case(
        "coarse-conditioning-mismatch",
        lambda: coarse_model(skinning=SkinningField(3, width=8, depth=2, cond_features=4)),
        Raises("occupancy, skinning", "expected cond_features 4"),
    ),
    case(
        "coarse-code-wrong-size",
        lambda: COARSE(
            torch.zeros(1, 2, 3),
            torch.eye(4).expand(1, 3, 4, 4),
            torch.zeros(1, 7),
            torch.zeros(1, 10),
        ),
        Raises("z", "(B=1, 8)"),
    ),
    case(
        "coarse-bones-wrong-device",
        lambda: COARSE(
            torch.zeros(1, 2, 3),
            meta(torch.eye(4).expand(1, 3, 4, 4)),
            torch.zeros(1, 8),
            torch.zeros(1, 10),
        ),
        Raises("bones", "expected device cpu (that of posed), got meta"),
    ),
    case(
        "normal_field-code-wrong-size",
        lambda: NORMAL_FIELD(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 2), UNIT[:2]),
        Raises("z", "(N=2, 4)"),
    ),
    case(
        "detail-images-out-of-range",
        lambda: CACHE.rows(torch.tensor([1])),
        Raises("images", "expected indices in [0, 1), got 1 to 1"),
    ),
    case(
        "detail-images-float",
        lambda: render_normal_maps(None, CACHE, torch.zeros(1)),
        Raises("images", "expected an integer or bool tensor"),
    ),
    case(
        "detail-codes-missing",
        lambda: render_normal_maps(NORMAL_FIELD, CACHE, torch.tensor([0])),
        Raises("codes", "the normal field needs the detail codes"),
    ),
    case(
        "detail-coarse-maps",
        lambda: render_normal_maps(None, CACHE, torch.tensor([0])),
        close(
            torch.tensor(
                [[[[0.0, 1.0], [1.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]]]
            )
        ),
    ),
    case("fit_scan-code-wrong-size", scan_fit(z0=torch.zeros(2, 7)), Raises("z0", "(I, 8)")),
    case(
        "fit_scan-no-points",
        scan_fit(points=torch.zeros(0, 3), inside=mask(0)),
        Raises("points", "expected at least one labelled point"),
    ),
    case("fit_scan-no-steps", scan_fit(steps=0), Raises("steps", "expected >= 1, got 0")),
    case("fit_scan-no-batch", scan_fit(batch_points=0), Raises("batch_points", "expected >= 1")),
    # ------------------------------------------------------------ training loops (checked first)
    case(
        "train_avatar-joints-missing",
        lambda: train_avatar(AVATAR, SCANS, progress=False),
        Raises("joints", "the avatar's bootstrapping losses need the canonical joints"),
    ),
    case(
        "train_coarse-codes-per-scan",
        lambda: train_coarse(COARSE, latent_codes.LatentCodes(2, 8), SCANS, None, None),
        Raises("codes", "expected one per scan (3), got 2"),
    ),
    case(
        "train_detail-real-wrong-shape",
        lambda: train_detail(NORMAL_FIELD, CODES, DISC, CACHE, torch.zeros(1, 3, 4, 4)),
        Raises("real", "(1, 3, 2, 2)"),
    ),
    case(
        "train_detail-discriminator-missing",
        lambda: train_detail(NORMAL_FIELD, CODES, None, CACHE, torch.zeros(1, 3, 2, 2)),
        Raises("discriminator", "needed when recipe.adversarial > 0"),
    ),
    case(
        "train_detail-high-pass-negative",
        lambda: train_detail(
            NORMAL_FIELD, CODES, DISC, CACHE, torch.zeros(1, 3, 2, 2), DetailRecipe(high_pass=-1.0)
        ),
        Raises("recipe.high_pass", ">= 0"),
    ),
    case(
        "train_ag3d-images-not-square",
        lambda: train_ag3d(None, None, images(torch.zeros(2, 3, 8, 6))),
        Raises("rgb", "(N, 3, H, H)"),
    ),
    case(
        "train_ag3d-steps-negative",
        lambda: train_ag3d(None, None, images(), AG3DRecipe(steps=-1)),
        Raises("steps, batch", "expected >= 0 and >= 1"),
    ),
    case(
        "detail-cosine-no-overlap-is-zero",
        lambda: cosine_loss(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2)),
        close(torch.tensor(0.0)),
    ),
]


@pytest.mark.parametrize("call,expect", CASES)
def test_bad_input(call, expect):
    if isinstance(expect, Raises):
        with pytest.raises(expect.error) as info:
            call()
        message = str(info.value)
        assert message.startswith(expect.name + ":"), message
        assert expect.text in message, message
    else:
        expect.check(call())


def test_every_case_has_its_own_id():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)


def test_messages_name_both_devices():
    # the example: points on another device than the bones
    with pytest.raises(ValueError) as info:
        lbs(meta(X), W, A)
    assert "cpu" in str(info.value) and "meta" in str(info.value)
