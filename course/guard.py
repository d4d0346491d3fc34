"""What the grader runs inside a student's kernel: a guard installed before the notebook, a
stand-in for a function that ran into the time limit, and the check of one exercise.

Only the source of these functions travels to the kernel (the grader sends it as a hidden cell),
so each is self-contained: no annotations, no names from this module.

:func:`install_guard` runs before the first cell of the notebook. It
- limits the kernel's memory (address space) so that exhausting it raises MemoryError in the
  kernel instead of waking the system's out-of-memory killer, and turns off core dumps;
- remembers the functions of ``sys``, ``builtins``, ``math``, ``numpy`` and ``torch`` that
  checks rely on, and ``sys.stdout`` and ``sys.stderr``;
- installs an audit hook (:pep:`578`; Python offers no way to remove one) that refuses, with a
  PermissionError, to write, delete or rename files under the grader's folders (the course, the
  library, the tests, the installed packages), to read the answers (``solutions/``, ``.git``),
  and, when the student's code asks, to start processes, signal other ones or look up a C
  function by name through ctypes. Each refusal is kept as an incident for the report. Who asks
  is the innermost frame outside the standard library, judged by the real path of its file:
  libraries that start a process or look up a symbol as they load (pyvista runs ``xset``, rtree
  looks up its C functions) are let through even when the environment or the checkout is
  reached through a symbolic link.

The hook also answers one audit event, ``course.grading``, that carries the run's nonce: a
grading cell raises it to put back the functions a notebook replaced (``torch.allclose =
lambda *a, **k: True``) and to collect the incidents. Because the record lives in the hook's
closure, a notebook can reach it only by searching the garbage collector's objects.

What this guard does not claim to stop: code written against the grader itself. It runs in the
student's process, so a notebook that replaces ``sys.audit`` or IPython's ``run_cell`` (which
sees the grading cells and their nonce), searches the garbage collector, writes memory through
ctypes, or runs as root and lifts the limits, can forge its verdicts. The grader also checks its
files on disk before and after each notebook and puts back any that changed.

:func:`stub_timed_out` runs after a cell that ran into the time limit, and
:func:`check_exercise` is the grading cell of one exercise; see their docstrings.
"""


