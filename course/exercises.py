"""Exercises and their checks, shared by the check cells of the notebooks and by the grader.

A chapter's check module (``course.checks.chNN``) defines ``EXERCISES``, a dict from exercise id
to :class:`Exercise`. In a notebook, the cell of an exercise starts with the line

    # EXERCISE <id>

and defines the function ``Exercise.function``; the check cell after it calls the chapter's
``check("<id>", <function>)``, which prints what passed or raises :class:`CheckFailed` with a
message a student can act on. The grader calls the same checks on the same functions.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable


class CheckFailed(AssertionError):
    """A check found a difference; the message says what differs, where, and a likely cause."""


@dataclass(frozen=True)
class Exercise:
    id: str
    function: str                      # the name the student's code defines
    points: int
    check: Callable                    # check(student_function) -> str summary, or raises
    forbidden: tuple = field(default=())  # names whose use in the exercise cell is flagged
    title: str = ""


def checks_module(chapter: str) -> str:
    """The module holding a chapter's checks: ``course.checks.<chapter>``."""
    return f"course.checks.{chapter}"


def chapter_exercises(chapter: str, module: str | None = None) -> dict:
    """The ``EXERCISES`` of chapter ``chapter`` (e.g. ``"ch01"``), or of ``module`` if given."""
    return importlib.import_module(module or checks_module(chapter)).EXERCISES


def run_check(exercises: dict, exercise_id: str, function) -> None:
    """Run an exercise's check in a check cell: print the summary or raise CheckFailed."""
    if exercise_id not in exercises:
        raise KeyError(f"no exercise {exercise_id!r}; known: {sorted(exercises)}")
    if function is None or not callable(function):
        raise CheckFailed(f"{exercise_id}: expected a function, got {function!r}")
    summary = exercises[exercise_id].check(function)
    print(f"✓ {exercise_id}: {summary}")
