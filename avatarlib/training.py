"""The training loop shared by the chapters: clipped steps, progress, resumable checkpoints.

A chapter supplies ``loss_fn(step) -> (loss, logs)``; :func:`fit` does the rest. With a
``checkpoint`` path, the model, the optimiser, the learning-rate schedule, the random state and
the history are saved every ``every`` steps (atomically) and at the end, and a later call with the
same path continues from the last save: an interrupted run resumed gives the same result as an
uninterrupted one.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import torch

from ._checks import check_number
from .checkpoint import applying, load_checkpoint, save_atomic

LossFn = Callable[[int], tuple]


def cosine_schedule(
    optimiser: torch.optim.Optimizer, steps: int, warmup: int = 0, final: float = 0.05
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup`` steps, then cosine decay to ``final`` times the rate.
    steps >= 0, warmup >= 0, final in [0, 1]."""
    check_number("steps", steps, 0, integer=True)
    check_number("warmup", warmup, 0, integer=True)
    check_number("final", final, 0, high=1)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        t = min(1.0, (step - warmup) / max(1, steps - warmup))
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t))

    return torch.optim.lr_scheduler.LambdaLR(optimiser, factor)


def fit(
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    loss_fn: LossFn,
    steps: int,
    scheduler=None,
    clip: float | None = 0.1,
    checkpoint: str | None = None,
    every: int = 50,
    progress: bool = True,
    desc: str = "training",
    config: dict | None = None,
) -> list[dict]:
    """Run ``steps`` optimisation steps and return the history (one dict of logs per step).

    clip: the largest gradient norm (SNARF and gDNA clip at 0.1), > 0; ``None`` switches it off.
    every: steps between checkpoints, >= 1.
    A loss that is not finite stops training with an error naming the step, instead of
    writing NaN into the weights. ``config`` (any picklable description of the run) is saved
    with the checkpoint, and resuming a checkpoint made with another config is an error rather
    than a silent mix of two runs.
    """
    check_number("steps", steps, 0, integer=True)
    check_number("every", every, 1, integer=True)
    if clip is not None:
        check_number("clip", clip, 0, strict=True)
    start, history = 0, []
    if checkpoint and os.path.exists(checkpoint):
        fix = "delete it to train from the start, or pass another path"
        state = load_checkpoint(
            checkpoint, fix, keys=("model", "optimiser", "scheduler", "rng", "step", "history")
        )
        if state.get("config") != config:
            raise ValueError(
                f"checkpoint {checkpoint} was made by another run "
                f"({state.get('config')}"
                f", not {config}): delete it, or pass another path"
            )
        with applying(checkpoint, fix):
            model.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimiser"])
            if scheduler is not None:
                scheduler.load_state_dict(state["scheduler"])
            torch.set_rng_state(state["rng"])
        start, history = state["step"], state["history"]

    def save(step: int) -> None:
        if checkpoint:
            save_atomic(
                checkpoint,
                {
                    "model": model.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "scheduler": scheduler.state_dict() if scheduler else None,
                    "rng": torch.get_rng_state(),
                    "step": step,
                    "history": history,
                    "config": config,
                },
            )

    bar = range(start, steps)
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(bar, initial=start, total=steps, desc=desc, mininterval=1.0)
    model.train()
    for step in bar:
        loss, logs = loss_fn(step)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"step {step}: the loss is {loss.item()} ({logs})")
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimiser.step()
        if scheduler is not None:
            scheduler.step()
        history.append({"step": step, "loss": loss.item(), **logs})
        if progress:
            bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
        if checkpoint and (step + 1) % every == 0:
            save(step + 1)
    if checkpoint and start < steps:
        save(steps)
    model.eval()
    return history
