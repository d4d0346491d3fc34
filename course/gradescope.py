"""Gradescope: an autograder bundle that grades with this course's grader.

    python -m course export gradescope autograder.zip   # the bundle to upload
    python -m course gradescope                         # what its run_autograder runs

Gradescope builds an image from the zip once: ``setup.sh`` installs the course into a virtual
environment in ``/autograder/source`` and warms the world's data cache by grading the released
student notebooks once. Then, per submission, ``run_autograder`` grades every ``.ipynb`` of
``/autograder/submission/`` with :func:`course.grade.grade_notebook` (fast mode, the same guard,
time limit per cell and checks as ``python -m course grade``). It writes
``/autograder/results/results.json`` in Gradescope's schema: one test per exercise (``name``,
``score``, ``max_score``, ``status``, ``output``, ``visibility``), the total as ``score``,
``execution_time``, and the grader's notes as ``output``.

The bundle holds the library, the world, the pipeline, the checks, the shipped checkpoints and
the student notebooks. It leaves out ``solutions/``: a submission runs in the same container,
and could read anything in the bundle. ``GRADESCOPE_ROOT`` replaces ``/autograder``, which is
how the tests run the bundle in a temporary folder.
"""

from __future__ import annotations

import json
import os
import stat
import time
import zipfile
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
# what the bundle holds: folders (their files, caches left out) and single files
BUNDLED = ("avatarlib", "course", "data_synth", "pipeline", "checkpoints", "chapters")
BUNDLED_FILES = ("pyproject.toml", "requirements.txt", "README.md")
SKIPPED = ("__pycache__", ".ipynb_checkpoints")

SETUP = """\
#!/usr/bin/env bash
# Run once by Gradescope when it builds the autograder's image.
set -euo pipefail
apt-get update -q && apt-get install -y -q python3 python3-venv python3-pip libegl1 libgl1
cd /autograder/source
python3 -m venv .venv
.venv/bin/pip install --quiet -r requirements.txt
.venv/bin/pip install --quiet --no-deps -e .
# build the world's data cache into the image: each submission starts from it
export AVATAR_CACHE=/autograder/source/cache
.venv/bin/python -m course grade chapters/ --jobs 1 > /dev/null || true
"""

RUN_AUTOGRADER = """\
#!/usr/bin/env bash
# Run by Gradescope for each submission: grade /autograder/submission/*.ipynb.
ROOT="${GRADESCOPE_ROOT:-/autograder}"
cd "$ROOT/source"
export AVATAR_CACHE="${AVATAR_CACHE:-$ROOT/source/cache}"
exec "${COURSE_PYTHON:-$ROOT/source/.venv/bin/python}" -m course gradescope
"""


def bundle_files(repository: Path = REPOSITORY) -> list[Path]:
    """The course's files the bundle holds, relative to the repository, sorted."""
    files = [Path(name) for name in BUNDLED_FILES if (repository / name).is_file()]
    for folder in BUNDLED:
        for path in sorted((repository / folder).rglob("*")):
            parts = path.relative_to(repository).parts
            if path.is_file() and not any(part in SKIPPED for part in parts):
                if path.suffix != ".pyc" and "training" not in parts:
                    files.append(path.relative_to(repository))
    return sorted(files)


def export_bundle(out: str | Path, repository: Path = REPOSITORY) -> int:
    """Write the autograder zip: ``setup.sh`` and ``run_autograder`` at its root, the course in
    ``source/``. Returns the number of files written."""
    out = Path(out)
    if out.suffix != ".zip":
        raise ValueError(f"{out}: expected a .zip file name for the Gradescope bundle")
    files = bundle_files(repository)
    executable = (stat.S_IFREG | 0o755) << 16
    tmp = out.with_name(out.name + ".partial")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as bundle:
        for name, text in (("setup.sh", SETUP), ("run_autograder", RUN_AUTOGRADER)):
            info = zipfile.ZipInfo(name)
            info.external_attr = executable
            info.compress_type = zipfile.ZIP_DEFLATED
            bundle.writestr(info, text)
        for path in files:
            bundle.write(repository / path, f"source/{path.as_posix()}")
    os.replace(tmp, out)  # nothing half-written
    return len(files) + 2


def submitted(folder: Path) -> list[Path]:
    """The notebooks of a submission (subfolders included, Jupyter's checkpoints left out)."""
    found = folder.rglob("*.ipynb") if folder.is_dir() else []
    return sorted(path for path in found if ".ipynb_checkpoints" not in path.parts)


def results(reports: list[dict], seconds: float) -> dict:
    """Gradescope's ``results.json`` for the reports of one submission's notebooks.

    One test per exercise of each graded notebook. Of two notebooks of one chapter only the
    better counts (the output says so); a notebook that cannot be graded is a failed test of
    0 points saying why.
    """
    best: dict[str, dict] = {}
    lines, tests = [], []
    for report in reports:
        name = Path(report["notebook"]).name
        if "error" in report:
            lines.append(f"{name}: not graded: {report['error']}")
            tests.append(_test(f"{name}: not graded", 0, 0, report["error"]))
            continue
        chapter = report["chapter"]
        if chapter in best:
            kept, other = sorted((best[chapter], report), key=lambda r: -r["total"])
            lines.append(
                f"{chapter}: {Path(other['notebook']).name} not counted; "
                f"{Path(kept['notebook']).name} scores more or the same"
            )
            best[chapter] = kept
        else:
            best[chapter] = report
    if not reports:
        lines.append("no .ipynb notebook in the submission: upload your chapter's notebook")
    for chapter, report in sorted(best.items()):
        lines.append(
            f"{chapter} ({Path(report['notebook']).name}): {report['total']} of "
            f"{report['max_total']} points"
        )
        lines += [f"  note: {note}" for note in report["notes"]]
        for row in report["exercises"]:
            tests.append(
                _test(f"{chapter} {row['id']}", row["points"], row["max_points"], row["message"])
            )
    return {
        "score": sum(report["total"] for report in best.values()),
        "execution_time": round(seconds),
        "output": "\n".join(lines),
        "visibility": "visible",
        "stdout_visibility": "hidden",
        "tests": tests,
    }


def _test(name: str, score: float, max_score: float, output: str) -> dict:
    status = "passed" if max_score and score == max_score else "failed"
    return {
        "name": name,
        "score": score,
        "max_score": max_score,
        "status": status,
        "output": output,
        "visibility": "visible",
    }


def run(root: str | Path | None = None) -> dict:
    """Grade ``root/submission``'s notebooks and write ``root/results/results.json``; root:
    ``GRADESCOPE_ROOT``, else ``/autograder``."""
    from course.gradebook import grade_paths

    root = Path(root or os.environ.get("GRADESCOPE_ROOT", "/autograder"))
    start = time.perf_counter()
    reports = grade_paths(submitted(root / "submission"), jobs=1)
    result = results(reports, time.perf_counter() - start)
    (root / "results").mkdir(parents=True, exist_ok=True)
    path = root / "results" / "results.json"
    path.write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"wrote {path}: {result['score']} points, {len(result['tests'])} tests")
    return result
