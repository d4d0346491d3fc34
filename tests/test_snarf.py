"""SNARF's correspondence search, its batched Broyden solver, implicit gradients and aggregation,
against independent references: scipy roots, analytic roots, numpy skinning, finite differences
of re-running the search, and hand-written formulas.

The body world: the stick figure in its Da-pose (canonical), posed by relative bones
``posed_bones @ inv(canonical_bones)``; the canonical field is the body's own weights
interpolated from the Da-posed vertices (:class:`VertexWeights`), and posed points are canonical
surface samples skinned forward *with that field*, so that their true correspondence is known.
Everything runs in float64.
"""

import copy

import numpy as np
import pytest
import torch
import trimesh
from scipy.optimize import brentq, root
from scipy.spatial import cKDTree
from torch.func import functional_call

from avatarlib.body.lbs import relative_bones
from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.snarf.aggregation import hard_max, soft_blend
from avatarlib.snarf.broyden import broyden
from avatarlib.snarf.search import (
    SNARF_SEED_BONES,
    correspondences,
    implicit_points,
    seed_points,
    skin_rows,
)
from avatarlib.snarf.skinning_field import SkinningField
from data_synth.poses import sample_poses
from data_synth.skeleton import DA_POSE, JOINT

F64 = torch.float64
LEFT_ARM = {JOINT[n] for n in ("left_shoulder", "left_elbow", "left_wrist", "left_hand")}
RIGHT_ARM = {JOINT[n] for n in ("right_shoulder", "right_elbow", "right_wrist", "right_hand")}


# --------------------------------------------------------------------------- the body world
class World:
    """The Da-posed stick figure in float64, its vertex-weight field and posing helpers."""

    def __init__(self, body):
        self.body = copy.deepcopy(body).double()  # never mutate the shared fixture
        zeros = torch.zeros(1, 10, dtype=F64)
        canon = self.body(zeros, torch.tensor(DA_POSE)[None])
        self.vertices = canon.vertices[0]  # (V, 3) Da-posed
        self.canonical_bones = canon.bones  # (1, 24, 4, 4)
        self.weights = self.body.weights  # (V, 24)
        self.faces = self.body.faces.numpy()
        self.field = VertexWeights(self.vertices, self.weights)  # k = 10
        self.tree = cKDTree(self.vertices.numpy())

    def posed(self, pose):
        """(posed vertices (V, 3), relative bones (1, 24, 4, 4)) of an axis-angle pose (24, 3)."""
        out = self.body(torch.zeros(1, 10, dtype=F64), torch.as_tensor(pose, dtype=F64)[None])
        return out.vertices[0], relative_bones(out.bones, self.canonical_bones)

    def surface_samples(self, n, seed):
        mesh = trimesh.Trimesh(self.vertices.numpy(), self.faces, process=False)
        points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        return torch.tensor(points, dtype=F64)

    def skin(self, canonical, bones):
        """Forward skinning of canonical points (N, 3) with the field -> posed (1, N, 3)."""
        batch = torch.zeros(len(canonical), dtype=torch.long)
        return skin_rows(canonical, self.field, bones, batch)[None]

    # independent numpy versions of the field (inverse distance over the k = 10 nearest)
    def numpy_weights(self, x, neighbours=None):
        """Weights at x (N, 3); ``neighbours`` (N, 10) freezes the vertex set (else k-NN of x)."""
        if neighbours is None:
            _, neighbours = self.tree.query(x, k=10)
        V, W = self.vertices.numpy(), self.weights.numpy()
        inv = 1.0 / np.maximum(np.linalg.norm(x[:, None] - V[neighbours], axis=-1), 1e-9)
        return np.einsum("nk,nkj->nj", inv, W[neighbours]) / inv.sum(1, keepdims=True)


