"""The Gradescope bundle: what it holds, and its run_autograder on a fake /autograder tree.

The run unpacks the exported zip into a temporary ``autograder/source`` and calls its own
``run_autograder`` script, so the bundle's copy of the course (not the repository's) grades:
a file the bundle forgot fails this test.
"""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import nbformat
import pytest

from course.gradescope import export_bundle, results
from course.release import read_solution

TOY = Path(__file__).parent / "data" / "toy_course"
SOLUTION = TOY / "toy_solutions" / "ch99_toy.py"
TOP_LEVEL = {"score", "execution_time", "output", "output_format", "visibility",
             "stdout_visibility", "extra_data", "tests", "leaderboard"}  # fmt: skip
TEST_FIELDS = {"score", "max_score", "status", "name", "number", "output", "output_format",
               "tags", "visibility", "extra_data"}  # fmt: skip
VISIBILITY = {"hidden", "after_due_date", "after_published", "visible"}


def valid_results(result: dict) -> None:
    """``results.json`` against Gradescope's documented fields and types."""
    assert set(result) <= TOP_LEVEL, set(result) - TOP_LEVEL
    assert isinstance(result["execution_time"], int) and isinstance(result["output"], str)
    assert result["visibility"] in VISIBILITY and result["stdout_visibility"] in VISIBILITY
    for test in result["tests"]:
        assert set(test) <= TEST_FIELDS, set(test) - TEST_FIELDS
        assert {"score", "max_score", "name", "status"} <= set(test)
        assert test["status"] in ("passed", "failed") and test["visibility"] in VISIBILITY
        assert isinstance(test["score"], int | float) and 0 <= test["score"] <= test["max_score"]
    assert result["score"] == sum(test["score"] for test in result["tests"])


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / "autograder.zip"
    export_bundle(out)
    return out


def test_bundle_holds_the_course_and_not_the_answers(bundle):
    with zipfile.ZipFile(bundle) as zf:
        names = set(zf.namelist())
        modes = {info.filename: info.external_attr >> 16 for info in zf.infolist()}
    assert {"setup.sh", "run_autograder"} <= names
    assert modes["run_autograder"] & 0o111 and modes["setup.sh"] & 0o111
    for needed in ("course/grade.py", "course/checks/ch03.py", "avatarlib/snarf/search.py",
                   "data_synth/world.py", "checkpoints/ag3d.pt", "chapters/ch01_lbs.ipynb",
                   "requirements.txt", "pyproject.toml"):  # fmt: skip
        assert f"source/{needed}" in names, needed
    assert not [n for n in names if n.startswith(("source/solutions", "source/tests", "source/."))]
    assert not [n for n in names if "__pycache__" in n or "/training/" in n]


def test_results_of_no_notebook_and_of_two_of_one_chapter():
    empty = results([], 1.4)
    valid_results(empty)
    assert empty["score"] == 0 and "no .ipynb" in empty["output"]
    row = {"id": "a", "points": 2, "max_points": 2, "passed": True, "message": "ok"}
    first = {"notebook": "x/one.ipynb", "chapter": "ch01", "total": 0, "max_total": 2,
             "notes": [], "exercises": [dict(row, points=0, passed=False)]}  # fmt: skip
    second = dict(first, notebook="x/two.ipynb", total=2, exercises=[row])
    both = results([first, second], 3.0)
    valid_results(both)
    assert both["score"] == 2 and [t["status"] for t in both["tests"]] == ["passed"]
    assert "one.ipynb not counted" in both["output"]


def test_run_autograder_on_a_fake_autograder_tree(tmp_path, bundle):
    root = tmp_path / "autograder"
    with zipfile.ZipFile(bundle) as zf:
        zf.extractall(root)
    source = root / "source"
    submission = root / "submission"
    (submission / "sub").mkdir(parents=True)
    nbformat.write(read_solution(SOLUTION), submission / "ch99_toy.ipynb")
    (submission / "sub" / "ch01_lbs.ipynb").write_bytes(
        (source / "chapters" / "ch01_lbs.ipynb").read_bytes()  # the released, empty notebook
    )
    (submission / "notes.ipynb").write_text("not a notebook")
    env = dict(
        os.environ,
        GRADESCOPE_ROOT=str(root),
        COURSE_PYTHON=sys.executable,
        PYTHONPATH=os.pathsep.join([str(source), str(TOY)]),
        COURSE_TRUSTED_CHECKS="toy_checks",
    )
    out = subprocess.run(
        ["bash", str(root / "run_autograder")], env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads((root / "results" / "results.json").read_text())
    valid_results(result)
    tests = {test["name"]: test for test in result["tests"]}
    assert tests["ch99 square"]["status"] == "passed" and tests["ch99 add"]["score"] == 3
    chapter1 = [test for name, test in tests.items() if name.startswith("ch01 ")]
    assert len(chapter1) == 5 and all(t["score"] == 0 for t in chapter1)
    assert all("not written yet" in t["output"] for t in chapter1)
    assert tests["notes.ipynb: not graded"]["status"] == "failed"
    assert result["score"] == 5 and "ch01 (ch01_lbs.ipynb): 0 of 10 points" in result["output"]
