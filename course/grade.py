"""Grading a student's notebook: ``python -m course grade NOTEBOOK``.

The grader's own process reads the notebook, loads the chapter's exercises (trusted code) and
checks each exercise cell statically: it must exist, parse, and not use a forbidden name. Then a
fresh kernel (a separate process) runs the notebook cell by cell in an empty temporary folder,
in fast mode unless asked otherwise, and then one grading cell per exercise.

- Before the notebook, a hidden cell installs the guard of :mod:`course.guard`: a memory limit,
  and an audit hook that refuses writes to the grader's files, reads of the answers, and
  processes started by the notebook.
- A grading cell puts back library functions the notebook replaced, imports the course, the
  library and the check module anew from disk, calls the exercise's check on the student's
  function while watching for calls of the reference, and prints its verdict on one line that
  starts with a nonce drawn for this kernel; the grader reads only those lines, so a student's
  own print of "passed" counts for nothing.
- A cell that kills the kernel (``os._exit``, a segfault) or hangs past the interrupt is left
  out and the notebook run again in a fresh kernel; a check that does so scores zero and the
  remaining checks go on in a fresh kernel. Every other exercise keeps its own score.
- The grader's files on disk are compared before and after, and put back if they changed.

Points are all or nothing per exercise. The report adds notes: what the guard refused, what was
put back, which cells were left out.
"""
from __future__ import annotations

import ast
import copy
import getpass
import importlib
import inspect
import json
import logging
import os
import secrets
import signal
import sysconfig
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
from IPython.core.inputtransformer2 import TransformerManager
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

from course import guard
from course.exercises import Exercise, chapter_exercises, checks_module
from course.release import chapter_of, course_metadata, exercise_id, read_solution
from data_synth.cache import default_cache_dir

DEFAULT_TIMEOUT = 120  # seconds per cell
DEFAULT_MEMORY = 8 * 2 ** 30  # bytes of address space a kernel may use
_TIMEOUT = "Timeout"  # the error name nbclient reports for a cell it interrupted
_LOG = logging.getLogger(__name__)  # nbclient's log: silent unless the caller configures logging
_LOG.addHandler(logging.NullHandler())


class GradingError(ValueError):
    """The notebook cannot be graded at all: unreadable, not a notebook, no chapter."""


def load_notebook(path: Path) -> nbformat.NotebookNode:
    """The notebook at ``path`` (``.ipynb``, or a jupytext ``.py``); GradingError if unreadable."""
    try:
        nb = read_solution(path) if path.suffix == ".py" else nbformat.read(path, as_version=4)
        nbformat.validate(nb)
    except Exception as error:  # nbformat and jupytext raise many kinds on a malformed file
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise GradingError(f"cannot read {path} as a notebook: {reason}") from None
    return nb


def load_exercises(nb: nbformat.NotebookNode, path: Path) -> tuple[dict, str]:
    """The notebook's exercises and the name of their check module; GradingError if unknown."""
    chapter = chapter_of(nb, path)
    if not isinstance(chapter, str):
        raise GradingError(f"cannot tell the chapter of {path}: no course.chapter metadata and "
                           "the file name does not start with chNN_")
    module = course_metadata(nb).get("checks") or checks_module(chapter)
    trusted = os.environ.get("COURSE_TRUSTED_CHECKS", "").split(",")
    if not module.startswith("course.checks.") and module not in trusted:
        raise GradingError(f"{path} asks for checks from {module!r}; only course.checks.* is "
                           "trusted (list other modules in COURSE_TRUSTED_CHECKS)")
    try:
        return chapter_exercises(chapter, module), module
    except Exception as error:  # a wrong module name in the metadata fails in many ways
        raise GradingError(f"no exercises for chapter {chapter} in module {module!r}: "
                           f"{type(error).__name__}: {error}") from None


def exercise_cells(nb: nbformat.NotebookNode) -> dict[str, list[int]]:
    """The indices of the code cells of each exercise id, in notebook order."""
    cells = {}
    for index, cell in enumerate(nb.cells):
        name = exercise_id(cell.source) if cell.cell_type == "code" else None
        if name:
            cells.setdefault(name, []).append(index)
    return cells