def numpy_skin(x, weights, bones):
    """sum_j w_j A_j [x; 1] in numpy: x (N, 3), weights (N, J), bones (J, 4, 4) -> (N, 3)."""
    T = np.einsum("nj,jab->nab", weights, bones)
    return np.einsum("nab,nb->na", T[:, :3, :3], x) + T[:, :3, 3]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The problems here are small: intra-op threads only add wake-up latency (tens of
    milliseconds per operation on a busy 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def world(body):
    return World(body)


@pytest.fixture(scope="module")
def surface_search(world):
    """2000 canonical surface samples, a random pose (spread 0.5), the search with 9 seeds."""
    pose = sample_poses(np.random.default_rng(0), 1, spread=0.5)[0]
    _, bones = world.posed(pose)
    canonical = world.surface_samples(2000, seed=0)
    posed = world.skin(canonical, bones)
    return canonical, posed, bones, correspondences(posed, bones, world.field)


# --------------------------------------------------------------------------- 1. Broyden
def sine_problem(c, log=None):
    """g(x) = x + 0.1 sin(x) - c, row by row (rows of c (M, 3)); logs (rows, residual norms)."""

    def g(x, rows):
        out = x + 0.1 * torch.sin(x) - c[rows]
        if log is not None:
            log.append((rows.clone(), out.norm(dim=-1)))
        return out

    return g


def scalar_roots(c):
    """Roots of x + 0.1 sin(x) = c component by component (scipy brentq)."""
    f = lambda x, ci: x + 0.1 * np.sin(x) - ci
    return np.vectorize(lambda ci: brentq(f, ci - 0.2, ci + 0.2, args=(ci,), xtol=1e-14))(c)


def test_broyden_converges_to_analytic_roots(rng):
    c = torch.tensor(rng.uniform(-3, 3, (64, 3)))
    x0 = c + torch.tensor(rng.normal(0, 0.3, (64, 3)))
    eye = torch.eye(3, dtype=F64).expand(64, 3, 3)
    res = broyden(sine_problem(c), x0, eye, cvg_thresh=1e-10, dvg_thresh=10.0)
    assert res.valid.all()
    np.testing.assert_allclose(res.x.numpy(), scalar_roots(c.numpy()), atol=1e-9)
    # the reported residual is |g| at the returned iterate
    np.testing.assert_allclose(
        res.residual.numpy(), (res.x + 0.1 * torch.sin(res.x) - c).norm(dim=-1).numpy(), atol=1e-15
    )
    assert (res.residual < 1e-10).all() and (res.steps > 0).all()


def test_broyden_flags_divergent_rows():
    # arctan: Newton's method diverges from |x0| > 1.39 (each step overshoots further);
    # started with the exact inverse Jacobian diag(1 + x0^2), Broyden's first step is Newton's
    g = lambda x, rows: torch.atan(x)  # (root 0)
    x0 = torch.tensor(
        [[0.5, 0.3, -0.2], [1.5, 0.0, 0.0], [0.2, -0.4, 0.1], [0.0, -1.5, 0.0]], dtype=F64
    )
    J_inv0 = torch.diag_embed(1 + x0**2)
    res = broyden(g, x0, J_inv0)
    assert res.valid.tolist() == [True, False, True, False]
    np.testing.assert_allclose(res.x[[0, 2]].numpy(), 0, atol=1e-5)
    assert (res.x[[1, 3]].abs().max(-1).values > 0.5).all()  # not at the root
    assert (res.residual[[1, 3]] >= 1e-5).all() and torch.isfinite(res.x).all()
    # no root at all (x^2 + 1 > 0) and no divergence threshold: the iterates may run off to
    # overflow; the rows stay invalid and nothing is NaN
    res = broyden(lambda x, rows: x**2 + 1, x0, J_inv0, dvg_thresh=float("inf"))
    assert not res.valid.any()
    assert torch.isfinite(res.x).all() and not torch.isnan(res.residual).any()
    assert (res.residual >= 1).all()


@pytest.mark.parametrize("from_step", [0, 1, 3])
def test_broyden_nan_rows_are_invalid_never_nan(rng, from_step):
    c = torch.tensor(rng.uniform(-2, 2, (20, 3)))
    x0 = c + 0.5
    bad = torch.zeros(20, dtype=torch.bool)
    bad[[2, 7, 11]] = True
    calls = []

    def g(x, rows):
        out = x + 0.1 * torch.sin(x) - c[rows]
        if len(calls) >= from_step:  # NaN on the bad rows from this call on
            out[bad[rows]] = float("nan")
        calls.append(rows)
        return out

    res = broyden(
        g, x0, torch.eye(3, dtype=F64).expand(20, 3, 3), cvg_thresh=1e-10, dvg_thresh=10.0
    )
    assert torch.isfinite(res.x).all() and not torch.isnan(res.residual).any()
    assert res.valid.tolist() == (~bad).tolist()
    np.testing.assert_allclose(res.x[~bad].numpy(), scalar_roots(c[~bad].numpy()), atol=1e-9)
    # a NaN row is never evaluated again after its first NaN
    for rows in calls[from_step + 1 :]:
        assert not bad[rows].any()


def test_broyden_evaluates_only_active_rows(rng):
    M = 40
    c = torch.tensor(rng.uniform(-3, 3, (M, 3)))
    roots = torch.tensor(scalar_roots(c.numpy()))
    # rows started at different distances from their roots need different numbers of steps
    x0 = c + torch.tensor(rng.normal(0, 1.0, (M, 3)) * rng.uniform(0, 1.5, (M, 1)))
    x0[:5] = roots[:5]  # started at the root: converged before any step
    x0[5:8] = c[5:8] + 20.0  # residual over dvg_thresh from the start
    log = []
    res = broyden(
        sine_problem(c, log),
        x0,
        torch.eye(3, dtype=F64).expand(M, 3, 3),
        cvg_thresh=1e-8,
        dvg_thresh=10.0,
        max_steps=30,
    )
    assert torch.equal(log[0][0], torch.arange(M))
    for (rows, norm), (next_rows, _) in zip(log, log[1:]):
        # the rows of the next call are exactly the rows that were still unfinished
        still = rows[torch.isfinite(norm) & (norm >= 1e-8) & (norm < 10.0)]
        assert torch.equal(next_rows, still), (rows, norm, next_rows)
    evaluated = torch.cat([rows for rows, _ in log])
    assert not torch.isin(evaluated[M:], torch.arange(8)).any()
    # every row's step count is the number of its evaluations after the first
    np.testing.assert_array_equal(
        res.steps.numpy(), np.bincount(evaluated.numpy(), minlength=M) - 1
    )
    assert res.valid[:5].all() and not res.valid[5:8].any() and res.valid[8:].all()
    assert len({len(rows) for rows, _ in log}) > 3  # rows finished at different steps


# --------------------------------------------------------------------------- 2. search
def test_search_recovers_true_canonical_points(surface_search):
    canonical, posed, bones, corr = surface_search
    assert corr.points.shape == (1, 2000, len(SNARF_SEED_BONES), 3)
    distance = (corr.points[0] - canonical[:, None]).norm(dim=-1)
    found = ((distance < 1e-4) & corr.valid[0]).any(-1)
    assert found.double().mean() >= 0.995, found.double().mean()


def test_valid_candidates_are_roots_of_numpy_skinning(world, surface_search):
    canonical, posed, bones, corr = surface_search
    points, valid = corr.points[0].numpy(), corr.valid[0].numpy()
    target = np.broadcast_to(posed[0].numpy()[:, None], points.shape)[valid]
    x = points[valid]
    residual = numpy_skin(x, world.numpy_weights(x), bones[0].numpy()) - target
    assert np.linalg.norm(residual, axis=-1).max() < 1e-5
    np.testing.assert_allclose(
        corr.residual[0].numpy()[valid], np.linalg.norm(residual, axis=-1), atol=1e-9
    )
    assert (corr.residual[0][~corr.valid[0]] >= 1e-5).all()


def test_valid_candidates_match_scipy_roots(world, surface_search):
    """scipy's hybr, from the candidate moved by 3 mm, on the float64 numpy skinning residual.

    The vertex-weight field is discontinuous where its set of 10 nearest vertices changes, and
    such a jump can put a second root within a millimetre of the first (seen for about 1% of
    candidates). The scipy problem therefore freezes the neighbour set at the candidate's own:
    the same function as the field around the candidate (checked), but smooth, so that its root
    near the candidate is unique.

    The verdict is the root hybr reaches (residual below 1e-10, within 0.1 mm of the candidate),
    not its ``success`` flag: with ``xtol`` 1e-13 hybr often reaches the rounding floor
    (|f| ~ 1e-17) and then reports "not making good progress" because no step can shrink further
    (1% of starts on this problem, so a test of 50 draws that trusted the flag failed on one
    machine's rounding and not on another's).
    """
    canonical, posed, bones, corr = surface_search
    rng = np.random.default_rng(1)
    rows = corr.valid[0].nonzero().numpy()
    A = bones[0].numpy()
    for i, k in rows[rng.choice(len(rows), 50, replace=False)]:
        x_c, x_d = corr.points[0, i, k].numpy(), posed[0, i].numpy()
        _, neighbours = world.tree.query(x_c, k=10)
        w = lambda x: world.numpy_weights(x[None], neighbours[None])
        np.testing.assert_allclose(w(x_c), world.field(torch.tensor(x_c[None])).numpy(), atol=1e-12)
        fun = lambda x: numpy_skin(x[None], w(x), A)[0] - x_d
        step = rng.normal(size=3)
        sol = root(
            fun, x_c + 0.003 * step / np.linalg.norm(step), method="hybr", options={"xtol": 1e-13}
        )
        assert np.linalg.norm(sol.fun) < 1e-10, (i, k, sol.message)
        assert np.linalg.norm(sol.x - x_c) < 1e-4, (i, k, sol.x, x_c)


# --------------------------------------------------------------------------- 3. multiple roots
def test_crossed_forearms_give_a_root_on_each_arm(world):
    # both upper arms forward, both elbows bent: the forearms cross in front of the chest
    pose = DA_POSE.copy()
    for side, s in (("left", 1), ("right", -1)):
        pose[JOINT[side + "_shoulder"], 1] = -1.2 * s
        pose[JOINT[side + "_elbow"], 1] = -1.8 * s
    posed_vertices, bones = world.posed(pose)
    bone = world.weights.argmax(1)
    left = torch.isin(bone, torch.tensor(sorted(LEFT_ARM - {JOINT["left_shoulder"]})))
    right = torch.isin(bone, torch.tensor(sorted(RIGHT_ARM - {JOINT["right_shoulder"]})))
    gap = torch.cdist(posed_vertices[left], posed_vertices[right])
    i = gap.min(1).values.argmin()
    j = gap[i].argmin()
    assert gap[i, j] < 0.005  # the two arms touch
    x_d = 0.5 * (posed_vertices[left][i] + posed_vertices[right][j])
    corr = correspondences(x_d[None, None], bones, world.field)
    candidates = corr.points[0, 0][corr.valid[0, 0]].numpy()
    assert len(candidates) >= 2
    # every candidate maps back onto the posed point
    back = numpy_skin(candidates, world.numpy_weights(candidates), bones[0].numpy())
    np.testing.assert_allclose(back, np.broadcast_to(x_d.numpy(), back.shape), atol=1e-5)
    # among the candidates on the canonical body (others lie off it, in front of the chest or
    # the upper arm): one on each forearm, far apart
    distance_to_body, _ = world.tree.query(candidates)
    on_body = candidates[distance_to_body < 0.02]
    dominant = world.numpy_weights(on_body).argmax(1)
    on_left, on_right = np.isin(dominant, list(LEFT_ARM)), np.isin(dominant, list(RIGHT_ARM))
    assert on_left.any() and on_right.any(), (candidates, dominant)
    assert (on_body[on_left, 0] > 0.4).all() and (on_body[on_right, 0] < -0.4).all()
    spread = np.linalg.norm(on_body[on_left][:, None] - on_body[on_right][None], axis=-1)
    assert spread.min() > 0.8


# --------------------------------------------------------------------------- 4. seeds
def test_seed_points_move_back_rigidly(world, rng):
    _, bones = world.posed(sample_poses(rng, 1, spread=0.5)[0])
    posed = torch.tensor(rng.normal(0, 0.3, (1, 7, 3)))
    seeds = (0, 4, 18, 23)
    got = seed_points(posed, bones, seeds).numpy()
    for k, j in enumerate(seeds):
        A_inv = np.linalg.inv(bones[0, j].numpy())
        np.testing.assert_allclose(
            got[0, :, k], posed[0].numpy() @ A_inv[:3, :3].T + A_inv[:3, 3], atol=1e-12
        )


def matched(points_a, valid_a, points_b, valid_b, tol):
    """(N, K) bool: a's candidate is invalid or some valid candidate of b is within tol of it."""
    d = (points_a[:, :, None] - points_b[:, None]).norm(dim=-1)
    return ~valid_a | (d.masked_fill(~valid_b[:, None], float("inf")).min(-1).values < tol)


def test_more_seeds_find_at_least_the_same_roots(world, surface_search):
    canonical, posed, bones, _ = surface_search
    posed = posed[:, :150]
    few = correspondences(posed, bones, world.field)
    all_bones = correspondences(posed, bones, world.field, seed_bones=tuple(range(24)))
    assert all_bones.points.shape == (1, 150, 24, 3)
    assert matched(few.points[0], few.valid[0], all_bones.points[0], all_bones.valid[0], 1e-6).all()
    # candidate k comes from seed_bones[k]: the 9 SNARF seeds are the same rows of the 24
    sub = list(SNARF_SEED_BONES)
    assert torch.equal(all_bones.valid[:, :, sub], few.valid)
    torch.testing.assert_close(all_bones.points[:, :, sub], few.points, atol=1e-9, rtol=0)
    assert all_bones.valid.sum() > few.valid.sum()


@pytest.mark.parametrize("seeds", [(24,), (-1,), (), (0, 1, 30)])
def test_bad_seed_indices_raise(world, seeds):
    bones = torch.eye(4, dtype=F64).expand(1, 24, 4, 4)
    with pytest.raises(ValueError, match="seed_bones"):
        correspondences(torch.zeros(1, 3, 3, dtype=F64), bones, world.field, seed_bones=seeds)


def test_bad_init_and_shapes_raise(world):
    bones = torch.eye(4, dtype=F64).expand(1, 24, 4, 4)
    posed = torch.zeros(1, 3, 3, dtype=F64)
    with pytest.raises(ValueError, match="init"):
        correspondences(posed, bones, world.field, init="newton")
    with pytest.raises(ValueError, match="posed"):
        correspondences(posed[0], bones, world.field)
    with pytest.raises(ValueError, match="bones"):
        correspondences(posed, bones[..., :3, :], world.field)
    with pytest.raises(ValueError, match="dtype"):
        correspondences(posed.float(), bones, world.field)


def test_exact_and_rotation_init_find_the_same_roots(world, rng):
    """On a smooth field (a small random SkinningField), converged tightly (1e-8)."""
    torch.manual_seed(0)
    field = SkinningField(width=32, depth=3).double()
    fn = lambda x, batch: field(x)
    _, bones = world.posed(sample_poses(rng, 1, spread=0.5)[0])
    canonical = world.surface_samples(300, seed=2)
    with torch.no_grad():
        posed = skin_rows(canonical, fn, bones, torch.zeros(300, dtype=torch.long))[None]
        rot = correspondences(posed, bones, fn, init="rotation", cvg_thresh=1e-8)
        exact = correspondences(posed, bones, fn, init="exact", cvg_thresh=1e-8)
    assert rot.valid.double().mean() > 0.9 and exact.valid.double().mean() > 0.9
    assert matched(rot.points[0], rot.valid[0], exact.points[0], exact.valid[0], 1e-5).all()
    assert matched(exact.points[0], exact.valid[0], rot.points[0], rot.valid[0], 1e-5).all()
    # and both recover the true point of every posed point
    for corr in (rot, exact):
        d = (corr.points[0] - canonical[:, None]).norm(dim=-1)
        assert ((d < 1e-5) & corr.valid[0]).any(-1).all()


@pytest.mark.parametrize("init", ["rotation", "exact"])
def test_first_step_is_the_initial_quasi_newton_step(world, rng, init):
    """One step from the seed: x0 - J0^{-1} g(x0), J0 the blended rotation ("rotation") or the
    Jacobian of forward skinning by central differences ("exact"), kept if |g| went down."""
    torch.manual_seed(0)
    field = SkinningField(width=32, depth=3).double()
    fn = lambda x, batch: field(x)
    _, bones = world.posed(sample_poses(rng, 1, spread=0.5)[0])
    canonical = world.surface_samples(40, seed=3)
    A = bones[0].numpy()
    weights = lambda x: field(torch.tensor(x)).detach().numpy()
    with torch.no_grad():
        posed = skin_rows(canonical, fn, bones, torch.zeros(40, dtype=torch.long))[None]
        corr = correspondences(posed, bones, fn, seed_bones=(0, 18), init=init, max_steps=1)
        x0 = seed_points(posed, bones, (0, 18))[0].reshape(-1, 3).numpy()
    target = np.repeat(posed[0].numpy(), 2, axis=0)
    g = lambda x: numpy_skin(x, weights(x), A) - target
    if init == "exact":
        h = 1e-6
        J = np.stack([(g(x0 + h * e) - g(x0 - h * e)) / (2 * h) for e in np.eye(3)], -1)
    else:
        J = np.einsum("nj,jab->nab", weights(x0), A)[:, :3, :3]
    x1 = x0 - np.linalg.solve(J, g(x0)[..., None])[..., 0]
    down = np.linalg.norm(g(x1), axis=-1) < np.linalg.norm(g(x0), axis=-1)
    assert down.mean() > 0.5
    expected = np.where(down[:, None], x1, x0)
    np.testing.assert_allclose(corr.points[0].reshape(-1, 3).numpy(), expected, atol=1e-7)


def test_batches_and_chunks_use_their_own_bones_and_weights(world, rng):
    """B = 2 poses, a field conditioned per batch item, points searched in chunks of 25."""
    torch.manual_seed(0)
    field = SkinningField(width=32, depth=3, cond_features=4).double()
    codes = torch.randn(2, 4, dtype=F64)
    fn = lambda x, batch: field(x, codes[batch])
    bones = torch.cat([world.posed(p)[1] for p in sample_poses(rng, 2, spread=0.5)])
    canonical = world.surface_samples(120, seed=4).view(2, 60, 3)
    with torch.no_grad():
        batch = torch.arange(2).repeat_interleave(60)
        posed = skin_rows(canonical.reshape(-1, 3), fn, bones, batch).view(2, 60, 3)
        corr = correspondences(posed, bones, fn, chunk=25, cvg_thresh=1e-8)
    for b in range(2):
        w = field(corr.points[b].reshape(-1, 3), codes[b].expand(60 * 9, 4)).detach().numpy()
        back = numpy_skin(corr.points[b].reshape(-1, 3).numpy(), w, bones[b].numpy())
        err = np.linalg.norm(back.reshape(60, 9, 3) - posed[b, :, None].numpy(), axis=-1)
        assert (err[corr.valid[b].numpy()] < 1e-7).all()
        d = (corr.points[b] - canonical[b, :, None]).norm(dim=-1)
        assert ((d < 1e-6) & corr.valid[b]).any(-1).all()


# --------------------------------------------------------------------------- 5. gradients
class ImplicitProblem:
    """A tiny SkinningField (width 16, depth 2) and 3 posed points, one valid root of each.

    ``points(params, bones, posed)`` re-runs the search (to 1e-12) and returns the valid
    candidates through ``implicit_points``: its value is the root, so finite differences see the
    root move, while autograd sees only the implicit-function-theorem gradient.
    """

    def __init__(self, world):
        torch.manual_seed(1)
        self.field = SkinningField(width=16, depth=2).double()
        self.params = {n: p.detach().clone() for n, p in self.field.named_parameters()}
        _, self.bones = world.posed(sample_poses(np.random.default_rng(3), 1, spread=0.3)[0])
        canonical = world.vertices[[100, 2500, 4000]]
        with torch.no_grad():
            self.posed = skin_rows(
                canonical, self.fn(self.params), self.bones, torch.zeros(3, dtype=torch.long)
            )[None]
        self.corr = self.search(self.params, self.bones, self.posed)
        # one valid candidate per point (the first seed's), to keep gradcheck's outputs few
        first = self.corr.valid.double().argmax(-1)
        self.mask = torch.zeros_like(self.corr.valid)
        self.mask[0, torch.arange(3), first[0]] = True
        assert self.corr.valid[self.mask].all()

    def fn(self, params):
        return lambda x, batch: functional_call(self.field, params, (x,))

    def search(self, params, bones, posed):
        return correspondences(posed, bones, self.fn(params), cvg_thresh=1e-12)

    def points(self, params=None, bones=None, posed=None):
        params = self.params if params is None else params
        bones = self.bones if bones is None else bones
        posed = self.posed if posed is None else posed
        corr = self.search(params, bones, posed)
        assert corr.valid[self.mask].all()  # the same roots stay valid under the perturbation
        return implicit_points(corr, posed, bones, self.fn(params))[self.mask]


@pytest.fixture(scope="module")
def implicit(world):
    return ImplicitProblem(world)


def test_implicit_points_value_is_the_candidates(implicit):
    params = {n: p.clone().requires_grad_(True) for n, p in implicit.params.items()}
    out = implicit_points(implicit.corr, implicit.posed, implicit.bones, implicit.fn(params))
    assert torch.equal(out.detach(), implicit.corr.points)
    assert out.requires_grad


def test_implicit_gradient_field_parameters_gradcheck(implicit):
    names = list(implicit.params)

    def f(*values):
        return implicit.points(params=dict(zip(names, values)))

    values = [p.clone().requires_grad_(True) for p in implicit.params.values()]
    for i in (0, 3):  # every entry of the two biases
        single = lambda v, i=i: f(*values[:i], v, *values[i + 1 :])
        assert torch.autograd.gradcheck(single, (values[i],), eps=1e-6, atol=1e-5, rtol=1e-3)
    # all parameters at once, along random directions
    assert torch.autograd.gradcheck(
        f, tuple(values), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True
    )


def test_implicit_gradient_bones_and_posed_gradcheck(implicit):
    last_row = implicit.bones[..., 3:, :]

    def f(top, joints):  # only the 3x4 part of the bones of the listed joints moves
        bones = implicit.bones.clone()
        bones[:, joints, :3] = top
        return implicit.points(bones=torch.cat([bones[..., :3, :], last_row], -2))

    for joints in ([0, 16], [18, 4]):
        top = implicit.bones[:, joints, :3].clone().requires_grad_(True)
        assert torch.autograd.gradcheck(
            lambda t: f(t, joints), (top,), eps=1e-6, atol=1e-5, rtol=1e-3
        )
    top = implicit.bones[:, :, :3].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda t: f(t, list(range(24))), (top,), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True
    )
    posed = implicit.posed.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: implicit.points(posed=p), (posed,), eps=1e-6, atol=1e-5, rtol=1e-3
    )