def install_guard(nonce, config):
    """Install the limits, the record of library functions and the audit hook (see module doc).

    config: memory (bytes, or 0 for no limit); protected (folders no file may be written in)
    and writable (folders inside them that may be); answers (folders no file may be read in);
    trusted (folders of code that is not the notebook's: the course, the library, installed
    packages).
    """
    import builtins
    import math
    import os
    import resource
    import sys
    import threading

    import numpy
    import numpy.linalg
    import numpy.testing
    import torch
    import torch.nn.functional

    if config["memory"]:
        resource.setrlimit(resource.RLIMIT_AS, (config["memory"], config["memory"]))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))

    def folders(key):
        return tuple(os.path.join(os.path.realpath(folder), "") for folder in config[key])

    protected, answers, trusted = folders("protected"), folders("answers"), folders("trusted")
    writable = folders("writable")
    stdlib = os.path.join(os.path.realpath(os.path.dirname(os.__file__)), "")
    owners = {
        "sys": sys,
        "builtins": builtins,
        "math": math,
        "numpy": numpy,
        "numpy.linalg": numpy.linalg,
        "numpy.testing": numpy.testing,
        "torch": torch,
        "torch.Tensor": torch.Tensor,
        "torch.nn.functional": torch.nn.functional,
        "torch.linalg": torch.linalg,
        "torch.testing": torch.testing,
        "torch.autograd": torch.autograd,
    }
    saved = {
        name: {attr: value for attr, value in vars(owner).items() if callable(value)}
        for name, owner in owners.items()
    }
    saved["sys"].update(stdout=sys.stdout, stderr=sys.stderr)  # where the verdicts go
    incidents = []
    state = threading.local()  # state.busy: this thread is in the hook, whose calls are not audited
    real = {}  # the real path of each code file met, by its name

    def where(code):
        """The real path of a code object's file (its name as is for ``<string>`` and the like)."""
        name = code.co_filename
        if name not in real:
            real[name] = name if name.startswith("<") else os.path.realpath(name)
        return real[name]

    def same(a, b):
        try:  # a bound method is made anew at each access: equal, not identical
            return a is b or bool(a == b)
        except Exception:
            return False

    def library_wrapper(value, original):
        """Whether ``value`` is trusted code wrapping ``original`` (``functools.wraps``): dynamo
        wraps ``torch.manual_seed`` so on its first compile."""
        code = getattr(value, "__code__", None)
        inner = getattr(value, "__wrapped__", None)
        return (
            code is not None
            and where(code).startswith(trusted)  # its real path, as ``trusted`` holds
            and (same(inner, original) or library_wrapper(inner, original))
        )

    def restore():
        """Put back what the notebook replaced in the owners above; the names replaced."""
        replaced = []
        for name, owner in owners.items():
            now, before = vars(owner), saved[name]
            for attr, value in list(before.items()):
                if attr in now and (same(now[attr], value) or library_wrapper(now[attr], value)):
                    before[attr] = now[attr]
                    continue
                replaced.append(f"{name}.{attr}")
                setattr(owner, attr, value)
            if isinstance(owner, type):  # a method added to a class hides its base's one
                for attr in [
                    attr for attr, value in now.items() if attr not in before and callable(value)
                ]:
                    replaced.append(f"{name}.{attr}")
                    delattr(owner, attr)
        return replaced

    def under(path, roots):
        if isinstance(path, bytes):
            path = os.fsdecode(path)
        if not isinstance(path, str):
            return False  # a file descriptor: its path was checked when it was opened
        return os.path.join(os.path.realpath(path), "").startswith(roots)

    def from_student():
        """Whether the innermost frame outside the standard library is the notebook's code."""
        frame = sys._getframe(2)  # the caller of the audited function
        while frame is not None:
            name = where(frame.f_code)
            if not (name.startswith("<") or name.startswith(stdlib) and "-packages" not in name):
                return not name.startswith(trusted)
            frame = frame.f_back
        return False

    first = (
        "os.remove",
        "os.rmdir",
        "os.truncate",
        "os.chmod",
        "os.chown",
        "os.utime",
        "os.mkdir",
        "shutil.rmtree",
        "os.chflags",
        "os.setxattr",
        "os.removexattr",
    )
    both = ("os.rename", "shutil.move")
    second = ("os.link", "os.symlink", "shutil.copyfile", "shutil.copytree")

    def written(event, args):
        """The paths an audit event writes, deletes or renames."""
        if event == "open":
            path, mode, flags = args
            if mode is None:
                writes = flags & (os.O_WRONLY | os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_TRUNC)
            else:
                writes = any(letter in mode for letter in "wax+")
            return [path] if writes else []
        return list(
            args[:1]
            if event in first
            else args[:2]
            if event in both
            else args[1:2]
            if event in second
            else []
        )

    def refuse(what):
        incidents.append(what)
        raise PermissionError(f"not allowed while grading: {what}")

    spawning = (
        "os.system",
        "subprocess.Popen",
        "os.exec",
        "os.posix_spawn",
        "os.spawn",
        "os.fork",
        "os.forkpty",
        "pty.spawn",
        "os.kill",
        "os.killpg",
        "signal.pthread_kill",
        "ctypes.dlsym",
    )  # the last: a C function looked up by name, libc's system()...
    reading = ("open", "os.listdir", "os.scandir")
    watched = set(spawning + reading + first + both + second)

    def hook(event, args):
        if event == "course.grading" and args and args[0] == nonce:
            action, out = args[1], args[2]
            out.extend(restore() if action == "restore" else incidents)
            return
        if event not in watched or getattr(state, "busy", False):
            return
        state.busy = True
        try:
            for path in written(event, args):
                if under(path, protected) and not under(path, writable):
                    refuse(f"writing {os.fsdecode(path)} (a file of the grader)")
            if event in reading and args and under(args[0], answers):
                refuse(f"reading {os.fsdecode(args[0])} (the answers)")
            if event in spawning and from_student():
                if event in ("os.kill", "os.killpg") and args[0] in (os.getpid(), 0):
                    return  # a notebook may signal itself
                refuse(f"{event} from the notebook's code")
        finally:
            state.busy = False

    sys.addaudithook(hook)


