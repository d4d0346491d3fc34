"""distributed: gDNA's coarse stage (4 scans x 562 points a step, as the gdna benchmark) trained
on 2 ranks x 1 thread (torchrun, gloo) against 1 process x 2 threads: steps per second.

Each run is this module started as a worker (``--worker``), plain or under torchrun; it times
``2 + 2 repeats`` steps and 2 steps of ``train_coarse``, and their difference leaves out the
start (the process group, the first, slower step). The worker prints its seconds a step."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

STEPS = 10  # timed steps a run, after 2 untimed


def _worker() -> None:
    import torch

    from avatarlib import distributed
    from avatarlib.gdna.coarse import train_coarse
    from avatarlib.gdna.latent_codes import LatentCodes
    from data_synth.body import stick_figure_body
    from data_synth.skeleton import DA_POSE
    from data_synth.subject import load_population
    from pipeline import coarse

    from .gdna import timed_recipe

    ranks = distributed.init_from_env()
    with ranks.main_first():
        scans = load_population(16)
    body = stick_figure_body()

    def seconds(steps):
        recipe = timed_recipe(steps)
        model, codes = coarse.build(body), LatentCodes(len(scans), coarse.CODE_DIM)
        ranks.barrier()
        start = time.perf_counter()
        train_coarse(model, codes, scans, body, torch.as_tensor(DA_POSE), recipe, progress=False)
        return time.perf_counter() - start

    step_s = (seconds(2 + STEPS) - seconds(2)) / STEPS
    if ranks.main:
        print(json.dumps({"step_s": step_s, "threads": torch.get_num_threads()}))
    distributed.shutdown()


def _launch(ranks: int, threads: int) -> dict:
    launcher = [sys.executable]
    if ranks > 1:
        launcher += ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "GLOO_SOCKET_IFNAME": "lo"}
    out = subprocess.run(
        [*launcher, "-m", "benchmarks.distributed", "--worker"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> dict:
    return {"1 process x 2 threads": _launch(1, 2), "2 ranks x 1 thread": _launch(2, 1)}


def report(r: dict) -> None:
    one, two = (r[k]["step_s"] for k in ("1 process x 2 threads", "2 ranks x 1 thread"))
    print(
        f"distributed  coarse step, 4 scans: 1 process x 2 threads {1 / one:.2f} steps/s, "
        f"2 ranks x 1 thread {1 / two:.2f} steps/s; ratio {one / two:.2f}"
    )


if __name__ == "__main__" and "--worker" in sys.argv:
    _worker()
