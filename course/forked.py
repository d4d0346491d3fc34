"""Grading many notebooks that differ from one notebook in one cell each, from one kernel.

A planted bug changes one exercise cell of a chapter. Graded fresh, every such notebook starts a
kernel, installs the guard, imports the course and runs the cells before the bug again, all
identical to the chapter's own run. :func:`grade_variants` runs the chapter once in a guarded
kernel; just before a changed cell, the kernel forks (:func:`course.kernel_fork.run_rest`), and
the child runs the changed cell, every cell after it and the grading cells, as the fresh kernel
would have, on one thread (OpenMP's threads do not survive a fork). The child's cell outputs and
errors, with the parent's for the cells before, make the same
:class:`course.execution.Execution` the fresh run makes, scored by the same code
(:func:`course.grade.report_of`).

The child cannot answer the Jupyter protocol (it shares the parent's sockets), so it is judged
only on what a grader reads: each cell's standard output and error. A child that dies, runs past
its time or changes more than the cell is replaced by a fresh run of its notebook
(:func:`course.grade.grade_and_run`), so that the report is always one a fresh kernel gives.
``tests/test_chapters.py`` checks on a sample of planted bugs that both give the same report.

This is a speed-up for grading planted bugs in the tests; students' notebooks are always graded
in fresh kernels.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import nbformat

from course import execution

CHILD_SECONDS = 900  # a child that runs longer is killed and its notebook graded fresh


@dataclass
class Variant:
    """A notebook that differs from the graded one in the source of code cell ``cell``."""

    cell: int
    source: str


def _variant_run(
    base: execution.Execution,
    cell: int,
    cells: list[int],
    names: list[str],
    results: list[dict],
    nonce: str,
) -> execution.Execution | None:
    """The Execution of a variant whose cell ``cell`` changed: the base run's cells before it,
    the child's ``results`` from it on (for the notebook's cells ``cells``, then the checks
    ``names``); None when the child's results do not fit."""
    if len(results) != len(cells) + len(names):
        return None
    run = execution.Execution(kernels=1)
    run.errors = {i: error for i, error in base.errors.items() if i < cell}
    run.outputs = {i: text for i, text in base.outputs.items() if i < cell}
    for index, result in zip(cells, results):
        run.outputs[index] = result["stdout"]
        if result["error"]:
            run.errors[index] = result["error"]
    for name, result in zip(names, results[len(cells) :]):
        cell_output = nbformat.v4.new_code_cell()
        cell_output.outputs = [nbformat.v4.new_output("stream", text=result["stdout"])]
        run.checks[name] = execution.verdict_lines(cell_output, nonce), result["error"]
    return run


def grade_variants(
    path: str | Path, variants: list[Variant], timeout: int, memory: int | None = None
) -> tuple[list[dict], list[int]]:
    """The reports of the variants of the notebook at ``path`` (each as a fresh run would give
    it), and the positions of those graded fresh because their child failed.

    The notebook itself (and its grading cells) runs once, in one guarded kernel; see the
    module's docstring. A variant whose cell is not a code cell of the notebook is a ValueError.
    """
    from course import grade

    path = Path(path)
    memory = grade.DEFAULT_MEMORY if memory is None else memory
    nb = grade.load_notebook(path)
    exercises, module = grade.load_exercises(nb, path)
    config = execution.guard_config(module, memory)
    files = execution.GraderFiles(config["grader"])
    code = [i for i, cell in enumerate(nb.cells) if cell.cell_type == "code"]
    for variant in variants:
        if variant.cell not in code:
            raise ValueError(f"variant: cell {variant.cell} is not a code cell of {path}")
    names = list(exercises)
    with tempfile.TemporaryDirectory(prefix="course-variants-") as work:
        work = Path(work)
        jobs = {}  # variant position -> (its result file, the kernel's nonce)

        def forks(index: int, nonce: str) -> list[str]:
            """The hidden cells to run before cell ``index``: a fork for each of its variants."""
            sources = []
            for k, variant in enumerate(variants):
                if variant.cell != index:
                    continue
                cells = [
                    {
                        "source": variant.source if i == index else nb.cells[i].source,
                        "history": True,
                    }
                    for i in code
                    if i >= index
                ] + [
                    {
                        "source": execution.grading_source(nonce, module, name, config),
                        "history": False,
                    }
                    for name in names
                ]
                job, result = work / f"job{k}.json", work / f"result{k}.json"
                job.write_text(
                    json.dumps({"cells": cells, "result": str(result), "seconds": CHILD_SECONDS})
                )
                jobs[k] = result, nonce
                sources.append(f"from course.kernel_fork import run_rest\nrun_rest({str(job)!r})\n")
            return sources

        base = execution.execute(
            nb, module, names, timeout, True, config, forks=forks, fork_seconds=CHILD_SECONDS + 60
        )
        reports, fresh = [], []
        for k, variant in enumerate(variants):
            changed = nbformat.from_dict(nb)
            changed.cells[variant.cell].source = variant.source
            run = None
            if k in jobs and jobs[k][0].exists() and base.kernels == 1:
                result, nonce = jobs[k]
                rest = [i for i in code if i >= variant.cell]
                run = _variant_run(
                    base, variant.cell, rest, names, json.loads(result.read_text()), nonce
                )
            if run is None:
                fresh.append(k)
                copy = work / f"{path.stem}_variant{k}.ipynb"
                nbformat.write(changed, copy)
                report = grade.grade_and_run(copy, timeout, True, memory)[0]
                reports.append(dict(report, notebook=str(path)))
            else:
                reports.append(grade.report_of(path, changed, exercises, run, memory))
    changed_files, kept = files.restore()
    if changed_files:
        for report in reports:
            report["notes"].append(
                f"the grader's files changed on disk while these notebooks ran: "
                f"{', '.join(changed_files)}; they were put back (kept in {kept})"
            )
    return reports, fresh
