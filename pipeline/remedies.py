"""What a command line says to do about a damaged checkpoint: the command that retrains it, or
``git checkout`` for a shipped one (the policy of :mod:`avatarlib.checkpoint`)."""

from __future__ import annotations

import os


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
