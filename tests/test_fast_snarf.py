"""Fast-SNARF's voxel search (:mod:`avatarlib.fast_snarf.search`) against independent references:
``grid_sample`` for the hand-written lookup, ``torch.linalg.inv`` for the adjugate, the blend of
the grid's own weights (:func:`avatarlib.body.lbs.blend_transforms`) for the precomputed transforms,
chapter 2's search on the same field for the roots, and finite differences of re-running the
search (``gradcheck``) for the implicit gradient.

Two worlds: the stick figure with its weights on the 16 x 64 x 64 grid, and a toy of two bones
on a 3 x 4 x 5 grid, small enough for float64 gradcheck.
"""

import warnings

import numpy as np
import pytest
import torch

from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.body.lbs import blend_transforms, relative_bones
from avatarlib.fast_snarf import search as fast_snarf
from avatarlib.fast_snarf.search import (
    FastSnarf,
    implicit_points,
    inverse3,
    lookup,
    search,
    transform_grid,
)
from avatarlib.fast_snarf.weight_grid import LearnedWeightGrid, WeightGrid
from avatarlib.snarf.avatar import SnarfAvatar
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    SnarfSearch,
    correspondences,
    roots_found,
    seed_points,
    unique_candidates,
)
from avatarlib.snarf.skinning_field import SkinningField, fit_to_body
from data_synth.poses import sample_poses
from data_synth.skeleton import PARENTS

F64 = torch.float64


@pytest.fixture(scope="module")
def world(body, rest):
    zeros = torch.zeros(1, 10)
    pose = torch.tensor(sample_poses(np.random.default_rng(3), 1, spread=0.5), dtype=torch.float32)
    posed = body(zeros, pose)
    bones = relative_bones(posed.bones, rest.bones)
    grid = WeightGrid.from_body(rest.vertices[0], body.weights)
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(len(rest.vertices[0]), (600,), generator=g)
    xd = posed.vertices[:, idx] + 0.03 * torch.randn(1, 600, 3, generator=g)
    return {"vertices": rest.vertices[0], "bones": bones, "grid": grid, "xd": xd}


def toy(dtype=F64):
    """Two bones on a 3 x 4 x 5 grid over [-1, 1]^3: bone 1 turns 30 degrees about z and moves;
    its weight rises smoothly with x."""
    lo, hi = -torch.ones(3, dtype=dtype), torch.ones(3, dtype=dtype)
    nodes = WeightGrid.nodes(lo, hi, (3, 4, 5))
    w1 = torch.sigmoid(2 * nodes[:, 0] + 0.5 * nodes[:, 1])
    grid = torch.stack([1 - w1, w1], 0).reshape(1, 2, 3, 4, 5)
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    bones = torch.eye(4, dtype=dtype).repeat(1, 2, 1, 1)
    bones[0, 1, :3, :3] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=dtype)
    bones[0, 1, :3, 3] = torch.tensor([0.1, -0.05, 0.02], dtype=dtype)
    return WeightGrid(grid, lo, hi), bones


def test_the_lookup_is_grid_sample(world):
    T = transform_grid(
        world["grid"],
        world["bones"].expand(2, -1, -1, -1) * torch.tensor([1.0, 0.9]).view(2, 1, 1, 1),
    )  # two different grids in one batch
    lo, hi = T.lo, T.hi
    g = torch.Generator().manual_seed(1)
    x = lo + (hi - lo) * (1.4 * torch.rand(2, 500, 3, generator=g) - 0.2)  # some outside
    u = (2 * (x - lo) / (hi - lo) - 1).view(2, 500, 1, 1, 3)
    want = torch.nn.functional.grid_sample(
        T.values.permute(0, 4, 1, 2, 3), u, padding_mode="border", align_corners=True
    )
    assert torch.allclose(
        lookup(T, x), want.view(2, 12, 500).transpose(1, 2).view(2, 500, 3, 4), atol=1e-5
    )


def test_precomputed_transforms_are_the_blend_of_the_grid_weights(world):
    """Blending is linear in w: interpolating sum_j w_j A_j equals blending interpolated w."""
    T = transform_grid(world["grid"], world["bones"])
    x = world["vertices"][::7][None] + 0.02
    want = blend_transforms(world["grid"](x[0]), world["bones"])
    assert torch.allclose(lookup(T, x), want, atol=1e-5)


