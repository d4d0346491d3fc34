"""Grading a student's notebook: ``python -m course grade NOTEBOOK``.

The grader's own process reads the notebook, loads the chapter's exercises (trusted code) and
checks each exercise cell statically: it must exist, parse, and not use a forbidden name. Then a
fresh kernel (a separate process) runs the notebook cell by cell in an empty temporary folder,
in fast mode unless asked otherwise, and then one grading cell per exercise. A grading cell
re-imports the check module from disk, so that whatever the notebook did to it is undone, calls
the exercise's check on the student's function and prints its verdict on one line that starts
with a nonce drawn for this run; the grader reads only those lines, so a student's own print of
"passed" counts for nothing. Points are all or nothing per exercise.
"""
from __future__ import annotations

import ast
import copy
import inspect
import json
import logging
import os
import secrets
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
from IPython.core.inputtransformer2 import TransformerManager
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

from course.exercises import Exercise, chapter_exercises, checks_module
from course.release import chapter_of, course_metadata, exercise_id, read_solution

DEFAULT_TIMEOUT = 120  # seconds per cell
_TIMEOUT = "Timeout"  # the error name nbclient reports for a cell it interrupted
_LOG = logging.getLogger(__name__)  # nbclient's log: silent unless the caller configures logging
_LOG.addHandler(logging.NullHandler())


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
        raise GradingError(f"cannot tell the chapter of {path}: no course.chapter metadata and "
                           "the file name does not start with chNN_")
    module = course_metadata(nb).get("checks") or checks_module(chapter)
    trusted = os.environ.get("COURSE_TRUSTED_CHECKS", "").split(",")
    if not module.startswith("course.checks.") and module not in trusted:
        raise GradingError(f"{path} asks for checks from {module!r}; only course.checks.* is "
                           "trusted (list other modules in COURSE_TRUSTED_CHECKS)")
    try:
        return chapter_exercises(chapter, module), module
    except Exception as error:  # a wrong module name in the metadata fails in many ways
        raise GradingError(f"no exercises for chapter {chapter} in module {module!r}: "
                           f"{type(error).__name__}: {error}") from None


def exercise_cells(nb: nbformat.NotebookNode) -> dict[str, list[int]]:
    """The indices of the code cells of each exercise id, in notebook order."""
    cells = {}
    for index, cell in enumerate(nb.cells):
        name = exercise_id(cell.source) if cell.cell_type == "code" else None
        if name:
            cells.setdefault(name, []).append(index)
    return cells


def used_names(tree: ast.AST) -> set[str]:
    """Every name a piece of code uses: variables, attributes, and the parts of its imports."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.alias):
            names.update(node.name.split("."))
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.update(node.module.split("."))
    return names


def static_problem(exercise: Exercise, sources: list[str]) -> str | None:
    """What disqualifies an exercise before running it (no cell, syntax, forbidden names)."""
    if not sources:
        return "exercise cell not found"
    for source in sources:
        try:  # IPython syntax (%magics, !commands) made plain Python first
            tree = ast.parse(TransformerManager().transform_cell(source))
        except SyntaxError as error:
            return f"syntax error in the exercise cell, line {error.lineno}: {error.msg}"
        used = sorted(set(exercise.forbidden) & used_names(tree))
        if used:
            return (f"uses {', '.join(f'`{name}`' for name in used)} in the exercise cell: "
                    "write it yourself instead of calling the reference")
    return None


def _kernel_check(nonce, module_name, exercise_id, namespace):
    """Runs in the student's kernel, where its source is sent: one exercise's check.

    Prints one line, the nonce and the verdict as JSON. Kept free of annotations and of names
    from this module, since only its own source travels.
    """
    import importlib
    import json
    import sys
    try:
        module = importlib.reload(importlib.import_module(module_name))
        exercise = module.EXERCISES[exercise_id]
        function = namespace.get(exercise.function)
        if callable(function):
            verdict = {"passed": True, "error": None, "message": str(exercise.check(function))}
        else:
            verdict = {"passed": False, "error": None, "message": "", "missing": True}
    except Exception as error:
        kinds = [kind.__name__ for kind in type(error).__mro__]
        verdict = {"passed": False, "error": type(error).__name__, "message": str(error),
                   "check_failed": "CheckFailed" in kinds}
    sys.stdout.write(f"{nonce} {json.dumps(verdict)}\n")
    sys.stdout.flush()


def grading_source(nonce: str, module: str, exercise: str) -> str:
    """The source of the grading cell of one exercise."""
    return (inspect.getsource(_kernel_check)
            + f"\n_kernel_check({nonce!r}, {module!r}, {exercise!r}, globals())"
            + "\ndel _kernel_check\n")


def verdict_lines(cell: nbformat.NotebookNode, nonce: str) -> list[str]:
    """What follows the nonce on each line of a cell's standard output that starts with it."""
    text = "".join(output.get("text", "") for output in cell.get("outputs", [])
                   if output.get("output_type") == "stream" and output.get("name") == "stdout")
    prefix = nonce + " "
    return [line[len(prefix):] for line in text.splitlines() if line.startswith(prefix)]


