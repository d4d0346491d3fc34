"""What a model's normal maps show beyond the real ones: banding at the coarse volume's cell
period, and the wavelength of what a detail model adds (:mod:`avatarlib.spectrum`).

Legend: ``B`` maps, ``H`` = ``W`` map side.
"""

from __future__ import annotations

import torch

from avatarlib.normals import BACKGROUND
from avatarlib.spectrum import band_power, high_pass, peak_wavelength, radial_power_spectrum
from data_synth import normal_maps


def cell_frequency(model) -> float:
    """The frequency (cycles a pixel of the normal maps) at which the coarse model's feature
    volume repeats along y: a pixel's height over a cell's (the volume's y span over its H - 1
    intervals, ``align_corners``)."""
    H = model.generator.out_size[1]
    cell = float(model.bounds[1, 1] - model.bounds[0, 1]) / (H - 1)
    return normal_maps.EXTENT / normal_maps.RESOLUTION / cell


def banding_ratio(fake: torch.Tensor, real: torch.Tensor, frequency: float) -> float:
    """Banding of normal maps fake (B, 3, H, W) against real ones of the same people: the ratio
    of their vertical detail power within 10 % of ``frequency`` (cycles a pixel;
    :func:`avatarlib.spectrum.band_power`), each on its own figure."""
    power = lambda maps: band_power(
        maps.permute(0, 2, 3, 1), (maps != BACKGROUND).any(1), frequency
    )
    return power(fake) / power(real)


# The longest wavelength (pixels, 27 cm) counted as detail by :func:`detail_wavelengths`: the
# 5 x 5 high-pass keeps less than 3 % of the power of longer waves, and what a detail model adds
# there is a correction of the coarse shape, not a wrinkle.
DETAIL_BAND = 16.0


def detail_residual(maps: torch.Tensor, base: torch.Tensor):
    """What normal maps (B, 3, H, W) add to base maps (B, 3, H, W) of the same surfaces (a
    detail model's over the coarse shape's, or a scan's over the same scan without its
    wrinkles), after a 5 x 5 high-pass (:func:`avatarlib.spectrum.high_pass`), which weakens
    the large-scale corrections a detail model also makes to the coarse shape.

    Returns:
        (residual (B, H, W, 3), mask (B, H, W) bool): the pixels 2 inside the figure where the
        two maps see the same surface (a difference of at most 0.5 in every channel).
    """
    residual = (maps - base).permute(0, 2, 3, 1)
    figure = ((maps != BACKGROUND) & (base != BACKGROUND)).all(1)
    detail, inner = high_pass(residual, figure)
    return detail, inner & (residual.abs().amax(-1) < 0.5)


def detail_spectrum(maps: torch.Tensor, base: torch.Tensor):
    """The radial power spectrum (:func:`avatarlib.spectrum.radial_power_spectrum`) of
    :func:`detail_residual`: frequencies (H // 2,) in cycles a pixel, power (H // 2,)."""
    return radial_power_spectrum(*detail_residual(maps, base))


def detail_wavelengths(maps: torch.Tensor, base: torch.Tensor) -> tuple[float, float]:
    """The dominant wavelengths (pixels, :func:`avatarlib.spectrum.peak_wavelength`) of
    :func:`detail_spectrum`: over the whole spectrum, where a detail model's corrections of
    the coarse shape can be the peak, and within the detail band, up to :data:`DETAIL_BAND`."""
    spectrum = detail_spectrum(maps, base)
    return peak_wavelength(*spectrum), peak_wavelength(*spectrum, DETAIL_BAND)
