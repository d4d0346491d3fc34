"""The radial power spectrum of normal-map residuals: which wavelengths a map's detail has.

A detail signal r (the normals minus a smooth version of them, inside the figure) is resolvable
at a map's resolution when its period covers several pixels; a wave of fewer than 2 pixels a
period is aliased (Nyquist), and a model cannot learn it from such maps. The power spectrum of
r, averaged over rings of equal spatial frequency |f| (cycles a pixel), shows where its energy
lies; its peak gives the dominant wavelength 1 / |f| in pixels.

Banding, stripes across the body at one period (a feature volume's cell, say), shows in the
*vertical* spectrum instead: the power of each column's 1D FFT, at one frequency along y.
:func:`high_pass` gives the residual of a whole normal map (the map minus its local mean on the
figure, away from the outline), so a model's maps and the real ones can be compared by
:func:`band_power` without a smooth version of either.

Legend: ``B`` maps, ``H`` = ``W`` map side.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from .._checks import check_number, check_tensor


def radial_power_spectrum(
    residual: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring-averaged power of residual maps.

    residual: (B, H, W, C) with H = W, e.g. normals minus their smooth version; mask: None or
    (B, H, W) bool, the pixels that count (others are zeroed, and each map is first made
    zero-mean inside its mask, so the figure's outline adds little).
    returns: frequencies (H // 2,) in cycles a pixel (1 / H .. 1 / 2), power (H // 2,), the
    mean over maps, channels and the ring of |FFT|^2.
    """
    dims = {}
    check_tensor("residual", residual, ("B", "H", "H", "C"), dims)
    if mask is not None:
        check_tensor("mask", mask, ("B", "H", "H"), dims, floating=False)
        inside = mask[..., None].to(residual.dtype)
        mean = (residual * inside).sum((1, 2), keepdim=True) / inside.sum(
            (1, 2), keepdim=True
        ).clamp_min(1)
        residual = (residual - mean) * inside
    H = dims["H"]
    power = torch.fft.fft2(residual.movedim(-1, 1)).abs().pow(2).mean((0, 1))  # (H, W)
    like = dict(dtype=residual.dtype, device=residual.device)
    f = torch.fft.fftfreq(H, **like)
    radius = (f[:, None] ** 2 + f[None, :] ** 2).sqrt()
    ring = (radius * H).round().long()  # ring index
    keep = (ring >= 1) & (ring <= H // 2)
    total = torch.zeros(H // 2 + 1, **like).index_add_(0, ring[keep], power[keep])
    count = torch.zeros(H // 2 + 1, **like).index_add_(0, ring[keep], torch.ones_like(power[keep]))
    rings = torch.arange(1, H // 2 + 1, **like)
    return rings / H, total[1:] / count[1:].clamp_min(1)


def peak_wavelength(
    frequencies: torch.Tensor, power: torch.Tensor, longest: float | None = None
) -> float:
    """The wavelength (pixels) at the peak of a spectrum (:func:`radial_power_spectrum`'s
    frequencies (N,) in cycles a pixel and power (N,)), among wavelengths up to ``longest``
    pixels (None: all)."""
    if longest is not None:
        check_number("longest", longest, 2.0)
        power = power.masked_fill(frequencies < 1 / longest, -1.0)
    return float(1 / frequencies[power.argmax()])


def dominant_wavelength(
    residual: torch.Tensor, mask: torch.Tensor | None = None, longest: float | None = None
) -> float:
    """:func:`peak_wavelength` of :func:`radial_power_spectrum`.  residual: (B, H, W, C), mask
    (B, H, W) or None."""
    return peak_wavelength(*radial_power_spectrum(residual, mask), longest)


def high_pass(maps: torch.Tensor, mask: torch.Tensor, size: int = 5):
    """Detail of images (B, H, W, C) on a figure mask (B, H, W) bool: the maps minus their mean
    over the figure pixels of a ``size`` x ``size`` box, and the pixels whose box lies wholly
    on the figure (the outline's step is not detail).

    Returns:
        (residual (B, H, W, C), inner (B, H, W) bool): the residual, zero off ``inner``.
    """
    dims = {}
    check_tensor("maps", maps, ("B", "H", "W", "C"), dims)
    check_tensor("mask", mask, ("B", "H", "W"), dims, floating=False)
    check_number("size", size, 1, integer=True)
    if size % 2 == 0:
        raise ValueError(f"size: expected an odd box side, got {size}")
    box = lambda t: F.avg_pool2d(t, size, 1, size // 2, count_include_pad=True)
    m = mask[:, None].to(maps.dtype)  # (B, 1, H, W)
    x = maps.movedim(-1, 1) * m
    mean = box(x) / box(m).clamp_min(1e-6)
    inner = box(m)[:, 0] > 1 - 1e-6
    return ((x - mean) * inner[:, None]).movedim(1, -1), inner


def gaussian_high_pass(maps: torch.Tensor, mask: torch.Tensor, sigma: float = 2.0) -> torch.Tensor:
    """Detail of images (B, C, H, W) on a figure mask (B, H, W) bool: the maps minus their
    Gaussian blur of ``sigma`` pixels taken over the figure alone (a normalised convolution, so
    the background does not bleed into the outline), zero off the figure; differentiable.

    :func:`high_pass`'s box keeps only the pixels whose box lies on the figure, for measuring;
    this one keeps every figure pixel, for a network to look at (the course's detail
    discriminator sees it, :class:`avatarlib.gdna.detail.DiscriminatorInput`).
    """
    dims = {}
    check_tensor("maps", maps, ("B", "C", "H", "W"), dims)
    check_tensor("mask", mask, ("B", "H", "W"), dims, floating=False)
    check_number("sigma", sigma, 0.0, strict=True)
    radius = math.ceil(3 * sigma)
    if min(dims["H"], dims["W"]) <= radius:  # the image is mirrored at its border
        raise ValueError(
            f"maps: expected H and W above 3 sigma ({radius} pixels), got {dims['H']} x {dims['W']}"
        )
    x = torch.arange(-radius, radius + 1, dtype=maps.dtype, device=maps.device)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    g = g / g.sum()

    def blur(t):  # separable, reflected at the image border
        c = t.shape[1]
        t = F.pad(t, (radius,) * 4, mode="reflect")
        t = F.conv2d(t, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
        return F.conv2d(t, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)

    m = mask[:, None].to(maps.dtype)
    smooth = blur(maps * m) / blur(m).clamp_min(1e-6)
    return (maps - smooth) * m


def vertical_power_spectrum(
    residual: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Power by frequency along y: the 1D FFT of every column of residual (B, H, W, C) inside
    mask (B, H, W) bool (zeroed outside), |FFT|^2 averaged over maps, columns and channels and
    divided by the share of pixels inside, so that figures of different sizes compare.

    Returns:
        frequencies (H // 2,) cycles a pixel (1 / H .. 1 / 2), power (H // 2,).
    """
    dims = {}
    check_tensor("residual", residual, ("B", "H", "W", "C"), dims)
    check_tensor("mask", mask, ("B", "H", "W"), dims, floating=False)
    H = dims["H"]
    inside = mask[..., None].to(residual.dtype)
    power = torch.fft.rfft(residual * inside, dim=1).abs().pow(2).mean((0, 2, 3))  # (H // 2 + 1,)
    share = inside.mean().clamp_min(1e-12)
    frequencies = torch.fft.rfftfreq(H, dtype=residual.dtype)
    return frequencies[1 : H // 2 + 1], power[1 : H // 2 + 1] / share


def band_power(
    maps: torch.Tensor, mask: torch.Tensor, frequency: float, width: float = 0.1
) -> float:
    """The vertical power of the maps' detail (:func:`high_pass`, :func:`vertical_power_spectrum`)
    summed over frequencies within ``width`` (relative) of ``frequency`` (cycles a pixel).

    maps: (B, H, W, C) images; mask: (B, H, W) bool, the figure. Divide two of these (a model's
    maps by real ones of the same people) for a banding ratio.
    """
    check_number("frequency", frequency, 0.0, strict=True)
    check_number("width", width, 0.0)
    residual, inner = high_pass(maps, mask)
    f, power = vertical_power_spectrum(residual, inner)
    band = (f >= frequency * (1 - width)) & (f <= frequency * (1 + width))
    if not band.any():
        raise ValueError(
            f"frequency, width: no frequency of the {maps.shape[1]}-pixel maps lies within "
            f"{width:.0%} of {frequency:.3f} cycles a pixel"
        )
    return float(power[band].sum())
