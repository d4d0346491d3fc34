"""AG3D's parts against independent references: the weight grid against trilinear reads of its
own nodes and the k-d tree weights, the body's distance against an analytic sphere, the
deformer against forward skinning, the modulated convolution against a per-image loop, and the
untrained model's renders against the rasterised body (its field is the body itself)."""

import dataclasses
import math
import re

import numpy as np
import pytest
import torch
import trimesh
from torch.nn import functional as F

from avatarlib.ag3d.body_sdf import BodySdf
from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.ag3d.discriminator import AG3DDiscriminator, crop
from avatarlib.ag3d.generator import ModulatedConv2d, TriplaneGenerator
from avatarlib.ag3d.model import AG3D, AG3DConfig, body_ray_bounds, project
from avatarlib.ag3d.training import AG3DRecipe, ImageData, head_weights, train_ag3d
from avatarlib.ag3d.triplane import sample_triplanes
from avatarlib.ag3d.volume_rendering import composite, sample_pdf
from avatarlib.body.lbs import lbs
from avatarlib.body.vertex_weights import VertexWeights
from avatarlib.fast_snarf.weight_grid import WeightGrid
from avatarlib.rasterize import rasterize_perspective
from course.checks import ch06

SMALL = AG3DConfig(
    channels=8, plane_resolution=16, features=8, resolution=16, focal=32.0, coarse=16, fine=16
)


@pytest.fixture(scope="module")
def model(body, rest):
    torch.manual_seed(0)
    return AG3D(rest.vertices[0], body.faces, body.weights, SMALL)


@pytest.fixture(scope="module")
def labels(body):
    from data_synth.images import world_to_camera
    from data_synth.poses import sample_poses
    from data_synth.subject import canonical_bones

    poses = torch.as_tensor(sample_poses(np.random.default_rng(0), 2), dtype=torch.float32)
    bones, _ = canonical_bones(body, torch.zeros(2, body.num_betas), poses)
    cameras = torch.stack([world_to_camera(0.3, 0.05), world_to_camera(2.5, -0.05)])
    return bones, cameras, poses


def test_the_library_passes_the_chapter_checks():
    def triplanes(planes, x, box):
        return sample_triplanes(planes, x, box)

    def composite_(depths, density, values, white):
        out = composite(depths, density, values, white)
        return out.values, out.opacity, out.weights

    def pdf(bins, weights, u):  # the library draws its own u: feed the check's through rand
        state = torch.random.get_rng_state()
        try:
            torch.rand = lambda *a, **k: u
            return sample_pdf(bins, weights, u.shape[1])
        finally:
            del torch.rand
            torch.random.set_rng_state(state)

    ch06.check_triplanes(triplanes)
    ch06.check_composite(composite_)
    ch06.check_ray_bounds(body_ray_bounds)
    ch06.check_idw(lambda x, v, w, k: VertexWeights(v, w, k)(x))


def test_the_weight_grid_reads_its_nodes_trilinearly(body, rest):
    grid = WeightGrid.from_body(rest.vertices[0], body.weights, resolution=(6, 10, 8))
    field = VertexWeights(rest.vertices[0], body.weights)
    lo, hi = grid.lo, grid.hi
    # a node: the k-d tree's weights exactly
    node = lo + (hi - lo) * torch.tensor([3 / 7, 4 / 9, 2 / 5])
    assert torch.allclose(grid(node[None]), field(node[None]), atol=1e-5)
    # between nodes: the trilinear mix of the eight corners, by hand
    step = (hi - lo) / torch.tensor([7.0, 9.0, 5.0])
    f = torch.tensor([0.3, 0.6, 0.45])
    x = node + f * step
    corners = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    want = sum(
        float(np.prod([f[a] if c else 1 - f[a] for a, c in enumerate(ijk)]))
        * field((node + torch.tensor(ijk, dtype=torch.float32) * step)[None])
        for ijk in corners
    )
    assert torch.allclose(grid(x[None]), want, atol=1e-5)
    # weights of a convex combination: non-negative, summing to one
    w = grid(rest.vertices[0][::50] + 0.03)
    assert (w >= -1e-6).all() and torch.allclose(w.sum(1), torch.ones(len(w)), atol=1e-5)


