"""Parsing a cell's Python, safely from several grading threads at once.

CPython 3.11's ``ast.parse`` keeps its recursion-depth count in state that all threads share:
two threads parsing at the same moment can fail with ``SystemError: AST constructor recursion
depth mismatch`` (CPython issue gh-106905, fixed in later releases). The grader grades notebooks
in threads (:mod:`course.gradebook`, the chapter tests), so every parse of a cell goes through
:func:`parse`, which lets one thread parse at a time.
"""

from __future__ import annotations

import ast
import threading

_LOCK = threading.Lock()


def parse(code: str) -> ast.Module:
    """``ast.parse(code)``, one thread at a time (see the module's docstring)."""
    with _LOCK:
        return ast.parse(code)
