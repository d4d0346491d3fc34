"""A disk cache of numpy archives: atomic writes, checksums, rebuilt when damaged.

Each entry is one ``.npz`` holding its arrays and a SHA-256 checksum of them, named by a hash of
its configuration and of the world's source code. Writing goes to a
temporary file in the same folder, flushed to disk, then ``os.replace``, so a reader sees the old
entry or the new one, never half of one. An entry that fails to load or to match its checksum is
damaged: being derivable, it is rebuilt (and replaces the damaged file atomically), with one line
on stderr, ``warning: <path> is damaged (<reason>): rebuilding it``. (Checkpoints, which are
not derivable in minutes, are an error instead: :mod:`avatarlib.checkpoint`.)
"""

from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import os
import tempfile
import zipfile

import numpy as np

CHECKSUM = "__checksum__"


def default_cache_dir() -> str:
    """``$AVATAR_CACHE`` or ``~/.cache/avatar_course``."""
    return os.environ.get(
        "AVATAR_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "avatar_course")
    )


# Modules that draw pictures and parse commands but build nothing the cache holds: they are left
# out of the fingerprint, so that a better picture does not rebuild the world.
PICTURES_ONLY = ("__main__.py", "render.py", "world.py")


@functools.lru_cache(maxsize=1)
def world_fingerprint() -> str:
    """A hash of the world's code: any change to how the world is built renews the cache.

    It hashes each module's syntax tree without its docstrings, so that reformatting the code
    or editing its documentation keeps the cache (comments are not in the tree either), and
    leaves out :data:`PICTURES_ONLY`.
    """
    folder = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        if name.endswith(".py") and name not in PICTURES_ONLY:
            with open(os.path.join(folder, name), encoding="utf-8") as f:
                h.update(name.encode() + _code_only(f.read()).encode())
    return h.hexdigest()[:16]


def _code_only(source: str) -> str:
    """The syntax tree of ``source`` as text, without the docstrings of module, classes and
    functions."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def key(**config) -> str:
    """A short stable name for a configuration (JSON-serialisable values) of this world."""
    text = json.dumps(dict(config, world=world_fingerprint()), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def save(path: str, arrays: dict) -> None:
    """Write ``arrays`` to ``path`` atomically, with their checksum."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays, **{CHECKSUM: np.array(_checksum(arrays))})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _read(path: str) -> tuple[dict | None, str | None]:
    """(the arrays at ``path``, None), (None, None) when the entry is missing, or (None, why it
    is damaged)."""
    if not os.path.exists(path):
        return None, None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        from avatarlib.checkpoint import damage_reason

        return None, damage_reason(path, error, "cache entry")
    stored = arrays.pop(CHECKSUM, None)
    if stored is None:
        return None, "no checksum"
    if str(stored) != _checksum(arrays):
        return None, "its arrays do not match their checksum"
    return arrays, None


def load(path: str) -> dict | None:
    """The arrays at ``path``, or None if the entry is missing or damaged."""
    return _read(path)[0]


@contextlib.contextmanager
def one_thread():
    """Run torch on one thread inside: its reductions and matrix products round differently
    with one thread and with two, and the world must be the same bits whoever builds it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def cached(path: str, build) -> dict:
    """The entry at ``path``, built by ``build()`` on one thread (:func:`one_thread`) and saved
    when missing or damaged (a damaged entry with a one-line warning on stderr)."""
    arrays, damage = _read(path)
    if arrays is None:
        if damage is not None:
            from avatarlib.checkpoint import DamagedFileError, warn

            warn(DamagedFileError(path, damage, "rebuilding it"))
        with one_thread():
            arrays = build()
        save(path, arrays)
    return arrays
