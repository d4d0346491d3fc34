"""Saving and loading checkpoints: atomic writes, and one clear error for a damaged file.

:func:`save_atomic` writes to a temporary file in the same folder and renames it over the
checkpoint, so a reader (or a run killed mid-save) sees the old file or the new one, never half
of one. :func:`load_checkpoint` turns a file that cannot be read (cut short, empty, random bytes,
not a dict, not the expected kind of checkpoint) into a :class:`DamagedFileError` whose message
is one line: ``"<path> is damaged (<reason>): <what to do>"``; :func:`applying` does the same for
a checkpoint that reads but does not fit the model it is loaded into.

The policy of the course: a damaged *checkpoint* (a trained model, a resumable training state)
is an error that says how to get it back (the command that retrains it, or ``git checkout`` for
a shipped one); the command lines print that line and exit with status 2. A damaged *cache*
entry (derivable data: ``data_synth.cache``, the detail stage's surface caches) is rebuilt, and
the same line, ending in "rebuilding it", is printed as a warning (:func:`warn`).

:class:`Checkpointed` is what makes a training loop resumable. It holds the loop's named parts
(anything with ``state_dict``: models, optimisers, schedules, EMA copies), the generator the
loop draws its random numbers from (torch's global one by default), the step and the history,
and saves them atomically every ``every`` steps and after the last (on several ranks, rank 0
writes, after checking that all ranks' random streams agree: :mod:`avatarlib.distributed`);
made again with the same path it loads them, and the loop continues from the last save. An
interrupted run resumed therefore gives the same result as one never interrupted. A ``config``
(any picklable description of the run) is saved too, and resuming a file made with another
config is an error, not a silent mix of two runs. The file, a dict::

    {<part name>: part.state_dict() (None for an absent part), "rng": generator state,
     "step": steps done, "history": the loop's history, "config": config}
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import sys
import zipfile
from collections.abc import Iterator

import torch

from ._checks import check_number
from .distributed import current


class DamagedFileError(ValueError):
    """A file that exists but cannot be used; the message is one line naming it and the fix."""

    def __init__(self, path, reason: str, what_to_do: str):
        self.path, self.reason, self.what_to_do = display_path(path), reason, what_to_do
        super().__init__(f"{self.path} is damaged ({reason}): {what_to_do}")


def display_path(path) -> str:
    """``path`` relative to the working folder when it lies inside it, else absolute."""
    path = os.path.abspath(os.fspath(path))
    relative = os.path.relpath(path, os.getcwd())
    return path if relative.startswith("..") else relative


def one_line(text: str, limit: int = 160) -> str:
    """``text`` with its whitespace (newlines, tabs) collapsed, cut to ``limit`` characters."""
    text = re.sub(r"\s+", " ", str(text)).strip()
    return text if len(text) <= limit else text[: limit - 3].rstrip() + "..."


def save_atomic(path, state) -> None:
    """``torch.save(state)`` to a temporary file in ``path``'s folder, flushed to disk, then
    renamed over ``path``: never a half-written checkpoint. The temporary file is removed when
    the save fails or is interrupted."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "xb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def damage_reason(path, error: Exception, kind: str = "checkpoint") -> str:
    """A few words on why the file at ``path`` could not be read (``error``, from the reader):
    empty, cut short (a zip archive without its end), or the reader's error on one line."""
    size = os.path.getsize(path)
    if size == 0:
        return "empty file"
    with open(path, "rb") as f:
        head = f.read(4)
    if head == b"PK\x03\x04" and not zipfile.is_zipfile(path):
        return f"cut short: {size} bytes, the end of the archive is missing"
    return one_line(f"{size} bytes, not a readable {kind}: {type(error).__name__}: {error}")


def load_checkpoint(path, what_to_do: str, keys=(), weights_only: bool = False):
    """``torch.load(path)`` onto the CPU (a file written from a GPU loads anywhere), or a
    :class:`DamagedFileError` ``"<path> is damaged (<reason>): <what_to_do>"`` when the file
    cannot be read or (with ``keys``) is not a dict holding all of ``keys``. A missing or
    unreadable (permissions) file is left to ``torch.load``'s ``OSError``: callers say what to
    do about a missing file themselves."""
    path = os.fspath(path)
    try:
        state = torch.load(path, weights_only=weights_only, map_location="cpu")
    except OSError:
        raise
    except Exception as error:  # whatever the unpickler meets in a damaged file
        raise DamagedFileError(path, damage_reason(path, error), what_to_do) from error
    if keys and not isinstance(state, dict):
        raise DamagedFileError(
            path, f"not a checkpoint: it holds a {type(state).__name__}, not a dict", what_to_do
        )
    missing = [k for k in keys if k not in state]
    if missing:
        raise DamagedFileError(
            path, f"not this kind of checkpoint: no {', '.join(missing)}", what_to_do
        )
    return state


@contextlib.contextmanager
def applying(path, what_to_do: str):
    """Around the code that puts a loaded checkpoint's contents into a model: an error there
    (``load_state_dict``'s missing or misshapen weights, a config with unknown fields) becomes
    a :class:`DamagedFileError` saying that ``path`` does not fit the model."""
    try:
        yield
    except DamagedFileError:
        raise
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as error:
        raise DamagedFileError(
            path, one_line(f"does not fit the model: {type(error).__name__}: {error}"), what_to_do
        ) from error


def warn(error: DamagedFileError) -> None:
    """One line on stderr: ``warning: <path> is damaged (<reason>): <what is done about it>``
    (through tqdm, so that a progress bar of this process is redrawn below it, not broken)."""
    from tqdm.auto import tqdm

    tqdm.write(f"warning: {error}", file=sys.stderr)
    sys.stderr.flush()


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
