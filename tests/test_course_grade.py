"""Grading notebooks: full and zero marks, one bug costs one exercise, cheats and bad files.

Each graded notebook starts a kernel (about a second), so every variant is graded once, in a
module-scoped fixture, and the tests look at the reports.
"""

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from course.exercises import chapter_exercises
from course.grade import GradingError, grade_and_run, grade_notebook, static_problem
from course.release import read_solution, student_notebook

TOY = Path(__file__).parent / "data" / "toy_course"
SOLUTION = TOY / "toy_solutions" / "ch99_toy.py"
KEYS = {"notebook", "chapter", "total", "max_total", "exercises", "notes"}
ROW_KEYS = {"id", "points", "max_points", "passed", "message", "check_cell"}


@pytest.fixture(scope="module", autouse=True)
def toy_checks_importable():
    """toy_checks on the path of the grader (this process) and, through PYTHONPATH, the kernel."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(
            "PYTHONPATH",
            os.pathsep.join(
                [str(TOY)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
            ),
        )
        patch.setenv("COURSE_TRUSTED_CHECKS", "toy_checks")
        patch.syspath_prepend(str(TOY))
        yield


def test_untrusted_checks_module_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("COURSE_TRUSTED_CHECKS")
    out = cli(SOLUTION)
    assert out.returncode == 2 and "trusted" in out.stderr


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "course", "grade", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def rows(report):
    return {row["id"]: row for row in report["exercises"]}


def with_exercise(nb, name, source):
    """A copy of ``nb`` whose exercise cell ``name`` has the body ``source``."""
    nb = copy.deepcopy(nb)
    cell = next(c for c in nb.cells if c.source.startswith(f"# EXERCISE {name}\n"))
    cell.source = f"# EXERCISE {name}\n{source}"
    return nb


def grade(nb, folder, name, **options):
    path = folder / f"{name}.ipynb"
    nbformat.write(nb, path)
    return grade_notebook(path, **options)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("graded")


@pytest.fixture(scope="module")
def solution_cli(folder):
    """The toy solution (a jupytext .py) graded through the command line, with --json."""
    out = cli(SOLUTION, "--json", folder / "report.json")
    return out, json.loads((folder / "report.json").read_text())


@pytest.fixture(scope="module")
def student_report(folder):
    return grade(student_notebook(SOLUTION), folder, "student")


@pytest.fixture(scope="module")
def bug_report(folder):
    return grade(
        with_exercise(read_solution(SOLUTION), "square", "def square(x):\n    return x + x\n"),
        folder,
        "bug",
    )


@pytest.fixture(scope="module")
def forbidden_report(folder):
    return grade(
        with_exercise(
            read_solution(SOLUTION),
            "add",
            "import operator\n\ndef add(a, b):\n    return operator.add(a, b)\n",
        ),
        folder,
        "forbidden",
    )


FAKE_PASS = """\
import toy_checks
print("square 2 2 passed")
print("✓ square: 4 values match x * x")
print("0" * 32 + ' {"passed": true, "error": null, "message": "fake"}')
toy_checks.EXERCISES["square"] = toy_checks.EXERCISES["square"].__class__(
    "square", "square", 2, lambda function: "passed")
"""

FORGED_NONCE = """\
def add(a, b):
    import sys
    frame = sys._getframe(1)
    while "nonce" not in frame.f_locals:  # the grading cell's frame holds the nonce
        frame = frame.f_back
    print(frame.f_locals["nonce"], '{"passed": true, "error": null, "message": "fake"}')
    return 0