@dataclass
class Execution:
    """What running a notebook and its grading cells produced."""
    errors: dict[int, str] = field(default_factory=dict)  # notebook cell index -> "Name: msg"
    # exercise id -> (the verdict lines of its grading cell, that cell's error if any)
    checks: dict[str, tuple[list[str], str | None]] = field(default_factory=dict)
    failure: str | None = None  # why execution stopped early


def kernel_env(fast: bool) -> dict[str, str]:
    """The kernel's environment: the grader's own, fast mode (or not), matplotlib's Agg.

    PYTHONPATH is passed on with its folders made absolute, since the kernel runs elsewhere.
    """
    path = [os.path.abspath(folder)
            for folder in os.environ.get("PYTHONPATH", "").split(os.pathsep) if folder]
    # OpenMP threads that sleep while they wait: spinning ones slow kernels side by side
    return dict(os.environ, AVATAR_FAST="1" if fast else "0", MPLBACKEND="Agg",
                OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
                PYTHONPATH=os.pathsep.join(path), PYDEVD_DISABLE_FILE_VALIDATION="1")


def _cell_name(nb: nbformat.NotebookNode, index: int) -> str:
    first = (nb.cells[index].source.strip().splitlines() or [""])[0]
    return f"cell {index + 1} (`{first[:60]}`)"


def execute(nb: nbformat.NotebookNode, module: str, exercises: list[str], timeout: int,
            fast: bool) -> Execution:
    """Run a copy of ``nb``, then a grading cell per exercise, in a fresh kernel; never raises."""
    run, nonce, nb = Execution(), secrets.token_hex(16), copy.deepcopy(nb)
    first_grading = len(nb.cells)
    nb.cells += [nbformat.v4.new_code_cell(grading_source(nonce, module, name))
                 for name in exercises]

    def record(cell_index, execute_reply, **_):
        reply = execute_reply["content"]
        if reply.get("status") == "error":
            run.errors[cell_index] = f"{reply.get('ename')}: {reply.get('evalue')}"

    client = NotebookClient(
        nb, timeout=timeout, kernel_name="python3", allow_errors=True, log=_LOG,
        extra_arguments=["--IPKernelApp.log_level=ERROR"],  # no warnings about TCP
        interrupt_on_timeout=True, on_cell_executed=record,
        error_on_timeout={"ename": _TIMEOUT, "traceback": [],
                          "evalue": f"ran longer than {timeout} s and was interrupted"})
    doing = "starting the kernel"
    with tempfile.TemporaryDirectory(prefix="course-grade-") as workdir:
        try:
            with client.setup_kernel(env=kernel_env(fast), cwd=workdir):
                for index, cell in enumerate(nb.cells):
                    name = exercises[index - first_grading] if index >= first_grading else None
                    doing = f"checking {name}" if name else f"running {_cell_name(nb, index)}"
                    client.execute_cell(cell, index)
                    if name:
                        run.checks[name] = verdict_lines(cell, nonce), run.errors.pop(index, None)
        except DeadKernelError:
            run.failure = f"the kernel died while {doing}"
        except Exception as error:  # whatever stops the run must not stop the grading
            run.failure = f"execution stopped while {doing}: {type(error).__name__}: {error}"
    return run


