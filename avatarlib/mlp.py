"""The implicit-network MLP of SNARF and gDNA (IDR style).

Weight-normalised linear layers, softplus (beta 100) between them, an optional skip connection
that concatenates the input again (and divides by sqrt 2), optional geometric initialisation
(Atzmon and Lipman 2020) that starts the network close to the signed distance of a sphere.

Legend: ``N`` points, ``D`` input size, ``O`` output size.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ._checks import check_number, check_same, check_tensor


class ImplicitMLP(nn.Module):
    """(N, D) -> (N, O). Inputs have the weights' dtype and device."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        width: int = 128,
        depth: int = 4,
        skips: tuple = (),
        weight_norm: bool = True,
        geometric_init: bool = False,
        radius: float = 1.0,
        inside_positive: bool = False,
        beta: float = 100.0,
        raw_features: int | None = None,
    ):
        """Build the layers.

        Args:
            in_features: D, the input's size.
            out_features: O, the output's size.
            width: hidden size.
            depth: number of linear layers, >= 1.
            skips: layer indices that see the input again (concatenated, scaled by 1 / sqrt 2).
            weight_norm: weight-normalise every layer.
            geometric_init: start as the SDF of a sphere of radius ``radius`` (output negative
                inside).
            radius: the initial sphere's radius (with ``geometric_init``).
            inside_positive: flip the initial sign, for occupancy logits (positive inside).
            beta: the softplus activations' sharpness.
            raw_features: with geometric init, only the first ``raw_features`` inputs (the raw
                coordinates ahead of a positional encoding) start with non-zero first-layer
                weights, so the initial function is still the sphere (IDR's rule); None: all.
        """
        super().__init__()
        check_number("depth", depth, 1, integer=True)
        self.in_features, self.skips = in_features, tuple(skips)
        sizes = [in_features] + [width] * (depth - 1) + [out_features]
        layers = []
        for i in range(depth):
            fan_in = sizes[i] + (in_features if i in self.skips else 0)
            layer = nn.Linear(fan_in, sizes[i + 1])
            if geometric_init:
                self._geometric_init(layer, i == depth - 1, fan_in, radius, inside_positive)
                if raw_features is not None and (i == 0 or i in self.skips):
                    with torch.no_grad():  # the encoded input columns start at zero
                        layer.weight[:, fan_in - in_features + raw_features :] = 0.0
            layers.append(nn.utils.parametrizations.weight_norm(layer) if weight_norm else layer)
        self.layers = nn.ModuleList(layers)
        self.activation = nn.Softplus(beta=beta)

    @staticmethod
    def _geometric_init(layer, last, fan_in, radius, inside_positive):
        with torch.no_grad():
            if last:
                sign = -1.0 if inside_positive else 1.0
                layer.weight.normal_(sign * math.sqrt(math.pi / fan_in), 1e-4)
                layer.bias.fill_(-sign * radius)
            else:
                layer.weight.normal_(0.0, math.sqrt(2.0 / layer.out_features))
                layer.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_tensor("x", x, ("N", self.in_features))
        check_same("x", x, self.layers[0].bias, "the network's weights")
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.skips:
                h = torch.cat([h, x], -1) / math.sqrt(2)
            h = layer(h)
            if i < len(self.layers) - 1:
                h = self.activation(h)
        return h
