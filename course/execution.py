"""Running a notebook and its grading cells in guarded kernels, for :mod:`course.grade`.

- :func:`execute` runs a notebook, then one grading cell per exercise, in a fresh kernel with the
  guard of :mod:`course.guard` installed first (:func:`guard_config` says what it protects). A
  cell that kills the kernel or hangs past the interrupt is left out and the notebook run again
  in a fresh kernel; a check that does so is recorded and the other checks go on in a fresh one.
  A function of the notebook's that ran into the time limit is replaced by a stand-in that fails
  at once (:func:`course.guard.stub_timed_out`), so a loop costs one time limit, not one per
  cell that calls it.
- :class:`GraderFiles` keeps the grader's files as they were, to put back what a notebook changed.
"""

from __future__ import annotations

import ast
import copy
import getpass
import inspect
import logging
import os
import secrets
import signal
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
from IPython.core.inputtransformer2 import TransformerManager
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

from course import guard
from course.exercises import code_folders
from course.syntax import parse
from data_synth.cache import default_cache_dir

TIMEOUT_ERROR = "Timeout"  # the error name nbclient reports for a cell it interrupted
_LOG = logging.getLogger(__name__)  # nbclient's log: silent unless the caller configures logging
_LOG.addHandler(logging.NullHandler())


class GraderFiles:
    """The files under some folders (``__pycache__`` aside), kept to put back what changes."""

    def __init__(self, folders: list[str]):
        self.folders = [Path(folder) for folder in folders]
        self.saved = self._read()

    def _read(self) -> dict[Path, bytes]:
        return {
            path: path.read_bytes()
            for folder in self.folders
            for path in folder.rglob("*")
            if path.is_file() and "__pycache__" not in path.parts
        }

    def restore(self) -> tuple[list[str], str | None]:
        """Put back changed and deleted files, remove new ones.

        returns: the paths that differed, and the folder where the changed and new files were
        moved (in case someone edited the course while grading ran), or None.
        """
        now = self._read()
        changed = sorted(
            path for path in self.saved.keys() | now.keys() if now.get(path) != self.saved.get(path)
        )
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


def guard_config(module: str, memory: int) -> dict:
    """What the kernel's guard protects (see :mod:`course.guard`) for the checks ``module``.

    - protected: no file may be written here: the course, the library, the check module's
      folder, the whole repository when the course runs from one, the installed packages; but
      the data cache (``writable``) may.
    - answers: no file may be read here: the repository's ``solutions/`` and ``.git``, and the
      folders in ``COURSE_ANSWERS`` (os.pathsep-separated).
    - library, trusted: see :func:`course.exercises.code_folders`; grader: the folders whose
      files are checked before and after grading; fresh: the packages each check imports anew.
    """
    folders = code_folders(module)
    packages, checks, installed = folders["packages"], folders["checks"], folders["installed"]
    root = Path(packages[0]).parent
    repository = [str(root)] if (root / "pyproject.toml").exists() else []
    answers = [str(root / "solutions"), str(root / ".git")] + [
        folder for folder in os.environ.get("COURSE_ANSWERS", "").split(os.pathsep) if folder
    ]
    return {
        "memory": memory,
        "protected": repository + packages + [checks] + installed,
        "answers": answers if repository else answers[2:],
        "writable": [default_cache_dir()],
        "library": folders["library"],
        "trusted": folders["trusted"],
        "grader": packages + [checks],
        "fresh": sorted({"course", "avatarlib", "data_synth", "pipeline", module.split(".")[0]}),
    }


def guard_source(nonce: str, config: dict) -> str:
    """The hidden first cell: the guard of :mod:`course.guard`, installed with ``config``."""
    return (
        inspect.getsource(guard.install_guard)
        + f"\ninstall_guard({nonce!r}, {config!r})\ndel install_guard\n"
    )


def stub_source(nonce: str, config: dict, seconds: int, cell: str, checks: list[str]) -> str:
    """The hidden cell run after a cell that ran into the time limit (see
    :func:`course.guard.stub_timed_out`); it also shows that the kernel answers again."""
    return (
        inspect.getsource(guard.stub_timed_out)
        + f"\nstub_timed_out({nonce!r}, globals(), {config['trusted']!r}, {seconds!r}, "
        f"{cell!r}, {checks!r})\ndel stub_timed_out\n"
    )


