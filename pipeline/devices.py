"""``--device``: where a pipeline command computes.

The library computes wherever its inputs are (``tests/test_devices.py``), so a command needs
only to put its model and its data there. The world, the caches and the checkpoints stay on
the CPU: data is built there and moved (:func:`moved`), and checkpoints are written from any
device and read onto the CPU (:func:`avatarlib.checkpoint.load_checkpoint`), so a model
trained on a GPU loads on a laptop.
"""

from __future__ import annotations

import dataclasses
import os

import torch

DEVICES = "cpu, cuda or cuda:N"


def resolve(name: str) -> torch.device:
    """The device ``--device name`` asks for, checked against this machine.

    Args:
        name: ``"cpu"``, ``"cuda"`` (under torchrun: the GPU of the rank's ``LOCAL_RANK``) or
            ``"cuda:N"``.

    Returns:
        torch.device with its index where it has one.

    Raises:
        ValueError: another name, or a GPU this machine does not have, saying what it has.
    """
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device: expected {DEVICES}, got {name!r}") from None
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise ValueError(f"--device: expected {DEVICES}, got {name!r}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # torchrun: one GPU a rank
        if device.index is not None:
            raise ValueError(
                f"--device {name} under torchrun: each rank takes the GPU of its LOCAL_RANK; "
                "pass --device cuda"
            )
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise ValueError(
            f"--device {name}: this PyTorch sees no CUDA GPU (torch.cuda.is_available() is "
            "False: a CPU-only build, or no driver); run with --device cpu"
        )
    index = device.index or 0
    if index >= count:
        raise ValueError(
            f"--device {device}: this machine has {count} CUDA GPU(s), cuda:0 to cuda:{count - 1}"
        )
    return torch.device("cuda", index)


def moved(data, device: torch.device):
    """``data`` on ``device``: a tensor, or a dataclass or NamedTuple whose tensor fields move
    (its other fields, such as a resolution, stay as they are)."""
    if isinstance(data, torch.Tensor):
        return data.to(device)
    if dataclasses.is_dataclass(data):
        fields = {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}
        return dataclasses.replace(data, **{k: moved(v, device) for k, v in fields.items()})
    if isinstance(data, tuple) and hasattr(data, "_fields"):
        return type(data)(*(moved(v, device) for v in data))
    return data
