"""The measures of surface detail of the detail-stage audit (issue 42): AUROC against analytic
cases, the band powers against plane waves, and the band-spectrum distance on small synthetic
normal maps (a sphere-like figure with smooth variation, with and without a band-limited
texture), never the world's caches."""

import functools
import math

import numpy as np
import pytest
import torch
from torch.nn.functional import normalize

from avatarlib.normals import BACKGROUND
from pipeline.detail_metrics import (
    DETAIL_BANDS,
    auroc,
    band_powers,
    detail_band_distance,
    detail_band_features,
    detail_distance,
    detail_energy_features,
)

SIZE = 64


@functools.cache
def figures(n, seed, texture=None, wavelength=(4.5, 7.0), amplitude=0.3):
    """n normal maps (n, 3, SIZE, SIZE): a disc figure of random radius and centre whose normals
    vary smoothly (a sphere's, tilted by a random low-frequency field), with, if ``texture``,
    a plane wave of random direction and a wavelength in ``wavelength`` pixels tilting x and y
    by up to ``amplitude``; BACKGROUND off the figure. Cached: callers must not change it."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(SIZE).float(), torch.arange(SIZE).float(), indexing="ij")
    maps = []
    for _ in range(n):
        r = 18 + 8 * torch.rand((), generator=g)
        cx, cy = 32 + 4 * torch.randn(2, generator=g)
        u, v = (x - cx) / r, (y - cy) / r
        inside = u**2 + v**2 < 1
        nz = (1 - u**2 - v**2).clamp_min(0.05).sqrt()
        n_ = torch.stack([u, v, nz])
        k = torch.randn(2, 2, generator=g) * 0.08  # smooth, long-wave tilt
        phase = torch.rand(2, generator=g) * 6.3
        n_[0] += 0.2 * torch.sin(k[0, 0] * x + k[0, 1] * y + phase[0])
        n_[1] += 0.2 * torch.sin(k[1, 0] * x + k[1, 1] * y + phase[1])
        if texture:
            angle = torch.rand((), generator=g) * math.pi
            lam = wavelength[0] + (wavelength[1] - wavelength[0]) * torch.rand((), generator=g)
            t = torch.sin(2 * math.pi * (x * angle.cos() + y * angle.sin()) / lam)
            n_[0] += amplitude * t * angle.cos()
            n_[1] += amplitude * t * angle.sin()
        n_ = normalize(n_, dim=0)
        maps.append(torch.where(inside[None], n_, torch.full_like(n_, BACKGROUND)))
    return torch.stack(maps)


def test_auroc_analytic_values():
    assert auroc([3, 4, 5], [0, 1, 2]) == 1.0  # perfectly separated
    assert auroc([0, 1, 2], [3, 4, 5]) == 0.0  # separated the other way
    assert auroc([1, 2, 3], [1, 2, 3]) == 0.5  # identical sets
    assert auroc([7, 7], [7, 7, 7]) == 0.5  # all tied
    # ties count one half: (1 > 1 ? 0.5) + (2 > 1 : 1) over 2 pairs
    assert auroc([1, 2], [1]) == pytest.approx(0.75)
    assert auroc(torch.tensor([0.5]), np.array([0.1, 0.9])) == pytest.approx(0.5)


def test_auroc_is_the_pairwise_probability():
    rng = np.random.default_rng(0)
    p, q = rng.integers(0, 6, 40).astype(float), rng.integers(1, 7, 31).astype(float)
    brute = ((p[:, None] > q[None]).sum() + 0.5 * (p[:, None] == q[None]).sum()) / (40 * 31)
    assert auroc(p, q) == pytest.approx(brute, abs=1e-12)
    assert auroc(p, q) == pytest.approx(1 - auroc(q, p), abs=1e-12)
    with pytest.raises(ValueError, match="positive"):
        auroc([], [1.0])


@pytest.mark.parametrize("wavelength, band", [(2.5, 0), (5.0, 2), (7.0, 3), (12.0, 5)])
def test_band_powers_of_a_plane_wave(wavelength, band):
    """A plane wave over a whole map puts its power into the band of its wavelength, and the
    bands' total is its mean square (Parseval) as far as the 5 x 5 high-pass keeps it."""
    y, x = torch.meshgrid(torch.arange(SIZE).float(), torch.arange(SIZE).float(), indexing="ij")
    t = torch.sin(2 * math.pi * (x * 0.8 + y * 0.6) / wavelength)
    maps = torch.stack([t, 0 * t, 0 * t])[None] * 0.1
    mask = torch.ones(1, SIZE, SIZE, dtype=torch.bool)
    p = band_powers(maps, mask)  # (1, K, 3)
    assert p.shape == (1, len(DETAIL_BANDS) - 1, 3)
    assert int(p[0, :, 0].argmax()) == band
    assert float(p[0, band, 0]) > 0.6 * float(p[0, :, 0].sum())  # leakage: the map is no period
    assert float(p[0, :, 1:].abs().max()) < 1e-10  # channels kept apart
    assert float(p[0, :, 0].sum()) <= 0.005 * 1.0001  # no more than the wave's mean square


