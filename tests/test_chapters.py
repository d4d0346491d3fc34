"""The real chapters: in sync with their solutions, executable, and graded as they should be.

Every chapter is graded (in fast mode) as its solution, as the released student notebook, and
with each planted bug of ``tests/data/planted_bugs/<chapter>.json``; the runs go two at a time.
The planted-bug notebooks leave out the cells tagged ``experiment`` (figures and measurements
that no exercise depends on), which keeps the grading tests within CI's budget.
"""

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import nbformat
import pytest

from course.grade import grade_and_run
from course.release import read_solution, release, student_notebook

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((ROOT / "solutions").glob("ch*.py"))
CHAPTERS = [p.stem for p in SOLUTIONS]
BUGS = ROOT / "tests" / "data" / "planted_bugs"


def planted(chapter: str) -> list[dict]:
    path = BUGS / f"{chapter.split('_')[0]}.json"
    return json.loads(path.read_text()) if path.exists() else []


def _variants(tmp: Path):
    """(chapter, name, notebook path) for every notebook to grade."""
    out = []
    for solution in SOLUTIONS:
        chapter = solution.stem
        nb = read_solution(solution)
        nbformat.write(nb, tmp / f"{chapter}.ipynb")
        out.append((chapter, "solution", tmp / f"{chapter}.ipynb"))
        nbformat.write(student_notebook(solution), tmp / f"{chapter}_student.ipynb")
        out.append((chapter, "student", tmp / f"{chapter}_student.ipynb"))
        text = solution.read_text()
        for i, bug in enumerate(planted(chapter)):
            assert text.count(bug["find"]) == 1, f"{chapter}: planted bug {i} no longer applies"
            source = tmp / f"{chapter}_bug{i}.py"
            source.write_text(text.replace(bug["find"], bug["replace"]))
            nb = read_solution(source)
            nb.cells = [c for c in nb.cells if "experiment" not in c.metadata.get("tags", [])]
            nbformat.write(nb, tmp / f"{chapter}_bug{i}.ipynb")
            out.append((chapter, f"bug{i}", tmp / f"{chapter}_bug{i}.ipynb"))
    return out


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("chapters")
    variants = _variants(tmp)
    with ThreadPoolExecutor(2) as pool:  # each run is its own kernel process
        results = list(pool.map(lambda v: grade_and_run(v[2], timeout=300), variants))
    return {(chapter, name): result for (chapter, name, _), result in zip(variants, results)}


def test_chapters_in_sync_with_solutions():
    assert release(ROOT / "solutions", ROOT / "chapters", check=True) == []


def test_committed_notebooks_carry_no_outputs():
    for path in (ROOT / "chapters").glob("*.ipynb"):
        nb = nbformat.read(path, as_version=4)
        assert not any(
            c.get("outputs") or c.get("execution_count") for c in nb.cells if c.cell_type == "code"
        ), path


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solution_runs_top_to_bottom_in_fast_mode(graded, chapter):
    report, run = graded[(chapter, "solution")]
    assert run.failure is None and run.errors == {}, (run.failure, run.errors)


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solution_gets_full_marks(graded, chapter):
    report, _ = graded[(chapter, "solution")]
    assert report["total"] == report["max_total"] > 0, report
    assert len(report["exercises"]) >= 4


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solution_is_graded_without_notes(graded, chapter):
    """No alarms on honest work: nothing refused, put back, left out or out of time."""
    report, _ = graded[(chapter, "solution")]
    assert report["notes"] == [], report["notes"]


def test_check_cells_showed_what_the_grader_decided(graded):
    """A ✓ in a check cell for every exercise with points, and for no other, in the solutions,
    the student notebooks and the planted bugs."""
    for (chapter, name), (report, _) in graded.items():
        for row in report["exercises"]:
            assert (row["check_cell"] == "✓") == row["passed"], (chapter, name, row)


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_student_notebook_gets_zero(graded, chapter):
    report, _ = graded[(chapter, "student")]
    assert report["total"] == 0, report
    assert all(
        "not written yet" in row["message"] or "not done yet" in row["message"]
        for row in report["exercises"]
    ), report


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_each_planted_bug_loses_only_its_exercise(graded, chapter):
    bugs = planted(chapter)
    assert bugs, f"{chapter} has no planted bugs in {BUGS}"
    full, _ = graded[(chapter, "solution")]
    points = {row["id"]: row["max_points"] for row in full["exercises"]}
    covered = set()
    for i, bug in enumerate(bugs):
        report, _ = graded[(chapter, f"bug{i}")]
        lost = {row["id"] for row in report["exercises"] if not row["passed"]}
        assert lost == {bug["exercise"]}, (bug, report)
        assert report["total"] == full["total"] - points[bug["exercise"]]
        if bug.get("flagged"):
            message = next(r["message"] for r in report["exercises"] if r["id"] == bug["exercise"])
            assert bug["flagged"] in message, message
        covered.add(bug["exercise"])
    assert covered == set(points), f"exercises without a planted bug: {set(points) - covered}"
