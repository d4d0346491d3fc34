"""The radial power spectrum of normal-map residuals: which wavelengths a map's detail has.

A detail signal r (the normals minus a smooth version of them, inside the figure) is resolvable
at a map's resolution when its period covers several pixels; a wave of fewer than 2 pixels a
period is aliased (Nyquist), and a model cannot learn it from such maps. The power spectrum of
r, averaged over rings of equal spatial frequency |f| (cycles a pixel), shows where its energy
lies; its peak gives the dominant wavelength 1 / |f| in pixels.

Legend: ``B`` maps, ``H`` = ``W`` map side.
"""

from __future__ import annotations

import torch

from ._checks import check_tensor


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
    f = torch.fft.fftfreq(H, dtype=residual.dtype)
    radius = (f[:, None] ** 2 + f[None, :] ** 2).sqrt()
    ring = (radius * H).round().long()  # ring index
    keep = (ring >= 1) & (ring <= H // 2)
    total = torch.zeros(H // 2 + 1, dtype=residual.dtype).index_add_(0, ring[keep], power[keep])
    count = torch.zeros(H // 2 + 1, dtype=residual.dtype).index_add_(
        0, ring[keep], torch.ones_like(power[keep])
    )
    rings = torch.arange(1, H // 2 + 1)
    return rings.to(residual.dtype) / H, total[1:] / count[1:].clamp_min(1)


def dominant_wavelength(residual: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The wavelength (pixels) at the peak of :func:`radial_power_spectrum`.  residual:
    (B, H, W, C), mask (B, H, W) or None."""
    frequencies, power = radial_power_spectrum(residual, mask)
    return float(1 / frequencies[power.argmax()])