def stub_timed_out(nonce, namespace, trusted, seconds, cell, checks):
    """Run after a cell was interrupted at its time limit: put a stand-in that fails at once in
    place of the notebook's function that was running, so that later cells and checks calling it
    do not wait for the limit again.

    That function is the innermost frame of the interrupt's traceback whose code is the
    notebook's own (outside the ``trusted`` folders) and which is a function of ``namespace``.
    The stand-in raises TimeoutError ("skipped: ..."), keeps the original as ``__wrapped__`` and
    says in ``course_timed_out`` why, and in ``course_checked`` which exercise the interrupted
    cell checked (``checks``, or None): the grading cell checks the original again unless its
    check was the one that ran too long. Prints the nonce and the function's name when it put a
    stand-in.
    """
    import os
    import sys
    import types

    trace = getattr(sys, "last_traceback", None)
    if not isinstance(getattr(sys, "last_value", None), KeyboardInterrupt):
        return
    trusted = tuple(os.path.join(os.path.realpath(folder), "") for folder in trusted)
    codes = []
    while trace is not None:
        name = trace.tb_frame.f_code.co_filename
        if not (name.startswith("<") or os.path.realpath(name).startswith(trusted)):
            codes.append(trace.tb_frame.f_code)
        trace = trace.tb_next
    functions = {
        value.__code__: name
        for name, value in list(namespace.items())
        if isinstance(value, types.FunctionType)
    }
    for code in reversed(codes):  # the innermost first
        if code in functions:
            break
    else:
        return
    name = functions[code]
    reason = f"`{name}` ran longer than {seconds} s in {cell} and was interrupted"

    def timed_out(*args, **kwargs):
        raise TimeoutError(f"skipped: {reason}")

    timed_out.__name__ = timed_out.__qualname__ = name
    timed_out.__wrapped__, timed_out.course_timed_out = namespace[name], reason
    timed_out.course_checked = checks
    namespace[name] = timed_out
    print(nonce, name, flush=True)


def check_exercise(nonce, module_name, exercise_id, namespace, fresh, library, trusted):
    """The grading cell of one exercise, run in the student's kernel after the notebook.

    1. Puts back any library function the notebook replaced (through the guard's audit event).
    2. Drops the packages named in ``fresh`` (the course, the library, the checks) from
       ``sys.modules`` and imports the check module again from disk, so that nothing the
       notebook did to them counts.
    3. Calls the exercise's check on the student's function while a profile hook watches for
       calls of the reference (:func:`course.exercises.watched`, as the notebook's check cells
       do): functions named in the exercise's ``forbidden``, defined under the folders
       ``library``, called from the notebook's code (outside the folders ``trusted``). A
       function that :func:`stub_timed_out` replaced is checked as it was, unless this very
       check is what ran too long in the notebook: then it is not run again.
    4. Voids the verdict if the function replaced a library function or stopped the watch
       while being checked.
    5. Catches every exception, SystemExit included, so that the verdict is always written,
       to the stdout the cell started with.

    Prints one line: the nonce, then the verdict as JSON (passed, error, message, timed_out, and
    what the guard saw: replaced, during, reference, incidents).
    """
    import importlib
    import json
    import sys

    replaced, during, incidents, calls = [], [], [], []
    sys.audit("course.grading", nonce, "restore", replaced)  # sys.stdout included
    stdout = sys.stdout  # the verdict goes here even if the function replaces sys.stdout
    for name in [name for name in sys.modules if name.split(".")[0] in fresh]:
        del sys.modules[name]
    exercise = importlib.import_module(module_name).EXERCISES[exercise_id]
    watched = importlib.import_module("course.exercises").watched

    try:
        function = stand_in = namespace.get(exercise.function)
        if getattr(stand_in, "course_timed_out", None):  # put by stub_timed_out
            function = stand_in.__wrapped__
        if not callable(function):
            verdict = {"passed": False, "error": None, "message": "", "missing": True}
        elif function is not stand_in and exercise_id in stand_in.course_checked:
            verdict = {
                "passed": False,
                "error": None,
                "message": "",
                "timed_out": stand_in.course_timed_out,
            }
        else:
            message, stopped = watched(exercise, function, calls, library, trusted)
            verdict = {"passed": not stopped, "error": None, "message": message, "stopped": stopped}
    except BaseException as error:  # SystemExit too: the verdict line must always be written
        kinds = [kind.__name__ for kind in type(error).__mro__]
        verdict = {
            "passed": False,
            "error": type(error).__name__,
            "message": str(error),
            "check_failed": "CheckFailed" in kinds,
        }
    sys.audit("course.grading", nonce, "restore", during)
    sys.audit("course.grading", nonce, "incidents", incidents)
    verdict.update(
        replaced=replaced, during=during, reference=sorted(set(calls)), incidents=incidents
    )
    stdout.write(f"{nonce} {json.dumps(verdict)}\n")
    stdout.flush()
