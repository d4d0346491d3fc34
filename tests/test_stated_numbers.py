"""The chapters' text states no measured number that no cell computes (course.stated_numbers)."""

from pathlib import Path

import pytest

from course.stated_numbers import stated_numbers

ROOT = Path(__file__).resolve().parents[1]


def _cell(tmp_path, text: str, code: str = "x = 1") -> Path:
    path = tmp_path / "ch99_toy.py"
    path.write_text(f"# %% [markdown]\n{text}\n\n# %%\n{code}\n")
    return path


@pytest.mark.parametrize(
    "text, found",
    [
        ("# The loss fell to 0.031 after training.", ["0.031"]),
        ("# It took 42 s, 12% of the budget.", ["42 s", "12%"]),
        ("# In this run 7 of 9 seeds converged.", ["7", "9"]),
        ("# gDNA uses 0.01 (gDNA supp. Sec. 1.1).", []),
        ("# Maps of 128 x 128 pixels.", []),
        ("# $\\sigma = 0.25$ and `lr = 3e-3`.", []),
        ("# Reading and exercises: 20 min (an estimate).", []),
        ("# 2000 steps took 28 min.", ["28 min"]),
        ("# R1 (Mescheder 2018) at 0.5 per pixel.", []),
    ],
)
def test_what_counts_as_a_stated_result(tmp_path, text, found):
    assert [s.number for s in stated_numbers(_cell(tmp_path, text))] == found


def test_a_number_the_code_writes_is_a_setting(tmp_path):
    assert stated_numbers(_cell(tmp_path, "# Noise of 0.015 around the surface.")) != []
    assert stated_numbers(_cell(tmp_path, "# Noise of 0.015.", "sigma = 0.015")) == []


@pytest.mark.parametrize(
    "solution", sorted((ROOT / "solutions").glob("ch*.py")), ids=lambda p: p.stem
)
def test_no_chapter_states_a_number_no_cell_computes(solution):
    rows = stated_numbers(solution)
    assert rows == [], "\n".join(map(str, rows)) + "\n(python -m course numbers lists them)"
