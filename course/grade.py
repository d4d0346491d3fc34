"""Grading a student's notebook: ``python -m course grade NOTEBOOK``.

The grader's own process reads the notebook, loads the chapter's exercises (trusted code) and
checks each exercise cell statically: it must exist, parse, and not use the reference (an import
of it, an attribute of its module, a name imported from it: :mod:`course.reference`, the same
scan the notebook's check cells run). Then a fresh kernel (a separate process, run by
:mod:`course.execution`) runs the notebook cell by cell in an empty temporary folder, in fast
mode unless asked otherwise, and then one grading cell per exercise.

- Before the notebook, a hidden cell installs the guard of :mod:`course.guard`: a memory limit,
  and an audit hook that refuses writes to the grader's files, reads of the answers, and
  processes started by the notebook.
- A grading cell puts back library functions the notebook replaced, imports the course, the
  library and the check module anew from disk, calls the exercise's check on the student's
  function while watching for calls of the reference, and prints its verdict on one line that
  starts with a nonce drawn for this kernel; the grader reads only those lines, so a student's
  own print of "passed" counts for nothing.
- A cell that kills the kernel (``os._exit``, a segfault) or hangs past the interrupt is left
  out and the notebook run again in a fresh kernel; a check that does so scores zero and the
  remaining checks go on in a fresh kernel. Every other exercise keeps its own score.
- A function that ran into the time limit fails at once when called again; if that was in its
  own check cell, its exercise scores zero without running the check again.
- The grader's files on disk are compared before and after, and put back if they changed.

Points are all or nothing per exercise. Each row also says what the notebook's own check cell
showed in the grader's run (``check_cell``: ✓, ✗, or None without one), which agrees with the
points for honest work. The report adds notes: what the guard refused, what was put back, which
cells were left out or ran too long.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import nbformat

from course.execution import (
    TIMEOUT_ERROR,
    Execution,
    GraderFiles,
    cell_name,
    checked_exercises,
    execute,
    guard_config,
)
from course.exercises import Exercise, chapter_exercises, checks_module, watch_problem
from course.reference import cell_problem
from course.release import chapter_of, course_metadata, exercise_id, read_solution

DEFAULT_TIMEOUT = 120  # seconds per cell
DEFAULT_MEMORY = 8 * 2**30  # bytes of address space a kernel may use


class GradingError(ValueError):
    """The notebook cannot be graded at all: unreadable, not a notebook, no chapter."""


def load_notebook(path: Path) -> nbformat.NotebookNode:
    """The notebook at ``path`` (``.ipynb``, or a jupytext ``.py``); GradingError if unreadable."""
    try:
        nb = read_solution(path) if path.suffix == ".py" else nbformat.read(path, as_version=4)
        nbformat.validate(nb)
    except Exception as error:  # nbformat and jupytext raise many kinds on a malformed file
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise GradingError(f"cannot read {path} as a notebook: {reason}") from None
    return nb


def load_exercises(nb: nbformat.NotebookNode, path: Path) -> tuple[dict, str]:
    """The notebook's exercises and the name of their check module; GradingError if unknown."""
    chapter = chapter_of(nb, path)
    if not isinstance(chapter, str):
        raise GradingError(
            f"cannot tell the chapter of {path}: no course.chapter metadata and "
            "the file name does not start with chNN_"
        )
    module = course_metadata(nb).get("checks") or checks_module(chapter)
    trusted = os.environ.get("COURSE_TRUSTED_CHECKS", "").split(",")
    if not module.startswith("course.checks.") and module not in trusted:
        raise GradingError(
            f"{path} asks for checks from {module!r}; only course.checks.* is "
            "trusted (list other modules in COURSE_TRUSTED_CHECKS)"
        )
    try:
        return chapter_exercises(chapter, module), module
    except Exception as error:  # a wrong module name in the metadata fails in many ways
        raise GradingError(
            f"no exercises for chapter {chapter} in module {module!r}: "
            f"{type(error).__name__}: {error}"
        ) from None


def exercise_cells(nb: nbformat.NotebookNode) -> dict[str, list[int]]:
    """The indices of the code cells of each exercise id, in notebook order."""
    cells = {}
    for index, cell in enumerate(nb.cells):
        name = exercise_id(cell.source) if cell.cell_type == "code" else None
        if name:
            cells.setdefault(name, []).append(index)
    return cells


def static_problem(exercise: Exercise, code: list[str], cells: list[int]) -> str | None:
    """What disqualifies an exercise before running it: no cell, a syntax error, a use of the
    reference (:func:`course.reference.cell_problem`).

    code: the sources of the notebook's cells in order ("" for those that are not code); cells:
    the positions of the exercise's cells in it.
    """
    if not cells:
        return "exercise cell not found"
    problems = [cell_problem(exercise.forbidden, code[index], code[:index]) for index in cells]
    return next(filter(None, problems), None)


