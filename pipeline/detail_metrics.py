"""What a model's normal maps show beyond the real ones: banding at the coarse volume's cell
period, and the wavelength of what a detail model adds (:mod:`avatarlib.gdna.spectrum`).

Legend: ``B`` maps, ``H`` = ``W`` map side.
"""

from __future__ import annotations

import torch

from avatarlib._checks import check_tensor
from avatarlib.frechet import frechet_distance
from avatarlib.gdna.spectrum import band_power, high_pass, peak_wavelength, radial_power_spectrum
from avatarlib.normals import BACKGROUND, figure_of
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
    :func:`avatarlib.gdna.spectrum.band_power`), each on its own figure."""
    power = lambda maps: band_power(maps.permute(0, 2, 3, 1), figure_of(maps), frequency)
    return power(fake) / power(real)


# The longest wavelength (pixels, 27 cm) counted as detail by :func:`detail_wavelengths`: the
# 5 x 5 high-pass keeps less than 3 % of the power of longer waves, and what a detail model adds
# there is a correction of the coarse shape, not a wrinkle.
DETAIL_BAND = 16.0


def detail_residual(maps: torch.Tensor, base: torch.Tensor):
    """What normal maps (B, 3, H, W) add to base maps (B, 3, H, W) of the same surfaces (a
    detail model's over the coarse shape's, or a scan's over the same scan without its
    wrinkles), after a 5 x 5 high-pass (:func:`avatarlib.gdna.spectrum.high_pass`), which weakens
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
    """The radial power spectrum (:func:`avatarlib.gdna.spectrum.radial_power_spectrum`) of
    :func:`detail_residual`: frequencies (H // 2,) in cycles a pixel, power (H // 2,)."""
    return radial_power_spectrum(*detail_residual(maps, base))


def detail_wavelengths(maps: torch.Tensor, base: torch.Tensor) -> tuple[float, float]:
    """The dominant wavelengths (pixels, :func:`avatarlib.gdna.spectrum.peak_wavelength`) of
    :func:`detail_spectrum`: over the whole spectrum, where a detail model's corrections of
    the coarse shape can be the peak, and within the detail band, up to :data:`DETAIL_BAND`."""
    spectrum = detail_spectrum(maps, base)
    return peak_wavelength(*spectrum), peak_wavelength(*spectrum, DETAIL_BAND)


# --- Measures of surface detail that see the wrinkles (issue 42, section 1) ------------------

# The wavelength bands (pixels) of :func:`detail_band_features`, log-spaced by sqrt 2 from the
# Nyquist limit (2 pixels) to :data:`DETAIL_BAND`; the world's wrinkles (7 to 12 cm, 4.1 to 7
# pixels of the 128-pixel maps) fall in the 4 to 5.7 and 5.7 to 8 pixel bands.
DETAIL_BANDS = (2.0, 2.0 * 2**0.5, 4.0, 4.0 * 2**0.5, 8.0, 8.0 * 2**0.5, DETAIL_BAND)
# The band the wrinkles live in (pixels a period), for the cue audit.
WRINKLE_BAND = (4.0, 8.0)


def _checked_maps(maps: torch.Tensor, mask: torch.Tensor | None) -> tuple[dict, torch.Tensor]:
    """maps (B, 3, H, W) and mask (B, H, W) bool checked (None: each map's own figure); their
    sizes by name, and the mask."""
    dims = {}
    check_tensor("maps", maps, ("B", 3, "H", "W"), dims)
    if mask is None:
        mask = figure_of(maps)
    check_tensor("mask", mask, ("B", "H", "W"), dims, floating=False)
    return dims, mask


