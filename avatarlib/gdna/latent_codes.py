"""Auto-decoding (Park et al. 2019, DeepSDF): one learned code per training scan, no encoder.

gDNA keeps a table of shape codes (and detail codes), one row per scan, initialised at zero and
optimised jointly with the networks; an L2 penalty (weight 1e-3) keeps them near the origin.
New people are drawn from a per-dimension Gaussian fitted to the learned codes:

    z = mean + scale * std * eps,      eps ~ N(0, I)      (gdna_model.py, sample_codes)

Legend: ``S`` scans, ``Z`` code size, ``B`` batch.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_device, check_index, check_number, check_tensor
from ..runtime import draw_device


class LatentCodes(nn.Module):
    """A table of ``num_codes`` codes of size ``dim``, all zero at the start."""

    def __init__(self, num_codes: int, dim: int = 64):
        super().__init__()
        if num_codes < 1 or dim < 1:
            raise ValueError(f"num_codes, dim: expected >= 1, got {num_codes}, {dim}")
        self.codes = nn.Parameter(torch.zeros(num_codes, dim))

    def forward(self, index: torch.Tensor) -> torch.Tensor:
        """(B, Z) the codes of scans ``index`` (B,) long (not a bool mask), on the codes'
        device; B = 0 gives (0, Z)."""
        check_tensor("index", index, ("B",), floating=False)
        check_device("index", index, self.codes, "the codes")
        check_index("index", index, len(self.codes), "scan indices")
        return self.codes[index]

    def regulariser(self, index: torch.Tensor) -> torch.Tensor:
        """Mean squared code of scans ``index`` (gDNA weights it 1e-3); 0 for no scans."""
        codes = self(index)
        return codes.square().mean() if codes.numel() else codes.sum()

    def gaussian(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(Z,) mean and (Z,) standard deviation of the learned codes, per dimension."""
        codes = self.codes.detach()
        return codes.mean(0), codes.std(0) if len(codes) > 1 else torch.zeros_like(codes[0])

    def sample(
        self, n: int, scale: float = 1.0, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(n, Z) new codes from the fitted Gaussian; ``scale`` < 1 trades variety for quality.
        n >= 0, scale >= 0."""
        check_number("n", n, 0, integer=True)
        check_number("scale", scale, 0)
        mean, std = self.gaussian()
        drawn = draw_device(generator, mean)
        eps = torch.randn(n, len(mean), generator=generator, dtype=mean.dtype, device=drawn)
        return mean + scale * std * eps.to(mean.device)