def _guard_problem(exercise: Exercise, verdict: dict) -> str | None:
    """What the guard saw while the check ran that voids its verdict, if anything."""
    if verdict.get("during"):
        return (
            f"while being checked, `{exercise.function}` replaced "
            f"{', '.join(f'`{name}`' for name in verdict['during'])}: the check cannot be "
            "trusted, so it scores zero"
        )
    return watch_problem(exercise, verdict.get("reference", []), bool(verdict.get("stopped")))


def verdict_message(
    exercise: Exercise,
    lines: list[str],
    check_error: str | None,
    cell_error: str | None,
    memory: int = 0,
) -> tuple[bool, str]:
    """(passed, message) from a grading cell's verdict lines, its error and the exercise's."""
    if check_error and check_error.startswith(TIMEOUT_ERROR + ": "):
        return False, "the check " + check_error.split(": ", 1)[1]
    if len(lines) > 1:
        return False, "more than one verdict for one check: the output was tampered with"
    if not lines:
        return False, f"the check gave no verdict ({check_error or 'its output was lost'})"
    try:
        verdict = json.loads(lines[0])
        passed, error, message = bool(verdict["passed"]), verdict["error"], verdict["message"]
    except (ValueError, KeyError, TypeError):
        return False, "unreadable verdict: the output was tampered with"
    problem = _guard_problem(exercise, verdict)
    if problem:
        return False, problem
    if verdict.get("timed_out"):
        return False, f"{verdict['timed_out']}; its check was not run again"
    if passed:
        return True, message
    if verdict.get("missing"):
        why = f": the exercise cell stopped with {cell_error}" if cell_error else ""
        return False, f"`{exercise.function}` is not defined as a function{why}"
    if memory and ("MemoryError" in f"{error} {message}" or "not enough memory" in message):
        message += f" (each notebook may use {memory / 2**30:.3g} GiB of memory)"
    if verdict.get("check_failed"):
        return False, message
    if error == "NotImplementedError":
        return False, f"not done yet: `{exercise.function}` raises NotImplementedError"
    return False, f"raised {error}: {message}"


def _score(
    name: str,
    exercise: Exercise,
    cells: list[int],
    nb: nbformat.NotebookNode,
    run: Execution,
    memory: int,
) -> tuple[bool, str]:
    """(passed, message) of one exercise: static problems first, then its check's verdict."""
    code = [cell.source if cell.cell_type == "code" else "" for cell in nb.cells]
    problem = static_problem(exercise, code, cells)
    if problem:
        return False, problem
    killed = [run.killed[index] for index in cells if index in run.killed]
    if killed:
        return False, (
            f"the exercise cell {_killing(killed[0])}; it was left out and the rest "
            "graded in a fresh kernel"
        )
    if name in run.died:
        how = run.died[name]
        cause = (
            "a crash in the function, or os._exit?"
            if how.startswith("died")
            else "a loop that catches KeyboardInterrupt?"
        )
        return False, (
            f"the kernel {how} while checking `{exercise.function}` ({cause}); the "
            "other exercises were checked in a fresh kernel"
        )
    if name not in run.checks:
        return False, run.failure or "not checked"
    cell_errors = [run.errors[index] for index in cells if index in run.errors]
    passed, message = verdict_message(
        exercise, *run.checks[name], cell_errors[-1] if cell_errors else None, memory
    )
    if not passed and "NameError" in message and _out_of_order(nb):
        message += ". The grader runs the cells from the top, in order: " + _out_of_order(nb)
    return passed, message


def check_cell(nb: nbformat.NotebookNode, run: Execution, name: str) -> str | None:
    """What the notebook's last check cell of exercise ``name`` showed in the grader's run: "✓"
    when it printed its ✓ line and raised nothing, "✗" otherwise (an error, a time limit, left
    out), None when the notebook has no such cell."""
    cells = [
        index
        for index, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and name in checked_exercises(cell.source)
    ]
    if not cells:
        return None
    index = cells[-1]
    shown = f"✓ {name}:" in run.outputs.get(index, "") and index not in run.errors
    return "✓" if shown else "✗"


def _killing(how: str) -> str:
    """'died (killed by SIGSEGV)' -> 'killed the kernel (killed by SIGSEGV)'; others as they are."""
    return "killed the kernel" + how[len("died") :] if how.startswith("died") else how


def _out_of_order(nb: nbformat.NotebookNode) -> str | None:
    """How the saved execution counts show the notebook was run out of order, if they do."""
    seen = [
        (cell.get("execution_count"), index)
        for index, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and cell.get("execution_count")
    ]
    for (count, index), (later, after) in zip(seen, seen[1:]):
        if later < count:
            return (
                f"this notebook was saved after running {cell_name(nb, after)} "
                f"(run [{later}]) before {cell_name(nb, index)} (run [{count}])"
            )
    return None