def test_band_powers_check_their_inputs():
    with pytest.raises(ValueError, match="maps"):
        band_powers(torch.zeros(2, SIZE, SIZE, 3))
    with pytest.raises(ValueError, match="bands"):
        band_powers(torch.zeros(1, 3, SIZE, SIZE), bands=(4.0, 3.0))
    with pytest.raises(ValueError, match="mask"):
        band_powers(torch.zeros(1, 3, SIZE, SIZE), torch.ones(1, SIZE, SIZE - 1, dtype=bool))


@pytest.mark.parametrize("distance", [detail_distance, detail_band_distance])
def test_identical_sets_are_at_zero_and_a_texture_is_far_above_the_floor(distance):
    a, b = figures(40, 0), figures(40, 1)
    assert distance(a, a) == pytest.approx(0.0, abs=1e-6)
    floor = distance(a, b)  # two draws of the same kind of figure
    textured = distance(figures(40, 2, texture=True), b)
    assert textured > 5 * floor  # a band-limited texture is seen, well above the floor
    # and a textured set is near another textured set, not near the plain ones
    assert distance(figures(40, 3, texture=True), figures(40, 2, texture=True)) < textured / 5


def test_a_texture_in_the_wrinkle_band_moves_those_bands():
    plain, textured = figures(16, 3), figures(16, 3, texture=True)
    gain = (band_powers(textured) / band_powers(plain).clamp_min(1e-12)).mean((0, 2))  # (K,)
    wrinkle_bands = gain[2:4]  # 4 to 5.7 and 5.7 to 8 pixels
    assert float(wrinkle_bands.min()) > 10
    assert float(wrinkle_bands.min()) > 3 * float(gain[[0, 5]].max())
    features = detail_band_features(plain)
    assert features.shape == (16, 3 * (len(DETAIL_BANDS) - 1)) and features.isfinite().all()


def test_energy_quantiles_read_the_texture_not_a_few_edges():
    """A few strong edges inside the figure (a hem, an occluding limb) move the mean detail
    energy but not the lower quantiles; a texture over the whole figure moves them all."""
    plain = figures(8, 6)
    edged = plain.clone()
    inside = (plain != BACKGROUND).any(1, keepdim=True)
    edged[:, 0, 31, 20:44] += 1.0  # a line of tilted normals across the figure
    edged = torch.where(inside, normalize(edged, dim=1), plain)
    textured = figures(8, 6, texture=True)
    f_plain, f_edged, f_tex = (detail_energy_features(m) for m in (plain, edged, textured))
    assert f_plain.shape == (8, 10)
    q25 = [1, 6]  # the 25 % quantile at both boxes
    assert float((f_edged[:, q25] - f_plain[:, q25]).abs().max()) < 0.15  # < 1.4 x
    assert float((f_tex[:, q25] - f_plain[:, q25]).min()) > 0.5  # > 3 x
    mean_energy = lambda m: band_powers(m).sum((1, 2))
    assert float((mean_energy(edged) / mean_energy(plain)).min()) > 1.5  # the mean moves
    with pytest.raises(ValueError, match="quantiles"):
        detail_energy_features(plain, quantiles=(0.0, 0.5))


def test_blur_and_noise_are_seen():
    from kornia.filters import gaussian_blur2d

    real, other = figures(40, 4, texture=True), figures(40, 5, texture=True)
    floor = detail_band_distance(real, other)
    inside = (real != BACKGROUND).any(1, keepdim=True)
    blurred = torch.where(inside, gaussian_blur2d(real, (5, 5), (1.0, 1.0)), real)
    noise = 0.3 * torch.randn(real.shape, generator=torch.Generator().manual_seed(0))
    noised = torch.where(inside, normalize(real + noise, dim=1), real)
    assert detail_band_distance(blurred, other) > 5 * floor
    assert detail_band_distance(noised, other) > 5 * floor
    floor = detail_distance(real, other)
    assert detail_distance(blurred, other) > 5 * floor
    assert detail_distance(noised, other) > 5 * floor


def test_band_strength_counts_what_is_added_in_the_wrinkle_band_only():
    """Waves in the 4-8 pixel band added to the smooth figures carry power there; the same
    added at 12-14 pixels carry several times less (the 5 x 5 high-pass and the band edges);
    the figures against themselves carry none."""
    from pipeline.detail_ablation import band_strength

    base = figures(8, 1)
    inside = band_strength(figures(8, 1, True, (5.0, 6.0)), base)
    outside = band_strength(figures(8, 1, True, (12.0, 14.0)), base)
    assert band_strength(base, base) == 0.0
    assert inside > 5 * outside > 0


def test_the_order_marks_only_gaps_beyond_twice_the_spread():
    from pipeline.detail_ablation import order

    report = {"m": {"a": 1.0, "b": 2.0, "c": 2.3}, "m_spread": {"a": 0.2, "b": 0.4, "c": 0.1}}
    assert order(report, "m") == "a < b ~ c"  # 1.0 > 2 x 0.4; 0.3 < 2 x 0.4
    report["m_spread"]["a"] = 0.6
    assert order(report, "m") == "a ~ b ~ c"
