"""Your own functions from an earlier chapter, for the capstone exercises of a later one.

A capstone assembles a system from the functions you wrote before: chapter 3's posed-occupancy
loss searches with your chapter-2 Broyden solver, chapter 6's renderer composites with your
``composite``. In a notebook::

    from course import load_my_solutions

    mine = load_my_solutions("ch02")  # reads chapters/ch02_snarf.ipynb
    mine.solve_broyden(...)           # your function, if it passes its check

Each exercise function of that chapter is taken from your notebook if it passes the chapter's
own check; otherwise the reference takes its place (the library's function behind the same
signature, ``REFERENCE`` in ``course/checks/chNN.py``), and the table this prints says so with
the check's reason, so that a capstone never rests silently on someone else's code. The
capstone's grade does not depend on which you loaded: its check calls your capstone with its
own pieces.
"""

from __future__ import annotations

import ast
import importlib
import io
import json
from contextlib import redirect_stdout
from pathlib import Path
from types import SimpleNamespace

from course.exercises import chapter_exercises, checks_module, exercise_id
from course.syntax import parse

ROOT = Path(__file__).resolve().parents[1]


class Solutions(SimpleNamespace):
    """The functions of one chapter, by name; ``origin[name]`` says whose each is."""

    def __init__(self, chapter: str, functions: dict, origin: dict):
        super().__init__(**functions)
        self._chapter, self.origin = chapter, origin

    def __repr__(self) -> str:
        rows = [f"{self._chapter} {name}: {whose}" for name, whose in self.origin.items()]
        return "\n".join(rows)


def find_notebook(chapter: str, folders=None) -> Path | None:
    """Your notebook of ``chapter`` (``chNN``): ``chNN_*.ipynb`` in the current folder, in
    ``chapters/`` below it or beside it, or in the course's ``chapters/``; None if none."""
    folders = folders or [Path.cwd(), Path.cwd() / "chapters", Path.cwd().parent / "chapters"]
    for folder in [*folders, ROOT / "chapters"]:
        found = sorted(Path(folder).glob(f"{chapter}_*.ipynb"))
        if found:
            return found[0]
    return None


def _cells(path: Path) -> list[str]:
    """The code cells of a notebook."""
    cells = json.loads(path.read_text())["cells"]
    return ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]


def _define(cells: list[str]) -> dict:
    """A namespace with every exercise cell run, after the imports of the other cells (the
    other cells are not run: they train models and draw figures)."""
    namespace: dict = {}
    for source in cells:
        if exercise_id(source):
            continue
        try:
            tree = parse(source)
        except SyntaxError:
            continue
        for node in tree.body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                try:
                    exec(compile(ast.Module([node], []), "<imports>", "exec"), namespace)
                except Exception:  # an import the exercises may not need
                    pass
    for source in cells:
        if exercise_id(source):
            try:
                exec(compile(source, f"<{exercise_id(source)}>", "exec"), namespace)
            except Exception:  # the function stays undefined and falls back
                pass
    return namespace


def _verdict(exercise, function) -> str | None:
    """None if ``function`` passes the exercise's check, else why not (one line)."""
    if not callable(function):
        return "not defined"
    try:
        with redirect_stdout(io.StringIO()):
            exercise.check(function)
    except NotImplementedError:
        return "not written yet"
    except Exception as error:
        if "not written yet" in str(error):
            return "not written yet"
        return f"failed its check: {str(error).splitlines()[0][:120] if str(error) else error!r}"
    return None


def load_my_solutions(chapter: str, notebook: str | Path | None = None, quiet: bool = False):
    """The exercise functions of ``chapter`` (``"ch02"``): yours where they pass their checks,
    the reference (flagged in the table printed) where they do not.

    notebook: your notebook of that chapter (default: :func:`find_notebook`).
    returns: :class:`Solutions`, one attribute per exercise function, and ``origin``.
    """
    exercises = chapter_exercises(chapter)
    reference = importlib.import_module(checks_module(chapter)).__dict__.get("REFERENCE")
    if reference is None:
        raise ValueError(f"chapter {chapter} has no REFERENCE functions to fall back on")
    path = Path(notebook) if notebook else find_notebook(chapter)
    if notebook and not path.exists():
        raise FileNotFoundError(f"no notebook {path} (chapter {chapter})")
    yours = _define(_cells(path)) if path else {}
    functions, origin = {}, {}
    for exercise in exercises.values():
        name = exercise.function
        why = _verdict(exercise, yours.get(name)) if path else None
        if path and why is None:
            functions[name], origin[name] = yours[name], "yours"
            continue
        functions[name] = reference[name]
        origin[name] = f"the reference (yours {why})" if path else "the reference (no notebook)"
    solutions = Solutions(chapter, functions, origin)
    if not quiet:
        where = path if path else "no notebook"
        print(f"{chapter} from {where}:\n{solutions!r}")
    return solutions
