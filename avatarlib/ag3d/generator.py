"""AG3D's generator: a latent code to canonical triplanes, and the 2x super-resolution.

EG3D and AG3D generate the three planes with a StyleGAN2 synthesis network: a mapping network
turns the latent z (and, optionally, the pose: AG3D's generator pose conditioning, off by
default) into a style w; a learned 4 x 4 constant is upsampled block by block, every 3 x 3
convolution *modulated* by w (its weights scaled per input channel by an affine map of w, then
demodulated to unit norm per output channel, StyleGAN2 Eq. 1-3); a last 1 x 1 layer gives the
3 C channels that are cut into the three planes.

The super-resolution module (EG3D's ``SuperresolutionHybrid2X``) takes the rendered feature
image (its first three channels are the raw RGB) and doubles it: two modulated convolutions at
the raw size, a bilinear upsampling, two more, and a 1 x 1 layer to RGB added to the upsampled
raw RGB, so that at the start it passes the raw image through.

Legend: ``B`` batch, ``Z`` latent size, ``W`` style size, ``C`` plane channels, ``R`` plane side,
``F`` rendered features, ``r`` rendered image side.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_same, check_tensor


class ModulatedConv2d(nn.Module):
    """A k x k convolution whose weights are scaled by styles of w (B, W), per image."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        w_dim: int,
        kernel: int = 3,
        demodulate: bool = True,
        padding_mode: str = "zeros",
    ):
        """Build the convolution; its styles start at 1.

        Args:
            c_in: input channels.
            c_out: output channels.
            w_dim: W, the style vector's size.
            kernel: k, the kernel's side (odd: the padding keeps the image's size).
            demodulate: normalise each output channel's weights (StyleGAN2); off for to-RGB
                and to-planes layers.
            padding_mode: ``"zeros"``, or ``"replicate"`` (the border pixels repeated: an
                image whose border is background stays background there).
        """
        super().__init__()
        if padding_mode not in ("zeros", "replicate"):
            raise ValueError(f"padding_mode: expected 'zeros' or 'replicate', got {padding_mode!r}")
        self.weight = nn.Parameter(torch.randn(c_out, c_in, kernel, kernel))
        self.affine = nn.Linear(w_dim, c_in)
        nn.init.zeros_(self.affine.weight)
        nn.init.ones_(self.affine.bias)  # styles start at 1
        self.bias = nn.Parameter(torch.zeros(c_out))
        self.scale = 1 / math.sqrt(c_in * kernel**2)
        self.padding, self.demodulate, self.padding_mode = kernel // 2, demodulate, padding_mode

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        B, C, H, W = x.shape
        weight = self.weight[None] * self.scale * self.affine(w)[:, None, :, None, None]
        if self.demodulate:
            weight = weight * (weight.square().sum((2, 3, 4), keepdim=True) + 1e-8).rsqrt()
        x, padding = x.reshape(1, B * C, H, W), self.padding
        if self.padding_mode == "replicate" and padding:
            x, padding = F.pad(x, (padding,) * 4, mode="replicate"), 0
        out = F.conv2d(x, weight.reshape(-1, C, *weight.shape[3:]), padding=padding, groups=B)
        return out.view(B, -1, H, W) + self.bias[:, None, None]


class StyledBlock(nn.Module):
    """[upsample x 2 ->] modulated conv -> lrelu -> modulated conv -> lrelu."""

    def __init__(self, c_in: int, c_out: int, w_dim: int, up: bool, padding_mode: str = "zeros"):
        super().__init__()
        self.up = up
        self.conv1 = ModulatedConv2d(c_in, c_out, w_dim, padding_mode=padding_mode)
        self.conv2 = ModulatedConv2d(c_out, c_out, w_dim, padding_mode=padding_mode)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        if self.up:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = F.leaky_relu(self.conv1(x, w), 0.2)
        return F.leaky_relu(self.conv2(x, w), 0.2)


class TriplaneGenerator(nn.Module):
    """z (B, Z) [and pose (B, P)] -> planes (B, 3, C, R, R) and the style w (B, W)."""

    def __init__(
        self,
        latent_dim: int = 64,
        w_dim: int = 64,
        channels: int = 16,
        resolution: int = 64,
        widths: tuple = (128, 128, 64, 64, 32),
        pose_dim: int = 0,
    ):
        """Build the mapping network and the synthesis blocks.

        Args:
            latent_dim: Z, the latent code's size.
            w_dim: W, the style's size.
            channels: C, features per plane (EG3D: 32).
            resolution: R, the planes' side, a power of two >= 8 (EG3D: 256).
            widths: channels of the 4 x 4 constant and of each block after it, one block per
                doubling up to ``resolution`` (the last repeated if too short).
            pose_dim: P, the size of the pose the generator is conditioned on (0: none).
        """
        super().__init__()
        blocks = int(math.log2(resolution)) - 2
        if resolution < 8 or 2 ** (blocks + 2) != resolution:
            raise ValueError(f"resolution: expected a power of two >= 8, got {resolution}")
        widths = list(widths) + [widths[-1]] * max(0, blocks + 1 - len(widths))
        self.latent_dim, self.pose_dim, self.channels = latent_dim, pose_dim, channels
        self.mapping = nn.Sequential(
            nn.Linear(latent_dim + pose_dim, w_dim),
            nn.LeakyReLU(0.2),
            nn.Linear(w_dim, w_dim),
            nn.LeakyReLU(0.2),
        )
        self.const = nn.Parameter(torch.randn(1, widths[0], 4, 4))
        self.blocks = nn.ModuleList(
            StyledBlock(widths[i], widths[i + 1], w_dim, up=True) for i in range(blocks)
        )
        self.to_planes = ModulatedConv2d(widths[blocks], 3 * channels, w_dim, 1, demodulate=False)

    def forward(self, z: torch.Tensor, pose: torch.Tensor | None = None):
        dims = {}
        check_tensor("z", z, ("B", self.latent_dim), dims)
        check_same("z", z, self.const, "the generator's weights")
        if self.pose_dim:
            check_tensor("pose", pose, ("B", self.pose_dim), dims)
            check_same("pose", pose, z, "z")
            z = torch.cat([z, pose], 1)
        w = self.mapping(z)
        x = self.const.expand(len(z), -1, -1, -1)
        for block in self.blocks:
            x = block(x, w)
        planes = self.to_planes(x, w)
        return planes.view(len(z), 3, self.channels, *planes.shape[2:]), w


class SuperResolution(nn.Module):
    """Rendered features (B, F, r, r) (RGB first, in [0, 1]) and w (B, W) -> RGB (B, 3, 2r, 2r)."""

    def __init__(
        self, features: int, w_dim: int = 64, width: int = 32, padding_mode: str = "replicate"
    ):
        super().__init__()
        self.features = features
        # replicate padding: zero padding at the white border drew a frame round every image
        self.block0 = StyledBlock(features, width, w_dim, up=False, padding_mode=padding_mode)
        self.block1 = StyledBlock(width, width, w_dim, up=True, padding_mode=padding_mode)
        self.to_rgb = ModulatedConv2d(width, 3, w_dim, 1, demodulate=False)
        nn.init.zeros_(self.to_rgb.weight)

    def forward(self, features: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        check_tensor("features", features, ("B", self.features, "r", "r"))
        x = self.block1(self.block0(features, w), w)
        skip = F.interpolate(features[:, :3], scale_factor=2, mode="bilinear", align_corners=False)
        return skip + self.to_rgb(x, w)