def checked_exercises(source: str) -> list[str]:
    """The ids of the exercises a cell checks: its top-level calls ``check("<id>", ...)``."""
    try:
        tree = parse(TransformerManager().transform_cell(source))
    except SyntaxError:
        return []
    calls = [node.value for node in tree.body if isinstance(node, ast.Expr)]
    return [
        call.args[0].value
        for call in calls
        if isinstance(call, ast.Call)
        and isinstance(call.func, ast.Name)
        and call.func.id == "check"
        and call.args
        and isinstance(call.args[0], ast.Constant)
        and isinstance(call.args[0].value, str)
    ]


def grading_source(nonce: str, module: str, exercise: str, config: dict) -> str:
    """The source of the grading cell of one exercise."""
    return (
        inspect.getsource(guard.check_exercise)
        + f"\ncheck_exercise({nonce!r}, {module!r}, {exercise!r}, globals(), "
        f"{set(config['fresh'])!r}, {config['library']!r}, {config['trusted']!r})"
        + "\ndel check_exercise\n"
    )


def cell_name(nb: nbformat.NotebookNode, index: int) -> str:
    """How a report names a cell: ``cell 7 (`check("rodrigues", rodrigues)`)``."""
    first = (nb.cells[index].source.strip().splitlines() or [""])[0]
    return f"cell {index + 1} (`{first[:60]}`)"


def stdout(cell: nbformat.NotebookNode) -> str:
    """What a cell that ran wrote to its standard output."""
    return "".join(
        output.get("text", "")
        for output in cell.get("outputs", [])
        if output.get("output_type") == "stream" and output.get("name") == "stdout"
    )


def verdict_lines(cell: nbformat.NotebookNode, nonce: str) -> list[str]:
    """What follows the nonce on each line of a cell's standard output that starts with it."""
    prefix = nonce + " "
    return [line[len(prefix) :] for line in stdout(cell).splitlines() if line.startswith(prefix)]


@dataclass
class Execution:
    """What running a notebook and its grading cells produced, over one or more kernels."""

    errors: dict[int, str] = field(default_factory=dict)  # notebook cell index -> "Name: msg"
    # exercise id -> (the verdict lines of its grading cell, that cell's error if any)
    checks: dict[str, tuple[list[str], str | None]] = field(default_factory=dict)
    killed: dict[int, str] = field(default_factory=dict)  # cell index -> how it killed the kernel
    died: dict[str, str] = field(default_factory=dict)  # exercise id -> how its check did
    outputs: dict[int, str] = field(default_factory=dict)  # notebook cell index -> its stdout
    # the name of a notebook's function that ran into the time limit -> the cell it ran in
    timed_out: dict[str, int] = field(default_factory=dict)
    failure: str | None = None  # why execution stopped before every exercise was checked
    kernels: int = 0  # how many kernels were started


def kernel_env(fast: bool, threads: int | None = None, tmp: str | None = None) -> dict[str, str]:
    """The kernel's environment: the grader's own, fast mode (or not), matplotlib's Agg.

    PYTHONPATH is passed on with its folders made absolute, since the kernel runs elsewhere;
    ``threads`` sets OMP_NUM_THREADS unless the grader's environment sets it; ``tmp`` (the
    kernel's folder) becomes TMPDIR, so that temporary files go with it, while PyTorch's compile
    cache stays where every kernel shares it.
    """
    path = [
        os.path.abspath(folder)
        for folder in os.environ.get("PYTHONPATH", "").split(os.pathsep)
        if folder
    ]
    env = dict(
        os.environ,
        AVATAR_FAST="1" if fast else "0",
        MPLBACKEND="Agg",
        # OpenMP threads that sleep while they wait: spinning ones slow kernels side by side
        OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
        PYTHONPATH=os.pathsep.join(path),
        PYDEVD_DISABLE_FILE_VALIDATION="1",
    )
    if threads and "OMP_NUM_THREADS" not in os.environ:
        env["OMP_NUM_THREADS"] = str(threads)
    if tmp:
        env.setdefault(
            "TORCHINDUCTOR_CACHE_DIR",
            os.path.join(tempfile.gettempdir(), "torchinductor_" + getpass.getuser()),
        )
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


