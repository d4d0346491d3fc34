"""The fused C++ seeds of AG3D's deformer against its PyTorch seeds (the reference: scipy's k-d
tree, torch.topk, torch.linalg.inv), on the chapter-6 deformer of the posed stick figure and on
toy bodies built for ties; and the fallback when the kernel cannot be built."""

import warnings

import numpy as np
import pytest
import torch

from avatarlib import extensions
from avatarlib.ag3d import deformer as ag3d_deformer
from avatarlib.ag3d.deformer import BodyDeformer, _kernel_runs
from data_synth.poses import sample_poses
from data_synth.subject import canonical_bones

# the C++ kernel against PyTorch's ops: their AVX2 and scalar paths alike
pytestmark = pytest.mark.float_compare

needs_kernel = pytest.mark.skipif(
    extensions.load() is None, reason="the kernel cannot be built here (see its warning)"
)


def plain_seeds(deformer, x, bones):
    """The PyTorch path's seeds: the kernel reported unavailable."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ag3d_deformer, "_kernel_runs", lambda *args: False)
        return deformer.seeds(x, bones)


def rigid_bones(J: int, g: torch.Generator, dtype=torch.float32) -> torch.Tensor:
    """(1, J, 4, 4) random rotations and translations."""
    q, _ = torch.linalg.qr(torch.randn(J, 3, 3, generator=g, dtype=torch.float64))
    bones = torch.eye(4, dtype=torch.float64).repeat(1, J, 1, 1)
    bones[0, :, :3, :3] = q * torch.linalg.det(q).sign()[:, None, None]
    bones[0, :, :3, 3] = 0.3 * torch.randn(J, 3, generator=g, dtype=torch.float64)
    return bones.to(dtype)


@pytest.fixture(scope="module")
def posed_body(body, rest):
    """The chapter-6 deformer (the Da-pose stick figure), two poses, and posed points as AG3D's
    renderer makes them: runs of 16 samples along lines through the posed body (ray samples near
    its surface), then scattered points, some of them far."""
    zeros = torch.zeros(1, body.num_betas)
    deformer = BodyDeformer(rest.vertices[0], body.weights)
    poses = torch.as_tensor(sample_poses(np.random.default_rng(4), 2), dtype=torch.float32)
    bones, _ = canonical_bones(body, zeros.expand(2, -1), poses)
    posed = deformer.posed_vertices(bones)  # (2, 556, 3)
    g = torch.Generator().manual_seed(0)
    start = posed[:, torch.randint(posed.shape[1], (200,), generator=g)]
    direction = torch.nn.functional.normalize(torch.randn(2, 200, 1, 3, generator=g), dim=-1)
    rays = start[:, :, None] + direction * torch.linspace(-0.15, 0.15, 16)[:, None]
    scattered = posed[:, :1].mean(1, keepdim=True) + 0.5 * torch.randn(2, 700, 3, generator=g)
    far = 100.0 * torch.randn(2, 20, 3, generator=g)
    x = torch.cat([rays.reshape(2, -1, 3), scattered, far], 1)
    return deformer, x, bones


@needs_kernel
@pytest.mark.parametrize("dtype, tolerance", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_the_kernel_gives_the_pytorch_seeds_on_the_posed_body(posed_body, dtype, tolerance):
    deformer, x, bones = posed_body
    x, bones = x.to(dtype), bones.to(dtype)
    fused, plain = deformer.seeds(x, bones), plain_seeds(deformer, x, bones)
    assert fused.shape == (2, 3920, 3, 3) and fused.dtype == dtype
    # within tolerance x max(1, |x|): the far points (100 m) carry float32's rounding of |x|
    error = (fused - plain).norm(dim=-1) / x.abs().amax(-1).clamp_min(1)[..., None]
    assert error.max() < tolerance
    # each point's seeds are its own: the same for one pose and every 3rd point (a strided x)
    assert torch.equal(deformer.seeds(x[1:, ::3], bones[1:]), fused[1:, ::3])


def toy_deformer(weights: torch.Tensor, g: torch.Generator, k: int = 10, every: int = 2):
    """A deformer of random vertices in the unit cube with the given weights (V, J)."""
    vertices = torch.rand(len(weights), 3, generator=g)
    return BodyDeformer(vertices, weights, k=k, every=every, resolution=(4, 8, 8))


@needs_kernel
@pytest.mark.parametrize("J", [24, 130])  # torch.topk's two selections: nth_element, partial_sort
def test_tied_bones_are_chosen_as_torch_topk_chooses_them(J):
    g = torch.Generator().manual_seed(1)
    weights = torch.zeros(60, J)
    weights[:20, 5] = 1  # one bone: the second among J - 1 zeros
    weights[20:40, [3, 7]] = 0.5  # two bones tied
    weights[40:, [2, 9, 11]] = 1 / 3  # three tied for two places
    # points at the vertices, each its own nearest vertex (k = 1): their weights, ties exact
    deformer = toy_deformer(weights[torch.randperm(60, generator=g)], g, k=1, every=1)
    bones = rigid_bones(J, g)
    x = deformer.posed_vertices(bones)
    fused, plain = deformer.seeds(x, bones), plain_seeds(deformer, x, bones)
    assert (fused - plain).norm(dim=-1).max() < 1e-5


@needs_kernel
def test_edge_cases_match_the_pytorch_seeds():
    g = torch.Generator().manual_seed(2)
    deformer = toy_deformer(torch.softmax(4 * torch.randn(60, 24, generator=g), -1), g)
    bones = rigid_bones(24, g)
    posed = deformer.posed_vertices(bones)  # (1, 30, 3)
    x = torch.cat(
        [
            posed,  # at the vertices: distance 0, clamped at 1e-6
            posed + 1e-7,
            torch.tensor([[[1e4, -1e4, 3e3], [0.0, 0.0, 0.0], [1e4, 1e4, 1e4]]]),  # far, jumps
            torch.rand(1, 500, 3, generator=g),
        ],
        1,
    )
    fused, plain = deformer.seeds(x, bones), plain_seeds(deformer, x, bones)
    scale = x.abs().amax(-1).clamp_min(1)[..., None]  # float32's rounding of the far points
    assert ((fused - plain).norm(dim=-1) < 1e-5 * scale).all()
    # k larger than the vertex count: all of them (min(k, P), as the PyTorch path)
    few = toy_deformer(torch.softmax(torch.randn(12, 24, generator=g), -1), g, every=4)
    x = torch.rand(1, 50, 3, generator=g)
    assert (few.seeds(x, bones) - plain_seeds(few, x, bones)).norm(dim=-1).max() < 1e-5
    # no points
    assert deformer.seeds(x[:, :0], bones).shape == plain_seeds(deformer, x[:, :0], bones).shape


@needs_kernel
def test_equidistant_vertices_keep_the_lower_index(monkeypatch):
    """At a tie for the k-th nearest the k-d tree keeps either vertex, the kernel the lower one,
    as a stable brute-force sort does."""

    def stable_nearest(x, points, k):
        d, idx = torch.cdist(x.double(), points.double()).sort(stable=True, dim=-1)
        return d[..., :k].to(x), idx[..., :k]

    # bones moving by eighths along x, each vertex on one bone: exact posed positions
    bones = torch.eye(4).repeat(1, 24, 1, 1)
    bones[0, :, 0, 3] = torch.arange(24) / 8
    weights = torch.eye(24)[torch.arange(40) % 24]
    g = torch.Generator().manual_seed(3)
    deformer = toy_deformer(weights, g, k=3, every=1)
    x = torch.full((1, 1, 3), 0.5)
    # four vertices 1 from x (the seeds' three nearest: the first three), the others farther
    tied = torch.tensor([[1.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.5, 0.5, 1.5], [-0.5, 0.5, 0.5]])
    deformer.vertices[3:] += 2.0
    deformer.vertices[[0, 1, 2, 39]] = tied - bones[0, [0, 1, 2, 39 % 24], :3, 3]
    assert (deformer.posed_vertices(bones)[0, [0, 1, 2, 39]] - x).norm(dim=-1).eq(1).all()
    fused = deformer.seeds(x, bones)
    monkeypatch.setattr(ag3d_deformer, "_nearest", stable_nearest)
    assert (fused - plain_seeds(deformer, x, bones)).abs().max() < 1e-6
    # keeping the last vertex instead would have moved the seeds
    deformer.vertices[2] += 2.0
    assert (fused - plain_seeds(deformer, x, bones)).abs().max() > 0.1


@needs_kernel
def test_a_point_that_is_not_finite_gets_seeds_that_are_not_and_leaves_the_others_alone(posed_body):
    deformer, x, bones = posed_body
    x = x[:1, :64].clone()
    fused = deformer.seeds(x, bones[:1])
    x[0, 10], x[0, 30, 1] = float("nan"), float("inf")
    broken = deformer.seeds(x, bones[:1])  # the k-d tree refuses such points (a ValueError)
    assert not broken[0, [10, 30]].isfinite().any()
    finite = torch.ones(64, dtype=torch.bool)
    finite[[10, 30]] = False
    assert torch.equal(broken[0, finite], fused[0, finite])


def test_the_kernel_runs_on_cpu_floats_without_gradients():
    x, bones = torch.zeros(1, 5, 3), torch.eye(4).expand(1, 24, 4, 4)
    assert _kernel_runs(x, bones) and _kernel_runs(x.double(), bones.double())
    assert not _kernel_runs(x.half(), bones.half())
    assert not _kernel_runs(x.double(), bones)
    assert not _kernel_runs(x.to("meta"), bones.to("meta"))
    assert not _kernel_runs(x.requires_grad_(True), bones)
    with torch.no_grad():
        assert _kernel_runs(x, bones)


def test_gradients_through_the_seeds_take_the_pytorch_path(posed_body):
    """The searches take no gradient through their seeds; the seeds asked for one still give it."""
    deformer, x, bones = posed_body
    x = x[:1, :100].clone().requires_grad_(True)
    seeds = deformer.seeds(x, bones[:1])
    (grad,) = torch.autograd.grad(seeds.sum(), x)
    assert grad.abs().sum() > 0


def test_without_the_kernel_the_pytorch_seeds_run_after_one_warning(posed_body, monkeypatch):
    deformer, x, bones = posed_body
    plain = plain_seeds(deformer, x, bones)

    def no_compiler():
        raise RuntimeError("Error building extension 'avatarlib_kernels': g++ not found")

    monkeypatch.setattr(extensions, "_build", no_compiler)
    monkeypatch.setattr(extensions, "_loaded", {})
    with pytest.warns(RuntimeWarning, match="kernels could not be built .*g.. not found"):
        fallback = deformer.seeds(x, bones)
    assert torch.equal(fallback, plain)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, then quietly PyTorch
        assert torch.equal(deformer.seeds(x, bones), plain)