def test_inverse3_against_linalg():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(200, 3, 3, generator=g, dtype=F64)
    assert torch.allclose(inverse3(A), torch.linalg.inv(A), atol=1e-8)
    singular = torch.tensor([[1.0, 2, 3], [2, 4, 6], [0, 1, 1]], dtype=F64)
    bad = torch.stack([singular, torch.full((3, 3), float("nan"), dtype=F64)])
    assert torch.equal(inverse3(bad), torch.eye(3, dtype=F64).expand(2, 3, 3))


def test_the_search_agrees_with_chapter_2_on_the_same_field(world):
    """Chapter 2's search (50 steps, |g| < 1e-5) with the grid's weights as its skinning field,
    restricted to the box, against the fast search (10 steps, 1e-4, 0.5): each finds at least
    99% of the other's distinct roots within 1e-4."""
    xd, bones, grid = world["xd"], world["bones"], world["grid"]
    ref = correspondences(xd, bones, grid)
    inside = ((ref.points >= grid.lo) & (ref.points <= grid.hi)).all(-1)
    ref = unique_candidates(ref._replace(valid=ref.valid & inside), 1e-4)
    fast = search(
        xd, transform_grid(grid, bones), seed_points(xd, bones, SNARF_SEED_BONES), compile=False
    )
    fast = unique_candidates(fast.correspondences, 1e-4)
    assert roots_found(fast, ref, 1e-4)[0] >= 0.99 and roots_found(ref, fast, 1e-4)[0] >= 0.99
    assert fast.valid.any(-1).double().mean() > 0.95


def toy_roots(n: int):
    """The toy's transform grid (float32), n canonical points (1, n, 3) in its box and their
    posed points (1, n, 3): known roots."""
    grid, bones = toy(torch.float32)
    T = transform_grid(grid, bones)
    g = torch.Generator().manual_seed(0)
    xc = 1.6 * torch.rand(1, n, 3, generator=g) - 0.8
    Tx = lookup(T, xc)
    return T, xc, (Tx[..., :3] @ xc[..., None])[..., 0] + Tx[..., 3]


def test_roots_are_roots_and_invalid_ones_say_why():
    T, xc, xd = toy_roots(50)
    seeds = torch.stack([xc + 0.05, xc + 5.0], 2)  # near the root / far outside
    out = search(xd, T, seeds, compile=False)
    assert out.valid[..., 0].all() and not out.valid[..., 1].any()
    assert (out.points[..., 0, :] - xc).norm(dim=-1).max() < 1e-5
    assert (out.residual[..., 0] < 1e-6).all()
    # a root outside the box is not valid, though converged
    outside = torch.tensor([[[1.2, 0.0, 0.0]]])
    T_out = lookup(T, outside)
    xd_out = (T_out[..., :3] @ outside[..., None])[..., 0] + T_out[..., 3]
    res = search(xd_out, T, outside[:, :, None] + 0.01, compile=False)
    assert res.residual.item() < 1e-4 and not res.valid.item()
    # a non-finite posed point: invalid, no error
    nan = search(torch.full((1, 1, 3), float("nan")), T, torch.zeros(1, 1, 1, 3), compile=False)
    assert not nan.valid.any()


@pytest.mark.slow
def test_compiled_and_plain_searches_agree_and_compilation_fails_cleanly(world, monkeypatch):
    xd, bones, grid = world["xd"], world["bones"], world["grid"]
    T, seeds = transform_grid(grid, bones), seed_points(xd, bones, SNARF_SEED_BONES)
    plain = search(xd, T, seeds, compile=False)
    compiled = search(xd, T, seeds, compile=True, kernel=False)  # torch.compile's steps
    same = plain.valid == compiled.valid
    assert same.double().mean() > 0.999
    both = plain.valid & compiled.valid
    assert (plain.points - compiled.points).norm(dim=-1)[both].max() < 1e-4

    def broken(*args, **kwargs):
        def fail(*a, **k):
            raise RuntimeError("no C++ compiler found")

        return fail

    monkeypatch.setattr(torch, "compile", broken)
    monkeypatch.setattr(fast_snarf, "_compiled", {})
    with pytest.warns(RuntimeWarning, match="no C.. compiler found"):
        fallback = search(xd, T, seeds, compile=True, kernel=False)
    assert torch.equal(fallback.valid, plain.valid)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, then quietly uncompiled
        search(xd, T, seeds, compile=True, kernel=False)