def test_implicit_gradient_matches_finite_difference_of_the_search(implicit):
    """d(root)/dt along one random direction of all parameters and bones at once."""
    g = torch.Generator().manual_seed(0)
    dirs = {n: torch.randn(p.shape, generator=g, dtype=F64) for n, p in implicit.params.items()}
    dir_bones = torch.zeros_like(implicit.bones)
    dir_bones[..., :3, :] = torch.randn(implicit.bones[..., :3, :].shape, generator=g, dtype=F64)
    u = torch.randn(implicit.mask.sum().item(), 3, generator=g, dtype=F64)

    def moved(t):
        params = {n: p + t * dirs[n] for n, p in implicit.params.items()}
        return implicit.points(params=params, bones=implicit.bones + t * dir_bones)

    h = 1e-5
    fd = ((moved(h) - moved(-h)) / (2 * h) * u).sum()
    t = torch.zeros((), dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad((moved(t) * u).sum(), t)
    assert abs(fd.item()) > 1e-3  # the direction does move the roots
    np.testing.assert_allclose(grad.item(), fd.item(), rtol=1e-5)


# --------------------------------------------------------------------------- 6. aggregation
def aggregation_inputs(rng):
    values = torch.tensor(rng.normal(0, 3, (2, 6, 4)))
    valid = torch.tensor(rng.random((2, 6, 4)) < 0.6)
    valid[0, 0] = False  # no valid candidate
    valid[1, 2] = True  # all valid
    valid[1, 3] = torch.tensor([False, True, False, False])
    return values, valid


def test_hard_max_matches_numpy(rng):
    values, valid = aggregation_inputs(rng)
    v, m = values.numpy(), valid.numpy()
    expected = np.full((2, 6), -7.0)
    for b in range(2):
        for n in range(6):
            if m[b, n].any():
                expected[b, n] = max(v[b, n, k] for k in range(4) if m[b, n, k])
    np.testing.assert_array_equal(hard_max(values, valid, empty=-7.0).numpy(), expected)
    assert hard_max(values, valid)[0, 0] == -1e4


def test_soft_blend_matches_formula_and_has_finite_gradient(rng):
    values, valid = aggregation_inputs(rng)
    logits = values.clone().requires_grad_(True)
    got = soft_blend(logits, valid)
    expected, grad = np.full((2, 6), -1e4), np.zeros((2, 6, 4))
    for b in range(2):
        for n in range(6):
            ks = [k for k in range(4) if valid[b, n, k]]
            if ks:
                p = 1 / (1 + np.exp(-values[b, n, ks].numpy()))
                w = np.exp(5 * p) / np.exp(5 * p).sum()
                mixed = (w * p).sum()
                expected[b, n] = np.log(mixed / (1 - mixed))
                # d mixed / d p_k = w_k (1 + 5 (p_k - mixed)); dp/dlogit = p (1 - p)
                d_mixed = w * (1 + 5 * (p - mixed)) * p * (1 - p)
                grad[b, n, ks] = d_mixed / (mixed * (1 - mixed))
    np.testing.assert_allclose(got.detach().numpy(), expected, rtol=1e-10)
    got.sum().backward()
    assert torch.isfinite(logits.grad).all()
    np.testing.assert_allclose(logits.grad.numpy(), grad, rtol=1e-8, atol=1e-12)
    assert (logits.grad[~valid] == 0).all()  # an invalid candidate has no say
    # a single valid candidate: the blend is that logit
    torch.testing.assert_close(got[1, 3], values[1, 3, 1])


@pytest.mark.parametrize("fn", [hard_max, soft_blend])
def test_aggregation_shapes_raise(fn):
    values, valid = torch.zeros(2, 5, 3), torch.ones(2, 5, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="values|logits"):
        fn(values[0], valid)
    with pytest.raises(ValueError, match="valid"):
        fn(values, valid[:, :, :2])
    with pytest.raises(ValueError, match="valid"):
        fn(values, valid[:1])
    with pytest.raises(ValueError, match="valid"):
        fn(values, valid.float())


def test_unique_candidates_keep_the_first_of_each_root():
    from avatarlib.snarf.search import Correspondences, unique_candidates

    a, b = torch.tensor([0.0, 0, 0]), torch.tensor([0.5, 0, 0])
    points = torch.stack([a, a + 1e-4, b, a, b + 2e-3]).view(1, 1, 5, 3)
    valid = torch.tensor([False, True, True, True, True]).view(1, 1, 5)
    out = unique_candidates(Correspondences(points, valid, torch.zeros(1, 1, 5)), tol=1e-3)
    # candidate 0 is invalid, so 1 is the first copy of root a; 3 repeats it; 4 is 2 mm from b
    assert out.valid.view(-1).tolist() == [False, True, True, False, True]
    assert torch.equal(out.points, points)
