"""Occupancy networks (Mescheder et al. 2019) as SNARF and gDNA use them.

A network f maps a point (and, optionally, a conditioning vector) to an occupancy *logit*: the
point is inside where f > 0, and sigmoid(f) is the probability of being inside. It is trained
with binary cross-entropy against inside / outside labels of points sampled near the surface
and in the bounding box.

Legend: ``N`` points, ``C`` conditioning features.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_device, check_tensor
from ..encoding import PositionalEncoding, encode_with_condition
from ..mlp import ImplicitMLP


class OccupancyNetwork(nn.Module):
    """x (N, 3) [, cond (N, C)] -> occupancy logits (N,), positive inside.

    SNARF's shape network is 8 layers of 256 with a skip at layer 4 and 4 encoding frequencies
    (CAPE setting); geometric initialisation starts it as a ball of ``radius`` (inside positive).
    """

    def __init__(
        self,
        frequencies: int = 4,
        width: int = 256,
        depth: int = 8,
        skips: tuple = (4,),
        cond_features: int = 0,
        geometric_init: bool = True,
        radius: float = 0.5,
    ):
        """Build the encoding and the MLP; the defaults are SNARF's shape network.

        Args:
            frequencies: positional-encoding frequencies (SNARF: 4).
            width: hidden size (SNARF: 256).
            depth: linear layers (SNARF: 8).
            skips: layers that see the input again (SNARF: layer 4).
            cond_features: C, the size of the condition (0: none).
            geometric_init: start as a ball of ``radius``, inside positive.
            radius: the initial ball's radius.
        """
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.cond_features = cond_features
        self.mlp = ImplicitMLP(
            self.encoding.out_features + cond_features,
            1,
            width,
            depth,
            skips,
            geometric_init=geometric_init,
            radius=radius,
            inside_positive=True,
            raw_features=3,
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        return self.mlp(encode_with_condition(self.encoding, x, cond, self.cond_features))[:, 0]


def occupancy_loss(logits: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """Mean binary cross-entropy of occupancy logits (...) against inside labels (...) bool, on
    one device; 0 (with a gradient) for no points."""
    check_tensor("logits", logits, (...,))
    check_tensor("inside", inside, (...,), floating=False)
    if inside.shape != logits.shape:
        raise ValueError(
            f"inside: expected the shape of logits {tuple(logits.shape)}, got {tuple(inside.shape)}"
        )
    check_device("inside", inside, logits, "logits")
    if logits.numel() == 0:
        return logits.sum()
    return nn.functional.binary_cross_entropy_with_logits(logits, inside.to(logits.dtype))
