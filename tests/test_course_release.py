"""Releasing student notebooks: solution blocks become stubs, output is deterministic, --check."""

import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from course.release import MarkerError, read_solution, release, stub_solutions, student_notebook

SOLUTION = Path(__file__).parent / "data" / "toy_course" / "toy_solutions" / "ch99_toy.py"


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "course", "release", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def exercise_cell(nb, name):
    return next(cell for cell in nb.cells if cell.source.startswith(f"# EXERCISE {name}\n"))


@pytest.fixture
def course(tmp_path):
    """A copy of the toy solutions and a chapters folder (not created) beside it."""
    shutil.copytree(SOLUTION.parent, tmp_path / "solutions")
    return tmp_path / "solutions", tmp_path / "chapters"


def test_solution_blocks_become_stubs():
    nb = student_notebook(SOLUTION)
    assert exercise_cell(nb, "square").source == (
        '# EXERCISE square\ndef square(x):\n    """x times x."""\n'
        '    # YOUR CODE HERE\n    raise NotImplementedError("square: write your code here")'
    )
    code = "\n".join(cell.source for cell in nb.cells)
    assert "SOLUTION" not in code and "x * x" not in code and "total += b" not in code
    assert 'raise NotImplementedError("add: write your code here")' in code
    assert 'check("add", add)' in code  # check cells stay


def test_outputs_ids_and_metadata_are_normalised():
    nb = student_notebook(SOLUTION)
    nbformat.validate(nb)
    assert [cell.id for cell in nb.cells] == [f"cell-{i}" for i in range(len(nb.cells))]
    for cell in nb.cells:
        assert cell.metadata == {}  # jupytext's lines_to_next_cell and friends removed
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None
    assert "jupytext" not in nb.metadata
    assert nb.metadata.kernelspec.name == "python3"
    assert nb.metadata.course == {"chapter": "ch99", "checks": "toy_checks"}


def test_stubs_keep_indentation_and_name_the_chapter_outside_exercises():
    text = (
        "# %% [markdown]\n# BEGIN SOLUTION is only text in a markdown cell\n\n"
        "# %%\nfor i in range(2):\n    if i:\n        # BEGIN SOLUTION\n        print(i)\n"
        "        # END SOLUTION\n\n# %%\n# BEGIN SOLUTION\nanswer = 42\n# END SOLUTION\n"
    )
    assert stub_solutions(text, "ch07") == (
        "# %% [markdown]\n# BEGIN SOLUTION is only text in a markdown cell\n\n"
        "# %%\nfor i in range(2):\n    if i:\n        # YOUR CODE HERE\n"
        '        raise NotImplementedError("ch07: write your code here")\n\n'
        '# %%\n# YOUR CODE HERE\nraise NotImplementedError("ch07: write your code here")\n'
    )


def test_read_solution_keeps_the_solutions():
    nb = read_solution(SOLUTION)
    assert "return x * x" in exercise_cell(nb, "square").source
    assert [cell.id for cell in nb.cells][:2] == ["cell-0", "cell-1"]


def test_release_is_idempotent(course):
    solutions, chapters = course
    assert [why for _, why in release(solutions, chapters)] == ["missing"]
    first = (chapters / "ch99_toy.ipynb").read_bytes()
    assert release(solutions, chapters) == []
    assert (chapters / "ch99_toy.ipynb").read_bytes() == first
    assert nbformat.reads(first.decode(), as_version=4).cells  # a readable notebook


def test_check_fails_after_a_solution_changes_and_passes_after_release(course):
    solutions, chapters = course
    release(solutions, chapters)
    assert release(solutions, chapters, check=True) == []
    source = solutions / "ch99_toy.py"
    source.write_text(source.read_text().replace('"""x times x."""', '"""x squared."""'))
    out = cli("--check", "--solutions", solutions, "--chapters", chapters)
    assert out.returncode == 1 and "ch99_toy.ipynb" in out.stdout, out
    assert release(solutions, chapters, check=True)  # --check wrote nothing
    release(solutions, chapters)
    assert release(solutions, chapters, check=True) == []


def test_check_reports_missing_and_stale_chapters(course):
    solutions, chapters = course
    chapters.mkdir()
    (chapters / "ch98_old.ipynb").write_text("{}")
    problems = {path.name: why for path, why in release(solutions, chapters, check=True)}
    assert problems == {
        "ch99_toy.ipynb": "missing",
        "ch98_old.ipynb": "stale: it has no solution file",
    }
    release(solutions, chapters)
    assert sorted(path.name for path in chapters.iterdir()) == ["ch99_toy.ipynb"]


def test_check_passes_without_solutions_or_chapters(tmp_path):
    out = cli("--check", "--solutions", tmp_path / "none", "--chapters", tmp_path / "nothing")
    assert out.returncode == 0, out.stderr
    (tmp_path / "empty_solutions").mkdir()
    (tmp_path / "empty_chapters").mkdir()
    assert release(tmp_path / "empty_solutions", tmp_path / "empty_chapters", check=True) == []


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("# %%\n# BEGIN SOLUTION\n# BEGIN SOLUTION\nx = 1\n# END SOLUTION\n", 3, "nested"),
        ("# %%\nx = 1\n    # END SOLUTION\n", 3, "without '# BEGIN SOLUTION'"),
        ("# %%\ndef f():\n    # BEGIN SOLUTION\n    return 1\n", 3, "without '# END SOLUTION'"),
        ("# %%\n# BEGIN SOLUTION\nx = 1\n\n# %%\n# END SOLUTION\n", 2, "without '# END"),
        ("# %%\nx = 0\n### BEGIN SOLUTION\n", 3, "malformed marker"),
        ("# %%\nx = 0\n# END SOLUTION.\n", 3, "malformed marker"),
    ],
)
def test_malformed_markers_name_file_and_line(tmp_path, text, line, words):
    path = tmp_path / "ch05_bad.py"
    path.write_text(text)
    with pytest.raises(MarkerError, match=rf"ch05_bad\.py:{line}: .*{words}"):
        student_notebook(path)


def test_cli_malformed_marker_is_one_line_exit_2(tmp_path):
    (tmp_path / "solutions").mkdir()
    (tmp_path / "solutions" / "ch05_bad.py").write_text("# %%\n# BEGIN SOLUTION\nx = 1\n")
    out = cli("--solutions", tmp_path / "solutions", "--chapters", tmp_path / "chapters")
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "ch05_bad.py:2" in lines[0], out.stderr
    assert not (tmp_path / "chapters").exists()


def test_cli_bad_arguments_are_one_line_exit_2():
    out = cli("--frobnicate")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
