"""Comparing a student's result with the reference, in words a student can act on."""

from __future__ import annotations

import numpy as np
import torch

from course.exercises import CheckFailed


def call(name: str, function, *args):
    """Call the student's function; an exception becomes a CheckFailed that names the call."""
    try:
        return function(*args)
    except NotImplementedError:
        raise CheckFailed(f"{name} is not written yet (it raises NotImplementedError)") from None
    except CheckFailed:
        raise
    except Exception as error:  # the student's bug, reported with the inputs' shapes
        shapes = ", ".join(
            str(tuple(a.shape)) if hasattr(a, "shape") else type(a).__name__ for a in args
        )
        raise CheckFailed(
            f"{name} raised {type(error).__name__}: {error} (called with inputs of shapes {shapes})"
        ) from None


def as_tensor(name: str, value, shape: tuple) -> torch.Tensor:
    """The student's output as a tensor of the expected shape, or a CheckFailed saying why not."""
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise CheckFailed(f"{name} should return a torch.Tensor, got {type(value).__name__}")
    if tuple(value.shape) != tuple(shape):
        raise CheckFailed(f"{name} should return shape {tuple(shape)}, got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        where = tuple(int(i) for i in (~torch.isfinite(value)).nonzero()[0])
        raise CheckFailed(f"{name} returned NaN or infinity, first at index {where}")
    return value


def worst(got: torch.Tensor, want: torch.Tensor, item_dims: int = 1):
    """Index of the item (over the leading dims) with the largest error, and that error."""
    err = (got.double() - want.double()).abs()
    err = err.flatten(start_dim=err.dim() - item_dims).amax(-1) if item_dims else err
    flat = int(err.argmax())
    index = tuple(int(i) for i in np.unravel_index(flat, tuple(err.shape)))
    return index, float(err.max())
