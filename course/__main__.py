"""Command line of the course machinery: ``python -m course --help``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

PROG = "python -m course"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit status 2, never a usage dump or traceback
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(2)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _gibibytes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of GiB, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number of GiB >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Release student notebooks and grade them.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    release = sub.add_parser("release", help="regenerate chapters/*.ipynb from solutions/*.py")
    release.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if a chapter is out of sync"
    )
    release.add_argument(
        "--solutions",
        type=Path,
        default=Path("solutions"),
        metavar="DIR",
        help="the solution files chNN_*.py (default: solutions)",
    )
    release.add_argument(
        "--chapters",
        type=Path,
        default=Path("chapters"),
        metavar="DIR",
        help="the student notebooks chNN_*.ipynb (default: chapters)",
    )
    grade = sub.add_parser(
        "grade",
        help="grade a notebook (.ipynb, or a jupytext .py), or every "
        ".ipynb of a folder into one table",
    )
    grade.add_argument("notebook", type=Path, metavar="NOTEBOOK_OR_FOLDER")
    grade.add_argument(
        "--json",
        type=Path,
        metavar="REPORT",
        help="also write the report (a folder's: the table and the reports) here",
    )
    grade.add_argument(
        "--csv",
        type=Path,
        metavar="TABLE",
        help="also write the table here (one row per exercise and per notebook)",
    )
    grade.add_argument(
        "--jobs",
        type=_positive,
        default=None,
        metavar="N",
        help="grade N notebooks of a folder at a time (default: one per core)",
    )
    grade.add_argument(
        "--timeout",
        type=_positive,
        default=120,
        metavar="SECONDS_PER_CELL",
        help="interrupt a cell after this long (default: 120)",
    )
    grade.add_argument(
        "--memory",
        type=_gibibytes,
        default=8,
        metavar="GIB",
        help="memory (address space) each kernel may use, 0 for no limit (default: 8)",
    )
    grade.add_argument(
        "--full", action="store_true", help="run at full size (default: AVATAR_FAST=1)"
    )
    grade.add_argument(
        "--roster",
        type=Path,
        metavar="ROSTER",
        help="a CSV of the students (id first, or --id-column; a 'file' column, or files "
        "named <id>_*.ipynb or <id>/*.ipynb): grade their notebooks in FOLDER",
    )
    grade.add_argument(
        "--id-column", metavar="NAME", help="the roster's column that identifies a student"
    )
    grade.add_argument(
        "--wide",
        type=Path,
        metavar="GRADEBOOK",
        help="with --roster: write one row per student, one column per chapter total and "
        "per exercise (an LMS gradebook import)",
    )
    export = sub.add_parser(
        "export", help="write the course for another grading tool: nbgrader or Gradescope"
    )
    export.add_argument("tool", choices=["nbgrader", "gradescope"])
    export.add_argument(
        "out",
        type=Path,
        metavar="OUT",
        help="nbgrader: a course folder to write; gradescope: the autograder's .zip",
    )
    sub.add_parser(
        "gradescope",
        help="grade a Gradescope submission (the bundle's run_autograder calls it; "
        "GRADESCOPE_ROOT replaces /autograder)",
    )
    numbers = sub.add_parser(
        "numbers", help="list the numbers the chapters' text states that no cell computes"
    )
    numbers.add_argument("chapter", nargs="*", help="chapters to read, e.g. ch03 (default: all)")
    numbers.add_argument(
        "--solutions",
        type=Path,
        default=Path("solutions"),
        metavar="DIR",
        help="(default: solutions)",
    )
    return parser


def _release(args) -> int:
    """Regenerate (or with --check, compare) the chapters; 1 if --check found differences."""
    from .release import release

    problems = release(args.solutions, args.chapters, check=args.check)
    for path, why in problems:
        done = "wrote" if path.exists() else "removed"
        print(f"{path}: {why}" if args.check else f"{done} {path} ({why})")
    if args.check and problems:
        print(f"{len(problems)} chapter file(s) out of sync: run {PROG} release", file=sys.stderr)
        return 1
    if not problems:
        print("all chapters match their solutions")
    return 0


def _grade(args) -> int:
    """Grade a notebook or a folder, print the table, write the reports asked; 0 once graded."""
    from .grade import format_report, grade_notebook
    from .gradebook import format_table, grade_folder, job_count, write_table

    options = dict(timeout=args.timeout, fast=not args.full, memory=int(args.memory * 2**30))
    if args.wide and not args.roster:
        raise ValueError("--wide needs --roster: the roster says whose each notebook is")
    if args.roster:
        return _grade_roster(args, options)
    if args.notebook.is_dir():
        start = time.perf_counter()
        reports = grade_folder(args.notebook, jobs=args.jobs, **options)
        print(
            format_table(reports, time.perf_counter() - start, job_count(args.jobs, len(reports)))
        )
        write_table(reports, args.csv, args.json)
        return 0
    report = grade_notebook(args.notebook, **options)
    print(format_report(report))
    write_table([report], args.csv)
    if args.json:
        args.json.write_text(
            json.dumps(report, indent=1, ensure_ascii=False) + "\n", encoding="utf-8"
        )
    return 0


def _export(args) -> int:
    """Write the nbgrader course folder or the Gradescope bundle."""
    if args.tool == "gradescope":
        from .gradescope import export_bundle

        count = export_bundle(args.out)
        print(f"wrote {args.out}: {count} files; upload it as the assignment's autograder")
        return 0
    from .nbgrader import export_course

    for path in export_course(args.out):
        print(f"wrote {path}")
    return 0


def _grade_roster(args, options) -> int:
    """Grade the roster's notebooks in a folder; print the per-notebook table, what the roster
    misses and what no student claims; write the gradebook (--wide) and the long tables."""
    from .gradebook import format_table, grade_paths, job_count, write_table
    from .roster import read_roster, student_files, unclaimed, wide_table, write_wide

    if not args.notebook.is_dir():
        raise ValueError(f"{args.notebook}: --roster grades a folder, not one notebook")
    columns, id_column, rows = read_roster(args.roster, args.id_column)
    files = student_files(args.notebook, columns, id_column, rows)
    present = sorted({path for paths in files.values() for path in paths if path.is_file()})
    start = time.perf_counter()
    reports = grade_paths(present, jobs=args.jobs, **options)
    if reports:
        seconds = time.perf_counter() - start
        print(format_table(reports, seconds, job_count(args.jobs, len(reports))))
    header, table = wide_table(
        columns, id_column, rows, files, dict(zip(present, reports, strict=True))
    )
    for row in table:
        if row["notes"]:
            print(f"{row[id_column]}: {row['notes']}")
    for path in unclaimed(args.notebook, files):
        print(f"{path}: in the folder, but no student of {args.roster} claims it", file=sys.stderr)
    if args.wide:
        write_wide(args.wide, header, table)
        print(f"wrote {args.wide}: {len(table)} students, {len(header)} columns")
    write_table(reports, args.csv, args.json)
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:  # bad markers, unreadable notebooks (GradingError is a ValueError), unwritable files
        if args.command == "numbers":
            from .stated_numbers import main as numbers

            return numbers(args.solutions, args.chapter)
        if args.command == "export":
            return _export(args)
        if args.command == "gradescope":
            from .gradescope import run

            run()
            return 0
        return _release(args) if args.command == "release" else _grade(args)
    except (ValueError, OSError) as error:
        sys.stderr.write(f"{PROG}: error: {error}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
