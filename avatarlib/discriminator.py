"""A compact StyleGAN2-style discriminator (Karras et al. 2020) for normal maps, as gDNA uses.

    from_rgb (1 x 1) -> residual blocks, each halving the image -> minibatch stddev -> 3 x 3 conv
    -> linear -> linear -> one logit

A residual block is conv 3 x 3, blur, conv 3 x 3 with stride 2, added to a blurred 1 x 1 stride-2
skip and divided by sqrt 2. The blur is the [1, 3, 3, 1] binomial filter that StyleGAN2 puts in
front of every downsampling. Layers use the equalised learning rate: weights drawn from N(0, 1)
and scaled by 1 / sqrt(fan in) at every call, so Adam updates every layer at the same pace.
gDNA's discriminator takes 256 x 256 maps with 64 to 512 channels; the course's default takes
128 x 128 with 16 to 128.

Legend: ``B`` batch, ``C`` channels, ``H`` = ``W`` image side.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_same, check_tensor


class EqualConv2d(nn.Module):
    """Conv2d with the equalised learning rate (StyleGAN's ``EqualConv2d``)."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        kernel: int,
        stride: int = 1,
        padding: int = 0,
        bias: bool = True,
    ):
        """Build the layer; its weights are drawn from N(0, 1) and scaled at every call.

        Args:
            c_in: input channels.
            c_out: output channels.
            kernel: the kernel's side.
            stride: as in ``nn.Conv2d``.
            padding: as in ``nn.Conv2d``.
            bias: add a learned bias per output channel (initially zero).
        """
        super().__init__()
        self.weight = nn.Parameter(torch.randn(c_out, c_in, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        self.scale, self.stride, self.padding = 1 / math.sqrt(c_in * kernel**2), stride, padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, self.weight * self.scale, self.bias, self.stride, self.padding)


class EqualLinear(nn.Module):
    """Linear with the equalised learning rate."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(c_out, c_in))
        self.bias = nn.Parameter(torch.zeros(c_out))
        self.scale = 1 / math.sqrt(c_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight * self.scale, self.bias)


class Blur(nn.Module):
    """The [1, 3, 3, 1] x [1, 3, 3, 1] / 64 low-pass filter, per channel; ``pad`` on each side."""

    def __init__(self, pad: tuple):
        super().__init__()
        k = torch.tensor([1.0, 3.0, 3.0, 1.0])
        self.register_buffer("kernel", (k[:, None] * k[None]) / 64)
        self.pad = pad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        C = x.shape[1]
        x = F.pad(x, (self.pad[0], self.pad[1], self.pad[0], self.pad[1]))
        return F.conv2d(x, self.kernel.expand(C, 1, 4, 4), groups=C)


def _act(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, 0.2) * math.sqrt(2)  # StyleGAN's gain keeps the variance


class ResBlock(nn.Module):
    """(B, C_in, H, W) -> (B, C_out, H / 2, W / 2)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = EqualConv2d(c_in, c_in, 3, padding=1)
        self.blur = Blur((2, 2))  # 4-tap blur then a stride-2 3 x 3 conv
        self.conv2 = EqualConv2d(c_in, c_out, 3, stride=2)
        self.skip_blur = Blur((1, 1))
        self.skip = EqualConv2d(c_in, c_out, 1, stride=2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = _act(self.conv2(self.blur(_act(self.conv1(x)))))
        return (h + self.skip(self.skip_blur(x))) / math.sqrt(2)


STDDEV_GROUP = 4  # images a minibatch standard deviation is taken over (StyleGAN2's)


def minibatch_stddev(x: torch.Tensor, group: int = STDDEV_GROUP) -> torch.Tensor:
    """(B, C, H, W) -> (B, C + 1, H, W): one more channel, the mean standard deviation of the
    features over groups of ``group`` images (StyleGAN's cue against collapse to one image)."""
    B, C, H, W = x.shape
    g = min(group, B)
    if B % g:
        g = 1
    y = x.view(g, B // g, C, H, W)
    std = (y.var(0, unbiased=False) + 1e-8).sqrt().mean((1, 2, 3))  # (B / g,)
    return torch.cat([x, std.repeat(g)[:, None, None, None].expand(B, 1, H, W)], 1)


class Discriminator(nn.Module):
    """Images (B, in_channels, H, W) [and conditions (B, condition_dim)] -> realness logits (B,).

    With ``condition_dim > 0`` it is EG3D's conditional discriminator: the last layer gives a
    vector, and the logit is its dot product with an embedding of the condition (camera and
    pose), divided by sqrt of its size (projection conditioning, Miyato and Koyama 2018).
    """

    def __init__(
        self,
        resolution: int = 128,
        channels: tuple = (16, 32, 64, 128, 128, 128),
        in_channels: int = 3,
        condition_dim: int = 0,
        embedding_dim: int = 64,
    ):
        """Build the blocks.

        Args:
            resolution: the image side, a power of two >= 8.
            channels: the width after from_rgb and at each halving, until 4 x 4 (the last
                repeated if too short).
            in_channels: the images' channels.
            condition_dim: size of the condition (0: unconditional).
            embedding_dim: size of the condition's embedding (used if ``condition_dim > 0``).
        """
        super().__init__()
        blocks = int(math.log2(resolution)) - 2
        if resolution < 8 or 2 ** (blocks + 2) != resolution:
            raise ValueError(f"resolution: expected a power of two >= 8, got {resolution}")
        widths = list(channels) + [channels[-1]] * max(0, blocks + 1 - len(channels))
        self.resolution, self.in_channels = resolution, in_channels
        self.condition_dim = condition_dim
        self.from_rgb = EqualConv2d(in_channels, widths[0], 1)
        self.blocks = nn.ModuleList(ResBlock(widths[i], widths[i + 1]) for i in range(blocks))
        c = widths[blocks]
        self.final_conv = EqualConv2d(c + 1, c, 3, padding=1)
        self.final_linear = EqualLinear(c * 16, c)
        self.out = EqualLinear(c, embedding_dim if condition_dim else 1)
        if condition_dim:
            self.embed = nn.Sequential(
                EqualLinear(condition_dim, embedding_dim),
                nn.LeakyReLU(0.2),
                EqualLinear(embedding_dim, embedding_dim),
            )

    def forward(self, images: torch.Tensor, condition: torch.Tensor | None = None) -> torch.Tensor:
        r, dims = self.resolution, {}
        check_tensor("images", images, ("B", self.in_channels, r, r), dims)
        check_same("images", images, self.from_rgb.weight, "the discriminator's weights")
        if self.condition_dim:
            check_tensor("condition", condition, ("B", self.condition_dim), dims)
            check_same("condition", condition, images, "images")
        h = _act(self.from_rgb(images))
        for block in self.blocks:
            h = block(h)
        h = _act(self.final_conv(minibatch_stddev(h)))
        out = self.out(_act(self.final_linear(h.flatten(1))))
        if not self.condition_dim:
            return out[:, 0]
        return (out * self.embed(condition)).sum(1) / math.sqrt(out.shape[1])
