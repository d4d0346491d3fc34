"""Input checks shared by the public entry points.

Every public function validates its tensors with :func:`check_tensor`, so a wrong input fails at
the call that received it, with a message naming the argument, the expected and the received
shape, instead of as a broadcast error three calls deeper. Messages read
``"<argument>: expected ..., got ..."``.

Checks of values (finite, in range, normalised) skip tensors on the ``meta`` device, which have
no values; their shapes, dtypes and devices are still checked.
"""

from __future__ import annotations

import operator

import torch


def _fmt(shape) -> str:
    return "(" + ", ".join("..." if s is ... else str(s) for s in shape) + ")"


def check_tensor(
    name: str,
    x,
    shape: tuple,
    dims: dict | None = None,
    floating: bool = True,
    finite: bool = False,
) -> torch.Tensor:
    """Check that ``x`` is a tensor of ``shape`` and return it.

    A named size is bound the first time it is seen in ``dims`` and must agree afterwards, so one
    ``dims`` dict shared by the checks of several arguments enforces that their batch sizes match.

    Args:
        name: the argument's name, for the error message.
        x: the value to check.
        shape: ints (fixed sizes) and strings (named sizes such as ``"B"``); a leading ``...``
            accepts any number of leading dimensions.
        dims: named sizes bound so far, updated in place (None: a fresh dict).
        floating: True asks for a floating-point tensor, False for an integer or bool one.
        finite: reject NaN and infinite values (one scan of the tensor).

    Returns:
        ``x`` itself, unchanged.

    Raises:
        ValueError: naming ``name``, if any check fails.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(
            f"{name}: expected a torch.Tensor of shape {_fmt(shape)}, got {type(x).__name__}"
        )
    if floating and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if not floating and (x.is_floating_point() or x.is_complex()):
        raise ValueError(f"{name}: expected an integer or bool tensor, got dtype {x.dtype}")
    dims = {} if dims is None else dims
    bound = dict(dims)  # sizes known before this argument, for the message
    lead = tuple(shape[:1]) == (...,)
    fixed = shape[1:] if lead else shape
    ok = x.dim() >= len(fixed) if lead else x.dim() == len(fixed)
    got_shape = x.shape[x.dim() - len(fixed) :] if ok else ()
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
        expected = tuple(
            f"{s}={bound[s]}" if isinstance(s, str) and s in bound else s for s in shape
        )
        raise ValueError(f"{name}: expected shape {_fmt(expected)}, got {_fmt(tuple(x.shape))}")
    if finite and has_values(x) and not torch.isfinite(x).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return x


def has_values(x: torch.Tensor) -> bool:
    """False for a tensor on the ``meta`` device: it has a shape but no values to check."""
    return x.device.type != "meta"


def check_device(name: str, x: torch.Tensor, ref: torch.Tensor, ref_name: str) -> None:
    """Check that ``x`` is on the device of ``ref``."""
    if x.device != ref.device:
        raise ValueError(
            f"{name}: expected device {ref.device} (that of {ref_name}), got {x.device}"
        )


def check_same(name: str, x: torch.Tensor, ref: torch.Tensor, ref_name: str) -> None:
    """Check that ``x`` has the dtype and device of ``ref``."""
    if x.dtype != ref.dtype:
        raise ValueError(f"{name}: expected dtype {ref.dtype} (that of {ref_name}), got {x.dtype}")
    check_device(name, x, ref, ref_name)


def _tolerance(x: torch.Tensor) -> float:
    """1e-3, or more for half-precision dtypes (ten of their rounding steps)."""
    return max(1e-3, 10 * torch.finfo(x.dtype).eps)


def check_weights(name: str, weights: torch.Tensor, dim: int = -1) -> None:
    """Check that skinning weights are finite, non-negative and sum to one along ``dim`` (the
    bones), each within 1e-3 (more for half precision): one scan of the tensor."""
    if not has_values(weights) or weights.numel() == 0:
        return
    w = weights.detach()
    if not torch.isfinite(w).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    tol = _tolerance(w)
    if w.min() < -tol:
        raise ValueError(f"{name}: expected non-negative weights, got {float(w.min()):.3g}")
    error = (w.sum(dim) - 1).abs()
    if error.max() > tol:
        i = int(error.argmax())
        raise ValueError(
            f"{name}: expected weights summing to 1 over the bones, got a sum of "
            f"{float(w.sum(dim).flatten()[i]):.4g} at {_at(i, error.shape)}"
        )


def check_rotations(name: str, rotations: torch.Tensor) -> None:
    """Check that (..., 3, 3) matrices are rotations: R^T R = I within 1e-3 (more for half
    precision) and det R > 0 (no reflection)."""
    if not has_values(rotations) or rotations.numel() == 0:
        return
    R = rotations.detach()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    error = (R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2))
    det = torch.linalg.det(R.double() if R.dtype in (torch.float16, torch.bfloat16) else R)
    bad = ~(error <= _tolerance(R)) | ~(det > 0)
    if bad.any():
        i = int(bad.flatten().nonzero()[0])
        raise ValueError(
            f"{name}: expected rotation matrices (R^T R = I, det R = 1), got one "
            f"with |R^T R - I| = {float(error.flatten()[i]):.3g} and det R = "
            f"{float(det.flatten()[i]):.3g} at {_at(i, error.shape)}"
        )


def check_index(name: str, index: torch.Tensor, size: int, what: str = "indices") -> None:
    """Check that an integer tensor holds indices in [0, size) (bool masks are refused)."""
    if index.dtype == torch.bool or index.is_floating_point() or index.is_complex():
        raise ValueError(f"{name}: expected an integer tensor of {what}, got dtype {index.dtype}")
    if has_values(index) and index.numel():
        lo, hi = int(index.min()), int(index.max())
        if lo < 0 or hi >= size:
            raise ValueError(f"{name}: expected {what} in [0, {size}), got {lo} to {hi}")


def check_number(
    name: str, value, low, strict: bool = False, integer: bool = False, high=None
) -> None:
    """Check a scalar parameter against its range. NaN fails every check.

    Args:
        name: the parameter's name, for the error message.
        value: the number to check.
        low: the least value: ``value >= low`` is required.
        strict: require ``value > low`` instead.
        integer: require an int (numpy ints and 0-d int tensors pass, bools do not).
        high: if given, also require ``value <= high``.

    Returns:
        None.

    Raises:
        ValueError: naming ``name``, if any check fails.
    """
    if integer:
        try:
            operator.index(value)  # ints, numpy ints, 0-d int tensors
        except TypeError:
            raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}") from None
        if isinstance(value, bool):
            raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    ok = value > low if strict else value >= low
    if high is not None:
        ok = ok and value <= high
    if not ok:
        want = f"in [{low}, {high}]" if high is not None else f"> {low}" if strict else f">= {low}"
        raise ValueError(f"{name}: expected {want}, got {value}")


def _at(i: int, shape) -> str:
    """ "index (b, n)" for flat index ``i`` of a tensor of ``shape``."""
    out = []
    for size in reversed(tuple(shape)):
        i, r = divmod(i, size)
        out.append(r)
    out = out[::-1]
    return f"index {out[0]}" if len(out) == 1 else f"index {tuple(out)}"