def band_powers(
    maps: torch.Tensor, mask: torch.Tensor | None = None, bands: tuple = DETAIL_BANDS
) -> torch.Tensor:
    """Per map and channel, the power of the figure's detail in wavelength bands.

    The detail is the maps' 5 x 5 high-pass on the figure (:func:`avatarlib.gdna.spectrum.
    high_pass`, zero off the pixels whose box lies on the figure); its 2D power spectrum,
    ``|FFT|^2 / (H W)`` divided by the number of those pixels, sums over all frequencies to the
    mean square detail per figure pixel (Parseval), and each band sums it over the ring of
    spatial frequencies 1 / hi < |f| <= 1 / lo cycles a pixel (radial, so waves of any
    direction count alike).

    Args:
        maps: (B, 3, H, W) normal maps, ``BACKGROUND`` off the figure.
        mask: (B, H, W) bool, the figure pixels that count (None: each map's own figure).
        bands: K + 1 increasing wavelengths (pixels) bounding K bands.

    Returns:
        (B, K, 3) band powers (mean square detail a figure pixel, per channel); a map without
        inner figure pixels gives zeros.
    """
    dims, mask = _checked_maps(maps, mask)
    edges = torch.as_tensor(bands, dtype=torch.float64)
    if len(edges) < 2 or not bool((edges[1:] > edges[:-1]).all()) or float(edges[0]) < 2.0:
        raise ValueError(f"bands: expected >= 2 increasing wavelengths >= 2 pixels, got {bands}")
    residual, inner = high_pass(maps.permute(0, 2, 3, 1), mask)  # (B, H, W, 3)
    H, W = dims["H"], dims["W"]
    power = torch.fft.fft2(residual.movedim(-1, 1).double()).abs().square()  # (B, 3, H, W)
    count = inner.flatten(1).sum(1).clamp_min(1).double()  # (B,)
    power = power / (H * W) / count[:, None, None, None]
    fy, fx = torch.fft.fftfreq(H, dtype=torch.float64), torch.fft.fftfreq(W, dtype=torch.float64)
    radius = (fy[:, None] ** 2 + fx[None, :] ** 2).sqrt()  # (H, W) cycles a pixel
    rings = torch.stack(
        [(radius > 1 / hi) & (radius <= 1 / lo) for lo, hi in zip(edges[:-1], edges[1:])]
    )  # (K, H, W)
    out = torch.einsum("bchw,khw->bkc", power, rings.double())
    return out.to(maps.dtype)


def detail_band_features(
    maps: torch.Tensor, mask: torch.Tensor | None = None, bands: tuple = DETAIL_BANDS
) -> torch.Tensor:
    """(B, 3 K) features of normal maps (B, 3, H, W): the log10 of :func:`band_powers` (with
    a floor of 1e-8), per band and channel; the input of :func:`detail_band_distance`."""
    return band_powers(maps, mask, bands).clamp_min(1e-8).log10().flatten(1)


def detail_band_distance(a: torch.Tensor, b: torch.Tensor, bands: tuple = DETAIL_BANDS) -> float:
    """A two-sample distance that sees surface detail: the Frechet distance
    (:func:`avatarlib.frechet.frechet_distance`) between the Gaussians of
    :func:`detail_band_features` of two sets of normal maps a (N, 3, H, W) and b (M, 3, H, W),
    N, M >= 2, each on its own figure.

    What it measures: how the distribution over maps of the detail's log power, band by band
    from 2 to 16 pixels a period and channel by channel, differs between the sets; a set without
    the wrinkles, blurred or noised moves the 4-8 pixel bands (or the shortest ones) by orders
    of magnitude, while pose, view, garment and body shape, which change what the bands hold
    much less, set the floor. Compare it with the distance between two disjoint sets of real
    maps (different people): that floor, not zero, is what "indistinguishable" reads.
    """
    return frechet_distance(
        detail_band_features(a, bands=bands), detail_band_features(b, bands=bands)
    )


