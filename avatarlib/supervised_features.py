"""A feature network trained on labels: the course's Inception network.

FID (Heusel et al. 2017) reads its features from an Inception network trained to classify
ImageNet: features that separate what people care about in photographs. Those weights cannot be
downloaded here, and ImageNet knows nothing of stick figures or normal maps; but the world knows
every label of every picture it draws. This network learns those labels (a garment's kind, a
sleeve's length, the parts' colours, the body's shape, where the joints are, where the camera
is) from the pictures, and its penultimate layer is what the Frechet distance compares:

    image (B, C, H, W) -> 4 (or more) blocks [3 x 3 conv stride 2, BatchNorm, ReLU, 3 x 3 conv,
    BatchNorm, ReLU] -> 4 x 4 average pool -> flatten -> linear -> features (B, D)
    -> one linear map per head

Every head is a *linear* read-out of the D features, so the features hold each label in a form
the Frechet distance's means and covariances can see. The 4 x 4 pooling keeps where things are
(the joints), which a global mean would throw away.

A head is either a classifier (``("class", k)``: k logits, cross-entropy) or a regression
(``("value", k)``: k numbers, the squared error of standardised targets; the targets' means and
standard deviations are buffers, so :meth:`SupervisedFeatureNet.attributes` answers in the
labels' own units). BatchNorm, not a per-image normalisation: on the last block's small maps
(1 x 1 for a 16 x 16 image) a per-image GroupNorm leaves nothing but the sign of each channel.
Evaluate in ``eval()`` mode (the running statistics): a picture's features then do not depend
on the others in its batch.

Legend: ``B`` images, ``C`` channels, ``D`` features.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_same, check_tensor

KINDS = ("class", "value")


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1),
        nn.BatchNorm2d(c_out),
        nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, padding=1),
        nn.BatchNorm2d(c_out),
        nn.ReLU(),
    )


class SupervisedFeatureNet(nn.Module):
    """Images (B, C, H, W), H and W >= 2 ** blocks (16 for the default four), values about
    [-1, 1] -> features (B, D) and heads."""

    def __init__(
        self,
        heads: dict,
        in_channels: int = 3,
        channels: tuple = (16, 32, 64, 64),
        features: int = 64,
    ):
        """Build the trunk and the heads.

        Args:
            heads: ``{name: (kind, size)}``, kind ``"class"`` (size classes) or ``"value"``
                (size numbers).
            in_channels: C.
            channels: the blocks' widths, one stride-2 block each (four for 64 x 64 pictures,
                five for 128 x 128).
            features: D, the penultimate layer's size.
        """
        super().__init__()
        for name, (kind, size) in heads.items():
            if kind not in KINDS or size < 1:
                raise ValueError(
                    f"heads[{name!r}]: expected (one of {KINDS}, size >= 1), got {(kind, size)}"
                )
        self.spec = dict(heads)
        self.in_channels = in_channels
        sizes = (in_channels,) + tuple(channels)
        self.trunk = nn.Sequential(*(_block(a, b) for a, b in zip(sizes[:-1], sizes[1:])))
        self.embed = nn.Linear(16 * channels[-1], features)
        self.heads = nn.ModuleDict({k: nn.Linear(features, s) for k, (_, s) in heads.items()})
        for k, (kind, s) in heads.items():
            if kind == "value":
                self.register_buffer(f"{k}_mean", torch.zeros(s))
                self.register_buffer(f"{k}_std", torch.ones(s))

    def standardise(self, labels: dict) -> None:
        """Set the regression heads' target means and standard deviations from labels
        ``{name: (N, size)}`` (the training set's), before training."""
        for k, (kind, _) in self.spec.items():
            if kind == "value":
                getattr(self, f"{k}_mean").copy_(labels[k].mean(0))
                getattr(self, f"{k}_std").copy_(labels[k].std(0).clamp_min(1e-6))

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, D), the penultimate layer (what the Frechet distance reads)."""
        check_tensor("images", images, ("B", self.in_channels, "H", "W"))
        check_same("images", images, self.embed.weight, "the network's weights")
        side = 2 ** len(self.trunk)
        if min(images.shape[2:]) < side:
            raise ValueError(
                f"images: expected H, W >= {side} ({len(self.trunk)} stride-2 blocks), got "
                f"{tuple(images.shape)}"
            )
        x = F.adaptive_avg_pool2d(self.trunk(images), 4)
        return self.embed(x.flatten(1))

    def forward(self, images: torch.Tensor) -> dict:
        """(B, C, H, W) -> ``{name: (B, size)}``: logits, or standardised values."""
        f = self.features(images)
        return {k: head(f) for k, head in self.heads.items()}

    def loss(self, images: torch.Tensor, labels: dict) -> tuple[torch.Tensor, dict]:
        """The sum over heads of cross-entropy (class heads, labels (B,) long) and of the mean
        squared error of standardised values (value heads, labels (B, size)); and each term."""
        out, terms = self(images), {}
        for k, (kind, _) in self.spec.items():
            if kind == "class":
                terms[k] = F.cross_entropy(out[k], labels[k])
            else:
                target = (labels[k] - getattr(self, f"{k}_mean")) / getattr(self, f"{k}_std")
                terms[k] = (out[k] - target).square().mean()
        return sum(terms.values()), terms

    @torch.no_grad()
    def attributes(self, images: torch.Tensor, chunk: int = 256) -> dict:
        """What the heads read in (B, C, H, W): ``{name: (B,) class}`` and ``{name: (B, size)}``
        values in the labels' units."""
        parts = [self(x) for x in images.split(chunk)]
        out = {}
        for k, (kind, _) in self.spec.items():
            v = torch.cat([p[k] for p in parts])
            if kind == "class":
                out[k] = v.argmax(1)
            else:
                out[k] = v * getattr(self, f"{k}_std") + getattr(self, f"{k}_mean")
        return out

    @torch.no_grad()
    def embed_all(self, images: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """:meth:`features` of many images (B, C, H, W) in chunks, without gradients."""
        if len(images) == 0:
            return images.new_zeros(0, self.embed.out_features)
        return torch.cat([self.features(x) for x in images.split(chunk)])