def used_names(tree: ast.AST) -> set[str]:
    """Every name a piece of code uses: variables, attributes, and the parts of its imports."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.alias):
            names.update(node.name.split("."))
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.update(node.module.split("."))
    return names


def static_problem(exercise: Exercise, sources: list[str]) -> str | None:
    """What disqualifies an exercise before running it (no cell, syntax, forbidden names)."""
    if not sources:
        return "exercise cell not found"
    for source in sources:
        try:  # IPython syntax (%magics, !commands) made plain Python first
            tree = ast.parse(TransformerManager().transform_cell(source))
        except SyntaxError as error:
            return f"syntax error in the exercise cell, line {error.lineno}: {error.msg}"
        used = sorted(set(exercise.forbidden) & used_names(tree))
        if used:
            return (f"uses {', '.join(f'`{name}`' for name in used)} in the exercise cell: "
                    "write it yourself instead of calling the reference")
    return None


class GraderFiles:
    """The files under some folders (``__pycache__`` aside), kept to put back what changes."""

    def __init__(self, folders: list[str]):
        self.folders = [Path(folder) for folder in folders]
        self.saved = self._read()

    def _read(self) -> dict[Path, bytes]:
        return {path: path.read_bytes() for folder in self.folders
                for path in folder.rglob("*")
                if path.is_file() and "__pycache__" not in path.parts}

    def restore(self) -> tuple[list[str], str | None]:
        """Put back changed and deleted files, remove new ones.

        returns: the paths that differed, and the folder where the changed and new files were
        moved (in case someone edited the course while grading ran), or None.
        """
        now = self._read()
        changed = sorted(path for path in self.saved.keys() | now.keys()
                         if now.get(path) != self.saved.get(path))
        if not changed:
            return [], None
        kept = Path(tempfile.mkdtemp(prefix="course-displaced-"))
        for number, path in enumerate(changed):
            if path in now:
                (kept / f"{number}_{path.name}").write_bytes(now[path])
                path.unlink()
            if path in self.saved:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(self.saved[path])
        return [str(path) for path in changed], str(kept)


def _cell_name(nb: nbformat.NotebookNode, index: int) -> str:
    first = (nb.cells[index].source.strip().splitlines() or [""])[0]
    return f"cell {index + 1} (`{first[:60]}`)"


def _folder(module) -> str:
    return str(Path(module.__file__).resolve().parent)


def guard_config(module: str, memory: int) -> dict:
    """What the kernel's guard protects (see :mod:`course.guard`) for the checks ``module``.

    - protected: no file may be written here: the course, the library, the check module's
      folder, the whole repository when the course runs from one, the installed packages; but
      the data cache (``writable``) may.
    - answers: no file may be read here: the repository's ``solutions/`` and ``.git``, and the
      folders in ``COURSE_ANSWERS`` (os.pathsep-separated).
    - library: where the reference functions live (avatarlib); trusted: code that is not the
      notebook's; grader: the folders whose files are checked before and after grading;
      fresh: the packages each check imports anew.
    """
    import avatarlib
    import course
    import data_synth
    import pipeline

    packages = [_folder(m) for m in (course, avatarlib, data_synth, pipeline)]
    checks = _folder(importlib.import_module(module))
    installed = sorted({sysconfig.get_path(key) for key in ("purelib", "platlib")})
    root = Path(packages[0]).parent
    repository = [str(root)] if (root / "pyproject.toml").exists() else []
    answers = [str(root / "solutions"), str(root / ".git")] + [
        folder for folder in os.environ.get("COURSE_ANSWERS", "").split(os.pathsep) if folder]
    return {"memory": memory, "protected": repository + packages + [checks] + installed,
            "answers": answers if repository else answers[2:],
            "writable": [default_cache_dir()], "library": packages[1:2],
            "trusted": packages + [checks] + installed + [sysconfig.get_path("stdlib")],
            "grader": packages + [checks],
            "fresh": sorted({"course", "avatarlib", "data_synth", "pipeline",
                             module.split(".")[0]})}


def guard_source(nonce: str, config: dict) -> str:
    """The hidden first cell: the guard of :mod:`course.guard`, installed with ``config``."""
    return (inspect.getsource(guard.install_guard)
            + f"\ninstall_guard({nonce!r}, {config!r})\ndel install_guard\n")


def grading_source(nonce: str, module: str, exercise: str, config: dict) -> str:
    """The source of the grading cell of one exercise."""
    return (inspect.getsource(guard.check_exercise)
            + f"\ncheck_exercise({nonce!r}, {module!r}, {exercise!r}, globals(), "
              f"{set(config['fresh'])!r}, {config['library']!r}, {config['trusted']!r})"
            + "\ndel check_exercise\n")


def verdict_lines(cell: nbformat.NotebookNode, nonce: str) -> list[str]:
    """What follows the nonce on each line of a cell's standard output that starts with it."""
    text = "".join(output.get("text", "") for output in cell.get("outputs", [])
                   if output.get("output_type") == "stream" and output.get("name") == "stdout")
    prefix = nonce + " "
    return [line[len(prefix):] for line in text.splitlines() if line.startswith(prefix)]


