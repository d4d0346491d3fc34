"""Releasing student notebooks: ``chapters/chNN_*.ipynb`` generated from ``solutions/chNN_*.py``.

A solution file is a jupytext percent-format script. In its code cells, the lines from
``# BEGIN SOLUTION`` to ``# END SOLUTION`` (markers included) are a solution block; the student
notebook has, in their place and at the indentation of the ``# BEGIN SOLUTION`` line::

    # YOUR CODE HERE
    raise NotImplementedError("<exercise id>: write your code here")

The output is deterministic (cell ids ``cell-0``, ``cell-1``, ..., no outputs, no jupytext
metadata, a python3 kernelspec), so ``release --check`` can tell whether the committed chapters
match their solutions.
"""

from __future__ import annotations

import re
from pathlib import Path

import jupytext
import nbformat

from course.exercises import exercise_id  # noqa: F401 (one definition, re-exported here)

BEGIN, END = "# BEGIN SOLUTION", "# END SOLUTION"
KERNELSPEC = {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"}
JUPYTEXT_CELL_METADATA = ("cell_marker", "lines_to_next_cell", "lines_to_end_of_cell_marker")

_CELL_MARKER = re.compile(r"^\s*#\s*%%+(\s.*)?$")  # a cell delimiter, as jupytext reads it
_TEXT_CELL = re.compile(r"^\s*\[(markdown|md|raw)\]")  # ... of a markdown or raw cell
_LOOSE_MARKER = re.compile(r"#+\s*(BEGIN|END)[\s_-]*SOLUTION", re.IGNORECASE)
_CHAPTER_FILE = re.compile(r"^(ch\d\d)_")


class MarkerError(ValueError):
    """A solution file's ``BEGIN``/``END SOLUTION`` markers do not pair up; names file and line."""


def course_metadata(nb: nbformat.NotebookNode) -> dict:
    """The notebook's ``course`` metadata (``chapter``, optionally ``checks``), or {}."""
    course = nb.metadata.get("course")
    return course if isinstance(course, dict) else {}


def chapter_of(nb: nbformat.NotebookNode, path: str | Path) -> str | None:
    """The chapter of a notebook: metadata ``course.chapter``, else a file name ``chNN_...``."""
    chapter = course_metadata(nb).get("chapter")
    match = _CHAPTER_FILE.match(Path(path).name)
    return chapter or (match[1] if match else None)


def _code_cells(lines: list[str]) -> list[range]:
    """The line ranges of the code cells of a percent-format script (marker lines excluded)."""
    cells, start, is_code = [], 0, True
    for number, line in enumerate(lines):
        marker = _CELL_MARKER.match(line)
        if marker:
            if is_code:
                cells.append(range(start, number))
            start, is_code = number + 1, not _TEXT_CELL.match(marker[1] or "")
    if is_code:
        cells.append(range(start, len(lines)))
    return cells


def _solution_blocks(lines: list[str], cell: range, where: str) -> list[range]:
    """The solution blocks of one code cell, markers included; MarkerError if they don't pair."""
    blocks, begin = [], None
    for number in cell:
        text = lines[number].strip()
        if text not in (BEGIN, END):
            if _LOOSE_MARKER.match(text):
                raise MarkerError(
                    f"{where}:{number + 1}: malformed marker {text!r}: "
                    f"write exactly {BEGIN!r} or {END!r}"
                )
            continue
        if text == BEGIN and begin is not None:
            raise MarkerError(
                f"{where}:{number + 1}: nested {BEGIN!r} "
                f"(the block opened at line {begin + 1} is not closed)"
            )
        if text == END and begin is None:
            raise MarkerError(f"{where}:{number + 1}: {END!r} without {BEGIN!r}")
        if text == BEGIN:
            begin = number
        else:
            blocks.append(range(begin, number + 1))
            begin = None
    if begin is not None:
        raise MarkerError(f"{where}:{begin + 1}: {BEGIN!r} without {END!r} in its cell")
    return blocks


def stub_solutions(text: str, default_id: str, where: str = "<solution>") -> str:
    """The script ``text`` with every solution block replaced by a stub.

    The stub names the exercise of the cell (its ``# EXERCISE <id>`` line) or ``default_id``.
    Raises MarkerError, naming ``where`` and the line, for markers that do not pair up.
    """
    lines = text.splitlines(keepends=True)
    blocks = []  # (lines of a block, exercise id), found and checked in file order
    for cell in _code_cells(lines):
        name = exercise_id("".join(lines[number] for number in cell)) or default_id
        blocks += [(block, name) for block in _solution_blocks(lines, cell, where)]
    for block, name in reversed(blocks):  # from the end, so that earlier line numbers hold
        begin = lines[block.start]
        indent = begin[: len(begin) - len(begin.lstrip())]
        lines[block.start : block.stop] = [
            f"{indent}# YOUR CODE HERE\n",
            f'{indent}raise NotImplementedError("{name}: write your code here")\n',
        ]
    return "".join(lines)


def _normalised(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """``nb`` made deterministic: stable cell ids, no outputs, no jupytext metadata, python3."""
    nb.nbformat, nb.nbformat_minor = 4, 5
    nb.metadata.pop("jupytext", None)
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    nb.metadata["language_info"] = {"name": "python"}
    for index, cell in enumerate(nb.cells):
        cell.id = f"cell-{index}"
        for key in JUPYTEXT_CELL_METADATA:
            cell.metadata.pop(key, None)
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nbformat.validate(nb)
    return nb


def read_solution(path: str | Path) -> nbformat.NotebookNode:
    """A solution file as an executable notebook, solutions in (what tests execute)."""
    return _normalised(jupytext.read(path, fmt="py:percent"))


def student_notebook(path: str | Path) -> nbformat.NotebookNode:
    """The student notebook of a solution file: solution blocks replaced by stubs."""
    text = Path(path).read_text(encoding="utf-8")
    chapter = chapter_of(jupytext.reads(text, fmt="py:percent"), path) or Path(path).stem
    return _normalised(jupytext.reads(stub_solutions(text, chapter, str(path)), fmt="py:percent"))


def notebook_text(nb: nbformat.NotebookNode) -> str:
    """The exact text a notebook file is written with (sorted keys, trailing newline)."""
    return nbformat.writes(nb, version=4) + "\n"


def expected_chapters(solutions: str | Path, chapters: str | Path) -> dict[Path, str | None]:
    """Every chapter file and the text it should have; None for a chapter without a solution."""
    solutions, chapters = Path(solutions), Path(chapters)
    expected = {
        chapters / f"{source.stem}.ipynb": notebook_text(student_notebook(source))
        for source in sorted(solutions.glob("ch[0-9][0-9]_*.py"))
    }
    for stale in sorted(chapters.glob("ch[0-9][0-9]_*.ipynb")):
        expected.setdefault(stale, None)
    return expected


def out_of_sync(expected: dict[Path, str | None]) -> list[tuple[Path, str]]:
    """``(chapter file, why)`` for each file that differs: missing, different, or no solution."""
    problems = []
    for path, text in expected.items():
        if text is None:
            problems.append((path, "stale: it has no solution file"))
        elif not path.is_file():
            problems.append((path, "missing"))
        elif path.read_bytes() != text.encode("utf-8"):
            problems.append((path, "different from its solution file"))
    return problems


def release(
    solutions: str | Path = "solutions", chapters: str | Path = "chapters", check: bool = False
) -> list[tuple[Path, str]]:
    """Regenerate the chapters from the solutions (unless ``check``); what was out of sync.

    Out-of-sync chapters are rewritten and stale ones (no solution file) removed; with
    ``check=True`` nothing is written.
    """
    expected = expected_chapters(solutions, chapters)
    problems = out_of_sync(expected)
    if not check:
        for path, _ in problems:
            if expected[path] is None:
                path.unlink()
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(expected[path].encode("utf-8"))
    return problems