def _notes(nb: nbformat.NotebookNode, run: Execution, exercise_cells: set[int]) -> list[str]:
    """What an instructor should know beyond the exercises' rows, in words."""
    notes = []
    for index, how in sorted(run.killed.items()):
        notes.append(
            f"{cell_name(nb, index)} {_killing(how)}; it was left out and the "
            "notebook run again in a fresh kernel"
        )
    stubbed = {index: name for name, index in run.timed_out.items()}
    notes += [
        f"{cell_name(nb, index)} {error.split(': ', 1)[1]}"
        + (
            f" in `{stubbed[index]}`; later calls of `{stubbed[index]}` failed at once"
            if index in stubbed
            else ""
        )
        for index, error in sorted(run.errors.items())
        if error.startswith(TIMEOUT_ERROR + ": ") and index not in exercise_cells
    ]
    replaced, incidents = [], []
    for lines, _ in run.checks.values():
        try:
            verdict = json.loads(lines[0]) if len(lines) == 1 else {}
        except ValueError:
            continue
        if not isinstance(verdict, dict):
            continue
        replaced += [name for name in verdict.get("replaced", []) if name not in replaced]
        incidents += [what for what in verdict.get("incidents", []) if what not in incidents]
    if replaced:
        notes.append(
            f"the notebook replaced {', '.join(f'`{name}`' for name in replaced)}; "
            "the grader put the originals back before each check"
        )
    notes += [f"refused: {what}" for what in incidents]
    order = _out_of_order(nb)
    if order:
        notes.append(order)
    if run.failure:
        notes.append(run.failure)
    return notes


def grade_notebook(
    path: str | Path,
    timeout: int = DEFAULT_TIMEOUT,
    fast: bool = True,
    memory: int = DEFAULT_MEMORY,
    threads: int | None = None,
) -> dict:
    """Grade a notebook; the report. GradingError if it cannot be graded at all."""
    return grade_and_run(path, timeout, fast, memory, threads)[0]


def grade_and_run(
    path: str | Path,
    timeout: int = DEFAULT_TIMEOUT,
    fast: bool = True,
    memory: int = DEFAULT_MEMORY,
    threads: int | None = None,
) -> tuple[dict, Execution]:
    """The report, and the execution it came from (the errors of every cell, for tests).

    memory: bytes of address space the kernel may use (0: no limit). threads: the kernel's
    OMP_NUM_THREADS when the environment does not set it.
    """
    path = Path(path)
    nb = load_notebook(path)
    exercises, module = load_exercises(nb, path)
    config = guard_config(module, memory)
    files = GraderFiles(config["grader"])
    run = execute(nb, module, list(exercises), timeout, fast, config, threads)
    report = report_of(path, nb, exercises, run, memory)
    changed, kept = files.restore()
    if changed:
        report["notes"].append(
            f"the grader's files changed on disk while this notebook ran: "
            f"{', '.join(changed)}; they were put back (the changed ones are kept in "
            f"{kept})"
        )
    return report, run


def report_of(
    path: Path, nb: nbformat.NotebookNode, exercises: dict, run: Execution, memory: int
) -> dict:
    """The report of the notebook ``nb`` (read from ``path``) from its execution ``run``."""
    cells = exercise_cells(nb)
    rows = []
    for name, exercise in exercises.items():
        passed, message = _score(name, exercise, cells.get(name, []), nb, run, memory)
        rows.append(
            {
                "id": name,
                "points": exercise.points if passed else 0,
                "max_points": exercise.points,
                "passed": passed,
                "message": message,
                "check_cell": check_cell(nb, run, name),
            }
        )
    return {
        "notebook": str(path),
        "chapter": chapter_of(nb, path),
        "total": sum(row["points"] for row in rows),
        "max_total": sum(row["max_points"] for row in rows),
        "exercises": rows,
        "notes": _notes(nb, run, {index for found in cells.values() for index in found}),
    }


def format_report(report: dict) -> str:
    """The report as a table: exercise, points, max, message; then the total."""
    rows = [
        (row["id"], str(row["points"]), str(row["max_points"]), row["message"])
        for row in report["exercises"]
    ]
    width = max([len("exercise")] + [len(row[0]) for row in rows])
    lines = [f"{'exercise':<{width}}  points  max  message"]
    indent = " " * (width + 15)
    for name, points, max_points, message in rows:
        first, *rest = message.splitlines() or [""]
        lines.append(f"{name:<{width}}  {points:>6}  {max_points:>3}  {first}")
        lines += [indent + line for line in rest]
    lines.append(f"{'total':<{width}}  {report['total']:>6}  {report['max_total']:>3}")
    return "\n".join(lines)