@dataclass
class Execution:
    """What running a notebook and its grading cells produced, over one or more kernels."""
    errors: dict[int, str] = field(default_factory=dict)  # notebook cell index -> "Name: msg"
    # exercise id -> (the verdict lines of its grading cell, that cell's error if any)
    checks: dict[str, tuple[list[str], str | None]] = field(default_factory=dict)
    killed: dict[int, str] = field(default_factory=dict)  # cell index -> how it killed the kernel
    died: dict[str, str] = field(default_factory=dict)  # exercise id -> how its check did
    failure: str | None = None  # why execution stopped before every exercise was checked
    kernels: int = 0  # how many kernels were started


def kernel_env(fast: bool, threads: int | None = None, tmp: str | None = None) -> dict[str, str]:
    """The kernel's environment: the grader's own, fast mode (or not), matplotlib's Agg.

    PYTHONPATH is passed on with its folders made absolute, since the kernel runs elsewhere;
    ``threads`` sets OMP_NUM_THREADS unless the grader's environment sets it; ``tmp`` (the
    kernel's folder) becomes TMPDIR, so that temporary files go with it, while PyTorch's compile
    cache stays where every kernel shares it.
    """
    path = [os.path.abspath(folder)
            for folder in os.environ.get("PYTHONPATH", "").split(os.pathsep) if folder]
    env = dict(os.environ, AVATAR_FAST="1" if fast else "0", MPLBACKEND="Agg",
               # OpenMP threads that sleep while they wait: spinning ones slow kernels side by side
               OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
               PYTHONPATH=os.pathsep.join(path), PYDEVD_DISABLE_FILE_VALIDATION="1")
    if threads and "OMP_NUM_THREADS" not in os.environ:
        env["OMP_NUM_THREADS"] = str(threads)
    if tmp:
        env.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(
            tempfile.gettempdir(), "torchinductor_" + getpass.getuser()))
        env["TMPDIR"] = tmp
    return env


def _how_it_died(client: NotebookClient) -> str:
    """' (exit status 3)', ' (killed by SIGSEGV)', or '' when the kernel's exit is unknown."""
    process = getattr(getattr(client.km, "provisioner", None), "process", None)
    code = process.poll() if process is not None else None
    if code is None:
        return ""
    if code < 0:
        try:
            return f" (killed by {signal.Signals(-code).name})"
        except ValueError:
            return f" (killed by signal {-code})"
    return f" (exit status {code})"


_PROBE_TIMEOUT = 10  # seconds a kernel has to answer after an interrupt


