"""nbgrader: the chapters as an nbgrader course folder, from the same single source.

    python -m course export nbgrader COURSE_DIR
    cd COURSE_DIR && nbgrader generate_assignment ch01_lbs && nbgrader autograde ch01_lbs

``COURSE_DIR/source/<chapter>/<chapter>.ipynb`` is each solution file of ``solutions/`` with
nbgrader's cell metadata (schema version 3):

- an exercise cell (``# EXERCISE <id>``) is an answer cell: ``solution: true``, grade id
  ``<id>``. nbgrader's release replaces its ``BEGIN SOLUTION`` / ``END SOLUTION`` blocks, as
  ``python -m course release`` does;
- its check cell (``check("<id>", ...)``) is a locked test cell worth the exercise's points,
  grade id ``<id>-check``. ``check`` raises when the function is wrong, which is how nbgrader
  scores a test cell zero.

``COURSE_DIR/nbgrader_config.py`` sets what autograding needs:
- fast mode (``AVATAR_FAST=1``), unless the environment sets it otherwise;
- quiet checks (``COURSE_QUIET_CHECKS=1``: warnings and progress bars go to stdout, since
  nbgrader scores a test cell that writes to stderr zero);
- a time limit of 300 s per cell.

What is lost against ``python -m course grade``: nbgrader runs the checks in the student's own
kernel, with none of this grader's guard (no memory limit, no audit hook, no fresh imports of
the checks, no nonce on verdicts). A notebook written against the checks can fake a pass
there. The notebook's check cells still scan the exercise cell and watch for calls of the
reference.
"""

from __future__ import annotations

import re
from pathlib import Path

import nbformat

from course.exercises import chapter_exercises, exercise_id
from course.release import chapter_of, course_metadata, read_solution

SOLUTIONS = Path(__file__).resolve().parent.parent / "solutions"
SCHEMA_VERSION = 3
_CHECK_CELL = re.compile(r"^\s*check\(\s*[\"']([\w.-]+)[\"']")
_GRADE_ID = re.compile(r"[^a-zA-Z0-9_\-]")  # nbgrader's grade ids: ^[a-zA-Z0-9_\-]*$

CONFIG = '''\
"""nbgrader's configuration for the course (written by python -m course export nbgrader)."""

import os

c = get_config()  # noqa: F821 (traitlets defines it when it loads this file)
# chapters shrink their experiments to seconds, as the course's own grader runs them
os.environ.setdefault("AVATAR_FAST", "1")
# nbgrader scores a test cell that writes to stderr zero: the checks send warnings to stdout
os.environ["COURSE_QUIET_CHECKS"] = "1"
c.CourseDirectory.root = os.path.dirname(os.path.abspath(__file__))
c.Execute.timeout = 300  # seconds per cell
c.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\\nraise NotImplementedError()"}
'''


def grade_id(text: str) -> str:
    """``text`` as an nbgrader grade id (other characters become ``_``)."""
    return _GRADE_ID.sub("_", text)


def _metadata(solution: bool, grade: bool, name: str, points: int | None = None) -> dict:
    meta = {
        "schema_version": SCHEMA_VERSION,
        "grade": grade,
        "grade_id": grade_id(name),
        "locked": grade,
        "solution": solution,
        "task": False,
    }
    if grade:
        meta["points"] = points
    return meta


def source_notebook(path: str | Path) -> nbformat.NotebookNode:
    """The solution file ``path`` as nbgrader's source notebook (answer and test cells marked).

    Raises ValueError when an exercise has no check cell, or a check cell no exercise.
    """
    nb = read_solution(path)
    chapter = chapter_of(nb, path)
    exercises = chapter_exercises(chapter, course_metadata(nb).get("checks"))
    answered, checked = set(), set()
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        name = exercise_id(cell.source)
        check = _CHECK_CELL.match(cell.source)
        if name:
            cell.metadata["nbgrader"] = _metadata(True, False, name)
            answered.add(name)
        elif check:
            name = check[1]
            if name not in exercises:
                raise ValueError(f"{path}: a check cell for {name!r}, which is no exercise")
            points = exercises[name].points
            cell.metadata["nbgrader"] = _metadata(False, True, f"{name}-check", points)
            checked.add(name)
    for cells, kind in ((answered, "exercise"), (checked, "check")):
        missing = sorted(set(exercises) - cells)
        if missing:
            raise ValueError(f"{path}: no {kind} cell for {missing}: nbgrader could not grade them")
    return nb


def export_course(out: str | Path, solutions: str | Path = SOLUTIONS) -> list[Path]:
    """Write the nbgrader course folder (see the module's docstring); the files written."""
    out, written = Path(out), []
    sources = sorted(Path(solutions).glob("ch[0-9][0-9]_*.py"))
    if not sources:
        raise ValueError(f"{solutions}: no solution files chNN_*.py")
    for path in sources:
        folder = out / "source" / path.stem
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{path.stem}.ipynb"
        nbformat.write(source_notebook(path), target)
        written.append(target)
    (out / "nbgrader_config.py").write_text(CONFIG, encoding="utf-8")
    return [*written, out / "nbgrader_config.py"]