@pytest.mark.slow
def test_the_body_distance_of_a_sphere_is_analytic():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    sdf = BodySdf(
        torch.as_tensor(sphere.vertices, dtype=torch.float32),
        torch.as_tensor(sphere.faces),
        step=0.01,
        band=0.1,
    )
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 3, generator=g) * 0.15
    want = (0.3 - x.norm(dim=-1)).clamp(-0.1, 0.1)  # positive inside
    assert (sdf(x) - want).abs().max() < 3e-3
    assert sdf(torch.tensor([[2.0, 0.0, 0.0]])).item() == pytest.approx(-0.1)
    # its gradient (central differences over a voxel): the outward radial direction, inward
    shell = torch.nn.functional.normalize(torch.randn(200, 3, generator=g), dim=-1) * 0.28
    cos = (sdf.gradient(shell) * -torch.nn.functional.normalize(shell, dim=-1)).sum(-1)
    assert cos.min() > 0.99 and (sdf.gradient(shell).norm(dim=-1) - 1).abs().max() < 0.05


def test_the_deformer_recovers_canonical_points_skinned_forward(body, rest, labels):
    bones = labels[0][:1]
    deformer = BodyDeformer(rest.vertices[0], body.weights)
    g = torch.Generator().manual_seed(1)
    canonical = rest.vertices[0][torch.randint(0, len(rest.vertices[0]), (500,), generator=g)]
    canonical = canonical + 0.02 * torch.randn(500, 3, generator=g)
    posed = lbs(canonical[None], deformer.field(canonical)[None], bones)
    corr = deformer.canonical(posed, bones)
    err = (corr.points[0] - canonical[:, None]).norm(dim=-1)
    err = torch.where(corr.valid[0], err, torch.full_like(err, float("inf"))).amin(1)
    assert (err < 1e-3).float().mean() > 0.97, (err < 1e-3).float().mean()
    # and every valid candidate is a root: it skins to its posed point
    valid = corr.valid[0]
    x_c = corr.points[0][valid]
    back = lbs(x_c[None], deformer.field(x_c)[None], bones)[0]
    assert (back - posed[0][valid.nonzero()[:, 0]]).norm(dim=-1).max() < 1e-3


def test_modulated_convolution_matches_a_per_image_loop():
    torch.manual_seed(0)
    conv = ModulatedConv2d(4, 5, 6)
    torch.nn.init.normal_(conv.affine.weight)
    x, w = torch.randn(3, 4, 7, 7), torch.randn(3, 6)
    got = conv(x, w)
    for b in range(3):
        weight = conv.weight * conv.scale * conv.affine(w[b])[None, :, None, None]
        weight = weight / weight.square().sum((1, 2, 3), keepdim=True).sqrt()
        want = F.conv2d(x[b : b + 1], weight, conv.bias, padding=1)
        assert torch.allclose(got[b : b + 1], want, atol=1e-5)
    planes, style = TriplaneGenerator(channels=8, resolution=16)(torch.randn(2, 64))
    assert planes.shape == (2, 3, 8, 16, 16) and style.shape == (2, 64)


def test_projection_and_face_crops(labels):
    _, cameras, _ = labels
    from data_synth.images import TARGET_Y

    target = torch.tensor([0.0, TARGET_Y, 0.0]).expand(2, 3)
    assert torch.allclose(project(target, cameras, 48.0, 24), torch.zeros(2, 2), atol=1e-6)
    image = torch.zeros(1, 1, 32, 32)
    image[0, 0, 8, 20] = 1.0  # row 8, column 20
    centre = torch.tensor([[(20 / 32) * 2 - 1, (8 / 32) * 2 - 1]])  # its top-left corner
    out = crop(image, centre, window=0.25, size=8)  # columns 16-23, rows 4-11, 1:1
    assert out[0, 0, 4, 4] == 1.0 and out.sum() == 1.0


