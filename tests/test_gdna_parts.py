"""gDNA's coarse-stage parts against independent references: numpy statistics for the code
table, torch's instance_norm for AdaIN, a linear field (which trilinear interpolation reproduces
exactly) for the feature volume lookup, the body model's own vertices for the warp, and a rigid
skinning field (posed occupancy = the canonical one at the point moved back) for the model."""

import numpy as np
import pytest
import torch
from test_snarf_avatar import rigid_bones

from avatarlib.gdna.coarse import CoarseModel
from avatarlib.gdna.generator import AdaIN, ShapeGenerator, sample_volume
from avatarlib.gdna.latent_codes import LatentCodes
from avatarlib.gdna.warp import WarpField, warp_loss
from avatarlib.snarf.occupancy import OccupancyNetwork, occupancy_loss
from avatarlib.snarf.skinning_field import SkinningField
from data_synth.skeleton import DA_POSE, PARENTS


def test_codes_start_at_zero_and_are_regularised_by_their_mean_square():
    codes = LatentCodes(5, 4)
    assert (codes(torch.arange(5)) == 0).all()
    with torch.no_grad():
        codes.codes.copy_(torch.arange(20.0).view(5, 4))
    index = torch.tensor([1, 3])
    want = np.mean(np.arange(20.0).reshape(5, 4)[[1, 3]] ** 2)
    assert codes.regulariser(index).item() == pytest.approx(want)
    with pytest.raises(ValueError, match=r"index: expected scan indices in \[0, 5\)"):
        codes(torch.tensor([5]))
    with pytest.raises(ValueError, match="integer"):
        codes(torch.tensor([0.0]))