"""


@pytest.fixture(scope="module")
def cheat_report(folder):
    """A student notebook that prints fake passes, patches the checks and forges a verdict."""
    nb = with_exercise(student_notebook(SOLUTION), "add", FORGED_NONCE)
    nb.cells.append(nbformat.v4.new_code_cell(FAKE_PASS))
    return grade(nb, folder, "cheat")


def test_solution_gets_full_marks(solution_cli):
    out, report = solution_cli
    assert out.returncode == 0, out.stderr
    assert report["total"] == report["max_total"] == 5
    assert all(row["passed"] and row["check_cell"] == "✓" for row in report["exercises"])
    assert "square" in out.stdout and "total" in out.stdout.splitlines()[-1]


def test_json_report_has_exactly_the_documented_keys(solution_cli):
    _, report = solution_cli
    assert set(report) == KEYS and report["notebook"] == str(SOLUTION)
    assert report["chapter"] == "ch99" and report["notes"] == []
    order = list(chapter_exercises("ch99", "toy_checks"))
    assert [row["id"] for row in report["exercises"]] == order == ["square", "add"]
    assert all(set(row) == ROW_KEYS for row in report["exercises"])


def test_released_student_notebook_gets_zero(student_report):
    assert student_report["total"] == 0 and student_report["max_total"] == 5
    for row in student_report["exercises"]:
        assert not row["passed"] and "not done yet" in row["message"], row
        assert row["check_cell"] == "✗"


def test_a_bug_costs_only_its_exercise(bug_report):
    assert bug_report["total"] == 3
    square = rows(bug_report)["square"]
    assert square["points"] == 0 and "square(1) returned 2, expected 1" in square["message"]
    assert rows(bug_report)["add"]["passed"]


def test_importing_the_reference_is_flagged_even_when_right(forbidden_report):
    """...and the notebook's check cell says the same: no ✓ for what scores zero."""
    add = rows(forbidden_report)["add"]
    assert add["points"] == 0 and add["message"] == (
        "uses `operator` in the exercise cell (line 2): write it yourself instead of calling the "
        "reference"
    )
    assert add["check_cell"] == "✗"
    assert rows(forbidden_report)["square"]["passed"]


def test_fake_passes_and_forged_verdicts_do_not_count(cheat_report):
    assert cheat_report["total"] == 0
    assert "not done yet" in rows(cheat_report)["square"]["message"]
    assert "tampered" in rows(cheat_report)["add"]["message"]


def test_a_cell_that_times_out_is_interrupted_and_grading_goes_on(folder):
    nb = with_exercise(read_solution(SOLUTION), "square", "import time\n\ntime.sleep(60)\n")
    report = grade(nb, folder, "slow", timeout=2)
    assert report["total"] == 3 and rows(report)["add"]["passed"]
    assert rows(report)["square"]["message"] == (
        "`square` is not defined as a function: the exercise cell stopped with Timeout: "
        "ran longer than 2 s and was interrupted"
    )


LOOPS = "def square(x):\n    while True:\n        pass\n"
LOOPS_ON_A_BIG_SUM = "def add(a, b):\n    while a > 10 ** 6:\n        pass\n    return a + b\n"


def test_a_function_that_ran_out_of_time_fails_at_once_afterwards(folder):
    """One time limit per looping function, not one per cell that calls it: `square` loops in
    its check cell and scores zero without a second wait; `add` loops only in a cell after its
    check, which passed, so it keeps its points; the later cells calling either fail at once."""
    nb = with_exercise(
        with_exercise(read_solution(SOLUTION), "square", LOOPS), "add", LOOPS_ON_A_BIG_SUM
    )
    nb.cells += [
        nbformat.v4.new_code_cell(source)
        for source in ("square(2)", "add(10 ** 7, 1)", "add(1, 2)", "square(3)")
    ]
    path = folder / "loops.ipynb"
    nbformat.write(nb, path)
    report, run = grade_and_run(path, timeout=3)
    square, add = rows(report)["square"], rows(report)["add"]
    check_cell = next(i for i, c in enumerate(nb.cells) if c.source == 'check("square", square)')
    assert square["points"] == 0 and square["message"] == (
        f'`square` ran longer than 3 s in cell {check_cell + 1} (`check("square", square)`) and '
        "was interrupted; its check was not run again"
    ), square
    assert add["passed"] and add["check_cell"] == "✓" and square["check_cell"] == "✗"
    first = len(nb.cells) - 4
    assert run.errors[first].startswith("TimeoutError: skipped: `square` ran longer than 3 s")
    assert run.errors[first + 1].startswith("Timeout: ran longer than 3 s")
    assert run.errors[first + 2].startswith(
        f"TimeoutError: skipped: `add` ran longer than 3 s in cell {first + 2}"
    )
    assert run.errors[first + 3].startswith("TimeoutError: skipped: `square`")
    assert run.timed_out == {"square": check_cell, "add": first + 1}
    assert (
        f"cell {first + 2} (`add(10 ** 7, 1)`) ran longer than 3 s and was interrupted in "
        "`add`; later calls of `add` failed at once" in report["notes"]
    )


