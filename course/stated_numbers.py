"""Numbers the text of a chapter states that no cell computes: ``python -m course numbers``.

A measured value typed into a markdown cell drifts when the world, a seed or a default changes,
and is false in fast mode. The rule of the course: a result is printed by the cell that
computes it, or stated as a trend that a cell asserts. This module finds the typed results that
are left, so that a test can hold their count at zero.

What counts as a stated result, in the prose of a markdown cell (math ``$...$`` and code
```...``` left out): a decimal (``0.97``), a percentage (``12%``), a number with a unit of time,
length or ratio (``5 s``, ``3 min``, ``4 mm``, ``2.3x``, ``x 5``); and in a sentence that reports
a run (``in this run``, ``one trial``), every number, integers too. What does not count:

- a size (``128 x 128``), which is a setting;
- a number in a sentence that cites its source: a paper's equation, section, figure or table
  (``Eq. 4``, ``supp. Sec. 1.1``, ``Fig. 9``, ``Tab. 2``), or an author and year (``et al.``,
  ``(Mescheder 2018)``);
- a number that a code cell of the same chapter also writes (a setting such as ``sigma = 0.01``,
  stated as ``0.01``): the text then describes the code;
- a sentence marked as a design choice, with ``(a setting)`` or ``(an estimate)``: the times
  per section, say, which are a plan for the student and not a measurement.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

_MATH = re.compile(r"\$\$.*?\$\$|\$[^$\n]+\$", re.DOTALL)
_CODE = re.compile(r"```.*?```|`[^`\n]+`", re.DOTALL)
_LINK = re.compile(r"\]\([^)]*\)")  # a link's address
_SHAPE = re.compile(r"\d+(?:\s*[x×]\s*\d+)+")  # a size, 128 x 128: a setting, not a result
_ABBREVIATION = re.compile(r"\b(Eq|Eqs|Sec|Fig|Figs|Tab|supp|Alg|al|e\.g|i\.e|vs|cf)\.\s")
_UNIT = r"(?:ms|s|min|h|mm|cm|m|px|MB|GB|GiB|x|×|times)\b"
_NUMBER = re.compile(
    r"(?<![\w.])(?:"
    r"\d+\.\d+\s*%?"  # a decimal, or a decimal percentage
    r"|\d+\s*%"  # a percentage
    rf"|\d+(?:\.\d+)?\s*{_UNIT}"  # a number with a unit
    r"|[x×]\s*\d+(?:\.\d+)?"  # a factor written x 5
    r")"
)
_CITATION = re.compile(
    r"\b(?:Eq|Eqs|Sec|Fig|Figs|Tab|Table|supp|Alg)[.~]*\s*\d|et al[.~]"
    r"|\b(?:19|20)\d\d(?=[),;\]]| ?\)|$)"  # a year, as a citation closes it
    r"|\(a setting\)|\(an estimate\)"
)
# a sentence that reports a run: each of its numbers is a stated result, integers too
_RUN = re.compile(
    r"\b(?:this run|a trial run|one trial|in a run|when (?:it was|they were) shipped)\b", re.I
)
_INTEGER = re.compile(r"(?<![\w.])\d[\d ]*\d(?![\w.])|(?<![\w.])\d(?![\w.])")
_SENTENCE = re.compile(r"(?<=[.!?])\s+(?=[A-Z*(|])|\n\s*\n|\n\s*[-|]")


@dataclass(frozen=True)
class Stated:
    chapter: str  # the solution file's stem
    cell: int  # the markdown cell's index in the notebook
    number: str
    sentence: str

    def __str__(self) -> str:
        text = " ".join(self.sentence.split())
        return f"{self.chapter} cell {self.cell}: {self.number!r} in: {text[:160]}"


def _code_numbers(nb) -> set[str]:
    """Every numeric literal the chapter's code cells write, as text (``0.01``, ``40``)."""
    found = set()
    for cell in nb.cells:
        if cell.cell_type == "code":
            found.update(re.findall(r"(?<![\w.])\d+(?:\.\d+)?", cell.source))
    return found


def stated_numbers(solution: str | Path) -> list[Stated]:
    """The stated results of one solution file, in the order of the text."""
    from course.release import read_solution

    solution = Path(solution)
    nb = read_solution(solution)
    in_code = _code_numbers(nb)
    found = []
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "markdown":
            continue
        prose = _LINK.sub("]", _CODE.sub(" ", _MATH.sub(" ", cell.source)))
        prose = _ABBREVIATION.sub(lambda m: m[1] + "~", _SHAPE.sub(" ", prose))
        for sentence in _SENTENCE.split(prose):
            if _CITATION.search(sentence):
                continue
            pattern = _INTEGER if _RUN.search(sentence) else _NUMBER
            for match in pattern.finditer(sentence):
                value = re.search(r"\d+(?:\.\d+)?", match[0])[0]
                if value not in in_code:
                    found.append(Stated(solution.stem, index, match[0].strip(), sentence))
    return found


def main(solutions: Path, chapters: list[str]) -> int:
    """Print every stated result of the chosen chapters (all if none); their count is the
    exit status's truth: 0 when there are none, 1 otherwise."""
    files = sorted(solutions.glob("ch*.py"))
    if chapters:
        files = [f for f in files if any(f.stem.startswith(c) for c in chapters)]
    total = 0
    for path in files:
        rows = stated_numbers(path)
        total += len(rows)
        for row in rows:
            print(row)
        print(f"{path.stem}: {len(rows)} stated numbers no cell computes")
    print(f"total: {total}")
    return 1 if total else 0
