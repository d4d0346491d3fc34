"""Exercises and their checks, shared by the check cells of the notebooks and by the grader.

A chapter's check module (``course.checks.chNN``) defines ``EXERCISES``, a dict from exercise id
to :class:`Exercise`. In a notebook, the cell of an exercise starts with the line

    # EXERCISE <id>

and defines the function ``Exercise.function``; the check cell after it calls the chapter's
``check("<id>", <function>)``, which prints what passed or raises :class:`CheckFailed` with a
message a student can act on. The grader calls the same checks on the same functions, and both
first scan the exercise cell for uses of the reference (:mod:`course.reference`), so that a ✓
in the notebook means the points.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import re
import sys
import sysconfig
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

# an exercise cell's first line (here, not in course.release: importing that module, which loads
# jupytext, would take seconds in a check cell)
_EXERCISE = re.compile(r"^#\s*EXERCISE\s+([\w.-]+)\s*$")


def exercise_id(source: str) -> str | None:
    """The id of an exercise cell (first non-blank line ``# EXERCISE <id>``), else None."""
    lines = source.strip().splitlines()
    match = _EXERCISE.match(lines[0].strip()) if lines else None
    return match[1] if match else None


class CheckFailed(AssertionError):
    """A check found a difference; the message says what differs, where, and a likely cause."""


@dataclass(frozen=True)
class Exercise:
    id: str
    function: str  # the name the student's code defines
    points: int
    check: Callable  # check(student_function) -> str summary, or raises
    forbidden: tuple = field(default=())  # the reference's modules and names (course.reference)
    title: str = ""


def checks_module(chapter: str) -> str:
    """The module holding a chapter's checks: ``course.checks.<chapter>``."""
    return f"course.checks.{chapter}"


def chapter_exercises(chapter: str, module: str | None = None) -> dict:
    """The ``EXERCISES`` of chapter ``chapter`` (e.g. ``"ch01"``), or of ``module`` if given."""
    return importlib.import_module(module or checks_module(chapter)).EXERCISES


@functools.cache
def code_folders(module: str) -> dict:
    """Where the code lies, for the checks ``module``: packages (the course, the library, the
    world, the pipeline), checks (the module's folder), installed (the packages' folders),
    library (where the reference functions live: avatarlib) and trusted (the code that is not
    the notebook's: all of these and the standard library)."""
    import avatarlib
    import course
    import data_synth
    import pipeline

    def folder(package):
        return os.path.dirname(os.path.realpath(package.__file__))

    packages = [folder(package) for package in (course, avatarlib, data_synth, pipeline)]
    checks = folder(importlib.import_module(module))
    installed = sorted({sysconfig.get_path(key) for key in ("purelib", "platlib")})
    return {
        "packages": packages,
        "checks": checks,
        "installed": installed,
        "library": packages[1:2],
        "trusted": packages + [checks] + installed + [sysconfig.get_path("stdlib")],
    }


def watched(exercise: Exercise, function, calls: list, library, trusted) -> tuple[str, bool]:
    """``exercise.check(function)`` while a profile hook records in ``calls`` the reference
    functions that the student's code calls: functions named in ``exercise.forbidden``, defined
    under the folders ``library``, called from the notebook's code (a frame outside the
    ``trusted`` folders, met before the check's own). Files are judged by their real path, so
    that a checkout or environment reached through a symbolic link counts as what it is.

    returns: the check's summary, and whether the function turned the hook off.
    """
    names = set(exercise.forbidden)
    checks = _prefixes([os.path.dirname(sys.modules[exercise.check.__module__].__file__)])
    library, trusted = _prefixes(library), _prefixes(trusted)
    real = {}  # the real path of each code file met, by its name

    def where(code):
        name = code.co_filename
        if name not in real:
            real[name] = name if name.startswith("<") else os.path.realpath(name)
        return real[name]

    def called_by_student(frame):
        frame = frame.f_back
        while frame is not None:
            name = where(frame.f_code)
            if name.startswith(checks):
                return False
            if not (name.startswith("<") or name.startswith(trusted)):
                return True
            frame = frame.f_back
        return False

    def watch(frame, event, arg):
        code = frame.f_code
        if (
            event == "call"
            and (code.co_name in names or code.co_qualname.split(".")[0] in names)
            and where(code).startswith(library)
            and called_by_student(frame)
        ):
            calls.append(code.co_qualname)

    sys.setprofile(watch)
    try:
        summary = str(exercise.check(function))
    finally:
        stopped = sys.getprofile() is not watch
        sys.setprofile(None)
    return summary, stopped


def _prefixes(folders) -> tuple[str, ...]:
    return tuple(os.path.join(os.path.realpath(folder), "") for folder in folders)


def watch_problem(exercise: Exercise, calls: list, stopped: bool) -> str | None:
    """What the watch of :func:`watched` saw that voids a check's verdict, if anything."""
    if calls:
        return (
            f"`{exercise.function}` calls the reference implementation "
            f"({', '.join(f'`{name}`' for name in sorted(set(calls)))}) while being "
            "checked: write it yourself"
        )
    if stopped:
        return (
            f"`{exercise.function}` turned off the grader's watch (sys.setprofile) while "
            "being checked, so the check cannot be trusted"
        )
    return None


def run_check(exercises: dict, exercise_id: str, function) -> None:
    """Run an exercise's check in a check cell: print the summary or raise CheckFailed.

    As the grader does: the exercise cell is scanned for uses of the reference first (in IPython,
    where the cell can be found), and the check runs while :func:`watched` looks for calls of
    the reference; either gives the grader's message. With ``COURSE_QUIET_CHECKS=1`` (nbgrader,
    which scores a cell that writes to stderr zero) warnings are off and stderr goes to stdout.
    """
    if os.environ.get("COURSE_QUIET_CHECKS") != "1":
        return _run_check(exercises, exercise_id, function)
    with warnings.catch_warnings(), contextlib.redirect_stderr(sys.stdout):
        warnings.simplefilter("ignore")
        return _run_check(exercises, exercise_id, function)


def _run_check(exercises: dict, exercise_id: str, function) -> None:
    if exercise_id not in exercises:
        raise KeyError(f"no exercise {exercise_id!r}; known: {sorted(exercises)}")
    if function is None or not callable(function):
        raise CheckFailed(f"{exercise_id}: expected a function, got {function!r}")
    exercise, cells = exercises[exercise_id], _exercise_cell(exercise_id)
    if cells:
        from course.reference import cell_problem

        problem = cell_problem(exercise.forbidden, *cells)
        if problem:
            raise CheckFailed(problem)
    folders, calls = code_folders(exercise.check.__module__), []
    try:
        summary, stopped = watched(
            exercise, function, calls, folders["library"], folders["trusted"]
        )
    except Exception:
        if calls:  # the grader says so first too
            raise CheckFailed(watch_problem(exercise, calls, False)) from None
        raise
    problem = watch_problem(exercise, calls, stopped)
    if problem:
        raise CheckFailed(problem)
    print(f"✓ {exercise_id}: {summary}")


def _exercise_cell(wanted: str) -> tuple[str, list[str]] | None:
    """In IPython: the source of the latest cell run whose first line is ``# EXERCISE <id>``, and
    those of the cells run before it; None elsewhere or when no such cell was run."""
    try:
        from IPython import get_ipython
    except ImportError:
        return None
    shell = get_ipython()
    history = shell.history_manager.input_hist_raw if shell is not None else []
    for index in range(len(history) - 1, -1, -1):
        if exercise_id(history[index]) == wanted:
            return history[index], history[:index]
    return None