def test_the_untrained_field_is_the_body(model, body, rest, labels):
    """With the residual zero the renders show the posed body model: the mask matches the
    rasterised body mesh and the normals the mesh's."""
    bones, cameras, _ = labels
    sharp = dataclasses.replace(SMALL, resolution=64, focal=128.0)  # limbs 3 pixels wide
    model.config, small = sharp, model.config
    try:
        with torch.no_grad():
            out = model(
                torch.randn(2, SMALL.latent_dim),
                bones,
                cameras,
                generator=torch.Generator().manual_seed(0),
            )
    finally:
        model.config = small
    posed = lbs(rest.vertices.expand(2, -1, -1), body.weights, bones)
    for b in range(2):
        R, t = cameras[b, :3, :3], cameras[b, :3, 3]
        v = posed[b] @ R.T + t
        frags = rasterize_perspective(v, body.faces, sharp.resolution, sharp.focal)
        mask = frags.mask
        seen = out.opacity[b] > 0.5
        # the density's soft edge (beta 1 cm) widens the silhouette by up to a pixel
        grown = F.max_pool2d(mask[None, None].float(), 3, 1, 1)[0, 0] > 0
        assert (seen[mask]).float().mean() > 0.99
        assert (seen & ~grown).float().mean() < 0.002, (seen & ~grown).sum()
        mesh = trimesh.Trimesh(v.numpy(), body.faces.numpy(), process=False)
        normals = frags.interpolate(
            torch.tensor(np.array(mesh.vertex_normals), dtype=torch.float32), body.faces
        )  # (mask, 3)
        opaque = out.opacity[b][mask] > 0.95
        rendered = out.normals[b].permute(1, 2, 0)[mask][opaque]
        cos = (F.normalize(normals[opaque], dim=-1) * rendered).sum(-1)
        assert cos.median() > 0.9, cos.median()
    assert out.rgb.shape == (2, 3, 128, 128) and out.raw.shape == (2, 3, 64, 64)
    # off the body: white, and the normal map's background
    off = out.opacity < 1e-3
    assert torch.allclose(out.raw.permute(0, 2, 3, 1)[off], torch.ones(3), atol=1e-3)


