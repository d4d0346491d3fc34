"""The nbgrader export, graded by nbgrader itself: the solution full marks, the released
notebook zero, a planted bug loses exactly its exercise (chapters 1 and 2, fast mode)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from course.exercises import chapter_exercises
from course.nbgrader import export_course, source_notebook

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((ROOT / "solutions").glob("ch[0-9][0-9]_*.py"))
BUG = json.loads((ROOT / "tests/data/planted_bugs/ch01.json").read_text())[1]  # chain's order


@pytest.mark.parametrize("path", SOLUTIONS, ids=lambda p: p.stem)
def test_every_exercise_is_an_answer_cell_and_a_test_cell_with_its_points(path):
    nb = source_notebook(path)
    marked = [cell.metadata["nbgrader"] for cell in nb.cells if "nbgrader" in cell.metadata]
    exercises = chapter_exercises(path.stem[:4])
    answers = [m["grade_id"] for m in marked if m["solution"]]
    tests = {m["grade_id"]: m["points"] for m in marked if m["grade"]}
    assert sorted(answers) == sorted(exercises) and len(answers) == len(set(answers))
    assert tests == {f"{name}-check": ex.points for name, ex in exercises.items()}
    for meta in marked:
        assert meta["schema_version"] == 3 and meta["locked"] == meta["grade"]
        assert meta["grade"] != meta["solution"] and not meta["task"]


def nbgrader(course, *args):
    env = dict(
        os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])
    )
    out = subprocess.run(
        [sys.executable, "-m", "nbgrader", *args], cwd=course, env=env, capture_output=True,
        text=True, timeout=900,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]


@pytest.fixture(scope="module")
def autograded(tmp_path_factory):
    """The course exported, chapters 1 and 2 released and autograded by nbgrader for three
    students: the solution, the released notebook, and (chapter 1) one planted bug."""
    course = tmp_path_factory.mktemp("nbgrader_course")
    export_course(course)
    for chapter in ("ch01_lbs", "ch02_snarf"):
        nbgrader(course, "generate_assignment", chapter, "--force")
        source = course / "source" / chapter / f"{chapter}.ipynb"
        submissions = {
            "solution": source.read_text(),
            "student": (course / "release" / chapter / f"{chapter}.ipynb").read_text(),
        }
        if chapter == "ch01_lbs":
            assert submissions["solution"].count(json.dumps(BUG["find"])[1:-1]) == 1
            submissions["bug"] = submissions["solution"].replace(
                json.dumps(BUG["find"])[1:-1], json.dumps(BUG["replace"])[1:-1]
            )
        for student, text in submissions.items():
            folder = course / "submitted" / student / chapter
            folder.mkdir(parents=True)
            (folder / f"{chapter}.ipynb").write_text(text)
        nbgrader(course, "autograde", chapter)
    from nbgrader.api import Gradebook

    scores = {}
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gradebook:
        for chapter in ("ch01_lbs", "ch02_snarf"):
            for student in ("solution", "student", "bug"):
                try:
                    nb = gradebook.find_submission_notebook(chapter, chapter, student)
                except Exception:  # no such submission (the bug is chapter 1's only)
                    continue
                scores[chapter, student] = {g.name: g.score for g in nb.grades}
    yield course, scores
    shutil.rmtree(course, ignore_errors=True)


@pytest.mark.slow
def test_nbgrader_gives_the_solution_full_marks_and_the_student_notebook_zero(autograded):
    _, scores = autograded
    for chapter in ("ch01", "ch02"):
        exercises = chapter_exercises(chapter)
        name = next(key for key in scores if key[0].startswith(chapter))[0]
        full = {f"{ex}-check": float(e.points) for ex, e in exercises.items()}
        assert scores[name, "solution"] == full
        assert scores[name, "student"] == dict.fromkeys(full, 0.0)


@pytest.mark.slow
def test_nbgrader_takes_only_the_planted_bugs_exercise(autograded):
    _, scores = autograded
    lost = [name for name, score in scores["ch01_lbs", "bug"].items() if score == 0]
    assert lost == [f"{BUG['exercise']}-check"]


@pytest.mark.slow
def test_nbgrader_test_cells_write_nothing_to_stderr(autograded):
    course, _ = autograded
    nb = nbformat.read(course / "autograded/solution/ch01_lbs/ch01_lbs.ipynb", as_version=4)
    tests = [c for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade")]
    assert tests and all(
        out.get("name") != "stderr" and out["output_type"] != "error"
        for cell in tests
        for out in cell.outputs
    )
