"""Combining a value over the canonical candidates of each posed point (SNARF Sec. 3.4).

Legend: ``B`` batch, ``N`` posed points, ``K`` candidates.

Only valid candidates are read: the values of invalid ones may be anything, NaN included. A point
without a valid candidate (K = 0 included) gets ``empty``.
"""

from __future__ import annotations

import torch

from .._checks import check_device, check_tensor


def _check(name: str, values: torch.Tensor, valid: torch.Tensor) -> None:
    check_tensor(name, values, ("B", "N", "K"), dims := {})
    check_tensor("valid", valid, ("B", "N", "K"), dims, floating=False)
    if valid.dtype != torch.bool:
        raise ValueError(f"valid: expected a bool tensor, got dtype {valid.dtype}")
    check_device("valid", valid, values, name)


def hard_max(values: torch.Tensor, valid: torch.Tensor, empty: float = -1e4) -> torch.Tensor:
    """(B, N): the largest value over valid candidates, ``empty`` where there is none.

    Used on occupancy logits at evaluation: a point is inside if any of its canonical
    correspondences is inside.  values, valid: (B, N, K).
    """
    _check("values", values, valid)
    if values.shape[-1] == 0:
        return values.new_full(values.shape[:-1], empty)
    masked = values.masked_fill(~valid, float("-inf")).amax(-1)
    return torch.where(valid.any(-1), masked, torch.full_like(masked, empty))


def soft_blend(
    logits: torch.Tensor, valid: torch.Tensor, sharpness: float = 5.0, empty: float = -1e4
) -> torch.Tensor:
    """(B, N): SNARF's differentiable soft maximum of occupancy logits over valid candidates.

    p_k = sigmoid(logit_k), w_k proportional to exp(sharpness p_k) over valid candidates,
    p = sum_k w_k p_k, returned as a logit. logits, valid: (B, N, K).
    """
    _check("logits", logits, valid)
    p = torch.sigmoid(logits.masked_fill(~valid, 0.0))  # invalid ones are weighed 0 below
    w = torch.softmax((sharpness * p).masked_fill(~valid, float("-inf")), -1)
    w = torch.nan_to_num(w, nan=0.0)  # rows without a valid candidate
    mixed = (w * p).sum(-1).clamp(1e-6, 1 - 1e-6)
    return torch.where(valid.any(-1), torch.logit(mixed), torch.full_like(mixed, empty))
