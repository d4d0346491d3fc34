"""Killed at a random moment and restarted, training and data generation lose nothing.

Each run is a separate process killed with SIGKILL (no clean-up code runs) at a random moment,
then started again; its result must equal, bit for bit, that of a run never interrupted. The
moment is drawn anew each time and printed in the failure message, so a failure can be
replayed with ``KILL_AT``.
"""
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

TRAIN = """
import sys, time, torch
from torch import nn
from avatarlib.training import fit
torch.set_num_threads(1)
torch.manual_seed(0)
net = nn.Sequential(nn.Linear(3, 64), nn.Softplus(), nn.Linear(64, 1))
opt = torch.optim.Adam(net.parameters(), 1e-3)

def loss_fn(step):
    time.sleep(0.002)                      # a few seconds in all: room for a random kill
    x = torch.rand(256, 3)
    return ((net(x)[:, 0] - x.sum(-1).sin()) ** 2).mean(), {}

fit(net, opt, loss_fn, 1500, checkpoint=sys.argv[1], every=25, progress=False)
torch.save(net.state_dict(), sys.argv[2])
"""

SCANS = """
import sys
from data_synth.scans import scan_set
scan_set(10, seed=11, n_near=3000, n_box=500, n_surface=500, cache_dir=sys.argv[1], workers=2)
"""


def _run(code: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env, cwd=ROOT,
                            start_new_session=True, stderr=subprocess.PIPE)


def _finish(process: subprocess.Popen) -> None:
    _, err = process.communicate(timeout=600)
    assert process.returncode == 0, err.decode()[-2000:]


def _kill_at_random(process: subprocess.Popen, started, high: float) -> float:
    """SIGKILL the process and its workers a random delay (up to ``high`` s) after
    ``started()`` first holds (the run has written something); returns the delay."""
    while not started():
        assert process.poll() is None, process.communicate()[1].decode()[-2000:]
        time.sleep(0.05)
    delay = float(os.environ.get("KILL_AT", random.uniform(0, high)))
    time.sleep(delay)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, f"the run ended before the kill at {delay} s"
    return delay


def test_training_killed_at_a_random_moment_resumes_to_the_same_weights(tmp_path):
    straight = _run(TRAIN, str(tmp_path / "straight.pt"), str(tmp_path / "straight_net.pt"))
    _finish(straight)
    killed = _run(TRAIN, str(tmp_path / "run.pt"), str(tmp_path / "net.pt"))
    delay = _kill_at_random(killed, (tmp_path / "run.pt").exists, 2.0)
    _finish(_run(TRAIN, str(tmp_path / "run.pt"), str(tmp_path / "net.pt")))
    a = torch.load(tmp_path / "straight_net.pt")
    b = torch.load(tmp_path / "net.pt")
    for name in a:
        assert torch.equal(a[name], b[name]), f"{name} differs after a kill at {delay:.2f} s"


def test_scan_generation_killed_at_a_random_moment_resumes_to_the_same_scans(tmp_path):
    from data_synth.scans import scan_set
    folder = tmp_path / "killed"
    killed = _run(SCANS, str(folder))
    delay = _kill_at_random(killed, lambda: len(list(folder.rglob("*.npz"))) > 0, 1.5)
    done = len([p for p in folder.rglob("*.npz") if ".tmp" not in p.name])
    assert done < 10, f"all scans were written before the kill at {delay:.2f} s"
    _finish(_run(SCANS, str(folder)))
    _finish(_run(SCANS, str(tmp_path / "fresh")))          # the uninterrupted run
    for run in (folder, tmp_path / "fresh"):
        assert len([p for p in run.rglob("*.npz") if ".tmp" not in p.name]) == 10
    options = dict(seed=11, n_near=3000, n_box=500, n_surface=500, workers=1)
    resumed = scan_set(10, cache_dir=str(folder), **options)        # both read from the cache
    fresh = scan_set(10, cache_dir=str(tmp_path / "fresh"), **options)
    for a, b in zip(resumed, fresh):
        for name in a:
            assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), \
                f"{name} differs after a kill at {delay:.2f} s ({done} scans were written)"
