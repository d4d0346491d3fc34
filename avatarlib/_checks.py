"""Input checks shared by the public entry points.

Every public function validates its tensors with :func:`check_tensor`, so a wrong input fails at
the call that received it, with a message naming the argument, the expected and the received
shape, instead of as a broadcast error three calls deeper.
"""
from __future__ import annotations

import torch


def _fmt(shape) -> str:
    return "(" + ", ".join("..." if s is ... else str(s) for s in shape) + ")"


def check_tensor(name: str, x, shape: tuple, dims: dict | None = None, floating: bool = True,
                 finite: bool = False) -> torch.Tensor:
    """Check that ``x`` is a tensor of ``shape`` and return it.

    ``floating`` asks for a floating-point tensor, ``floating=False`` for an integer or bool one.
    ``shape`` holds ints (fixed sizes) and strings (named sizes such as ``"B"``). A named size is
    bound the first time it is seen in ``dims`` and must agree afterwards, so one ``dims`` dict
    shared by the checks of several arguments enforces that their batch sizes match. A leading
    ``...`` accepts any number of leading dimensions.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {_fmt(shape)}, "
                         f"got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if not floating and (x.is_floating_point() or x.is_complex()):
        raise ValueError(f"{name}: expected an integer or bool tensor, got dtype {x.dtype}")
    dims = {} if dims is None else dims
    bound = dict(dims)  # sizes known before this argument, for the message
    lead = tuple(shape[:1]) == (...,)
    fixed = shape[1:] if lead else shape
    ok = x.dim() >= len(fixed) if lead else x.dim() == len(fixed)
    got_shape = x.shape[x.dim() - len(fixed):] if ok else ()
    if ok:
        for want, got in zip(fixed, got_shape):
            if isinstance(want, str):
                if dims.setdefault(want, got) != got:
                    ok = False
            elif want != got:
                ok = False
    if not ok:
        dims.clear()
        dims.update(bound)
        expected = tuple(f"{s}={bound[s]}" if isinstance(s, str) and s in bound else s
                         for s in shape)
        raise ValueError(f"{name}: expected shape {_fmt(expected)}, got {_fmt(tuple(x.shape))}")
    if finite and not torch.isfinite(x).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return x


def check_same(name: str, x: torch.Tensor, ref: torch.Tensor, ref_name: str) -> None:
    """Check that ``x`` has the dtype and device of ``ref``."""
    if x.dtype != ref.dtype:
        raise ValueError(f"{name}: expected dtype {ref.dtype} (that of {ref_name}), got {x.dtype}")
    if x.device != ref.device:
        raise ValueError(f"{name}: expected device {ref.device} (that of {ref_name}), "
                         f"got {x.device}")
