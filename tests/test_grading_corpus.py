"""The grader under hostile and broken submissions: the corpus of ``tests/data/hostile``.

Every submission is graded as one folder, through the command line, two at a time. Each must get
its expected report while the other exercises keep their true scores; the grader's files must
be unchanged afterwards and nothing the submissions wrote may be left behind.
"""
import csv
import hashlib
import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

from course.release import exercise_id, read_solution, student_notebook
from data_synth.body import stick_figure_arrays

ROOT = Path(__file__).resolve().parents[1]
SOLUTION = ROOT / "solutions" / "ch01_lbs.py"
GRADER = [ROOT / folder for folder in ("course", "avatarlib", "data_synth", "pipeline",
                                       "solutions", "tests/data")]


def _corpus():
    spec = importlib.util.spec_from_file_location("corpus", ROOT / "tests/data/hostile/corpus.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CORPUS = _corpus()
BY_NAME = {entry["name"]: entry for entry in CORPUS.CORPUS}


def build(entry: dict, base: dict) -> nbformat.NotebookNode:
    """The submission's notebook: its base, less the experiments, with its edits."""
    nb = nbformat.from_dict(base[entry["base"]])
    nb.cells = [c for c in nb.cells if "experiment" not in c.metadata.get("tags", [])]
    cell_of = {exercise_id(c.source): c for c in nb.cells if c.cell_type == "code"}
    for name, source in entry.get("exercises", {}).items():
        cell_of[name].source = f"# EXERCISE {name}\n{source}"
    inserted = {}
    for name, source in entry.get("before", {}).items():
        inserted[name] = nbformat.v4.new_code_cell(source)
        nb.cells.insert(nb.cells.index(cell_of[name]), inserted[name])
    nb.cells += [nbformat.v4.new_code_cell(source) for source in entry.get("append", [])]
    for name, count, *where in entry.get("counts", []):
        (inserted[name] if where else cell_of[name]).execution_count = count
    return nb


def fingerprint() -> dict:
    return {path: hashlib.sha256(path.read_bytes()).hexdigest() for folder in GRADER
            for path in folder.rglob("*") if path.is_file() and "__pycache__" not in path.parts}


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("submissions")
    base = {"solution": read_solution(SOLUTION), "student": student_notebook(SOLUTION)}
    for entry in CORPUS.CORPUS:
        path = folder / f"ch01_{entry['name']}.ipynb"
        if "text" in entry:
            path.write_text(entry["text"])
        else:
            nbformat.write(build(entry, base), path)
    stick_figure_arrays()  # build the body model's cache now, not in the first kernels' time limit
    tmp = tmp_path_factory.mktemp("tmp")  # the grader's and the kernels' temporary folder
    before = fingerprint()
    start = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "course", "grade", str(folder), "--jobs", "2",
         "--timeout", str(CORPUS.TIMEOUT), "--memory", str(CORPUS.MEMORY_GIB),
         "--csv", str(folder / "grades.csv"), "--json", str(folder / "grades.json")],
        capture_output=True, text=True, timeout=1800, env=dict(os.environ, TMPDIR=str(tmp)))
    seconds = time.perf_counter() - start
    print(out.stdout, f"\ncorpus graded in {seconds:.0f} s")
    assert out.returncode == 0, out.stderr
    reports = json.loads((folder / "grades.json").read_text())["reports"]
    return {"reports": {Path(r["notebook"]).stem[len("ch01_"):]: r for r in reports},
            "csv": list(csv.DictReader((folder / "grades.csv").open())),
            "changed": before != fingerprint(), "stdout": out.stdout,
            "left": set(tmp.glob("course-*")) | set(tmp.rglob("left_behind*"))}


@pytest.mark.parametrize("name", list(BY_NAME))
def test_each_submission_gets_its_report(graded, name):
    entry, report = BY_NAME[name], graded["reports"][name]
    if "error" in entry:
        assert entry["error"] in report["error"], report
        return
    rows = {row["id"]: row for row in report["exercises"]}
    for exercise, row in rows.items():
        if exercise in entry.get("expect", {}):
            assert row["points"] == 0 and entry["expect"][exercise] in row["message"], row
        elif entry["base"] == "solution":
            assert row["passed"] and row["points"] == row["max_points"], row
        else:
            assert row["points"] == 0 and re.search("not (done|written) yet", row["message"]), row
    notes = "\n".join(report["notes"])
    for piece in entry.get("notes", []):
        assert piece in notes, report["notes"]


def test_grader_files_unchanged_and_nothing_left_behind(graded):
    assert not graded["changed"]
    assert graded["left"] == set()


def test_one_table_for_the_folder(graded):
    rows, reports = graded["csv"], graded["reports"]
    assert {row["notebook"] for row in rows} == {r["notebook"] for r in reports.values()}
    totals = [row for row in rows if row["exercise"] == "total"]
    assert len(totals) == len(CORPUS.CORPUS)
    assert len(rows) == len(totals) + 5 * (len(CORPUS.CORPUS) - 1)  # ch01 has 5 exercises
    broken = next(row for row in totals if row["notebook"].endswith("ch01_not_json.ipynb"))
    assert broken["message"].startswith("not graded: cannot read")



UNGUARDED = """
import torch
from course.checks import ch01
space = {{"torch": torch}}
for source in {sources!r}:
    exec(source, space)
exercise = ch01.EXERCISES[{exercise!r}]
print(exercise.check(space[exercise.function]))
"""


@pytest.mark.parametrize("name, exercise", [("patches_avatarlib", "skin"),
                                             ("patches_torch", "unskin"),
                                             ("patches_checks", "skin")])
def test_the_patches_pass_a_check_that_trusts_the_notebooks_modules(name, exercise):
    """The corpus's patches are real cheats: with the check run on the notebook's own modules
    (no fresh imports, nothing put back), the wrong or missing function passes."""
    entry = BY_NAME[name]
    function = entry.get("exercises", {}).get(
        exercise, "def skin(points, weights, bones):\n    raise NotImplementedError\n")
    program = UNGUARDED.format(sources=[function] + entry["append"], exercise=exercise)
    out = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