def _session(nb: nbformat.NotebookNode, run: Execution, module: str, todo: list[str],
             config: dict, timeout: int, fast: bool,
             threads: int | None) -> tuple[str, object, str] | None:
    """Run ``nb`` (less the killed cells) and the checks of ``todo`` in one fresh kernel, in an
    empty temporary folder removed afterwards.

    Records into ``run``; returns None if every cell ran, else what stopped the kernel:
    ("cell", index, how) or ("check", exercise, how), where how says it died or hung.
    """
    nonce, nb = secrets.token_hex(16), copy.deepcopy(nb)  # a nonce per kernel
    first_grading = len(nb.cells)
    nb.cells += [nbformat.v4.new_code_cell(grading_source(nonce, module, name, config))
                 for name in todo]
    hidden_index = len(nb.cells)  # nbclient stores each cell it runs at its index: one slot
    nb.cells.append(nbformat.v4.new_code_cell())  # for the cells the notebook does not see
    probe = {}

    def record(cell_index, execute_reply, **_):
        reply = execute_reply["content"]
        if reply.get("status") != "error":
            return
        if cell_index != hidden_index:
            run.errors[cell_index] = f"{reply.get('ename')}: {reply.get('evalue')}"
        else:  # the guard or a probe
            probe["error"] = f"{reply.get('ename')}: {reply.get('evalue')}"

    client = NotebookClient(
        nb, timeout=timeout, kernel_name="python3", allow_errors=True, log=_LOG,
        extra_arguments=["--IPKernelApp.log_level=ERROR"],  # no warnings about TCP
        interrupt_on_timeout=True, on_cell_executed=record,
        error_on_timeout={"ename": _TIMEOUT, "traceback": [],
                          "evalue": f"ran longer than {timeout} s and was interrupted"})

    def hidden(source: str, seconds: int) -> str | None:
        """Run a cell the notebook does not see; its error ("Name: message"), if any."""
        probe.clear()
        client.timeout = seconds
        client.execute_cell(nbformat.v4.new_code_cell(source), hidden_index, store_history=False)
        client.timeout = timeout
        return probe.get("error")

    run.kernels += 1
    run.errors.clear()  # only the last kernel's run of the cells counts
    with tempfile.TemporaryDirectory(prefix="course-grade-") as workdir, \
            client.setup_kernel(env=kernel_env(fast, threads, workdir), cwd=workdir):
        error = hidden(guard_source(nonce, config), max(timeout, 60))
        if error:
            raise RuntimeError(f"the grader's guard failed in the kernel ({error})")
        for index, cell in enumerate(nb.cells[:hidden_index]):
            name = todo[index - first_grading] if index >= first_grading else None
            if name is None and (index in run.killed or cell.cell_type != "code"):
                continue
            stop = ("check", name) if name else ("cell", index)
            try:
                client.execute_cell(cell, index, store_history=name is None)
            except Exception as error:  # DeadKernelError, or the kernel's channels broke
                how = "died" + _how_it_died(client) if isinstance(error, DeadKernelError) \
                    else f"stopped answering ({type(error).__name__}: {error})"
                return stop + (how,)
            error = run.errors.pop(index, None) if name else run.errors.get(index)
            if name:
                run.checks[name] = verdict_lines(cell, nonce), error
            if (error or "").startswith(_TIMEOUT + ":") and \
                    (hidden("pass", _PROBE_TIMEOUT) or "").startswith(_TIMEOUT + ":"):
                return stop + (f"did not stop when interrupted after {timeout} s",)
    return None


MAX_KERNELS = 6  # a notebook whose cells keep killing the kernel is given up after this many


def execute(nb: nbformat.NotebookNode, module: str, exercises: list[str], timeout: int,
            fast: bool, config: dict | None = None, threads: int | None = None) -> Execution:
    """Run a copy of ``nb``, then a grading cell per exercise, in fresh kernels; never raises.

    A cell that kills the kernel, or hangs past the interrupt, is left out and the notebook run
    again in a fresh kernel; a check that does so scores zero and the remaining checks go on in
    a fresh kernel, so that every other exercise keeps its own score.
    """
    run, todo = Execution(), list(exercises)
    config = config or guard_config(module, 0)
    while todo:
        if run.kernels == MAX_KERNELS:
            run.failure = f"gave up after {MAX_KERNELS} kernels died or hung"
            break
        try:
            stop = _session(nb, run, module, todo, config, timeout, fast, threads)
        except Exception as error:  # the kernel did not start, or nbclient failed
            run.failure = f"execution stopped: {type(error).__name__}: {error}"
            break
        if stop is None:
            break
        kind, where, how = stop
        if kind == "cell":
            run.killed[where] = how
            run.errors.pop(where, None)
        else:
            run.died[where] = how
            run.checks.pop(where, None)
        todo = [name for name in todo if name not in run.checks and name not in run.died]
    return run


