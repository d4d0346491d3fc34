"""gDNA's 3D shape generator: a shape code to a feature volume over the canonical body.

A learned constant volume is modulated by the code (AdaIN), then upsampled block by block
(trilinear x 2, 3x3x3 convolution, AdaIN, leaky ReLU; the last block without AdaIN). The
occupancy network reads the feature at a point by trilinear interpolation (gDNA Sec. 3.1, supp.
Sec. 1.2). gDNA's sizes: code 64, constant 256 x 2 x 8 x 8, channels 256 -> 128 -> 64 -> 64, a
64-channel 16 x 64 x 64 volume, the thin axis along depth (z).

AdaIN (Huang and Belongie 2017) normalises each channel of each sample over space and applies a
scale and shift predicted from the code:

    AdaIN(h, z) = gamma(z) (h - mean(h)) / std(h) + beta(z)

Legend: ``B`` batch, ``Z`` code size, ``C`` channels, ``D, H, W`` volume size (z, y, x), ``N``
points.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_same, check_tensor


class AdaIN(nn.Module):
    """h (B, C, D, H, W), z (B, Z) -> (B, C, D, H, W); starts as plain instance normalisation."""

    def __init__(self, channels: int, code_dim: int, eps: float = 1e-5):
        super().__init__()
        self.style = nn.Linear(code_dim, 2 * channels)
        with torch.no_grad():  # gamma = 1, beta = 0 at the start
            self.style.bias[:channels] = 1.0
            self.style.bias[channels:] = 0.0
        self.eps = eps

    def forward(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.style(z)[:, :, None, None, None].chunk(2, 1)
        mean = h.mean((2, 3, 4), keepdim=True)
        std = (h.var((2, 3, 4), keepdim=True, unbiased=False) + self.eps).sqrt()
        return gamma * (h - mean) / std + beta


class ShapeGenerator(nn.Module):
    """Shape codes (B, Z) -> feature volumes (B, C_out, D, H, W).

    channels: the constant's channels, then each block's output (one upsampling per block);
    start: (D, H, W) of the constant. The defaults are gDNA's; the course trains smaller ones on
    a CPU.
    """

    def __init__(
        self, code_dim: int = 64, channels: tuple = (256, 128, 64, 64), start: tuple = (2, 8, 8)
    ):
        super().__init__()
        if len(channels) < 2 or len(start) != 3:
            raise ValueError(
                f"channels, start: expected at least 2 channel counts and (D, H, W), "
                f"got {channels}, {start}"
            )
        self.code_dim = code_dim
        self.constant = nn.Parameter(0.002 * torch.randn(1, channels[0], *start))
        self.style_in = AdaIN(channels[0], code_dim)
        self.convs = nn.ModuleList(
            nn.Conv3d(a, b, 3, padding=1) for a, b in zip(channels[:-1], channels[1:])
        )
        self.styles = nn.ModuleList(AdaIN(c, code_dim) for c in channels[1:-1])
        self.activation = nn.LeakyReLU(0.2)

    @property
    def out_features(self) -> int:
        return self.convs[-1].out_channels

    @property
    def out_size(self) -> tuple:
        """(D, H, W) of the volumes: the constant's, doubled by every block."""
        return tuple(n * 2 ** len(self.convs) for n in self.constant.shape[2:])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        check_tensor("z", z, ("B", self.code_dim))
        check_same("z", z, self.constant, "the generator's weights")
        h = self.activation(self.style_in(self.constant.expand(len(z), -1, -1, -1, -1), z))
        for i, conv in enumerate(self.convs):
            h = nn.functional.interpolate(h, scale_factor=2, mode="trilinear", align_corners=True)
            h = conv(h)
            if i < len(self.styles):  # the last block has no AdaIN
                h = self.styles[i](h, z)
            h = self.activation(h)
        return h


def sample_volume(volume: torch.Tensor, x: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Trilinear features (B, N, C) of a volume (B, C, D, H, W) at points x (B, N, 3).

    bounds: (2, 3) the box the volume spans, its corner voxels' centres at the box corners
    (``align_corners=True``); axis x runs along W, y along H, z along D. Points outside the box
    take the value of the nearest face. volume and x share one dtype and device; bounds have
    min < max on every axis.
    """
    dims = {}
    check_tensor("volume", volume, ("B", "C", "D", "H", "W"), dims)
    check_tensor("x", x, ("B", "N", 3), dims)
    check_tensor("bounds", bounds, (2, 3), finite=True)
    check_same("x", x, volume, "volume")
    if not (bounds[1] > bounds[0]).all():
        raise ValueError(f"bounds: expected min < max on every axis, got {bounds.tolist()}")
    lo, hi = bounds[0].to(x), bounds[1].to(x)
    grid = (2 * (x - lo) / (hi - lo) - 1)[:, :, None, None]  # (B, N, 1, 1, 3)
    out = nn.functional.grid_sample(
        volume, grid, mode="bilinear", padding_mode="border", align_corners=True
    )  # (B, C, N, 1, 1)
    return out[..., 0, 0].transpose(1, 2)