def test_codes_are_sampled_from_their_per_dimension_gaussian():
    rng = np.random.default_rng(0)
    table = rng.normal([1.0, -2.0, 0.0], [0.5, 2.0, 0.1], (400, 3))
    codes = LatentCodes(400, 3)
    with torch.no_grad():
        codes.codes.copy_(torch.tensor(table, dtype=torch.float32))
    mean, std = codes.gaussian()
    np.testing.assert_allclose(mean, table.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(std, table.std(0, ddof=1), rtol=1e-4)
    samples = codes.sample(20000, generator=torch.Generator().manual_seed(0)).numpy()
    np.testing.assert_allclose(samples.mean(0), table.mean(0), atol=0.05)
    np.testing.assert_allclose(samples.std(0), table.std(0, ddof=1), rtol=0.03)
    half = codes.sample(20000, scale=0.5, generator=torch.Generator().manual_seed(0)).numpy()
    np.testing.assert_allclose(half.std(0), 0.5 * samples.std(0), rtol=1e-4)


def test_adain_is_instance_norm_with_the_codes_scale_and_shift():
    torch.manual_seed(0)
    adain = AdaIN(6, 3)
    torch.nn.init.normal_(adain.style.weight)
    h, z = 3 * torch.randn(2, 6, 3, 4, 5) + 1, torch.randn(2, 3)
    gamma, beta = adain.style(z).detach().chunk(2, 1)
    want = torch.cat(
        [
            torch.nn.functional.instance_norm(h[b : b + 1], weight=gamma[b], bias=beta[b])
            for b in range(2)
        ]
    )
    np.testing.assert_allclose(adain(h, z).detach(), want, atol=1e-5)


def test_generator_modulates_each_sample_by_its_own_code():
    torch.manual_seed(0)
    gen = ShapeGenerator(code_dim=4, channels=(8, 6, 5), start=(2, 3, 4))
    for p in gen.parameters():  # styles that depend on the code
        torch.nn.init.normal_(p, std=0.3)
    z = torch.randn(3, 4)
    out = gen(z)
    assert out.shape == (3, 5, 8, 12, 16) and gen.out_features == 5
    alone = torch.cat([gen(z[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(out.detach(), alone.detach(), atol=1e-5)  # no mixing across B
    assert (out[0] - out[1]).abs().max() > 1e-3
    with pytest.raises(ValueError, match=r"z: expected shape \(B, 4\)"):
        gen(torch.zeros(2, 5))


def test_volume_lookup_reproduces_a_linear_field():
    bounds = torch.tensor([[-1.0, -0.5, -0.25], [1.0, 1.5, 0.25]])
    D, H, W = 4, 7, 6
    z, y, x = torch.meshgrid(
        *(
            torch.linspace(float(bounds[0, i]), float(bounds[1, i]), n)
            for i, n in ((2, D), (1, H), (0, W))
        ),
        indexing="ij",
    )
    volume = torch.stack([x + 2 * y + 3 * z, x * 0 + 1])[None]  # (1, 2, D, H, W)
    g = torch.Generator().manual_seed(0)
    p = bounds[0] + torch.rand(1, 50, 3, generator=g) * (bounds[1] - bounds[0])
    got = sample_volume(volume.double(), p.double(), bounds)
    want = p[0, :, 0] + 2 * p[0, :, 1] + 3 * p[0, :, 2]
    np.testing.assert_allclose(got[0, :, 0], want, atol=1e-6)
    np.testing.assert_allclose(got[0, :, 1], 1.0, atol=1e-12)
    far = torch.tensor([[[5.0, 0.5, 0.0]]])  # beyond x = 1
    assert sample_volume(volume, far, bounds)[0, 0, 0].item() == pytest.approx(1 + 1.0)
    p = p.double().requires_grad_(True)
    (grad,) = torch.autograd.grad(sample_volume(volume.double(), p, bounds)[..., 0].sum(), p)
    np.testing.assert_allclose(grad[0], np.tile([1.0, 2.0, 3.0], (50, 1)), atol=1e-6)


def test_warp_starts_as_identity_and_learns_the_body_models_size(body):
    pose = torch.as_tensor(DA_POSE[None], dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(8, 10, generator=g)
    vertices = body(betas, pose.expand(8, -1, -1)).vertices[:, ::20]
    neutral = body(torch.zeros(1, 10), pose).vertices[0, ::20]
    torch.manual_seed(0)
    warp = WarpField(width=64)
    before = warp_loss(warp, vertices, neutral, betas)
    assert before.item() == pytest.approx((vertices - neutral).square().mean().item(), rel=1e-6)
    optimiser = torch.optim.Adam(warp.parameters(), lr=3e-3)
    for _ in range(300):
        loss = warp_loss(warp, vertices, neutral, betas)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < 0.05 * before.item()
    with pytest.raises(ValueError, match=r"betas: expected shape \(B=8, 10\)"):
        warp(vertices, betas[:, :3])


class OneBoneConditioned(torch.nn.Module):
    """Weights one-hot on ``bone`` everywhere, taking (and ignoring) a code."""

    def __init__(self, bone, cond_features, J=24):
        super().__init__()
        self.bone, self.J, self.cond_features = bone, J, cond_features
        self.bias = torch.nn.Parameter(torch.zeros(()))

    def forward(self, x, cond):
        assert cond.shape == (len(x), self.cond_features)
        return (
            torch.nn.functional.one_hot(torch.full((len(x),), self.bone), self.J).to(x)
            + 0 * self.bias
        )


def _small_coarse(skinning=None):
    torch.manual_seed(0)
    gen = ShapeGenerator(code_dim=4, channels=(8, 6), start=(2, 4, 4))
    for p in gen.parameters():
        torch.nn.init.normal_(p, std=0.3)
    bounds = torch.tensor([[-1.0, -1.2, -0.3], [1.0, 1.0, 0.3]])
    occupancy = OccupancyNetwork(
        frequencies=2, width=32, depth=3, skips=(), cond_features=6, geometric_init=False
    )
    return CoarseModel(PARENTS, bounds, 4, gen, occupancy, skinning, WarpField(width=16))


def test_coarse_model_under_a_rigid_field_reads_the_volume_at_the_point_moved_back():
    model = _small_coarse(OneBoneConditioned(4, 4))
    with torch.no_grad():  # a warp that is not the identity
        torch.nn.init.normal_(model.warp.mlp.layers[-1].weight, std=0.1)
    bones, posed = rigid_bones(), 0.5 * torch.randn(2, 30, 3)
    z, betas = torch.randn(2, 4), torch.randn(2, 10)
    with torch.no_grad():
        out = model(posed, bones, z, betas)
        inv = torch.linalg.inv(bones[:, 4])
        back = torch.einsum("bij,bnj->bni", inv[:, :3, :3], posed) + inv[:, None, :3, 3]
        neutral = model.warp(back, betas)
        features = sample_volume(model.generator(z), neutral, model.bounds)
        want = model.occupancy(neutral.reshape(-1, 3), features.reshape(60, -1)).view(2, 30)
    assert out.correspondences.valid.any(-1).all()
    np.testing.assert_allclose(out.logits, want, atol=1e-4)
    assert (out.candidates[~out.correspondences.valid] == -1e4).all()


def test_coarse_model_loss_reaches_codes_skinning_warp_and_generator():
    model = _small_coarse(
        SkinningField(parents=PARENTS.tolist(), width=16, depth=2, cond_features=4)
    )
    z = torch.randn(1, 4, requires_grad=True)
    posed = 0.3 * torch.randn(1, 40, 3)
    out = model(posed, rigid_bones(1, 2), z, torch.randn(1, 10))
    occupancy_loss(out.logits, posed[..., 0] > 0).backward()
    for name in ("skinning", "warp", "generator", "occupancy"):
        grads = [p.grad for p in getattr(model, name).parameters() if p.grad is not None]
        assert grads and sum(g.abs().sum() for g in grads) > 0, name
    assert z.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"z: expected shape \(B=1, 4\)"):
        model(posed, rigid_bones(1, 2), torch.zeros(1, 5), torch.zeros(1, 10))


def test_coarse_training_lowers_every_loss(tmp_path, body):
    from avatarlib.gdna.coarse import CoarseRecipe, train_coarse
    from data_synth.subject import load_population

    scans = load_population(3, n_near=2000, n_box=250)
    assert scans.bones.shape == (3, 24, 4, 4) and scans.joints.shape == (3, 24, 3)
    da = torch.tensor(DA_POSE, dtype=torch.float32)
    vertices = body(scans.betas, da.expand(3, -1, -1)).vertices[:, ::10]
    neutral = body(torch.zeros(1, 10), da[None]).vertices[0, ::10]
    model = _small_coarse(SkinningField(parents=PARENTS.tolist(), width=32, cond_features=4))
    codes = LatentCodes(3, 4)
    before = warp_loss(model.warp, vertices, neutral, scans.betas).item()
    recipe = CoarseRecipe(
        steps=40,
        warmup=20,
        bootstrap_steps=20,
        batch=2,
        points=100,
        lr=3e-3,
        warp_steps=0,
        freeze_warp=False,
    )  # the joint training alone moves the warp
    history = train_coarse(
        model,
        codes,
        scans,
        body,
        da,
        recipe,
        checkpoint=str(tmp_path / "coarse.pt"),
        progress=False,
    )
    assert warp_loss(model.warp, vertices, neutral, scans.betas).item() < 0.9 * before
    bce = [h["bce"] for h in history if "bce" in h]
    assert np.mean(bce[-5:]) < np.mean(bce[:5])
    assert history[0]["joint_weights"] > history[19]["joint_weights"]
    assert codes.codes.abs().sum() > 0  # the codes were learned
    with pytest.raises(ValueError, match="codes: expected one per scan"):
        train_coarse(model, LatentCodes(2, 4), scans, body, da)


def test_a_frozen_warp_keeps_its_fit_through_joint_training(body):
    import copy

    from avatarlib.gdna.coarse import CoarseRecipe, fit_warp, train_coarse
    from data_synth.subject import load_population

    scans = load_population(2, n_near=2000, n_box=250)
    da = torch.tensor(DA_POSE, dtype=torch.float32)
    model = _small_coarse(SkinningField(parents=PARENTS.tolist(), width=32, cond_features=4))
    recipe = CoarseRecipe(steps=6, warmup=2, bootstrap_steps=2, batch=2, points=50, warp_steps=20)
    # the same random stream: train_coarse fits the warp first, as fit_warp does here
    reference = copy.deepcopy(model.warp)
    torch.manual_seed(1)
    fit_warp(reference, body, da, scans.betas, recipe.warp_steps)
    torch.manual_seed(1)
    history = train_coarse(model, LatentCodes(2, 4), scans, body, da, recipe, progress=False)
    fitted, after = reference.state_dict(), model.warp.state_dict()
    untrained = _small_coarse(None).warp.state_dict()
    assert any(not torch.equal(fitted[k], untrained[k]) for k in fitted)  # the fit moved it
    assert all(torch.equal(fitted[k], after[k]) for k in fitted)  # and nothing else did
    assert all("warp" in h for h in history) and any("bce" in h for h in history)
    assert all(p.requires_grad for p in model.warp.parameters())  # given back trainable
    with pytest.raises(ValueError, match="freeze_warp"):
        train_coarse(
            model, LatentCodes(2, 4), scans, body, da, CoarseRecipe(warp_steps=0), progress=False
        )


@pytest.mark.slow
def test_warp_fitted_alone_maps_unseen_bodies_onto_the_neutral_one(body):
    from avatarlib.gdna.coarse import fit_warp

    da = torch.tensor(DA_POSE, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    pool, unseen = torch.randn(64, 10, generator=g), torch.randn(16, 10, generator=g)
    with torch.no_grad():
        shaped = body(unseen, da.expand(16, -1, -1)).vertices
    neutral = body(torch.zeros(1, 10), da[None]).vertices[0]
    torch.manual_seed(0)
    warp = WarpField(width=64)
    with torch.no_grad():
        before = (warp(shaped, unseen) - neutral).norm(dim=-1).mean()
    fit_warp(warp, body, da, pool, steps=600)
    with torch.no_grad():
        after = (warp(shaped, unseen) - neutral).norm(dim=-1).mean()
    assert after < 0.35 * before, (before, after)  # measured: 41 mm to 10 mm


def test_coarse_mesh_of_a_ball_and_rigid_reposing():
    class Ball(torch.nn.Module):
        """Occupancy logits of a ball of radius 0.3 about the origin, features ignored."""

        cond_features = 6

        def forward(self, x, cond):
            return 0.3 - x.norm(dim=-1) + 0 * cond.sum(-1)

    model = _small_coarse(OneBoneConditioned(4, 4))
    model.occupancy = Ball()
    z, betas = torch.randn(1, 4), torch.zeros(1, 10)
    bounds = torch.tensor([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])
    mesh = model.mesh(z, betas, bounds, resolution=64)  # the untrained warp: identity
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.faces) > 1000 and np.abs(radius - 0.3).max() < 1.0 / 64
    bones = rigid_bones(2, 7)
    posed = model.repose(torch.as_tensor(mesh.vertices[:50]), z, bones)
    want = (
        torch.einsum("bij,nj->bni", bones[:, 4, :3, :3], torch.as_tensor(mesh.vertices[:50]))
        + bones[:, 4, None, :3, 3]
    )
    np.testing.assert_allclose(posed, want, atol=1e-5)
