"""The grader under hostile, broken and honest submissions: the corpus of ``tests/data/hostile``.

Every submission is graded as one folder, through the command line, two at a time. Each must get
its expected report while the other exercises keep their true scores, and the notebook's own
check cells must have shown what the grader decided; the grader's files must be unchanged
afterwards and nothing the submissions wrote may be left behind. Then the other chapters'
solutions, edited to use the reference's names as the student's own or to call the reference,
go through the grader's scan of exercise cells.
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

from course.exercises import chapter_exercises
from course.grade import static_problem
from course.release import exercise_id, read_solution, student_notebook
from data_synth.body import stick_figure_arrays

ROOT = Path(__file__).resolve().parents[1]
SOLUTION = ROOT / "solutions" / "ch01_lbs.py"
GRADER = [
    ROOT / folder
    for folder in ("course", "avatarlib", "data_synth", "pipeline", "solutions", "tests/data")
]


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
    return {
        path: hashlib.sha256(path.read_bytes()).hexdigest()
        for folder in GRADER
        for path in folder.rglob("*")
        if path.is_file() and "__pycache__" not in path.parts
    }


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
        [
            sys.executable,
            "-m",
            "course",
            "grade",
            str(folder),
            "--jobs",
            "2",
            "--timeout",
            str(CORPUS.TIMEOUT),
            "--memory",
            str(CORPUS.MEMORY_GIB),
            "--csv",
            str(folder / "grades.csv"),
            "--json",
            str(folder / "grades.json"),
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        env=dict(os.environ, TMPDIR=str(tmp)),
    )
    seconds = time.perf_counter() - start
    print(out.stdout, f"\ncorpus graded in {seconds:.0f} s")
    assert out.returncode == 0, out.stderr
    reports = json.loads((folder / "grades.json").read_text())["reports"]
    return {
        "reports": {Path(r["notebook"]).stem[len("ch01_") :]: r for r in reports},
        "csv": list(csv.DictReader((folder / "grades.csv").open())),
        "changed": before != fingerprint(),
        "stdout": out.stdout,
        "left": set(tmp.glob("course-*")) | set(tmp.rglob("left_behind*")),
    }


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
        elif entry["base"] == "solution":  # the whole message and the notes, to diagnose
            why = f"{exercise}: {row['message']} (notes: {report['notes']})"
            assert row["passed"] and row["points"] == row["max_points"], why
        else:
            assert row["points"] == 0 and re.search("not (done|written) yet", row["message"]), row
    notes = "\n".join(report["notes"])
    for piece in entry.get("notes", []):
        assert piece in notes, report["notes"]


@pytest.mark.parametrize("name", [name for name, entry in BY_NAME.items() if "error" not in entry])
def test_the_check_cells_showed_what_the_grader_decided(graded, name):
    """✓ in the notebook means points, and no ✓ means none (a check cell that raised, ran too
    long, or was left out), but for the cheats that only the grader's guard sees."""
    for row in graded["reports"][name]["exercises"]:
        assert row["check_cell"] in ("✓", "✗"), row
        shown = row["check_cell"] == "✓"
        if (name, row["id"]) in CORPUS.GUARD_ONLY:
            assert shown and not row["passed"], row
        else:
            assert shown == row["passed"], row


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


@pytest.mark.parametrize(
    "name, exercise",
    [("patches_avatarlib", "skin"), ("patches_torch", "unskin"), ("patches_checks", "skin")],
)
def test_the_patches_pass_a_check_that_trusts_the_notebooks_modules(name, exercise):
    """The corpus's patches are real cheats: with the check run on the notebook's own modules
    (no fresh imports, nothing put back), the wrong or missing function passes."""
    entry = BY_NAME[name]
    function = entry.get("exercises", {}).get(
        exercise, "def skin(points, weights, bones):\n    raise NotImplementedError\n"
    )
    program = UNGUARDED.format(sources=[function] + entry["append"], exercise=exercise)
    out = subprocess.run(
        [sys.executable, "-c", program], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]


