"""The radial power spectrum against analytic waves, and the world's wrinkles against it: the
normal maps resolve them (at least 4 pixels a period)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from avatarlib.gdna.spectrum import (
    band_power,
    dominant_wavelength,
    gaussian_high_pass,
    high_pass,
    radial_power_spectrum,
    vertical_power_spectrum,
)
from data_synth.identity import WRINKLE_WAVELENGTH
from data_synth.normal_maps import EXTENT, RESOLUTION, azimuths, render_normal_map
from data_synth.scans import make_scan, scan_poses, subject, subject_figure


def wave(wavelength, angle, size=128):
    y, x = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    phase = 2 * math.pi * (x * math.cos(angle) + y * math.sin(angle)) / wavelength
    return torch.sin(phase)[None, ..., None].expand(1, size, size, 3).float()


@pytest.mark.parametrize("wavelength, angle", [(3.0, 0.3), (5.0, 1.0), (8.0, 0.0), (16.0, 2.0)])
def test_dominant_wavelength_of_a_plane_wave(wavelength, angle):
    # the rings are 1 / 128 cycles a pixel wide: the peak is the ring nearest 1 / wavelength
    ring = round(128 / wavelength)
    assert dominant_wavelength(wave(wavelength, angle)) == pytest.approx(128 / ring)


def test_the_peak_among_short_wavelengths_only():
    # a strong long wave over a weak short one: the whole spectrum peaks at the long one
    r = 3 * wave(32.0, 0.0) + wave(8.0, 0.5)
    assert dominant_wavelength(r) == pytest.approx(32.0)
    assert dominant_wavelength(r, longest=16) == pytest.approx(128 / round(128 / 8))
    with pytest.raises(ValueError, match="longest"):
        dominant_wavelength(r, longest=1.0)


def test_mask_and_mean():
    r = wave(8.0, 0.5) + 5.0  # an offset is not detail
    mask = torch.zeros(1, 128, 128, dtype=torch.bool)
    mask[:, 32:96, 32:96] = True
    frequencies, power = radial_power_spectrum(r, mask)
    assert frequencies[0] == 1 / 128 and frequencies[-1] == 0.5 and len(power) == 64
    assert dominant_wavelength(r, mask) == pytest.approx(8.0)
    with pytest.raises(ValueError, match="mask"):
        radial_power_spectrum(r, mask[:, :64])


def test_world_wrinkles_are_resolved_by_the_normal_maps():
    """Normal maps of two clothed subjects with and without their wrinkles, 3 views each: the
    difference (the wrinkles' signal, away from the outline) peaks at a wavelength of at least
    4 pixels, and little of its power lies at shorter ones."""
    assert WRINKLE_WAVELENGTH[0] / (EXTENT / RESOLUTION) >= 4
    residuals, masks = [], []
    for index in (1, 2):
        who, pose = subject(0, index), scan_poses(0, index, "random", 1)[0]
        scan = make_scan(who, pose, n_near=0, n_box=0, n_surface=0)
        v, f = torch.as_tensor(scan["vertices"]), torch.as_tensor(scan["faces"]).long()
        for azimuth in azimuths()[::6]:
            wrinkled, mask = render_normal_map(subject_figure(who, pose), v, f, float(azimuth))
            smooth, _ = render_normal_map(
                subject_figure(who, pose, wrinkled=False), v, f, float(azimuth)
            )
            residuals.append(wrinkled - smooth)
            masks.append(mask)
    r, mask = torch.stack(residuals), torch.stack(masks)
    mask = -F.max_pool2d(-mask[:, None].float(), 5, 1, 2)[:, 0] > 0.5  # 2 pixels off the outline
    mask &= r.abs().amax(-1) < 0.5  # a hit that moved onto another surface
    frequencies, power = radial_power_spectrum(r, mask)
    assert dominant_wavelength(r, mask) >= 4
    assert float(power[frequencies > 0.25].sum() / power.sum()) < 0.2
    assert np.isfinite(power.numpy()).all()


def stripes(wavelength, along="y", size=64):
    """(1, size, size, 3) sin waves across y (horizontal bands) or x, on a square figure in the
    middle; the mask."""
    y, x = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    t = y if along == "y" else x
    maps = torch.sin(2 * math.pi * t / wavelength)[None, ..., None].expand(1, size, size, 3)
    mask = torch.zeros(1, size, size, dtype=torch.bool)
    mask[:, 8:56, 8:56] = True
    return maps.float(), mask


def test_high_pass_keeps_detail_and_drops_ramps_and_the_outline():
    y, x = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    ramp = (0.1 * x + 0.05 * y)[None, ..., None].expand(1, 32, 32, 2)
    mask = torch.zeros(1, 32, 32, dtype=torch.bool)
    mask[:, 4:28, 6:26] = True
    residual, inner = high_pass(ramp, mask)
    # the box mean of a linear function is its centre value; only pixels 2 inside count
    assert torch.allclose(residual, torch.zeros_like(residual), atol=1e-5)
    assert inner.sum() == (24 - 4) * (20 - 4) and not (inner & ~mask).any()
    spikes = torch.zeros(1, 32, 32, 1)
    spikes[0, 16, 16] = 1.0
    residual, _ = high_pass(spikes, mask)
    assert residual[0, 16, 16, 0] == pytest.approx(1 - 1 / 25)
    with pytest.raises(ValueError, match="odd"):
        high_pass(ramp, mask, size=4)


def test_band_power_sees_horizontal_bands_at_their_frequency_only():
    bands, mask = stripes(4.0, "y")
    across, _ = stripes(4.0, "x")
    f = 1 / 4
    assert band_power(bands, mask, f) > 100 * band_power(bands, mask, f / 2)
    assert band_power(bands, mask, f) > 100 * band_power(across, mask, f)
    frequencies, power = vertical_power_spectrum(*high_pass(bands, mask))
    assert frequencies[power.argmax()] == pytest.approx(f)
    with pytest.raises(ValueError, match="no frequency"):
        band_power(bands, mask, 0.3, width=0.01)


def test_gaussian_high_pass_is_scipys_normalised_convolution():
    """The maps minus sum(g * m * x) / sum(g * m), g scipy's Gaussian (mirrored at the image
    border, cut at 3 sigma), on a random figure; zero off it; a ramp far from the outline is
    smooth (its blur is itself) and leaves nothing; the gradient is the float64 gradcheck's."""
    from scipy.ndimage import gaussian_filter

    generator = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 3, 40, 36, generator=generator, dtype=torch.float64)
    mask = torch.zeros(2, 40, 36, dtype=torch.bool)
    mask[0, 5:30, 8:30] = True
    mask[1, 12:40, 0:20] = True  # touching the border
    blur = lambda a: gaussian_filter(a, 2.0, mode="mirror", truncate=3.0)
    expected = np.zeros(maps.shape)
    for b in range(2):
        m = mask[b].double().numpy()
        for c in range(3):
            x = maps[b, c].numpy()
            expected[b, c] = (x - blur(x * m) / np.maximum(blur(m), 1e-6)) * m
    residual = gaussian_high_pass(maps, mask, 2.0)
    np.testing.assert_allclose(residual.numpy(), expected, atol=1e-12)
    assert (
        residual.dtype == torch.float64
        and float(residual[~mask[:, None].expand_as(maps)].abs().max()) == 0.0
    )

    y, x = torch.meshgrid(torch.arange(40.0), torch.arange(36.0), indexing="ij")
    ramp = (0.02 * x + 0.03 * y).expand(1, 3, 40, 36)
    big = torch.zeros(1, 40, 36, dtype=torch.bool)
    big[0, 2:38, 2:34] = True
    inner = gaussian_high_pass(ramp, big, 2.0)[0, :, 9:31, 9:27]  # 7 px (> 3 sigma) inside
    assert float(inner.abs().max()) < 1e-5

    small = maps[:1, :1, :16, :16].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: gaussian_high_pass(t, mask[:1, :16, :16], 1.5), small)
    with pytest.raises(ValueError, match="sigma"):
        gaussian_high_pass(maps, mask, 0.0)
    with pytest.raises(ValueError, match="mask"):
        gaussian_high_pass(maps, mask[:, :, :10], 2.0)
    with pytest.raises(ValueError, match=r"above 3 sigma \(6 pixels\), got 6 x 36"):
        gaussian_high_pass(maps[:, :, :6], mask[:, :6], 2.0)
