"""NeRF positional encoding (Mildenhall et al. 2020, Eq. 4) as NeRF's and SNARF's code write it:
without Eq. 4's pi, and with the raw input kept first.

    gamma(x) = (x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x))

Legend: ``N`` points, ``D`` input size, ``L`` frequencies. Output size ``D (1 + 2 L)``.
"""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_number, check_same, check_tensor


class PositionalEncoding(nn.Module):
    """(..., D) -> (..., D (1 + 2 L)); ``frequencies=0`` is the identity (gDNA uses 4)."""

    def __init__(self, in_features: int = 3, frequencies: int = 4):
        super().__init__()
        check_number("in_features", in_features, 1, integer=True)
        check_number("frequencies", frequencies, 0, integer=True)
        self.in_features, self.frequencies = in_features, frequencies
        self.register_buffer("scales", 2.0 ** torch.arange(frequencies, dtype=torch.float32))

    @property
    def out_features(self) -> int:
        return self.in_features * (1 + 2 * self.frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_tensor("x", x, (..., self.in_features))
        if self.frequencies == 0:
            return x
        angles = (x[..., None, :] * self.scales.to(x.dtype)[:, None]).flatten(-2)  # (..., L D)
        # interleave per frequency: sin(2^l x), cos(2^l x)
        trig = torch.stack([angles.sin(), angles.cos()], -2)  # (..., 2, L D)
        trig = trig.unflatten(-1, (self.frequencies, self.in_features)).transpose(-3, -2)
        return torch.cat([x, trig.flatten(-3)], -1)


def encode_with_condition(
    encoding: PositionalEncoding, x: torch.Tensor, cond: torch.Tensor | None, cond_features: int
) -> torch.Tensor:
    """The input of a conditioned field: gamma(x) (N, D') with cond (N, C) appended, checked
    (cond with x's dtype and device)."""
    dims = {}
    check_tensor("x", x, ("N", 3), dims)
    h = encoding(x)
    if cond_features:
        check_tensor("cond", cond, ("N", cond_features), dims)
        check_same("cond", cond, x, "x")
        return torch.cat([h, cond], -1)
    if cond is not None:
        raise ValueError("cond: this field has no conditioning (cond_features=0), got a tensor")
    return h