def auroc(positive, negative) -> float:
    """The area under the ROC curve of scores that should be higher for ``positive`` (P,) than
    for ``negative`` (Q,): the Mann-Whitney U over P Q, the probability that a random positive
    scores above a random negative, ties counting one half (1: perfectly separated, 0.5:
    indistinguishable, 0: separated the other way). numpy arrays or tensors, P, Q >= 1."""
    import numpy as np

    p = np.asarray(positive, dtype=np.float64).ravel()
    q = np.asarray(negative, dtype=np.float64).ravel()
    if len(p) == 0 or len(q) == 0:
        raise ValueError(f"positive, negative: expected >= 1 score each, got {len(p)}, {len(q)}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("positive, negative: expected finite scores")
    scores = np.concatenate([p, q])
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # average ranks (1-based) over runs of equal scores
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_scores)) + 1]
    ends = np.r_[starts[1:], len(scores)]
    average = (starts + ends + 1) / 2.0  # mean of ranks start+1 .. end
    ranks[order] = np.repeat(average, ends - starts)
    u = ranks[: len(p)].sum() - len(p) * (len(p) + 1) / 2
    return float(u / (len(p) * len(q)))


# The quantiles and high-pass boxes of :func:`detail_energy_features`.
DETAIL_QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)
DETAIL_BOXES = (3, 5)


def detail_energy_features(
    maps: torch.Tensor,
    mask: torch.Tensor | None = None,
    boxes: tuple = DETAIL_BOXES,
    quantiles: tuple = DETAIL_QUANTILES,
) -> torch.Tensor:
    """(B, len(boxes) x len(quantiles)) features of normal maps (B, 3, H, W): for each high-pass
    box side (:func:`avatarlib.gdna.spectrum.high_pass`, 3 and 5 pixels: waves of up to about 6 and
    10 pixels), the log10 of the quantiles, over the figure's inner pixels, of the squared
    high-pass summed over channels (floor 1e-8); the input of :func:`detail_distance`.

    Quantiles rather than the mean: the mean square detail of a figure is dominated by a few
    strong edges inside it (hems, a limb in front of the torso, the face), which the wrinkles
    hardly change, while the lower quantiles read the texture of the smooth cloth between them,
    where the wrinkles raise the detail energy several times.

    Args:
        maps: (B, 3, H, W), ``BACKGROUND`` off the figure.
        mask: (B, H, W) bool, the figure pixels that count (None: each map's own figure).
        boxes: odd high-pass box sides.
        quantiles: in (0, 1).

    Returns:
        (B, F) float; a map without inner pixels gives the floor, -8.
    """
    dims, mask = _checked_maps(maps, mask)
    q = torch.as_tensor(quantiles, dtype=maps.dtype)
    if not bool(((q > 0) & (q < 1)).all()):
        raise ValueError(f"quantiles: expected values in (0, 1), got {quantiles}")
    features = []
    for box in boxes:
        residual, inner = high_pass(maps.permute(0, 2, 3, 1), mask, box)
        energy = residual.square().sum(-1).flatten(1)  # (B, H W)
        energy = energy.masked_fill(~inner.flatten(1), float("nan"))
        values = torch.nanquantile(energy, q, dim=1).T  # (B, Q); NaN for an empty map
        features.append(values.nan_to_num(0.0))
    return torch.cat(features, 1).clamp_min(1e-8).log10()


def detail_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """The course's measure of surface detail: the Frechet distance
    (:func:`avatarlib.frechet.frechet_distance`) between the Gaussians of
    :func:`detail_energy_features` of two sets of normal maps a (N, 3, H, W) and b (M, 3, H, W),
    N, M >= 2, each on its own figure.

    What it measures: how the distribution over maps of the fine-detail energy of the figure,
    quantile by quantile at two high-pass scales, differs between the sets. On the world's
    held-out people (``python -m pipeline.detail_audit --part metric``) the same people without
    their wrinkles are about 100 times, blurred about 40 and noised about 200 times further
    from other people's real maps than real maps of disjoint people are from each other; that
    floor, not zero, is what "indistinguishable" reads.
    """
    return frechet_distance(detail_energy_features(a), detail_energy_features(b))