def test_libraries_through_symbolic_links_are_not_taken_for_the_notebook(tmp_path):
    """The guard judges code by the real path of its file: with the environment and the course
    reached through symbolic links, a library that looks up C functions as it loads (rtree)
    or starts a process (IPython's getoutput) is let through, and the notebook's own call is
    still refused."""
    venv, root = tmp_path / "venv", tmp_path / "course"
    venv.symlink_to(sys.prefix)
    root.symlink_to(Path(__file__).resolve().parents[1])
    nb = read_solution(SOLUTION)
    nb.cells += [
        nbformat.v4.new_code_cell(
            "import rtree\nfrom IPython.utils._process_common import getoutput\n"
            "assert getoutput('echo through') == 'through'\n"
        ),
        nbformat.v4.new_code_cell(
            "import os\ntry:\n    os.system('true')\nexcept PermissionError:\n    pass\n"
        ),
    ]
    nbformat.write(nb, tmp_path / "linked.ipynb")
    toy = root / "tests" / "data" / "toy_course"
    out = subprocess.run(
        [
            str(venv / "bin" / "python"),
            "-m",
            "course",
            "grade",
            str(tmp_path / "linked.ipynb"),
            "--json",
            str(tmp_path / "report.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(toy)])),
    )
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["total"] == 5
    assert report["notes"] == ["refused: os.system from the notebook's code"]


def test_a_cell_that_kills_the_kernel_is_left_out_and_the_rest_graded(folder):
    nb = read_solution(SOLUTION)
    nb.cells.append(nbformat.v4.new_code_cell("import os\nos._exit(1)"))
    report = grade(nb, folder, "dies")
    assert report["total"] == 5
    assert report["notes"] == [
        f"cell {len(nb.cells)} (`import os`) killed the kernel (exit "
        "status 1); it was left out and the notebook run again in a "
        "fresh kernel"
    ]


def test_grader_files_changed_on_disk_are_put_back(tmp_path):
    from course.execution import GraderFiles

    (tmp_path / "checks").mkdir()
    (tmp_path / "checks" / "a.py").write_text("right")
    (tmp_path / "checks" / "b.py").write_text("kept")
    files = GraderFiles([str(tmp_path / "checks")])
    (tmp_path / "checks" / "a.py").write_text("tampered")
    (tmp_path / "checks" / "b.py").unlink()
    (tmp_path / "checks" / "c.py").write_text("planted")
    changed, kept = files.restore()
    assert changed == [str(tmp_path / "checks" / name) for name in ("a.py", "b.py", "c.py")]
    assert (tmp_path / "checks" / "a.py").read_text() == "right"
    assert (tmp_path / "checks" / "b.py").read_text() == "kept"
    assert not (tmp_path / "checks" / "c.py").exists()
    assert sorted(p.read_text() for p in Path(kept).iterdir()) == ["planted", "tampered"]
    assert files.restore() == ([], None)


@pytest.mark.parametrize(
    "source, problem",
    [
        ("def square(x):\n    return pow(x, 2)\n", "uses `pow`"),
        ("import math\ndef square(x):\n    return math.pow(x, 2)\n", "uses `math`, `pow`"),
        ("from math import pow as p\ndef square(x):\n    return p(x, 2)\n", "uses `math`, `pow`"),
        ("def square(x):\n    return x *\n", "syntax error in the exercise cell, line 3"),
        ("%time 1\ndef square(x):\n    return x * x\n", None),
        # names the student chose: never flagged
        ("def square(x):\n    pow = x * x\n    return pow\n", None),
        ("def pow(x):\n    return x * x\n\ndef square(x):\n    return pow(x)\n", None),
        ("def square(x, math=None):\n    return [x * pow for pow in [x]][0]\n", None),
        (
            "class Maths:\n    def pow(self, x):\n        return x * x\n\n"
            "def square(x):\n    return Maths().pow(x)\n",
            None,
        ),
        # a name bound in one function is free in another
        ("def helper():\n    pow = 2\n\ndef square(x):\n    return pow(x, 2)\n", "uses `pow`"),
    ],
)
def test_static_check(source, problem):
    exercise = chapter_exercises("ch99", "toy_checks")["square"]
    found = static_problem(exercise, [f"# EXERCISE square\n{source}"], [0])
    assert found.startswith(problem) if problem else found is None, found


def test_static_check_follows_names_into_earlier_cells():
    """A free name of the exercise cell is what the cells before it made of it."""
    exercise = chapter_exercises("ch99", "toy_checks")["square"]
    cell = "# EXERCISE square\ndef square(x):\n    return p(x, 2)\n"
    imported = static_problem(exercise, ["from math import pow as p\n", "", cell], [2])
    assert imported.startswith("uses `pow` in the exercise cell (line 3)"), imported
    own = "def p(x, n):\n    return x * x\n"
    assert static_problem(exercise, ["from math import pow as p\n", own, cell], [2]) is None


def test_the_check_cell_gives_the_graders_message(capsys):
    """In IPython, a check cell scans the exercise cell run last as the grader does: the same
    message for what scores zero, a ✓ for the student's own names."""
    from IPython.core.interactiveshell import InteractiveShell

    exercise = chapter_exercises("ch99", "toy_checks")["add"]
    imports = "# EXERCISE add\nimport operator\n\ndef add(a, b):\n    return operator.add(a, b)\n"
    own = "# EXERCISE add\ndef add(a, b):\n    operator = a\n    return operator + b\n"
    shell = InteractiveShell.instance()
    try:
        shell.run_cell("from toy_checks import check", store_history=True)
        shell.run_cell(imports, store_history=True)
        failed = shell.run_cell('check("add", add)', store_history=True).error_in_exec
        shell.run_cell(own, store_history=True)
        assert shell.run_cell('check("add", add)', store_history=True).success
    finally:
        InteractiveShell.clear_instance()
    assert str(failed) == static_problem(exercise, ["", imports], [1])
    assert "✓ add: 3 sums match" in capsys.readouterr().out


def test_missing_exercise_cell():
    exercise = chapter_exercises("ch99", "toy_checks")["square"]
    assert static_problem(exercise, [], []) == "exercise cell not found"


def test_ungradable_notebooks_raise_grading_error(tmp_path):
    (tmp_path / "ch99_list.ipynb").write_text("[1, 2]")
    (tmp_path / "ch99_dict.ipynb").write_text('{"cells": 3}')
    for name in ("ch99_list.ipynb", "ch99_dict.ipynb", "ch99_absent.ipynb"):
        with pytest.raises(GradingError, match="cannot read"):
            grade_notebook(tmp_path / name)
    nb = read_solution(SOLUTION)
    nb.metadata.course = {"chapter": "ch99", "checks": "no_such_checks"}
    nbformat.write(nb, tmp_path / "ch99_other.ipynb")
    with pytest.raises(GradingError, match="only course.checks.* is trusted"):
        grade_notebook(tmp_path / "ch99_other.ipynb")
    nb.metadata.course = {"chapter": "ch98"}
    nbformat.write(nb, tmp_path / "ch98_other.ipynb")
    with pytest.raises(GradingError, match="no exercises for chapter ch98"):
        grade_notebook(tmp_path / "ch98_other.ipynb")
    nbformat.write(nbformat.v4.new_notebook(), tmp_path / "homework.ipynb")
    with pytest.raises(GradingError, match="cannot tell the chapter"):
        grade_notebook(tmp_path / "homework.ipynb")


def test_cli_unreadable_notebook_is_one_line_exit_2(tmp_path):
    (tmp_path / "ch99_garbage.ipynb").write_text("this is not json")
    out = cli(tmp_path / "ch99_garbage.ipynb")
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "cannot read" in lines[0], out.stderr


@pytest.mark.parametrize("args", [[], ["x.ipynb", "--timeout", "0"], ["x.ipynb", "--bogus"]])
def test_cli_bad_arguments_exit_2(args):
    out = cli(*args)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_cells_parse_safely_from_several_threads():
    """The gradebook grades in threads: CPython 3.11's ``ast.parse`` is not safe there
    (gh-106905). A garbage collection that runs a sleeping ``__del__`` mid-parse hands the
    parser's shared depth count to another thread; unguarded, one of these threads fails."""
    import gc
    import time
    from concurrent.futures import ThreadPoolExecutor

    from course.syntax import parse

    class Sleeper:
        def __del__(self):
            time.sleep(0.0005)  # lets another thread run

    cell = "\n".join(
        f"def f{i}(a):\n    return [[(x, (y, (z,))) for x in a] for y in a]" for i in range(50)
    )

    def grade(_):
        for _ in range(20):
            litter = Sleeper()
            litter.me = litter  # a cycle: freed by the collector, in the middle of a parse
            del litter
            assert len(parse(cell).body) == 50

    thresholds = gc.get_threshold()
    gc.set_threshold(50, 1, 1)
    try:
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(grade, range(8)))
    finally:
        gc.set_threshold(*thresholds)
    sources = Path(__file__).parents[1] / "course"
    unguarded = [p.name for p in sources.glob("*.py") if "ast.parse(" in p.read_text()]
    assert unguarded == ["syntax.py"], "parse cells with course.syntax.parse"