def _toy_roots(jacobian):
    """The toy's implicit roots as a function of its weight grid and bones."""
    grid0, bones0 = toy()
    # inside cells: on a cell face the trilinear Jacobian jumps, and finite differences with it
    xc = torch.tensor([[[0.3, -0.2, 0.1], [-0.4, 0.4, -0.3], [0.1, 0.6, 0.5]]], dtype=F64)
    T0 = lookup(transform_grid(grid0, bones0), xc)
    xd = (T0[..., :3] @ xc[..., None])[..., 0] + T0[..., 3]

    def roots(weights, bones):
        T = transform_grid(WeightGrid(weights, grid0.lo, grid0.hi), bones)
        corr = search(
            xd, T, xc[:, :, None] + 0.02, steps=30, cvg_thresh=1e-10, polish=1e-13, compile=False
        )
        assert corr.valid.all()
        return implicit_points(corr, xd, T, jacobian)

    return roots, (grid0.grid.clone().requires_grad_(True), bones0.clone().requires_grad_(True))


def test_the_exact_implicit_gradient_passes_gradcheck():
    roots, inputs = _toy_roots("exact")
    assert torch.autograd.gradcheck(roots, inputs, eps=1e-6, atol=1e-6)


def test_the_broyden_jacobian_gradient_is_close_to_the_exact_one():
    g = torch.Generator().manual_seed(0)
    grads = {}
    for jacobian in ("exact", "broyden"):
        roots, inputs = _toy_roots(jacobian)
        direction = torch.randn(1, 3, 1, 3, generator=g.manual_seed(0), dtype=F64)
        (roots(*inputs) * direction).sum().backward()
        grads[jacobian] = torch.cat([p.grad.flatten() for p in inputs])
    error = (grads["broyden"] - grads["exact"]).norm() / grads["exact"].norm()
    assert 0 < error < 0.05


def test_fast_snarf_is_a_drop_in_deformer_for_the_snarf_avatar(world, body):
    """Chapter 3's avatar with its skinning MLP (fitted to the body) on a grid: its logits agree
    with chapter 2's search on most points, and the implicit gradient reaches the MLP through
    the grid."""
    torch.manual_seed(0)
    box = WeightGrid.box(world["vertices"])
    avatar = SnarfAvatar(PARENTS)
    fit_to_body(avatar.skinning, world["vertices"], body.faces, body.weights, 150)
    avatar.skinning.requires_grad_(True)
    fast = SnarfAvatar(PARENTS, deformer=FastSnarf(box, resolution=(16, 64, 64), compile=False))
    fast.load_state_dict(avatar.state_dict())
    xd, bones = world["xd"][:, :200], world["bones"]
    with torch.no_grad():
        a, b = avatar(xd, bones, "hard").logits, fast(xd, bones, "hard").logits
    assert ((a > 0) == (b > 0)).double().mean() > 0.95
    out = fast(xd, bones, "soft")
    out.logits.sum().backward()
    grad = [p.grad for p in fast.skinning.parameters()]
    assert all(gr is not None for gr in grad) and sum(gr.abs().sum() for gr in grad) > 0


def test_the_body_deformer_with_the_fast_search_finds_the_same_points(world, body):
    """AG3D's deformer (chapter 6) with either search, same grid and seeds."""
    slow = BodyDeformer(world["vertices"], body.weights, threshold=0.15)
    fast = BodyDeformer(world["vertices"], body.weights, threshold=0.15, search="fast")
    xd, bones = world["xd"], world["bones"]
    a, b = slow.canonical(xd, bones), fast.canonical(xd, bones)
    assert roots_found(a, b, 1e-3)[0] > 0.99 and roots_found(b, a, 1e-3)[0] > 0.99


def test_bad_inputs_fail_clearly(world):
    grid, bones = world["grid"], world["bones"]
    T = transform_grid(grid, bones)
    with pytest.raises(ValueError, match="bones"):
        transform_grid(grid, bones[:, :10])
    with pytest.raises(ValueError, match="weights: expected 1 grid or one per batch"):
        transform_grid(
            WeightGrid(grid.grid.expand(3, -1, -1, -1, -1), grid.lo, grid.hi),
            bones.expand(2, -1, -1, -1),
        )
    with pytest.raises(ValueError, match="seeds"):
        search(world["xd"], T, torch.zeros(1, 5, 2, 3))
    with pytest.raises(ValueError, match="polish <= cvg_thresh"):
        search(world["xd"], T, torch.zeros(1, 600, 2, 3), cvg_thresh=1.0)
    with pytest.raises(ValueError, match="jacobian"):
        FastSnarf(jacobian="inverse")
    with pytest.raises(ValueError, match="needs the box"):
        FastSnarf()(world["xd"], bones, lambda x, b: torch.ones(len(x), 24) / 24)
    with pytest.raises(ValueError, match="lo < hi"):
        WeightGrid(grid.grid, grid.hi, grid.lo)
    with pytest.raises(ValueError, match="search"):
        BodyDeformer(world["vertices"], torch.ones(len(world["vertices"]), 24) / 24, search="mlp")


