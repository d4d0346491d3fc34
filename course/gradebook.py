"""Grading a folder of submissions into one table: ``python -m course grade FOLDER``.

Each ``*.ipynb`` in the folder is graded as :func:`course.grade.grade_notebook` does, several at
a time (each in its own kernel process, so the grader's threads only wait), with the cores
shared out among the kernels. A notebook that cannot be graded at all (not JSON, no chapter)
gets a row that says why instead of stopping the others.

The table has one row per exercise of each notebook and one ``total`` row per notebook, whose
message holds the report's notes (or why it could not be graded):
``notebook, chapter, exercise, points, max_points, passed, message``.
"""

from __future__ import annotations

import csv
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from course.grade import GradingError, grade_notebook

COLUMNS = ("notebook", "chapter", "exercise", "points", "max_points", "passed", "message")


def submissions(folder: Path) -> list[Path]:
    """The notebooks of a folder, sorted; ValueError if there are none."""
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    paths = sorted(folder.glob("*.ipynb"))
    if not paths:
        raise ValueError(f"{folder}: no .ipynb files to grade")
    return paths


def _grade_one(path: Path, **options) -> dict:
    """The report of one notebook, or {notebook, error} when it cannot be graded; with the
    seconds it took."""
    start = time.perf_counter()
    try:
        report = grade_notebook(path, **options)
    except GradingError as error:
        report = {"notebook": str(path), "error": str(error)}
    return dict(report, seconds=round(time.perf_counter() - start, 1))


def job_count(jobs: int | None, notebooks: int) -> int:
    """How many notebooks are graded at a time: ``jobs``, or one per core, at most all."""
    return max(1, min(jobs or os.cpu_count() or 1, notebooks))


def grade_folder(folder: str | Path, jobs: int | None = None, **options) -> list[dict]:
    """The reports of every notebook in ``folder``, graded ``jobs`` at a time (default: one per
    core), each with the seconds it took. ``options`` go to
    :func:`course.grade.grade_notebook`."""
    return grade_paths(submissions(Path(folder)), jobs, **options)


def grade_paths(paths: list[Path], jobs: int | None = None, **options) -> list[dict]:
    """The reports of the notebooks ``paths``, in order, as :func:`grade_folder` grades them."""
    if not paths:
        return []
    jobs = job_count(jobs, len(paths))
    threads = max(1, (os.cpu_count() or 1) // jobs)
    with ThreadPoolExecutor(jobs) as pool:
        return list(pool.map(lambda path: _grade_one(path, threads=threads, **options), paths))


def table(reports: list[dict]) -> list[dict]:
    """The rows of the table (see the module's docstring)."""
    rows = []
    for report in reports:
        base = {"notebook": report["notebook"], "chapter": report.get("chapter", "")}
        if "error" in report:
            rows.append(
                dict(
                    base,
                    exercise="total",
                    points=0,
                    max_points="",
                    passed=False,
                    message=f"not graded: {report['error']}",
                )
            )
            continue
        rows += [
            dict(
                base,
                exercise=row["id"],
                points=row["points"],
                max_points=row["max_points"],
                passed=row["passed"],
                message=row["message"],
            )
            for row in report["exercises"]
        ]
        rows.append(
            dict(
                base,
                exercise="total",
                points=report["total"],
                max_points=report["max_total"],
                passed=report["total"] == report["max_total"],
                message="; ".join(report["notes"]),
            )
        )
    return rows


def write_table(
    reports: list[dict], csv_path: Path | None = None, json_path: Path | None = None
) -> None:
    """The table as CSV and, with the full reports, as JSON ({"rows": [...], "reports": [...]})."""
    rows = table(reports)
    if csv_path:
        with open(csv_path, "w", newline="", encoding="utf-8") as file:
            writer = csv.DictWriter(file, COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    if json_path:
        json_path.write_text(
            json.dumps({"rows": rows, "reports": reports}, indent=1, ensure_ascii=False) + "\n",
            encoding="utf-8",
        )


def format_table(reports: list[dict], seconds: float | None = None, jobs: int = 1) -> str:
    """One line per notebook: points, maximum, and the notes or the reason it was not graded;
    then, given the wall-clock ``seconds``, how long the folder took."""
    width = max(len(Path(report["notebook"]).name) for report in reports)
    lines = [f"{'notebook':<{width}}  points  max  notes"]
    for report in reports:
        name = Path(report["notebook"]).name
        if "error" in report:
            lines.append(f"{name:<{width}}  {'-':>6}  {'-':>3}  not graded: {report['error']}")
        else:
            notes = "; ".join(report["notes"])
            lines.append(
                f"{name:<{width}}  {report['total']:>6}  {report['max_total']:>3}  {notes}"
            )
    if seconds is not None:
        lines.append(
            f"{len(reports)} notebooks graded in {seconds:.0f} s, {jobs} at a time "
            f"(their own times add up to {sum(r['seconds'] for r in reports):.0f} s)"
        )
    return "\n".join(lines)
