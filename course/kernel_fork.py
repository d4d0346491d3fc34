"""What runs in a guarded kernel when :mod:`course.forked` forks it: the standard library only,
so that importing it costs the kernel nothing."""

import json
import os
import signal
import sys
import time
from pathlib import Path


def run_rest(job_path: str) -> None:
    """In the kernel: fork; the child runs the job's cells (``job_path``, JSON: ``cells``, a
    list of {source, history}; ``result``, where to write [{stdout, error}] per cell) and exits,
    while this process waits for it, at most ``seconds``, then carries on with its own cells.

    Runs from the course's folder, so the guard lets it fork (the notebook's code may not).
    """
    job = json.loads(Path(job_path).read_text())
    pid = os.fork()
    if pid == 0:
        _child(job)  # never returns
    deadline = time.monotonic() + job["seconds"]
    while not os.waitpid(pid, os.WNOHANG)[0]:
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return
        time.sleep(0.05)


def _child(job: dict) -> None:
    """The forked kernel's work: run the cells, write what each printed and raised, exit."""
    status = 1
    try:
        import torch
        from IPython import get_ipython

        torch.set_num_threads(1)  # GNU OpenMP's thread pool hangs a forked child
        shell = get_ipython()
        for part in (shell, shell.displayhook, shell.display_pub, getattr(shell, "kernel", None)):
            session = getattr(part, "session", None)
            if session is not None:  # the parent's sockets: nothing may be sent on them
                session.send = lambda *args, **kwargs: None
        printed = []
        # the streams stay the objects the guard knows; only where they write changes
        sys.stdout.write = lambda text: printed.append(text) or len(text)
        sys.stderr.write = lambda text: len(text)
        sys.stdout.flush = sys.stderr.flush = lambda: None
        results = []
        for cell in job["cells"]:
            printed.clear()
            outcome = shell.run_cell(cell["source"], store_history=cell["history"])
            error = outcome.error_before_exec or outcome.error_in_exec
            results.append(
                {
                    "stdout": "".join(printed),
                    "error": f"{type(error).__name__}: {error}" if error else None,
                }
            )
        partial = job["result"] + ".part"
        Path(partial).write_text(json.dumps(results))
        os.replace(partial, job["result"])
        status = 0
    finally:
        os._exit(status)
