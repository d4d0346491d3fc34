"""gDNA's detail stage against hand-computed values and independent references: normals moved
with finite-difference tangents, gDNA's Eq. 11 at known angles, the GAN losses and R1 on tiny
discriminators whose gradients are known in closed form, the Frechet distance against scipy's
sqrtm, minibatch stddev against numpy, and the training loop's resume against an uninterrupted
run."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from avatarlib import adversarial as gan
from avatarlib.body.kinematics import axis_angle_to_matrix
from avatarlib.discriminator import Discriminator, minibatch_stddev
from avatarlib.frechet import FeatureNet, frechet_distance
from avatarlib.gdna.detail import (
    DetailRecipe,
    DiscriminatorInput,
    NormalField,
    SurfaceCache,
    cosine_loss,
    render_normal_maps,
    train_detail,
)
from avatarlib.gdna.latent_codes import LatentCodes
from avatarlib.normals import BACKGROUND, aggregate_normals, skin_normals


def _bones(matrices, translations=None):
    B = torch.eye(4).repeat(len(matrices), 1, 1)
    B[:, :3, :3] = matrices
    if translations is not None:
        B[:, :3, 3] = translations
    return B[None]


def test_skinned_normals_stay_orthogonal_to_skinned_tangents():
    torch.manual_seed(0)
    # two bones, one a rotation, one a shear-and-scale: the blend is not a rotation
    A0 = axis_angle_to_matrix(torch.tensor([[0.3, -0.5, 0.2]]))[0]
    A1 = torch.tensor([[1.3, 0.4, 0.0], [0.0, 0.8, 0.2], [0.1, 0.0, 1.1]])
    bones = _bones(torch.stack([A0, A1]), torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]]))
    n = torch.nn.functional.normalize(torch.randn(1, 50, 3), dim=-1)
    w = torch.softmax(torch.randn(1, 50, 2), -1)
    out = skin_normals(n, w, bones)
    M = (w[..., None, None] * bones[:, None, :, :3, :3]).sum(2)  # (1, 50, 3, 3)
    tangents = torch.linalg.cross(n, torch.randn(1, 50, 3))  # orthogonal to n
    moved = (M @ tangents[..., None])[..., 0]
    assert (out * moved).sum(-1).abs().max() < 1e-5
    assert torch.allclose(out.norm(dim=-1), torch.ones(1, 50), atol=1e-6)
    assert ((out * (M @ n[..., None])[..., 0]).sum(-1) > 0).all()  # still outward
    # one rigid bone: the normal turns with the rotation
    rigid = skin_normals(n, torch.ones(1, 50, 1), _bones(A0[None]))
    assert torch.allclose(rigid, n @ A0.T, atol=1e-6)


def test_aggregation_follows_gdna_eq_11_at_known_angles():
    coarse = torch.tensor([[0.0, 0.0, 1.0]]).repeat(3, 1)
    predicted = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    out = aggregate_normals(predicted, coarse, sigma=0.2)
    assert torch.allclose(out[0], coarse[0])
    g = math.exp(-1 / (8 * 0.04))  # n . n_coarse = 0: g = e^-3.125
    want = np.array([g, 0.0, 1 - g]) / np.hypot(g, 1 - g)
    np.testing.assert_allclose(out[1].numpy(), want, atol=1e-6)
    g = math.exp(-(0.2**2) / (8 * 0.04))  # n . n_coarse = 0.8
    want = np.array([0.0, 0.6 * g, 0.8 * g + 1 - g])
    np.testing.assert_allclose(out[2].numpy(), want / np.linalg.norm(want), atol=1e-6)
    with pytest.raises(ValueError, match="coarse: expected the shape"):
        aggregate_normals(predicted, coarse[:2])


def test_gan_losses_match_hand_computed_values():
    real, fake = torch.tensor([2.0, 0.0]), torch.tensor([-1.0, 3.0])
    sp = lambda u: math.log1p(math.exp(u))
    assert gan.generator_loss(fake).item() == pytest.approx((sp(1.0) + sp(-3.0)) / 2)
    assert gan.discriminator_loss(real, fake).item() == pytest.approx(
        (sp(-1.0) + sp(3.0)) / 2 + (sp(-2.0) + sp(0.0)) / 2
    )
    # at D = 0 everywhere both are log 2 per term: the optimum of a confused discriminator
    zero = torch.zeros(4)
    assert gan.discriminator_loss(zero, zero).item() == pytest.approx(2 * math.log(2))
    with pytest.raises(ValueError, match="fake_logits"):
        gan.generator_loss(torch.zeros(2, 1))


def test_r1_on_tiny_discriminators_with_known_gradients():
    torch.manual_seed(0)
    # linear D(I) = <W, I> + b: dD/dI = W, so R1 = |W|^2 for every image, and dR1/dW = 2 W
    linear = torch.nn.Linear(12, 1)
    D = lambda x: linear(x.flatten(1))[:, 0]
    images = torch.randn(5, 3, 2, 2)
    r1 = gan.r1_penalty(D, images)
    assert r1.item() == pytest.approx(linear.weight.square().sum().item(), rel=1e-6)
    r1.backward()
    assert torch.allclose(linear.weight.grad, 2 * linear.weight.detach(), atol=1e-6)
    # quadratic D(I) = a |I|^2 / 2: dD/dI = a I, so R1 = a^2 mean |I|^2
    a = torch.tensor(0.7, requires_grad=True)
    r1 = gan.r1_penalty(lambda x: a * x.square().flatten(1).sum(1) / 2, images)
    want = 0.49 * images.square().flatten(1).sum(1).mean()
    assert r1.item() == pytest.approx(want.item(), rel=1e-6)
    # the lazy schedule: gamma / 2 x every on every 16th step
    assert [gan.r1_weight(s) for s in (0, 1, 15, 16, 32)] == [80.0, 0.0, 0.0, 80.0, 80.0]


def test_frechet_distance_agrees_with_scipy_sqrtm():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 8)) @ rng.normal(size=(8, 8))
    b = rng.normal(0.3, 1.2, size=(200, 8)) @ rng.normal(size=(8, 8))
    ca, cb = np.cov(a.T), np.cov(b.T)
    root = scipy.linalg.sqrtm(ca @ cb).real
    want = np.sum((a.mean(0) - b.mean(0)) ** 2) + np.trace(ca + cb - 2 * root)
    got = frechet_distance(torch.tensor(a).float(), torch.tensor(b).float())
    assert got == pytest.approx(want, rel=1e-5)  # float32 inputs; float64 below
    got64 = frechet_distance(torch.tensor(a), torch.tensor(b))
    assert got64 == pytest.approx(want, rel=1e-6)
    assert frechet_distance(torch.tensor(a), torch.tensor(a)) == pytest.approx(0.0, abs=1e-8)
    with pytest.raises(ValueError, match="at least 2"):
        frechet_distance(torch.tensor(a[:1]), torch.tensor(b))


def test_unwrinkled_maps_smooth_the_clothes_and_keep_the_rest():
    """The same silhouette; the clothes' normals turn (measured on subject 0: 6.9 degrees on
    average, 77% of the figure by more than 2); the skin and hair stay (10% within 0.1)."""
    from pipeline.detail import real_maps, unwrinkled_maps

    real, smooth = real_maps(1), unwrinkled_maps(1)
    figure = (real != BACKGROUND).any(1)
    assert torch.equal(figure, (smooth != BACKGROUND).any(1))
    turn = torch.acos((real * smooth).sum(1).clamp(-1, 1)).rad2deg()[figure]
    assert 0.5 < (turn > 2).float().mean() < 0.95
    assert (turn < 0.1).float().mean() > 0.05


@pytest.mark.slow
def test_frechet_distance_of_normal_maps_orders_real_blurred_noised_and_smoothed():
    # the high-pass features see the wrinkles: 32 held-out people without them scored 1.8 x the
    # real ones (`python -m pipeline ablation`)
    from kornia.filters import gaussian_blur2d

    from pipeline.detail import real_maps, unwrinkled_maps

    train, held = real_maps(16), real_maps(8, first=64)
    features = FeatureNet()
    reference = features(train)
    mask = (held != BACKGROUND).any(1, keepdim=True)
    blurred = torch.where(mask, gaussian_blur2d(held, (5, 5), (1.0, 1.0)), held)
    noised = torch.where(
        mask,
        torch.nn.functional.normalize(
            held + 0.3 * torch.randn(held.shape, generator=torch.Generator().manual_seed(0)), dim=1
        ),
        held,
    )
    smooth = unwrinkled_maps(8, first=64)
    fd = {
        name: frechet_distance(features(maps), reference)
        for name, maps in (
            ("held", held),
            ("blurred", blurred),
            ("noised", noised),
            ("smooth", smooth),
        )
    }
    assert fd["held"] < min(fd["blurred"], fd["noised"], fd["smooth"]), fd


def test_minibatch_stddev_matches_numpy_and_the_discriminator_checks_its_input():
    x = torch.randn(8, 5, 4, 4)
    out = minibatch_stddev(x, group=4)
    groups = x.numpy().reshape(4, 2, 5, 4, 4)
    want = np.sqrt(groups.var(0) + 1e-8).mean((1, 2, 3))  # (2,)
    np.testing.assert_allclose(out[:, 5, 0, 0].numpy(), np.tile(want, 4), rtol=1e-5)
    assert torch.equal(out[:, :5], x)
    D = Discriminator(32, channels=(8, 16, 16))
    assert D(torch.randn(3, 3, 32, 32)).shape == (3,)
    with pytest.raises(ValueError, match=r"images: expected .*\(B, 3, 32, 32\)"):
        D(torch.randn(3, 3, 64, 64))
    with pytest.raises(ValueError, match="power of two"):
        Discriminator(48)


def toy_cache(images=6, resolution=16, seed=0, pixels=(60,)):
    """A cache of flat random pixels (image i has ``pixels[i % len(pixels)]`` of them) with
    identity camera transforms, and 'true' maps whose normals tilt by a per-subject amount
    (3 subjects): learnable from the detail code alone."""
    g = torch.Generator().manual_seed(seed)
    counts = [pixels[i % len(pixels)] for i in range(images)]
    pixel = [torch.randperm(resolution**2, generator=g)[:n].sort().values for n in counts]
    P = sum(counts)
    coarse = torch.tensor([[0.0, 0.0, 1.0]]).repeat(P, 1)
    cache = SurfaceCache(
        torch.arange(images) % 3,
        torch.arange(images) // 3,
        torch.cumsum(torch.tensor([0, *counts]), 0),
        torch.cat(pixel),
        torch.rand(P, 3, generator=g),
        torch.randn(P, 4, generator=g),
        coarse,
        torch.eye(3).repeat(P, 1, 1),
        resolution,
    )
    tilt = torch.tensor([0.0, 0.4, -0.4])[cache.image_subject]
    true = torch.nn.functional.normalize(torch.stack([tilt, 0 * tilt, 1 + 0 * tilt], 1), dim=1)
    real = torch.full((images, resolution * resolution, 3), BACKGROUND)
    for i in range(images):
        real[i, pixel[i]] = true[i]
    return cache, real.view(images, resolution, resolution, 3).permute(0, 3, 1, 2)


def test_an_untrained_field_paints_the_coarse_normals_at_the_cached_pixels():
    cache, real = toy_cache()
    field = NormalField(code_dim=2, feature_dim=4, width=16, depth=3)
    maps = render_normal_maps(field, cache, torch.tensor([4, 3]), torch.randn(3, 2))
    coarse_maps = render_normal_maps(None, cache, torch.tensor([4, 3]))
    assert torch.equal(maps, coarse_maps)
    seen = (maps != BACKGROUND).any(1)
    assert torch.equal(seen, (real[[4, 3]] != BACKGROUND).any(1))
    assert torch.allclose(maps.permute(0, 2, 3, 1)[seen], torch.tensor([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"images: expected indices in \[0, 6\)"):
        render_normal_maps(None, cache, torch.tensor([6]))
    with pytest.raises(ValueError, match="codes"):
        render_normal_maps(field, cache, torch.tensor([0]))
    # 1 - cos on the pixels both maps see: tilt 0.4 -> 1 - cos(atan 0.4)
    assert cosine_loss(maps, real[[4, 3]]).item() == pytest.approx(
        (0 + (1 - 1 / math.hypot(1, 0.4))) / 2, rel=1e-5
    )


@pytest.mark.slow
def test_detail_training_learns_the_codes_and_resumes_to_the_same_result(tmp_path):
    """On a toy cache, 1 - cos falls 90-fold while the discriminator warms up (measured 0.047 to
    0.0005); the field's steps equal a cosine-only run's until the warm-up ends and differ
    after it; a run stopped in the adversarial phase resumes to the uninterrupted one."""
    cache, real = toy_cache()
    recipe = DetailRecipe(steps=120, batch=4, lr=1e-2, warmup=100, every=10)

    def run(checkpoint=None, steps=None, adversarial=1.0):
        torch.manual_seed(0)
        field = NormalField(code_dim=2, feature_dim=4, width=16, depth=3)
        codes = LatentCodes(3, 2)
        D = Discriminator(16, channels=(4, 8)) if adversarial else None
        r = dataclasses.replace(recipe, steps=steps or recipe.steps, adversarial=adversarial)
        history = train_detail(field, codes, D, cache, real, r, checkpoint, progress=False)
        return field, codes, history

    field, codes, history = run()
    normal = [h["normal"] for h in history]
    assert np.mean(normal[90:100]) < 0.5 * np.mean(normal[:10])
    assert "r1" in history[0] and "r1" not in history[1] and "d" in history[1]
    cosine = [h["normal"] for h in run(adversarial=0.0)[2]]
    assert normal[:101] == pytest.approx(cosine[:101], rel=1e-6)  # step 100's loss: before its step
    assert normal[101:] != pytest.approx(cosine[101:], rel=1e-3)
    path = str(tmp_path / "detail.pt")
    run(path, steps=110)  # interrupted after 110 of 120 steps
    _, resumed_codes, resumed = run(path)
    assert [h["normal"] for h in resumed] == pytest.approx([h["normal"] for h in history])
    assert torch.equal(resumed_codes.codes, codes.codes)
    with pytest.raises(ValueError, match="another run"):
        train_detail(
            NormalField(2, 4, 16, 3),
            LatentCodes(3, 2),
            None,
            cache,
            real,
            DetailRecipe(steps=120, batch=4, adversarial=0.0),
            path,
            progress=False,
        )


def test_shared_figure_keeps_the_pixels_both_maps_cover():
    from avatarlib.gdna.detail import shared_figure

    real = torch.full((1, 3, 4, 4), BACKGROUND)
    fake = torch.full((1, 3, 4, 4), BACKGROUND)
    real[..., :3, :] = 0.5  # rows 0-2
    fake[..., 1:, :] = -0.5  # rows 1-3
    shown_real, shown_fake = shared_figure(real, fake)
    assert (shown_real[..., 1:3, :] == 0.5).all() and (shown_fake[..., 1:3, :] == -0.5).all()
    assert (shown_real[..., [0, 3], :] == BACKGROUND).all()
    assert (shown_fake[..., [0, 3], :] == BACKGROUND).all()
    with pytest.raises(ValueError, match="fake"):
        shared_figure(real, fake[..., :3])


def test_banding_ratio_sees_stripes_at_the_volumes_cell_period_and_not_elsewhere():
    """Real maps of one subject (18 views) with faint horizontal stripes added (amplitude 0.1
    in n_y): at the coarse volume's cell period the ratio rises well above 1; stripes of twice
    the period leave the cell band alone."""
    from torch.nn.functional import normalize

    from pipeline import coarse
    from pipeline.detail import real_maps
    from pipeline.detail_metrics import banding_ratio, cell_frequency

    real = real_maps(1)
    f = cell_frequency(coarse.build())
    # the volume's 32 cells over the neutral body's height and 30 cm, at 1.7 cm a pixel
    assert 0.2 < f < 0.35
    figure = (real != BACKGROUND).any(1, keepdim=True)
    y = torch.arange(real.shape[2], dtype=torch.float32)[:, None].expand(-1, real.shape[3])

    def striped(frequency):
        wave = torch.stack([0 * y, torch.sin(2 * math.pi * frequency * y), 0 * y])
        return torch.where(figure, normalize(real + 0.1 * wave, dim=1), real)

    assert banding_ratio(real, real, f) == pytest.approx(1.0)
    assert banding_ratio(striped(f), real, f) > 1.3
    assert banding_ratio(striped(f / 2), real, f) < 1.1


def test_detail_wavelength_finds_a_wave_added_to_real_maps():
    """Real maps of one subject (18 views) with a wave of 6 pixels added (0.02 in n_x) and a
    stronger one of 32 pixels (0.5; the high-pass keeps 4 % of it): over the whole spectrum
    the long wave is the peak, within the detail band the short one; the maps over themselves
    add nothing to find."""
    from torch.nn.functional import normalize

    from pipeline.detail import real_maps
    from pipeline.detail_metrics import DETAIL_BAND, detail_spectrum, detail_wavelengths

    real = real_maps(1)
    figure = (real != BACKGROUND).any(1, keepdim=True)
    y = torch.arange(real.shape[2], dtype=torch.float32)[:, None].expand(-1, real.shape[3])
    wave = lambda length, size: torch.stack(
        [size * torch.sin(2 * math.pi * y / length), 0 * y, 0 * y]
    )
    waved = torch.where(figure, normalize(real + wave(6.0, 0.02) + wave(32.0, 0.5), dim=1), real)
    whole, band = detail_wavelengths(waved, real)
    assert whole > DETAIL_BAND
    assert band == pytest.approx(6.0, rel=0.1)
    frequencies, power = detail_spectrum(real, real)
    assert len(frequencies) == real.shape[2] // 2 and float(power.abs().max()) == 0.0


@pytest.mark.slow
def test_the_detail_discriminator_learns_to_tell_real_maps_from_silhouettes():
    """The detail stage's discriminator (``pipeline.detail.build``) on 4 subjects' real maps
    against the same maps with every figure pixel facing the camera: L_D falls from chance
    (2 log 2) to below 0.2 within 60 steps of Eq. 10 at the recipe's learning rate. A sign
    error in the loss, a dead layer or a detached input keeps it at chance."""
    from pipeline import detail as stage

    torch.manual_seed(0)
    real = stage.real_maps(4)
    figure = (real != BACKGROUND).any(1, keepdim=True)
    flat = torch.where(figure, torch.tensor([0.0, 0.0, 1.0])[None, :, None, None], real)
    _, discriminator = stage.build()
    optimiser = torch.optim.Adam(discriminator.parameters(), gan.LEARNING_RATE, betas=(0.0, 0.99))
    generator, losses = torch.Generator().manual_seed(0), []
    for _ in range(60):
        batch = torch.randint(len(real), (8,), generator=generator)
        loss = gan.discriminator_loss(discriminator(real[batch]), discriminator(flat[batch]))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[0] == pytest.approx(2 * math.log(2), abs=0.1)
    assert np.mean(losses[-10:]) < 0.2


@pytest.mark.slow
def test_the_recipes_discriminator_tells_real_from_coarse_maps_of_new_people():
    """What the detail recipe shows its discriminator (``DiscriminatorInput``: the pixels both
    maps cover, high-passed) lets it tell 9 subjects' real maps from their coarse shape's, and
    then 3 new subjects' too: held-out accuracy >= 0.7 after 300 steps of Eq. 10 with the
    recipe's R1 (measured: 0.95 by step 300 on 48 subjects, ``python -m pipeline.detail_audit
    --part ladder``, rung R3). On the whole maps it stays at chance (rung R2); a high-pass that
    kept the pose's shading, or a gain that drowned the residual, fails this."""
    from pipeline import detail as stage

    model, codes, _ = stage.coarse.load()
    real, coarse = (
        stage.real_maps(12),
        stage.all_maps(None, stage.population_cache(model, codes, 12)),
    )
    recipe = DetailRecipe()
    shown = DiscriminatorInput(real[:162], recipe)
    real, coarse = shown(real, coarse)
    _, discriminator = stage.build()
    optimiser = torch.optim.Adam(discriminator.parameters(), recipe.lr, betas=gan.ADAM_BETAS)
    generator = torch.Generator().manual_seed(0)
    for step in range(300):
        batch = torch.randint(162, (recipe.batch,), generator=generator)
        loss = gan.discriminator_loss(discriminator(real[batch]), discriminator(coarse[batch]))
        weight = gan.r1_weight(step, recipe.gamma, recipe.r1_every)
        if weight:
            loss = loss + weight * gan.r1_penalty(discriminator, real[batch])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        right = torch.cat([discriminator(real[162:]) > 0, discriminator(coarse[162:]) < 0])
    assert right.float().mean() >= 0.7


@pytest.mark.parametrize("seed", [0, 1])
def test_the_shipped_adversarial_runs_played_a_real_game(seed):
    """Over the second half of each shipped adversarial run (``python -m pipeline detail``),
    the discriminator's mean loss stays below chance (<= 1.30, chance 2 log 2 = 1.386) while
    the field's stays above log 2 (>= 0.75): neither player wins outright. A discriminator
    that never learns (the course's first recipe: 1.379 and 0.700) fails it, and so does one
    that wins (L_D near 0, L_G large). The cosine runs of the same seed load and have no
    discriminator."""
    from pipeline import detail as stage

    _, codes, history = stage.load(stage.checkpoint("adversarial", seed))
    tail = history[len(history) // 2 :]
    assert len(history) == stage.RECIPE.steps and codes.codes.shape[0] == stage.coarse.SUBJECTS
    assert np.mean([h["d"] for h in tail]) <= 1.30
    assert np.mean([h["g"] for h in tail]) >= 0.75
    _, _, cosine = stage.load(stage.checkpoint("cosine", seed))
    assert len(cosine) == stage.RECIPE.steps and "d" not in cosine[-1]
