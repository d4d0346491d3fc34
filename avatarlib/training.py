"""The training loop shared by the chapters, and the resumable state of every training loop.

:class:`Checkpointed` is what makes a loop resumable. It holds the loop's named parts (anything
with ``state_dict``: models, optimisers, schedules, EMA copies), the generator the loop draws
its random numbers from (torch's global one by default), the step and the history, and saves
them atomically every ``every`` steps and after the last (on several ranks, rank 0 writes,
after checking that all ranks' random streams agree: :mod:`avatarlib.distributed`); made again
with the same path it loads them, and the loop continues from the last save. An interrupted
run resumed therefore gives the same result as one never interrupted. A ``config`` (any
picklable description of the run) is saved too, and resuming a file made with another config
is an error, not a silent mix of two runs. The file, a dict::

    {<part name>: part.state_dict() (None for an absent part), "rng": generator state,
     "step": steps done, "history": the loop's history, "config": config}

:func:`fit` is the plain loop on it: a chapter supplies ``loss_fn(step) -> (loss, logs)``, and
each step is  theta <- optimiser(theta, clip(grad_theta loss, clip))  with an optional schedule.
Under torchrun the gradient is averaged over the ranks, and the history holds the ranks' mean.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator

import torch

from ._checks import check_number
from .checkpoint import applying, load_checkpoint, save_atomic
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


class Checkpointed:
    """The resumable state of a training loop; iterate :meth:`steps` to run the steps left.

    Args:
        path: the resume file (None: nothing is saved or loaded). When it exists, the parts, the
            generator, the step and the history are loaded from it: a damaged file, or one
            that does not fit the parts, is a one-line DamagedFileError; one made with another
            ``config`` a ValueError.
        parts: name -> an object with ``state_dict`` / ``load_state_dict`` (a model, an
            optimiser, a schedule, an EMA copy), or None for a part this run does not have
            (saved as None, not loaded).
        config: any picklable description of the run, compared on resuming.
        generator: the one the loop draws its random numbers from.
        every: steps between saves, >= 1.
        history: the loop's history when it starts from scratch (default an empty list); the
            loop appends to ``self.history``.
    """

    FIX = "delete it to train from the start, or pass another path"

    def __init__(
        self,
        path: str | None,
        parts: dict,
        config=None,
        generator: torch.Generator = torch.default_generator,
        every: int = 50,
        history: list | dict | None = None,
    ):
        if path:
            check_number("every", every, 1, integer=True)
        self.path, self.parts, self.config = path, parts, config
        self.generator, self.every = generator, every
        self.step, self.history = 0, [] if history is None else history
        self.ranks = current()
        if path and os.path.exists(path):
            self._resume()

    def _resume(self) -> None:
        keys = (*self.parts, "rng", "step", "history")
        state = load_checkpoint(self.path, self.FIX, keys=keys)
        if state.get("config") != self.config:
            raise ValueError(
                f"checkpoint {self.path} was made by another run "
                f"({state.get('config')}, not {self.config}): delete it, or pass another path"
            )
        with applying(self.path, self.FIX):
            for name, part in self.parts.items():
                if part is not None:
                    part.load_state_dict(state[name])
            self.generator.set_state(state["rng"])
        self.step, self.history = state["step"], state["history"]

    def save(self) -> None:
        """Write the state to ``path`` atomically (:func:`~avatarlib.checkpoint.save_atomic`);
        on several ranks, every rank calls it and rank 0 writes."""
        rng = self.generator.get_state()
        self.ranks.check_same(f"the random stream at step {self.step}", rng.numpy().tobytes())
        if not self.ranks.main:
            return
        parts = {k: None if p is None else p.state_dict() for k, p in self.parts.items()}
        state = {"rng": rng, "step": self.step, "history": self.history}
        save_atomic(self.path, {**parts, **state, "config": self.config})

    def steps(self, total: int, desc: str = "training", progress: bool = False):
        """The steps left, ``self.step`` .. total - 1, in a tqdm bar (shown with ``progress``);
        after each one's body has run, a save every ``every`` steps and after the last."""
        from tqdm.auto import tqdm

        return tqdm(
            self._steps(total),
            initial=self.step,
            total=total,
            desc=desc,
            disable=not progress,
            mininterval=1.0,
        )

    def _steps(self, total: int) -> Iterator[int]:
        for step in range(self.step, total):
            yield step
            self.step = step + 1
            if self.path and (self.step % self.every == 0 or self.step == total):
                self.save()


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
        checkpoint: the resume file (:class:`Checkpointed`, torch's global random state), or
            None.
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