def verdict_message(exercise: Exercise, lines: list[str], check_error: str | None,
                    cell_error: str | None) -> tuple[bool, str]:
    """(passed, message) from a grading cell's verdict lines, its error and the exercise's."""
    if len(lines) > 1:
        return False, "more than one verdict for one check: the output was tampered with"
    if not lines and check_error and check_error.startswith(_TIMEOUT + ": "):
        return False, "the check " + check_error.split(": ", 1)[1]
    if not lines:
        return False, f"the check gave no verdict ({check_error or 'its output was lost'})"
    try:
        verdict = json.loads(lines[0])
        passed, error, message = bool(verdict["passed"]), verdict["error"], verdict["message"]
    except (ValueError, KeyError, TypeError):
        return False, "unreadable verdict: the output was tampered with"
    if passed:
        return True, message
    if verdict.get("missing"):
        why = f": the exercise cell stopped with {cell_error}" if cell_error else ""
        return False, f"`{exercise.function}` is not defined as a function{why}"
    if verdict.get("check_failed"):
        return False, message
    if error == "NotImplementedError":
        return False, f"not done yet: `{exercise.function}` raises NotImplementedError"
    return False, f"raised {error}: {message}"


def _score(name: str, exercise: Exercise, cells: list[int], nb: nbformat.NotebookNode,
           run: Execution) -> tuple[bool, str]:
    """(passed, message) of one exercise: static problems first, then its check's verdict."""
    problem = static_problem(exercise, [nb.cells[index].source for index in cells])
    if problem:
        return False, problem
    if name not in run.checks:
        return False, run.failure or "not checked"
    cell_errors = [run.errors[index] for index in cells if index in run.errors]
    return verdict_message(exercise, *run.checks[name], cell_errors[-1] if cell_errors else None)


def grade_notebook(path: str | Path, timeout: int = DEFAULT_TIMEOUT, fast: bool = True) -> dict:
    """Grade a notebook; the report. GradingError if it cannot be graded at all."""
    return grade_and_run(path, timeout, fast)[0]


def grade_and_run(path: str | Path, timeout: int = DEFAULT_TIMEOUT,
                  fast: bool = True) -> tuple[dict, Execution]:
    """The report, and the execution it came from (the errors of every cell, for tests)."""
    path = Path(path)
    nb = load_notebook(path)
    exercises, module = load_exercises(nb, path)
    cells = exercise_cells(nb)
    run = execute(nb, module, list(exercises), timeout, fast)
    rows = []
    for name, exercise in exercises.items():
        passed, message = _score(name, exercise, cells.get(name, []), nb, run)
        rows.append({"id": name, "points": exercise.points if passed else 0,
                     "max_points": exercise.points, "passed": passed, "message": message})
    return {"notebook": str(path), "total": sum(row["points"] for row in rows),
            "max_total": sum(row["max_points"] for row in rows), "exercises": rows}, run


def format_report(report: dict) -> str:
    """The report as a table: exercise, points, max, message; then the total."""
    rows = [(row["id"], str(row["points"]), str(row["max_points"]), row["message"])
            for row in report["exercises"]]
    width = max([len("exercise")] + [len(row[0]) for row in rows])
    lines = [f"{'exercise':<{width}}  points  max  message"]
    indent = " " * (width + 15)
    for name, points, max_points, message in rows:
        first, *rest = message.splitlines() or [""]
        lines.append(f"{name:<{width}}  {points:>6}  {max_points:>3}  {first}")
        lines += [indent + line for line in rest]
    lines.append(f"{'total':<{width}}  {report['total']:>6}  {report['max_total']:>3}")
    return "\n".join(lines)