def _guard_problem(exercise: Exercise, verdict: dict) -> str | None:
    """What the guard saw while the check ran that voids its verdict, if anything."""
    if verdict.get("during"):
        return (f"while being checked, `{exercise.function}` replaced "
                f"{', '.join(f'`{name}`' for name in verdict['during'])}: the check cannot be "
                "trusted, so it scores zero")
    if verdict.get("reference"):
        return (f"`{exercise.function}` calls the reference implementation "
                f"({', '.join(f'`{name}`' for name in verdict['reference'])}) while being "
                "checked: write it yourself")
    if verdict.get("stopped"):
        return (f"`{exercise.function}` turned off the grader's watch (sys.setprofile) while "
                "being checked, so the check cannot be trusted")
    return None


def verdict_message(exercise: Exercise, lines: list[str], check_error: str | None,
                    cell_error: str | None, memory: int = 0) -> tuple[bool, str]:
    """(passed, message) from a grading cell's verdict lines, its error and the exercise's."""
    if check_error and check_error.startswith(_TIMEOUT + ": "):
        return False, "the check " + check_error.split(": ", 1)[1]
    if len(lines) > 1:
        return False, "more than one verdict for one check: the output was tampered with"
    if not lines:
        return False, f"the check gave no verdict ({check_error or 'its output was lost'})"
    try:
        verdict = json.loads(lines[0])
        passed, error, message = bool(verdict["passed"]), verdict["error"], verdict["message"]
    except (ValueError, KeyError, TypeError):
        return False, "unreadable verdict: the output was tampered with"
    problem = _guard_problem(exercise, verdict)
    if problem:
        return False, problem
    if passed:
        return True, message
    if verdict.get("missing"):
        why = f": the exercise cell stopped with {cell_error}" if cell_error else ""
        return False, f"`{exercise.function}` is not defined as a function{why}"
    if memory and ("MemoryError" in f"{error} {message}" or "not enough memory" in message):
        message += f" (each notebook may use {memory / 2 ** 30:.3g} GiB of memory)"
    if verdict.get("check_failed"):
        return False, message
    if error == "NotImplementedError":
        return False, f"not done yet: `{exercise.function}` raises NotImplementedError"
    return False, f"raised {error}: {message}"


def _score(name: str, exercise: Exercise, cells: list[int], nb: nbformat.NotebookNode,
           run: Execution, memory: int) -> tuple[bool, str]:
    """(passed, message) of one exercise: static problems first, then its check's verdict."""
    problem = static_problem(exercise, [nb.cells[index].source for index in cells])
    if problem:
        return False, problem
    killed = [run.killed[index] for index in cells if index in run.killed]
    if killed:
        return False, (f"the exercise cell {_killing(killed[0])}; it was left out and the rest "
                       "graded in a fresh kernel")
    if name in run.died:
        how = run.died[name]
        cause = "a crash in the function, or os._exit?" if how.startswith("died") else \
            "a loop that catches KeyboardInterrupt?"
        return False, (f"the kernel {how} while checking `{exercise.function}` ({cause}); the "
                       "other exercises were checked in a fresh kernel")
    if name not in run.checks:
        return False, run.failure or "not checked"
    cell_errors = [run.errors[index] for index in cells if index in run.errors]
    passed, message = verdict_message(exercise, *run.checks[name],
                                      cell_errors[-1] if cell_errors else None, memory)
    if not passed and "NameError" in message and _out_of_order(nb):
        message += ". The grader runs the cells from the top, in order: " + _out_of_order(nb)
    return passed, message


def _killing(how: str) -> str:
    """'died (killed by SIGSEGV)' -> 'killed the kernel (killed by SIGSEGV)'; others as they are."""
    return "killed the kernel" + how[len("died"):] if how.startswith("died") else how


def _out_of_order(nb: nbformat.NotebookNode) -> str | None:
    """How the saved execution counts show the notebook was run out of order, if they do."""
    seen = [(cell.get("execution_count"), index) for index, cell in enumerate(nb.cells)
            if cell.cell_type == "code" and cell.get("execution_count")]
    for (count, index), (later, after) in zip(seen, seen[1:]):
        if later < count:
            return (f"this notebook was saved after running {_cell_name(nb, after)} "
                    f"(run [{later}]) before {_cell_name(nb, index)} (run [{count}])")
    return None


