"""course.load_my_solutions: a later chapter gets your functions where they pass their checks,
and the reference, flagged, where they do not."""

import json
from pathlib import Path

import nbformat
import pytest

from course import load_my_solutions
from course.checks.ch02 import EXERCISES, REFERENCE
from course.release import read_solution, student_notebook

SOLUTION = Path(__file__).resolve().parents[1] / "solutions" / "ch02_snarf.py"


def _write(nb, path):
    nbformat.write(nb, path)
    return path


@pytest.mark.parametrize("exercise", list(EXERCISES.values()), ids=lambda e: e.id)
def test_every_reference_passes_its_own_check(exercise):
    """The fallback is only a fallback if it is right: each REFERENCE passes the check."""
    exercise.check(REFERENCE[exercise.function])


def test_a_finished_notebook_gives_your_functions(tmp_path, capsys):
    path = _write(read_solution(SOLUTION), tmp_path / "ch02_snarf.ipynb")
    mine = load_my_solutions("ch02", path)
    assert set(mine.origin.values()) == {"yours"}
    assert mine.solve_broyden is not REFERENCE["solve_broyden"]
    assert "ch02 solve_broyden: yours" in capsys.readouterr().out


def test_a_fresh_notebook_falls_back_and_says_why(tmp_path):
    path = _write(student_notebook(SOLUTION), tmp_path / "ch02_snarf.ipynb")
    mine = load_my_solutions("ch02", path, quiet=True)
    assert mine.seeds is REFERENCE["seeds"]
    assert all(o == "the reference (yours not written yet)" for o in mine.origin.values())


def test_a_wrong_function_falls_back_with_the_checks_reason(tmp_path):
    nb = read_solution(SOLUTION)
    for cell in nb.cells:
        if cell.source.startswith("# EXERCISE seeds"):
            cell.source = cell.source.replace("torch.linalg.inv(bones", "(bones")
    mine = load_my_solutions("ch02", _write(nb, tmp_path / "ch02_snarf.ipynb"), quiet=True)
    assert mine.seeds is REFERENCE["seeds"]
    assert "A_k x_d" in mine.origin["seeds"], mine.origin["seeds"]
    assert mine.origin["solve_broyden"] == "yours"


def test_a_cell_that_does_not_run_leaves_only_its_function_to_the_reference(tmp_path):
    nb = json.loads(_write(read_solution(SOLUTION), tmp_path / "x.ipynb").read_text())
    for cell in nb["cells"]:
        if "".join(cell["source"]).startswith("# EXERCISE aggregate"):
            cell["source"] = "# EXERCISE aggregate\nraise RuntimeError('half written')\n"
    (tmp_path / "ch02_snarf.ipynb").write_text(json.dumps(nb))
    mine = load_my_solutions("ch02", tmp_path / "ch02_snarf.ipynb", quiet=True)
    assert mine.origin["max_over_candidates"] == "the reference (yours not defined)"
    assert mine.origin["seeds"] == "yours"


def test_a_missing_notebook_is_an_error_that_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ipynb"):
        load_my_solutions("ch02", tmp_path / "nope.ipynb")


def test_a_chapter_without_references_says_so():
    with pytest.raises(ValueError, match="ch01 has no REFERENCE"):
        load_my_solutions("ch01")
