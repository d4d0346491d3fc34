"""The Frechet distance between two sets of images' feature statistics (FID, Heusel et al. 2017).

Fit a Gaussian to each set's features and measure the 2-Wasserstein distance between them:

    FD = |mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^(1/2))

tr (S_a S_b)^(1/2) is the sum of the square roots of the eigenvalues of S_a^(1/2) S_b S_a^(1/2),
a symmetric matrix, so two symmetric eigendecompositions in float64 replace the general matrix
square root (and its complex round-off) of scipy's ``sqrtm``.

FID reads its features from an Inception network trained on ImageNet; those weights cannot be
downloaded here, and a network trained on photographs says little about normal maps anyway. Two
stand-ins serve the course. For AG3D's pictures (``python -m pipeline
ag3d-measure``), networks trained on the world's labels
(:class:`~avatarlib.supervised_features.SupervisedFeatureNet`, ``pipeline.feature_net``): they
see colours, garments, hair and silhouettes, which a random network is blind to. For gDNA's detail
stage's normal maps, :class:`FeatureNet` here, **fixed and random**: the map's
high-pass residual (the map minus its 3 x 3 local mean) on the figure's interior (the pixels
that are not background, eroded by 2 pixels; zero elsewhere), through four stride-2 3 x 3
convolutions with ReLU (16, 32, 64, 64 channels, He-initialised from seed 0); the mean and the
standard deviation over the image of every channel at every depth (352 numbers) are the
features. The high-pass and the interior make the distance look at the surface detail, which the
detail stage changes, rather than at poses and silhouettes, which belong to the frozen coarse
shape. With the 64 training people's maps as the reference (18 views each), 32 held-out people's
maps scored 0.00056, the same maps without their wrinkles 0.0010, blurred (Gaussian, sigma 1
pixel) 0.050, noised (0.3 per channel) 0.13 and reduced to silhouettes 0.088 (``python -m
pipeline ablation``, on the world as it is now; the world's label-trained network scored the
maps without wrinkles as the real ones). On an earlier world, a first version that kept the
silhouette edges scored 0.0024, 0.24 and 0.068 (real, blurred, noised) and put the coarse
shape's maps (0.0030) next to the real ones: the edges outweighed the detail. The numbers are
comparable with each other, never with published FIDs.

Legend: ``N``, ``M`` samples, ``D`` features, ``B`` images.
"""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_device, check_same, check_tensor
from .normals import BACKGROUND


def frechet_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Frechet distance between the Gaussians of features a (N, D) and b (M, D), N, M >= 2,
    finite, on one device (computed in float64 whatever their dtypes)."""
    dims = {}
    check_tensor("a", a, ("N", "D"), dims, finite=True)
    check_tensor("b", b, ("M", "D"), dims, finite=True)
    check_device("b", b, a, "a")
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"a, b: expected at least 2 samples each, got {len(a)} and {len(b)}")
    a, b = a.double(), b.double()
    mu_a, mu_b = a.mean(0), b.mean(0)
    cov_a, cov_b = torch.cov(a.T).reshape(a.shape[1], -1), torch.cov(b.T).reshape(b.shape[1], -1)
    e, V = torch.linalg.eigh(cov_a)
    root_a = (V * e.clamp_min(0).sqrt()) @ V.T
    middle = torch.linalg.eigvalsh(root_a @ cov_b @ root_a)
    trace_root = middle.clamp_min(0).sqrt().sum()
    return float((mu_a - mu_b).square().sum() + cov_a.trace() + cov_b.trace() - 2 * trace_root)


class FeatureNet(nn.Module):
    """Images (B, 3, H, W) -> features (B, 352), fixed random weights (see the module text).

    The images have the network's dtype and device, and enough pixels that the last layer's
    map has at least two (a standard deviation of one value is NaN): more than 16 along H or W
    with the default four layers. No images (B = 0) give (0, 352).
    """

    def __init__(
        self,
        channels: tuple = (16, 32, 64, 64),
        seed: int = 0,
        background: float = BACKGROUND,
        erode: int = 2,
    ):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        sizes = (3,) + tuple(channels)
        self.convs = nn.ModuleList()
        for c_in, c_out in zip(sizes[:-1], sizes[1:]):
            conv = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)
            with torch.no_grad():
                conv.weight.copy_(
                    torch.randn(conv.weight.shape, generator=generator) * (2 / (9 * c_in)) ** 0.5
                )
                conv.bias.zero_()
            self.convs.append(conv)
        self.requires_grad_(False)
        self.out_features = 2 * sum(channels)
        self.background, self.erode = background, erode

    @torch.no_grad()
    def forward(self, images: torch.Tensor, chunk: int = 64) -> torch.Tensor:
        check_tensor("images", images, ("B", 3, "H", "W"))
        check_same("images", images, self.convs[0].weight, "the network's weights")
        H, W = images.shape[2:]
        for _ in self.convs:
            H, W = (H + 1) // 2, (W + 1) // 2  # a stride-2 3 x 3, padding 1
        if H * W < 2:
            raise ValueError(
                f"images: expected enough pixels for {len(self.convs)} stride-2 "
                f"layers to leave at least 2, got {tuple(images.shape)}"
            )
        if len(images) == 0:
            return images.new_zeros(0, self.out_features)
        out = []
        for x in images.split(chunk):
            # a rendered map's edges fade into the background: within 0.01 of it counts as it
            inside = ((x - self.background).abs() > 0.01).any(1, keepdim=True).float()
            k = 2 * self.erode + 1
            inside = -nn.functional.max_pool2d(-inside, k, 1, self.erode)  # erosion
            x = (x - nn.functional.avg_pool2d(x, 3, 1, 1, count_include_pad=False)) * inside
            pooled = []
            for conv in self.convs:
                x = torch.relu(conv(x))
                pooled += [x.mean((2, 3)), x.std((2, 3))]
            out.append(torch.cat(pooled, 1))
        return torch.cat(out) if out else images.new_zeros(0, self.out_features)
