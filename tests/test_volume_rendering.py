"""Triplanes and the volume renderer against analytic cases: a hand-written bilinear lookup, a
constant-density slab (transmittance exp(-sigma d)), weights that sum to the opacity, inverse-CDF
sampling against scipy's Kolmogorov-Smirnov test, and the eikonal loss of a true distance."""

import numpy as np
import pytest
import scipy.stats
import torch

from avatarlib.ag3d.triplane import (
    PLANES,
    SdfDensity,
    TriplaneDecoder,
    eikonal_loss,
    sample_triplanes,
)
from avatarlib.ag3d.volume_rendering import (
    composite,
    importance_depths,
    render_rays,
    sample_pdf,
    stratified_depths,
)
from course.checks.ch06 import triplanes_reference


def test_triplane_lookup_matches_a_hand_written_bilinear_mean():
    g = torch.Generator().manual_seed(0)
    planes = torch.randn(2, 3, 4, 6, 6, generator=g, dtype=torch.float64)
    box = 2.4
    x = (torch.rand(2, 7, 3, generator=g, dtype=torch.float64) - 0.5) * 1.3 * box  # some outside
    got = sample_triplanes(planes, x, box)
    # the chapter check's hand-written bilinear mean over the three planes
    want = triplanes_reference(planes.numpy(), x.numpy(), box)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-10)
    assert PLANES == ((0, 1), (0, 2), (2, 1))  # AG3D's order: (x, y), (x, z), (z, y)


def test_a_constant_slab_transmits_exp_minus_sigma_d():
    sigma, d = 3.0, 0.4
    depths = (
        stratified_depths(
            torch.zeros(5), torch.full((5,), 2.0), 200, torch.Generator().manual_seed(0)
        )
        .sort(1)
        .values
    )
    inside = ((depths > 0.5) & (depths < 0.5 + d)).double()
    # the density switches at sample points: the slab is exactly the samples' span inside it
    first = inside.argmax(1)
    last = inside.shape[1] - 1 - inside.flip(1).argmax(1)
    rows = torch.arange(5)
    span = depths[rows, last] - depths[rows, first]
    density = sigma * inside.float()
    out = composite(depths, density, torch.ones(5, 200, 1))
    # intervals fully inside have density sigma; the two boundary intervals have sigma / 2
    boundary = (depths[rows, first] - depths[rows, first - 1]) + (
        depths[rows, last + 1] - depths[rows, last]
    )
    want = 1 - torch.exp(-sigma * span - sigma / 2 * boundary)
    assert torch.allclose(out.opacity, want, atol=1e-5)
    # white background: what the slab lets through is white
    white = composite(depths, density, torch.zeros(5, 200, 1), white_background=True)
    assert torch.allclose(white.values[:, 0], 1 - want, atol=1e-5)


def test_weights_are_non_negative_and_sum_to_the_opacity_at_most_one():
    g = torch.Generator().manual_seed(1)
    depths = stratified_depths(torch.zeros(50), torch.ones(50), 64, g).sort(1).values
    density = 30 * torch.rand(50, 64, generator=g)
    values = torch.rand(50, 64, 3, generator=g)
    out = composite(depths, density, values)
    assert (out.weights >= 0).all() and (out.opacity <= 1 + 1e-6).all()
    assert torch.allclose(out.weights.sum(1), out.opacity)
    assert ((out.depth >= depths[:, 0]) & (out.depth <= depths[:, -1])).all()
    with pytest.raises(ValueError, match="sorted"):
        composite(depths.flip(1), density, values)


def test_inverse_cdf_sampling_reproduces_a_known_distribution():
    bins = torch.tensor([[0.0, 1.0, 1.5, 3.0, 4.0]], dtype=torch.float64)
    weights = torch.tensor([[1.0, 4.0, 0.0, 2.0]], dtype=torch.float64)
    samples = sample_pdf(bins, weights, 20_000, torch.Generator().manual_seed(2))[0].numpy()
    edges, w = bins[0].numpy(), weights[0].numpy() + 1e-5
    mass = np.concatenate([[0], np.cumsum(w)]) / w.sum()

    def cdf(t):  # the piecewise-linear CDF of that density
        return np.interp(t, edges, mass)

    assert scipy.stats.kstest(samples, cdf).pvalue > 0.01
    assert ((samples > 1.5) & (samples < 3.0)).mean() < 1e-3  # the empty interval
    # importance sampling puts the fine samples where the coarse weights are
    depths = torch.linspace(0, 1, 33)[None]
    coarse = torch.zeros(1, 32)
    coarse[0, 20] = 1.0
    fine = importance_depths(depths, coarse, 1000, torch.Generator().manual_seed(3))
    near = ((fine > depths[0, 19]) & (fine < depths[0, 22])).float().mean()
    assert near > 0.8