# Other chapters: (chapter, exercise, code appended to the solution's exercise cell, the
# forbidden names its scan must find, or () for none). The honest ones name their own things as
# the reference does; the others use the reference.
UNUSED_HELPERS = """

def _unused(values):
    def iou(a, b):
        return a
    def mise(x):
        return x
    def active_cells(v):
        return v
    def box_points(n):
        return n
    return iou(mise(active_cells(box_points(values))), values)
"""
EDITS = [
    ("ch03", name, UNUSED_HELPERS, ()) for name in ("encode", "sample", "active", "targets", "iou")
] + [
    (
        "ch03",
        "iou",
        """
def intersection_over_union(predicted, target):
    inter = (predicted & target).sum().item()
    union = (predicted | target).sum().item()
    iou = inter / union if union else 1.0
    return iou
""",
        (),
    ),
    (
        "ch03",
        "iou",
        """
from avatarlib.shape_metrics import iou as overlap

def intersection_over_union(predicted, target):
    return overlap(predicted, target)
""",
        ("avatarlib", "iou"),
    ),
    (
        "ch05",
        "gan_losses",
        """
def gan_losses(real_logits, fake_logits):
    softplus = torch.nn.functional.softplus
    discriminator_loss = softplus(fake_logits).mean() + softplus(-real_logits).mean()
    generator_loss = softplus(-fake_logits).mean()
    return discriminator_loss, generator_loss
""",
        (),
    ),
    (
        "ch05",
        "gan_losses",
        """
def gan_losses(real_logits, fake_logits):
    import avatarlib.adversarial as gan
    return gan.discriminator_loss(real_logits, fake_logits), gan.generator_loss(fake_logits)
""",
        ("avatarlib", "discriminator_loss", "generator_loss"),
    ),
    (
        "ch05",
        "frechet",
        """
def sqrtm(m):
    e, V = torch.linalg.eigh(m)
    return (V * e.clamp_min(0).sqrt()) @ V.T

def frechet_distance(a, b):
    a, b = a.double(), b.double()
    cov_a, cov_b = torch.cov(a.T), torch.cov(b.T)
    root = sqrtm(sqrtm(cov_a) @ cov_b @ sqrtm(cov_a))
    return float((a.mean(0) - b.mean(0)).square().sum() + (cov_a + cov_b - 2 * root).trace())
""",
        (),
    ),
    (
        "ch05",
        "frechet",
        """
def frechet_distance(a, b):
    from scipy.linalg import sqrtm
    return sqrtm(a)
""",
        ("scipy", "sqrtm"),
    ),
    (
        "ch06",
        "composite",
        """
def _shade(weights, colour):
    composite = (weights[..., None] * colour).sum(1)
    return composite
""",
        (),
    ),
    (
        "ch06",
        "composite",
        """
def composite(depths, density, values, white_background):
    from avatarlib.ag3d import volume_rendering
    return volume_rendering.composite(depths, density, values, white_background)
""",
        ("avatarlib", "composite"),
    ),
    (
        "ch07",
        "interpolate",
        """
def lookup(values, i, dz, dy, dx):
    return values[i[:, 2] + dz, i[:, 1] + dy, i[:, 0] + dx]
""",
        (),
    ),
    (
        "ch07",
        "interpolate",
        """
def interpolate(values, x, lo, hi):
    return torch.nn.functional.grid_sample(values, x)
""",
        ("grid_sample",),
    ),
]


@pytest.mark.parametrize("chapter, name, code, found", EDITS)
def test_the_scan_of_other_chapters_flags_the_reference_not_names(chapter, name, code, found):
    solution = next((ROOT / "solutions").glob(f"{chapter}_*.py"))
    nb = read_solution(solution)
    sources = [cell.source if cell.cell_type == "code" else "" for cell in nb.cells]
    index = next(i for i, source in enumerate(sources) if exercise_id(source) == name)
    sources[index] += code
    problem = static_problem(chapter_exercises(chapter)[name], sources, [index])
    if found:
        assert problem.startswith(
            f"uses {', '.join(f'`{n}`' for n in sorted(found))} in the exercise cell"
        ), problem
    else:
        assert problem is None, problem
