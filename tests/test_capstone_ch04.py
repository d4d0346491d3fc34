"""Chapter 4's capstone check on its own: the solution's `auto_decoder_step` passes it, and
each planted bug of the capstone fails it with the message the planted-bug file names
(without running the notebook)."""

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from course.checks.ch04 import check_auto_decoder_step
from course.exercises import CheckFailed

ROOT = Path(__file__).resolve().parents[1]
SOLUTION = (ROOT / "solutions" / "ch04_gdna.py").read_text()
BUGS = [
    bug
    for bug in json.loads((ROOT / "tests/data/planted_bugs/ch04.json").read_text())
    if bug["exercise"] == "auto_decoder_step"
]


def capstone(source: str):
    """The function of the capstone's exercise cell in ``source``."""
    start = source.index("# EXERCISE auto_decoder_step")
    cell = source[start : source.index("# %%", start)]
    namespace = {"torch": torch, "nn": nn}
    exec(compile(cell, "<capstone>", "exec"), namespace)
    return namespace["auto_decoder_step"]


def test_solution_passes():
    assert "supp. Eq. 4" in check_auto_decoder_step(capstone(SOLUTION))


@pytest.mark.parametrize("bug", BUGS, ids=[bug["why"] for bug in BUGS])
def test_planted_bug_fails(bug):
    assert SOLUTION.count(bug["find"]) == 1
    with pytest.raises(CheckFailed, match=None) as failure:
        check_auto_decoder_step(capstone(SOLUTION.replace(bug["find"], bug["replace"])))
    assert bug["flagged"] in str(failure.value)
