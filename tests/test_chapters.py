"""The real chapters: in sync with their solutions, executable, and graded as they should be.

Every chapter is graded (in fast mode) as its solution, as the released student notebook, and
with each planted bug of ``tests/data/planted_bugs/<chapter>.json``. The planted-bug notebooks
leave out the cells tagged ``experiment`` (figures and measurements that no exercise depends
on). They are graded by :func:`course.forked.grade_variants`: the chapter runs once, and the
kernel forks before each bugged cell, which is the same grading as a fresh kernel's in a
fraction of the time; ``SAMPLE`` of them are graded fresh too, and the two reports must be
equal. The runs go two at a time.
"""

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import nbformat
import pytest

from course.forked import Variant, grade_variants
from course.grade import grade_and_run
from course.release import read_solution, release, student_notebook

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((ROOT / "solutions").glob("ch*.py"))
CHAPTERS = [p.stem for p in SOLUTIONS]
BUGS = ROOT / "tests" / "data" / "planted_bugs"
# planted bugs also graded in a fresh kernel, whose report must equal the forked one: a bug in
# the first exercise (its child runs nearly every cell), and in two capstones
SAMPLE = {("ch01_lbs", 0), ("ch04_gdna", 8), ("ch07_fast_snarf", 12)}


def planted(chapter: str) -> list[dict]:
    path = BUGS / f"{chapter.split('_')[0]}.json"
    return json.loads(path.read_text()) if path.exists() else []


def without_experiments(source: Path) -> nbformat.NotebookNode:
    nb = read_solution(source)
    nb.cells = [c for c in nb.cells if "experiment" not in c.metadata.get("tags", [])]
    return nb


def bugged(chapter: str, solution: Path, tmp: Path) -> tuple[Path, list[Variant], dict]:
    """The chapter without its experiments (written to ``tmp``), its planted bugs as variants
    of it, and the bugs of SAMPLE as notebooks of their own {index: path}."""
    base, text = without_experiments(solution), solution.read_text()
    nbformat.write(base, tmp / f"{chapter}_base.ipynb")
    variants, alone = [], {}
    for i, bug in enumerate(planted(chapter)):
        assert text.count(bug["find"]) == 1, f"{chapter}: planted bug {i} no longer applies"
        source = tmp / f"{chapter}_bug{i}.py"
        source.write_text(text.replace(bug["find"], bug["replace"]))
        nb = without_experiments(source)
        changed = [j for j, (a, b) in enumerate(zip(base.cells, nb.cells)) if a.source != b.source]
        assert len(nb.cells) == len(base.cells) and len(changed) == 1, (chapter, i, changed)
        variants.append(Variant(changed[0], nb.cells[changed[0]].source))
        if (chapter, i) in SAMPLE:
            alone[i] = tmp / f"{chapter}_bug{i}.ipynb"
            nbformat.write(nb, alone[i])
    return tmp / f"{chapter}_base.ipynb", variants, alone


class Grades(NamedTuple):
    """reports: {(chapter, name): (report, run or None)}, with names "solution", "student",
    "bugN" (forked) and "bugN fresh" (SAMPLE's, in a fresh kernel); fallbacks: the forked bugs
    graded fresh because their child failed, {chapter: [N, ...]}."""

    reports: dict
    fallbacks: dict


@pytest.fixture(scope="module")
def graded(tmp_path_factory) -> Grades:
    tmp = tmp_path_factory.mktemp("chapters")
    jobs, fallbacks = [], {}
    for solution in SOLUTIONS:
        chapter = solution.stem
        nbformat.write(read_solution(solution), tmp / f"{chapter}.ipynb")
        jobs.append(((chapter, "solution"), tmp / f"{chapter}.ipynb"))
        nbformat.write(student_notebook(solution), tmp / f"{chapter}_student.ipynb")
        jobs.append(((chapter, "student"), tmp / f"{chapter}_student.ipynb"))
        base, variants, alone = bugged(chapter, solution, tmp)
        jobs.append(((chapter, "bugs"), (base, variants)))
        jobs += [((chapter, f"bug{i} fresh"), path) for i, path in alone.items()]

    def grade(job):
        (chapter, name), what = job
        if name != "bugs":
            return {(chapter, name): grade_and_run(what, timeout=300)}
        reports, fresh = grade_variants(*what, timeout=300)
        fallbacks[chapter] = fresh
        return {(chapter, f"bug{i}"): (report, None) for i, report in enumerate(reports)}

    jobs.sort(key=lambda job: job[0][1] != "bugs")  # the longest first
    with ThreadPoolExecutor(2) as pool:  # each run is its own kernel process
        results = {key: value for result in pool.map(grade, jobs) for key, value in result.items()}
    return Grades(results, fallbacks)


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
    report, run = graded.reports[(chapter, "solution")]
    assert run.failure is None and run.errors == {}, (run.failure, run.errors)


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solution_gets_full_marks(graded, chapter):
    report, _ = graded.reports[(chapter, "solution")]
    assert report["total"] == report["max_total"] > 0, report
    assert len(report["exercises"]) >= 4


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solution_is_graded_without_notes(graded, chapter):
    """No alarms on honest work: nothing refused, put back, left out or out of time."""
    report, _ = graded.reports[(chapter, "solution")]
    assert report["notes"] == [], report["notes"]


def test_check_cells_showed_what_the_grader_decided(graded):
    """A ✓ in a check cell for every exercise with points, and for no other, in the solutions,
    the student notebooks and the planted bugs."""
    for (chapter, name), (report, _) in graded.reports.items():
        for row in report["exercises"]:
            assert (row["check_cell"] == "✓") == row["passed"], (chapter, name, row)


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_student_notebook_gets_zero(graded, chapter):
    report, _ = graded.reports[(chapter, "student")]
    assert report["total"] == 0, report
    assert all(
        "not written yet" in row["message"] or "not done yet" in row["message"]
        for row in report["exercises"]
    ), report


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_each_planted_bug_loses_only_its_exercise(graded, chapter):
    bugs = planted(chapter)
    assert bugs, f"{chapter} has no planted bugs in {BUGS}"
    full, _ = graded.reports[(chapter, "solution")]
    points = {row["id"]: row["max_points"] for row in full["exercises"]}
    covered = set()
    for i, bug in enumerate(bugs):
        report, _ = graded.reports[(chapter, f"bug{i}")]
        lost = {row["id"] for row in report["exercises"] if not row["passed"]}
        assert lost == {bug["exercise"]}, (bug, report)
        assert report["total"] == full["total"] - points[bug["exercise"]]
        if bug.get("flagged"):
            message = next(r["message"] for r in report["exercises"] if r["id"] == bug["exercise"])
            assert bug["flagged"] in message, message
        covered.add(bug["exercise"])
    assert covered == set(points), f"exercises without a planted bug: {set(points) - covered}"


def test_forked_grading_gives_a_fresh_kernels_report(graded):
    for chapter, i in sorted(SAMPLE):
        fresh = graded.reports[(chapter, f"bug{i} fresh")][0]
        forked = graded.reports[(chapter, f"bug{i}")][0]
        assert {**fresh, "notebook": None} == {**forked, "notebook": None}, (chapter, i)
    assert graded.fallbacks == {chapter: [] for chapter in CHAPTERS}  # no child failed