def test_empty_space_skipping_on_a_body(model, labels):
    bones, cameras, _ = labels
    z = torch.randn(2, SMALL.latent_dim, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        planes, w = model.generator(z)
        runs = {
            name: model.render(
                planes,
                w,
                bones,
                cameras,
                skip=skip,
                bounds=bounds,
                generator=torch.Generator().manual_seed(3),
            )
            for name, skip, bounds in (
                ("plain", False, "sphere"),
                ("skip", True, "sphere"),
                ("body", True, "body"),
            )
        }
    mse = (runs["plain"].raw - runs["skip"].raw).square().mean()
    assert -10 * math.log10(float(mse)) > 40
    assert runs["plain"].evaluations >= 3 * runs["skip"].evaluations
    # the body's ray bounds put the samples where the body is: more of them are evaluated
    # than with one sphere, still fewer than the plain renderer's
    assert runs["body"].evaluations <= runs["plain"].evaluations / 2


def test_the_sdf_gradient_is_the_finite_difference(model):
    """The field's gradient: the residual's by autograd (against finite differences), plus the
    body distance's smoothed gradient (against the sphere's analytic one, above)."""
    planes = torch.randn(1, 3, SMALL.channels, 16, 16) * 0.5
    model.decoder.net[-1].weight.data.normal_(0, 0.01)  # a residual of a few cm (tanh unsaturated)
    try:
        x = model.deformer.vertices[::400] + 0.01
        sdf, _, grad = model.canonical_field(planes, x)
        residual = lambda p: model.canonical_field(planes, p)[0] - model.prior(p)
        eps = 1e-3
        fd = torch.stack(
            [(residual(x + eps * e) - residual(x - eps * e)) / (2 * eps) for e in torch.eye(3)], -1
        )
        g_res = grad - model.prior.gradient(x)
        assert g_res.abs().max() > 0.05  # not trivially zero
        assert torch.allclose(g_res, fd, atol=2e-3), (g_res - fd).abs().max()
    finally:
        torch.nn.init.zeros_(model.decoder.net[-1].weight)


def _train_tiny(body, rest, labels, path, disc=None, **recipe):
    """train_ag3d of a small model on two random images (batch 2, a save every step, R1 every
    other step; ``recipe``: other fields), resumable through ``path``; ``disc``: the
    discriminator to train (None: a new small one)."""
    bones, cameras, poses = labels
    r = SMALL.resolution
    g = torch.Generator().manual_seed(4)
    condition = torch.randn(2, 5, generator=g)
    data = ImageData(
        torch.rand(2, 3, 2 * r, 2 * r, generator=g),
        torch.rand(2, 3, r, r, generator=g),
        bones,
        cameras,
        condition,
        torch.zeros(2, 2),
    )
    torch.manual_seed(0)
    model = AG3D(rest.vertices[0], body.faces, body.weights, SMALL)
    disc = disc or AG3DDiscriminator(r, 5, 16, channels=(8, 8, 8))
    recipe = AG3DRecipe(**{"batch": 2, "every": 1, "r1_every": 2, **recipe})
    return train_ag3d(model, disc, data, recipe, path)


@pytest.mark.slow
def test_training_resumes_to_the_same_result(body, rest, labels, tmp_path):
    def run(steps, path):
        return _train_tiny(body, rest, labels, path, steps=steps)

    straight, h1 = run(3, str(tmp_path / "a.pt"))
    run(2, str(tmp_path / "b.pt"))
    resumed, h2 = run(3, str(tmp_path / "b.pt"))
    assert h1["loss_d"] == pytest.approx(h2["loss_d"], rel=1e-5)
    for p, q in zip(straight.parameters(), resumed.parameters()):
        assert torch.allclose(p, q, atol=1e-6)


@pytest.mark.slow
def test_the_normal_discriminators_join_in_the_second_stage(body, rest, labels):
    """AG3D supp. Eq. 1's two stages: before ``normal_from`` the normal heads take no part (their
    weights do not move), the image and face heads do; from it on, all four train."""

    def trained(steps):
        torch.manual_seed(1)
        disc = AG3DDiscriminator(SMALL.resolution, 5, 16, channels=(8, 8, 8))
        before = {k: [p.clone() for p in h.parameters()] for k, h in disc.heads.items()}
        _train_tiny(body, rest, labels, None, disc=disc, steps=steps, normal_from=2)
        return {
            k: any(not torch.equal(p, q) for p, q in zip(h.parameters(), before[k]))
            for k, h in disc.heads.items()
        }

    assert trained(2) == {"image": True, "face": True, "normal": False, "face_normal": False}
    assert all(trained(3).values())


def _heads_and_inputs(B: int = 3):
    """A small discriminator of four heads, random inputs for each, their condition."""
    torch.manual_seed(0)
    disc = AG3DDiscriminator(16, 5, 16, channels=(8, 8, 8))
    g = torch.Generator().manual_seed(1)
    sizes = {"image": (6, 32), "normal": (3, 16), "face": (3, 16), "face_normal": (3, 8)}
    inputs = {k: torch.randn(B, c, r, r, generator=g) for k, (c, r) in sizes.items()}
    return disc, inputs, torch.randn(B, 5, generator=g)


def test_the_summed_generator_loss_splits_into_parts_whose_gradients_add_up():
    """generator_objective's parts: their gradients through each head sum to the loss's
    (autograd of softplus(-sum_i lambda_i D_i)); Eq. 1's form is the sum of the parts itself."""
    from avatarlib.ag3d.training import generator_objective

    disc, inputs, c = _heads_and_inputs()
    weights = {"image": 1.0, "face": 1.0, "normal": 0.05, "face_normal": 0.05}
    for summed in (True, False):
        x = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
        loss, parts = generator_objective(disc.logits(x, c, weights), weights, summed)
        whole = torch.autograd.grad(loss, list(x.values()), retain_graph=True)
        split = torch.autograd.grad(sum(parts.values()), list(x.values()))
        for a, b in zip(whole, split):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    total = sum(w * disc.heads[k](inputs[k], c) for k, w in weights.items())
    loss, _ = generator_objective(disc.logits(inputs, c, weights), weights, True)
    torch.testing.assert_close(loss, F.softplus(-total).mean())


def test_the_summed_r1_is_the_squared_gradient_of_the_summed_logit():
    """One R1 on S = sum_i lambda_i D_i over all of a picture's inputs: its squared gradient,
    by autograd on S itself, equals what the D step adds, sum_i lambda_i^2 R1_i."""
    from avatarlib import adversarial as gan

    disc, inputs, c = _heads_and_inputs()
    weights = {"image": 1.0, "face": 1.0, "normal": 0.05, "face_normal": 0.05}
    x = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
    total = sum(w * disc.heads[k](x[k], c) for k, w in weights.items())
    grads = torch.autograd.grad(total.sum(), list(x.values()))
    want = sum(g.square().flatten(1).sum(1) for g in grads).mean()
    got = sum(w**2 * gan.r1_penalty(disc.heads[k], inputs[k], c) for k, w in weights.items())
    torch.testing.assert_close(got, want, rtol=1e-5, atol=0)


@pytest.mark.slow
def test_the_summed_form_trains_and_probes_the_gradient_cosine(body, rest, labels):
    _, history = _train_tiny(body, rest, labels, None, steps=2, summed=True, probe_every=1)
    cosines = history["grad_cosine"]
    assert len(cosines) == 2 and all(-1 <= c <= 1 for c in cosines), cosines
    _, history = _train_tiny(body, rest, labels, None, steps=1, summed=True)
    assert math.isnan(history["grad_cosine"][0])  # not probed


def test_head_weights_follow_the_recipe_and_its_stages():
    disc = AG3DDiscriminator(16, 5, 16, channels=(8, 8, 8))
    recipe = AG3DRecipe(normal_from=10)
    assert head_weights(disc, recipe, 9) == {"image": 1.0, "face": 1.0}
    assert head_weights(disc, recipe, 10) == {
        "image": 1.0,
        "face": 1.0,
        "normal": 0.05,
        "face_normal": 0.05,
    }
    no_normal = AG3DDiscriminator(16, 5, 16, normal=False, channels=(8, 8, 8))
    assert head_weights(no_normal, recipe, 10) == {"image": 1.0, "face": 1.0}
    with pytest.raises(ValueError, match="no weight for the head 'face'"):
        head_weights(disc, AG3DRecipe(weights={"image": 1.0, "normal": 1.0}), 0)


@pytest.mark.parametrize("padding, framed", [("replicate", False), ("zeros", True)])
def test_super_resolution_of_a_white_image_draws_no_frame(padding, framed):
    """The super-resolution's convolutions see past the border: repeating the border pixels, a
    white image stays uniform; zero padding (the control) darkens or lightens its border."""
    from avatarlib.ag3d.generator import SuperResolution

    torch.manual_seed(0)
    sr = SuperResolution(4, w_dim=8, width=8, padding_mode=padding)
    torch.nn.init.normal_(sr.to_rgb.weight)
    out = sr(torch.ones(1, 4, 8, 8), torch.randn(1, 8))[0]  # (3, 16, 16)
    spread = float((out - out[:, 8:9, 8:9]).detach().abs().amax())
    assert (spread > 1e-3) == framed, spread


@pytest.mark.slow
def test_resuming_with_another_recipe_is_an_error(body, rest, labels, tmp_path):
    """A resume state holds its recipe: another one (here R1 weighted 0.5, not 1) would mix two
    runs, so it is refused, before any step; more steps of the same recipe are not another run."""
    path = str(tmp_path / "run.pt")
    _train_tiny(body, rest, labels, path, steps=1)
    before = open(path, "rb").read()
    with pytest.raises(ValueError, match=re.escape(f"checkpoint {path} was made by another run")):
        _train_tiny(body, rest, labels, path, steps=2, gamma=0.5)
    assert open(path, "rb").read() == before  # nothing trained, nothing saved
    _, history = _train_tiny(body, rest, labels, path, steps=2)
    assert len(history["loss_d"]) == 2
