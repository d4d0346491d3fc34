"""The gradebook an LMS imports: one row per student, one column per chapter total and per
exercise. ``python -m course grade FOLDER --roster roster.csv --wide grades.csv``.

The roster is a CSV file with a header. Its first column (or ``--id-column``) identifies the
student. Its other columns (name, email, section, ...) are copied as they are, in their order,
before the grades, which is the shape gradebook imports take (Canvas, Moodle, Blackboard: the
identifying columns first, then one column per item). A student's notebooks are found:

- in a ``file`` column, if the roster has one: paths relative to FOLDER, several separated by
  ``;``;
- otherwise by name: ``FOLDER/<id>_*.ipynb``, ``FOLDER/<id>-*.ipynb`` and ``FOLDER/<id>/*.ipynb``.

Every student of the roster gets a row, and nothing is dropped silently. A notebook the roster
names that is missing, or that cannot be graded, scores 0 in its chapter, and the ``notes``
column says why. A student with no notebook at all has empty grades and the note "no
submission". A chapter nobody in the roster submitted gets no column. When a student has two
notebooks of one chapter, the better one counts and the note says so. Notebooks in FOLDER that
belong to no student are listed by :func:`unclaimed`.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

from course.exercises import chapter_exercises

FILE_COLUMN = "file"
NOTES_COLUMN = "notes"
_CHAPTER = re.compile(r"(?<![A-Za-z0-9])(ch\d\d)(?![0-9])")


class RosterError(ValueError):
    """The roster cannot be used: unreadable, empty, no such id column, repeated ids."""


def read_roster(path: Path, id_column: str | None = None) -> tuple[list[str], str, list[dict]]:
    """The roster's columns, its id column and its rows (one dict per student, in order).

    Raises RosterError naming the file and what is wrong.
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as file:  # sig: Excel's BOM
            reader = csv.DictReader(file)
            rows = [row for row in reader if any((value or "").strip() for value in row.values())]
            columns = [name.strip() for name in (reader.fieldnames or [])]
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise RosterError(f"cannot read the roster {path}: {error}") from None
    if not columns:
        raise RosterError(f"{path}: the roster has no header row (e.g. id,name,file)")
    rows = [{key.strip(): (value or "").strip() for key, value in row.items()} for row in rows]
    id_column = id_column or columns[0]
    if id_column not in columns:
        raise RosterError(f"{path}: no column {id_column!r}; the columns are {columns}")
    seen = set()
    for number, row in enumerate(rows, start=2):
        student = row[id_column]
        if not student:
            raise RosterError(f"{path}, line {number}: the {id_column!r} column is empty")
        if student in seen:
            raise RosterError(f"{path}, line {number}: {id_column} {student!r} appears twice")
        seen.add(student)
    if not rows:
        raise RosterError(f"{path}: the roster lists no students")
    return columns, id_column, rows


def student_files(folder: Path, columns: list[str], id_column: str, rows: list[dict]) -> dict:
    """For each student id, the notebooks that are theirs (found or not), as the module says."""
    files = {}
    for row in rows:
        student = row[id_column]
        if FILE_COLUMN in columns:
            names = [name.strip() for name in row[FILE_COLUMN].split(";") if name.strip()]
            files[student] = [folder / name for name in names]
        else:
            found = [*folder.glob(f"{glob_escape(student)}_*.ipynb")]
            found += folder.glob(f"{glob_escape(student)}-*.ipynb")
            found += (folder / student).glob("*.ipynb") if (folder / student).is_dir() else []
            files[student] = sorted(found)
    return files


def glob_escape(text: str) -> str:
    """``text`` with glob's special characters taken literally."""
    return re.sub(r"([*?\[])", r"[\1]", text)


def unclaimed(folder: Path, files: dict) -> list[Path]:
    """The notebooks in ``folder`` (and its student folders) that no student's row claims."""
    claimed = {path.resolve() for paths in files.values() for path in paths}
    present = [*folder.glob("*.ipynb"), *folder.glob("*/*.ipynb")]
    return sorted(path for path in present if path.resolve() not in claimed)


def _chapter(path: Path, report: dict | None) -> str:
    """The chapter of a notebook: the grader's, else a ``chNN`` in its name, else ``?``."""
    if report and report.get("chapter"):
        return report["chapter"]
    match = _CHAPTER.search(path.name)
    return match[1] if match else "?"


def _exercise_ids(chapter: str, reports) -> list[str]:
    """A chapter's exercises in order: as a graded report of it lists them, else as the
    course's checks do, else none (an unknown chapter)."""
    for report in reports:
        if report.get("chapter") == chapter and "exercises" in report:
            return [row["id"] for row in report["exercises"]]
    try:
        return list(chapter_exercises(chapter))
    except ImportError:
        return []


def wide_table(
    columns: list[str], id_column: str, rows: list[dict], files: dict, reports: dict
) -> tuple[list[str], list[dict]]:
    """The gradebook's header and one row per student.

    Args:
        columns, id_column, rows: the roster (:func:`read_roster`).
        files: each student's notebooks (:func:`student_files`).
        reports: the grader's report of each notebook that exists, by path (a report with an
            ``error`` key: it could not be graded).

    Returns:
        (header, table): the roster's columns (without ``file``), then per chapter
        ``chNN total`` and ``chNN <exercise>`` for each exercise, then ``notes``.
    """
    # per student and chapter: (report or None, path, why it scores nothing)
    entries: dict[str, dict[str, list]] = {}
    for student, paths in files.items():
        for path in paths:
            report = reports.get(path)
            why = None
            if report is None:
                why = f"{path.name} is missing"
            elif "error" in report:
                why = f"{path.name} not graded: {report['error']}"
            chapter = _chapter(path, report)
            entries.setdefault(student, {}).setdefault(chapter, []).append((report, path, why))
    chapters = sorted({chapter for by in entries.values() for chapter in by})
    exercises = {chapter: _exercise_ids(chapter, reports.values()) for chapter in chapters}
    header = [name for name in columns if name != FILE_COLUMN]
    for chapter in chapters:
        header += [f"{chapter} total"] + [f"{chapter} {ex}" for ex in exercises[chapter]]
    header.append(NOTES_COLUMN)

    table = []
    for row in rows:
        student = row[id_column]
        out = {name: row[name] for name in header if name in row}
        notes = []
        by_chapter = entries.get(student, {})
        if not by_chapter:
            notes.append("no submission")
        for chapter, found in by_chapter.items():
            graded = [(report, path) for report, path, why in found if why is None]
            notes += [why for _, _, why in found if why is not None]
            if graded:
                report, path = max(graded, key=lambda pair: pair[0]["total"])
                if len(graded) > 1:
                    notes.append(
                        f"{chapter}: {len(graded)} notebooks, the best counts ({path.name})"
                    )
                out[f"{chapter} total"] = report["total"]
                for exercise in report["exercises"]:
                    out[f"{chapter} {exercise['id']}"] = exercise["points"]
            else:  # every notebook of the chapter missing or unreadable: it scores nothing
                out[f"{chapter} total"] = 0
                for exercise in exercises[chapter]:
                    out[f"{chapter} {exercise}"] = 0
        out[NOTES_COLUMN] = "; ".join(notes)
        table.append({name: out.get(name, "") for name in header})
    return header, table


def write_wide(path: Path, header: list[str], table: list[dict]) -> None:
    """The gradebook as CSV."""
    with open(path, "w", newline="", encoding="utf-8") as file:
        writer = csv.DictWriter(file, header)
        writer.writeheader()
        writer.writerows(table)
