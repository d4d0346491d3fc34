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
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import sys
import zipfile

import torch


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


def shipped_remedy(path, shipped, command: str) -> str:
    """What to do about a damaged checkpoint ``path``: retrain it with ``command``; when it is
    the shipped file ``shipped`` (in the repository's ``checkpoints/``), or restore it from git."""
    fix = f"retrain it with `{command}`"
    if os.path.abspath(os.fspath(path)) == os.path.abspath(os.fspath(shipped)):
        fix += f" or restore it with `git checkout -- checkpoints/{os.path.basename(shipped)}`"
    return fix


def variant_remedy(path, shipped: dict, command: str, default: str) -> str:
    """What to do about a damaged checkpoint ``path`` of a command that trains variants
    (``shipped``: variant -> its shipped file): the variant whose file has ``path``'s name (else
    ``default``), retrained by ``<command> --variant <variant>``, into ``path``'s folder when it
    is not the shipped file; or restored from git when it is."""
    path = os.fspath(path)
    variant = next(
        (v for v, p in shipped.items() if os.path.basename(p) == os.path.basename(path)), default
    )
    ships = shipped[variant]
    command = f"{command} --variant {variant}"
    if os.path.abspath(path) != os.path.abspath(ships):
        command += f" --out {os.path.dirname(path) or '.'}"
    note = (
        ""
        if os.path.basename(path) == os.path.basename(ships)
        else f" (it writes {os.path.basename(ships)} there)"
    )
    return shipped_remedy(path, ships, command) + note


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