def _notes(nb: nbformat.NotebookNode, run: Execution, exercise_cells: set[int]) -> list[str]:
    """What an instructor should know beyond the exercises' rows, in words."""
    notes = []
    for index, how in sorted(run.killed.items()):
        notes.append(f"{_cell_name(nb, index)} {_killing(how)}; it was left out and the "
                     "notebook run again in a fresh kernel")
    notes += [f"{_cell_name(nb, index)} {error.split(': ', 1)[1]}"
              for index, error in sorted(run.errors.items())
              if error.startswith(_TIMEOUT + ": ") and index not in exercise_cells]
    replaced, incidents = [], []
    for lines, _ in run.checks.values():
        try:
            verdict = json.loads(lines[0]) if len(lines) == 1 else {}
        except ValueError:
            continue
        if not isinstance(verdict, dict):
            continue
        replaced += [name for name in verdict.get("replaced", []) if name not in replaced]
        incidents += [what for what in verdict.get("incidents", []) if what not in incidents]
    if replaced:
        notes.append(f"the notebook replaced {', '.join(f'`{name}`' for name in replaced)}; "
                     "the grader put the originals back before each check")
    notes += [f"refused: {what}" for what in incidents]
    order = _out_of_order(nb)
    if order:
        notes.append(order)
    if run.failure:
        notes.append(run.failure)
    return notes


def grade_notebook(path: str | Path, timeout: int = DEFAULT_TIMEOUT, fast: bool = True,
                   memory: int = DEFAULT_MEMORY, threads: int | None = None) -> dict:
    """Grade a notebook; the report. GradingError if it cannot be graded at all."""
    return grade_and_run(path, timeout, fast, memory, threads)[0]


def grade_and_run(path: str | Path, timeout: int = DEFAULT_TIMEOUT, fast: bool = True,
                  memory: int = DEFAULT_MEMORY,
                  threads: int | None = None) -> tuple[dict, Execution]:
    """The report, and the execution it came from (the errors of every cell, for tests).

    memory: bytes of address space the kernel may use (0: no limit). threads: the kernel's
    OMP_NUM_THREADS when the environment does not set it.
    """
    path = Path(path)
    nb = load_notebook(path)
    exercises, module = load_exercises(nb, path)
    cells = exercise_cells(nb)
    config = guard_config(module, memory)
    files = GraderFiles(config["grader"])
    run = execute(nb, module, list(exercises), timeout, fast, config, threads)
    rows = []
    for name, exercise in exercises.items():
        passed, message = _score(name, exercise, cells.get(name, []), nb, run, memory)
        rows.append({"id": name, "points": exercise.points if passed else 0,
                     "max_points": exercise.points, "passed": passed, "message": message})
    notes = _notes(nb, run, {index for found in cells.values() for index in found})
    changed, kept = files.restore()
    if changed:
        notes.append(f"the grader's files changed on disk while this notebook ran: "
                     f"{', '.join(changed)}; they were put back (the changed ones are kept in "
                     f"{kept})")
    return {"notebook": str(path), "chapter": chapter_of(nb, path),
            "total": sum(row["points"] for row in rows),
            "max_total": sum(row["max_points"] for row in rows), "exercises": rows,
            "notes": notes}, run


def format_report(report: dict) -> str:
    """The report as a table: exercise, points, max, message; then the total."""
    rows = [(row["id"], str(row["points"]), str(row["max_points"]), row["message"])
            for row in report["exercises"]]
    width = max([len("exercise")] + [len(row[0]) for row in rows])
    lines = [f"{'exercise':<{width}}  points  max  message"]
    indent = " " * (width + 15)
    for name, points, max_points, message in rows:
        first, *rest = message.splitlines() or [""]
        lines.append(f"{name:<{width}}  {points:>6}  {max_points:>3}  {first}")
        lines += [indent + line for line in rest]
    lines.append(f"{'total':<{width}}  {report['total']:>6}  {report['max_total']:>3}")
    return "\n".join(lines)
