"""The plain training loop (:func:`fit`, resumable by :class:`avatarlib.checkpoint.Checkpointed`)
and the one optimiser step every loop of the library takes (:func:`descend`).

In :func:`fit` the caller supplies ``loss_fn(step) -> (loss, logs)``, and
each step is  theta <- optimiser(theta, clip(grad_theta loss, clip))  with an optional schedule.
Under torchrun the gradient is averaged over the ranks, and the history holds the ranks' mean.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ._checks import check_number
from .checkpoint import Checkpointed
from .distributed import current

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


def descend(optimiser: torch.optim.Optimizer, loss: torch.Tensor, clip=None) -> None:
    """One step of ``optimiser`` down ``loss``: the gradients zeroed, backpropagated, averaged
    over the ranks under torchrun (:meth:`~avatarlib.distributed.Ranks.average_gradients`),
    with ``clip = (parameters, max_norm)`` their norm clipped to max_norm (None: not clipped)."""
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    current().average_gradients(p for group in optimiser.param_groups for p in group["params"])
    if clip is not None:
        torch.nn.utils.clip_grad_norm_(*clip)
    optimiser.step()


def check_finite(loss: float, step: int, logs: dict, what: str = "loss") -> None:
    """A FloatingPointError naming the step when ``loss`` is not finite: training stops
    instead of writing NaN into the weights."""
    if not math.isfinite(loss):
        raise FloatingPointError(f"step {step}: the {what} is {loss} ({logs})")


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
    """Run ``steps`` optimisation steps of ``model`` on ``loss_fn`` and return the history.

    Args:
        model: the module trained (put in train mode for the run, eval mode after it).
        optimiser: over the model's parameters.
        loss_fn: step -> (a scalar loss, a dict of numbers logged with it).
        steps: the total number of steps, >= 0 (a resumed run does the ones left).
        scheduler: stepped after every optimiser step, or None.
        clip: the largest gradient norm (SNARF and gDNA clip at 0.1), > 0; None switches it off.
        checkpoint: the resume file (:class:`~avatarlib.checkpoint.Checkpointed`, torch's
            global random state), or None.
        every: steps between checkpoints, >= 1.
        progress: show a progress bar titled ``desc``.
        config: any picklable description of the run, saved with the checkpoint; resuming a
            checkpoint made with another config is an error rather than a silent mix of two runs.

    Returns:
        One dict per step: ``{"step", "loss", **logs}``. A loss that is not finite stops
        training with an error naming the step.
    """
    check_number("steps", steps, 0, integer=True)
    check_number("every", every, 1, integer=True)
    if clip is not None:
        check_number("clip", clip, 0, strict=True)
    parts = {"model": model, "optimiser": optimiser, "scheduler": scheduler}
    run = Checkpointed(checkpoint, parts, config, every=every)
    bar = run.steps(steps, desc, progress and run.ranks.main)
    model.train()
    for step in bar:
        loss, logs = loss_fn(step)
        mean, *values = run.ranks.mean([loss.item(), *logs.values()])  # the whole batch's
        logs = dict(zip(logs, values))
        check_finite(mean, step, logs)
        descend(optimiser, loss, None if clip is None else (model.parameters(), clip))
        if scheduler is not None:
            scheduler.step()
        run.history.append({"step": step, "loss": mean, **logs})
        bar.set_postfix(loss=f"{mean:.4f}", refresh=False)
    model.eval()
    return run.history


def fit_recipe(
    model: torch.nn.Module, loss_fn: LossFn, recipe, checkpoint=None, progress=True, **kw
) -> list[dict]:
    """:func:`fit` as SNARF and gDNA train: Adam at ``recipe.lr``, a cosine decay over
    ``recipe.warmup + recipe.steps`` steps, gradients clipped at ``recipe.clip``; ``kw``
    (``desc``, ``config``) goes to :func:`fit`."""
    total = recipe.steps + recipe.warmup
    optimiser = torch.optim.Adam(model.parameters(), lr=recipe.lr)
    schedule = cosine_schedule(optimiser, total)
    return fit(
        model, optimiser, loss_fn, total, schedule, recipe.clip, checkpoint, progress=progress, **kw
    )