def _session(
    nb: nbformat.NotebookNode,
    run: Execution,
    module: str,
    todo: list[str],
    config: dict,
    timeout: int,
    fast: bool,
    threads: int | None,
    forks=None,
    fork_seconds: int = 0,
) -> tuple[str, object, str] | None:
    """Run ``nb`` (less the killed cells) and the checks of ``todo`` in one fresh kernel, in an
    empty temporary folder removed afterwards; in the first kernel, the hidden cells
    ``forks(index, nonce)`` before each cell (see :mod:`course.forked`), each given
    ``fork_seconds``.

    Records into ``run``; returns None if every cell ran, else what stopped the kernel:
    ("cell", index, how) or ("check", exercise, how), where how says it died or hung.
    """
    nonce, nb = secrets.token_hex(16), copy.deepcopy(nb)  # a nonce per kernel
    first_grading = len(nb.cells)
    nb.cells += [
        nbformat.v4.new_code_cell(grading_source(nonce, module, name, config)) for name in todo
    ]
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
        nb,
        timeout=timeout,
        kernel_name="python3",
        allow_errors=True,
        log=_LOG,
        extra_arguments=["--IPKernelApp.log_level=ERROR"],  # no warnings about TCP
        interrupt_on_timeout=True,
        on_cell_executed=record,
        error_on_timeout={
            "ename": TIMEOUT_ERROR,
            "traceback": [],
            "evalue": f"ran longer than {timeout} s and was interrupted",
        },
    )

    def hidden(source: str, seconds: int) -> tuple[str | None, list[str]]:
        """Run a cell the notebook does not see; its error ("Name: message") if any, and the
        lines it wrote after the nonce."""
        probe.clear()
        client.timeout = seconds
        cell = nbformat.v4.new_code_cell(source)
        client.execute_cell(cell, hidden_index, store_history=False)
        client.timeout = timeout
        return probe.get("error"), verdict_lines(cell, nonce)

    run.kernels += 1
    for cells in (run.errors, run.outputs, run.timed_out):
        cells.clear()  # only the last kernel's run of the cells counts
    with (
        tempfile.TemporaryDirectory(prefix="course-grade-") as workdir,
        client.setup_kernel(env=kernel_env(fast, threads, workdir), cwd=workdir),
    ):
        error, _ = hidden(guard_source(nonce, config), max(timeout, 60))
        if error:
            raise RuntimeError(f"the grader's guard failed in the kernel ({error})")
        for index, cell in enumerate(nb.cells[:hidden_index]):
            name = todo[index - first_grading] if index >= first_grading else None
            if name is None and (index in run.killed or cell.cell_type != "code"):
                continue
            stop = ("check", name) if name else ("cell", index)
            for source in forks(index, nonce) if forks and not name and run.kernels == 1 else []:
                error, _ = hidden(source, fork_seconds)
                if error:
                    raise RuntimeError(f"the grader's fork before cell {index} failed ({error})")
            try:
                client.execute_cell(cell, index, store_history=name is None)
            except Exception as error:  # DeadKernelError, or the kernel's channels broke
                how = (
                    "died" + _how_it_died(client)
                    if isinstance(error, DeadKernelError)
                    else f"stopped answering ({type(error).__name__}: {error})"
                )
                return stop + (how,)
            error = run.errors.pop(index, None) if name else run.errors.get(index)
            if name:
                run.checks[name] = verdict_lines(cell, nonce), error
            else:
                run.outputs[index] = stdout(cell)
            if not (error or "").startswith(TIMEOUT_ERROR + ":"):
                continue
            where = f"the grader's check of {name}" if name else cell_name(nb, index)
            checks = [name] if name else checked_exercises(cell.source)
            error, stubbed = hidden(
                stub_source(nonce, config, timeout, where, checks), _PROBE_TIMEOUT
            )
            if (error or "").startswith(TIMEOUT_ERROR + ":"):
                return stop + (f"did not stop when interrupted after {timeout} s",)
            if stubbed and not name:
                run.timed_out.setdefault(stubbed[0], index)
    return None


MAX_KERNELS = 6  # a notebook whose cells keep killing the kernel is given up after this many


def execute(
    nb: nbformat.NotebookNode,
    module: str,
    exercises: list[str],
    timeout: int,
    fast: bool,
    config: dict | None = None,
    threads: int | None = None,
    forks=None,
    fork_seconds: int = 0,
) -> Execution:
    """Run a copy of ``nb``, then a grading cell per exercise, in fresh kernels; never raises.

    A cell that kills the kernel, or hangs past the interrupt, is left out and the notebook run
    again in a fresh kernel; a check that does so scores zero and the remaining checks go on in
    a fresh kernel, so that every other exercise keeps its own score. ``forks`` and
    ``fork_seconds``: see :func:`_session`.
    """
    run, todo = Execution(), list(exercises)
    config = config or guard_config(module, 0)
    while todo:
        if run.kernels == MAX_KERNELS:
            run.failure = f"gave up after {MAX_KERNELS} kernels died or hung"
            break
        try:
            stop = _session(
                nb, run, module, todo, config, timeout, fast, threads, forks, fork_seconds
            )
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