def test_sdf_density_and_the_eikonal_loss():
    density = SdfDensity(0.1)  # beta starts at 0.1, |b| + 1e-4 above it
    d = torch.tensor([-1.0, 0.0, 1.0])
    assert torch.allclose(density(d), torch.sigmoid(d / 0.1) / 0.1)
    assert density(torch.tensor([5.0])).item() == pytest.approx(1 / 0.1, rel=1e-6)
    with torch.no_grad():
        density.beta.fill_(-0.05)  # learned below zero: |b| + floor
    assert density.sharpness.item() == pytest.approx(0.0501)
    sharp = SdfDensity(0.01, floor=0.004)
    with torch.no_grad():
        sharp.beta.zero_()
    assert sharp(torch.tensor([1.0])).item() == pytest.approx(1 / 0.004, rel=1e-6)  # the floor
    x = torch.randn(100, 3, requires_grad=True)
    (g,) = torch.autograd.grad((0.7 - x.norm(dim=-1)).sum(), x)  # a sphere's distance
    assert eikonal_loss(g).item() == pytest.approx(0.0, abs=1e-10)
    assert eikonal_loss(2 * g).item() == pytest.approx(1.0, rel=1e-5)
    decoder = TriplaneDecoder(channels=4, colour_features=3)
    sdf, colour = decoder(torch.randn(10, 4))
    assert sdf.shape == (10,) and colour.shape == (10, 3)
    assert (colour > -1e-3).all() and (colour < 1 + 1e-3).all()


def test_the_eikonal_double_backward_runs_through_the_triplanes():
    # the eikonal loss needs the gradient of the gradient through grid_sample (AG3D ships a
    # CUDA kernel for it); on this torch it must run on the CPU and be exact (gradcheck)
    g = torch.Generator().manual_seed(4)
    planes = torch.randn(1, 3, 2, 5, 5, generator=g, dtype=torch.float64, requires_grad=True)
    x = torch.rand(1, 6, 3, generator=g, dtype=torch.float64) - 0.5

    def loss(p):
        points = x.clone().requires_grad_(True)
        d = sample_triplanes(p, points, 2.0)[..., 0].sum()
        (grad,) = torch.autograd.grad(d, points, create_graph=True)
        return eikonal_loss(grad)

    assert torch.autograd.gradcheck(loss, (planes,))


def _sphere_bounds(origins, directions, radius):
    """near, far, hit of rays (R, 3) against the sphere of ``radius`` around the origin."""
    b = (origins * directions).sum(-1)
    disc = b.square() - (origins.square().sum(-1) - radius**2)
    hit, root = disc > 0, disc.clamp_min(0).sqrt()
    zero = torch.zeros_like(b)
    return torch.where(hit, (-b - root).clamp_min(0), zero), torch.where(hit, -b + root, zero), hit


def test_empty_space_skipping_cuts_evaluations_and_keeps_the_image():
    # a sphere of radius 0.5 (SDF positive inside, sharp density), seen by 32 x 32 parallel
    # rays; skipping keeps only points within 0.1 of 400 points on its surface
    g = torch.Generator().manual_seed(5)
    density = SdfDensity(0.005)

    def field(x):
        sdf = 0.5 - x.norm(dim=-1)
        return density(sdf), torch.stack([x[:, 0].abs(), x[:, 1].abs(), 0 * sdf + 0.5], -1)

    anchors = torch.nn.functional.normalize(torch.randn(400, 3, generator=g), dim=-1) * 0.5
    keep = lambda x: torch.cdist(x, anchors).amin(1) < 0.1
    u = torch.linspace(-0.7, 0.7, 32)
    y, x = torch.meshgrid(u, u, indexing="ij")
    origins = torch.stack([x.flatten(), y.flatten(), torch.full((1024,), 2.0)], -1)
    directions = torch.tensor([[0.0, 0.0, -1.0]]).expand(1024, 3)
    near, far, hit = _sphere_bounds(origins, directions, 0.7)
    full = render_rays(
        field, origins, directions, near, far, 48, 48, generator=torch.Generator().manual_seed(6)
    )
    skipped = render_rays(
        field,
        origins,
        directions,
        near,
        far,
        48,
        48,
        keep=keep,
        generator=torch.Generator().manual_seed(6),
    )
    mse = (full.composite.values - skipped.composite.values).square().mean()
    psnr = 10 * torch.log10(1 / mse.clamp_min(1e-12))
    assert psnr > 40, psnr
    assert full.evaluations >= 3 * skipped.evaluations, (full.evaluations, skipped.evaluations)
    # and the picture is the sphere: opaque inside its disc, white outside
    disc = origins[:, :2].norm(dim=-1) < 0.45
    assert (full.composite.opacity[disc] > 0.99).all()
    assert (full.composite.values[origins[:, :2].norm(dim=-1) > 0.55] > 0.99).all()