def test_snarf_search_is_chapter_2s_search(world):
    """The deformer object of chapters 3 and 4 returns exactly correspondences + duplicates."""
    field = SkinningField(parents=PARENTS)
    fn = lambda x, batch: field(x)
    xd, bones = world["xd"][:, :100], world["bones"]
    with torch.no_grad():
        corr, points = SnarfSearch()(xd, bones, fn)
        want = unique_candidates(correspondences(xd, bones, fn))
    assert torch.equal(corr.valid, want.valid) and torch.equal(points, want.points)


def test_fast_snarf_is_a_drop_in_deformer_for_gdna():
    """Chapter 4's coarse model with one grid per subject (the field depends on the code): the
    same logits as chapter 2's search under a rigid field, and gradients reaching the codes."""
    from test_gdna_parts import OneBoneConditioned, _small_coarse, rigid_bones

    box = (-2 * torch.ones(3), 2 * torch.ones(3))
    fast = FastSnarf(box, resolution=(8, 8, 8), per_subject=True, compile=False)
    slow_model, fast_model = (
        _small_coarse(OneBoneConditioned(4, 4)),
        _small_coarse(OneBoneConditioned(4, 4)),
    )
    fast_model.deformer = fast
    bones, posed = rigid_bones(), 0.5 * torch.randn(2, 30, 3)
    z, betas = torch.randn(2, 4), torch.randn(2, 10)
    with torch.no_grad():
        a, b = slow_model(posed, bones, z, betas), fast_model(posed, bones, z, betas)
    assert torch.equal(a.correspondences.valid.any(-1), b.correspondences.valid.any(-1))
    assert torch.allclose(a.logits, b.logits, atol=1e-4)

    model = _small_coarse(
        SkinningField(parents=PARENTS.tolist(), width=16, depth=2, cond_features=4)
    )
    model.deformer = fast
    z = torch.randn(2, 4, requires_grad=True)
    out = model(posed, bones, z, betas)
    out.logits.sum().backward()
    assert z.grad.abs().sum() > 0
    assert sum(p.grad.abs().sum() for p in model.skinning.parameters()) > 0


def test_a_learned_weight_grid_fits_the_body_and_learns_through_the_search(world, body):
    """Fast-SNARF's voxel mode: uniform at the start, TV against a hand-written sum, fitted to
    the body's weights at its vertices, and the implicit gradient reaching the logits."""
    lo, hi = world["grid"].lo, world["grid"].hi
    learned = LearnedWeightGrid(lo, hi, resolution=(4, 8, 8))
    w0 = learned().grid
    assert torch.allclose(w0, torch.full_like(w0, 1 / 24)) and learned.tv_loss() == 0
    with torch.no_grad():
        learned.logits.normal_(generator=torch.Generator().manual_seed(0))
    w = torch.softmax(20 * learned.logits, 1)[0].double()
    by_hand = sum(
        ((w.narrow(a, 1, n - 1) - w.narrow(a, 0, n - 1)) ** 2).mean()
        for a, n in ((1, 4), (2, 8), (3, 8))
    )
    assert torch.allclose(learned.tv_loss().double(), by_hand, rtol=1e-5)

    learned = LearnedWeightGrid(lo, hi, resolution=(8, 32, 32))
    optimiser = torch.optim.Adam(learned.parameters(), lr=0.05)
    target = body.weights
    for _ in range(150):
        w = learned()(world["vertices"])
        loss = -(target * torch.log(w + 1e-8)).sum(-1).mean() + 0.1 * learned.tv_loss()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    error = (learned()(world["vertices"]) - target).abs().sum(-1).mean()
    print(f"mean L1 weight error after fitting: {error:.3f}")
    assert error < 0.3  # uniform weights: 2 - 2/24, about 1.9
    learned.zero_grad(set_to_none=True)
    xd, bones = world["xd"][:, :50], world["bones"]
    _, points = FastSnarf(compile=False)(xd, bones, learned())
    points.sum().backward()
    assert learned.logits.grad is not None and learned.logits.grad.abs().sum() > 0
