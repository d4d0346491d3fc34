"""Killed at a random moment and restarted, training and data generation lose nothing.

Training (every chapter's ``fit``, and chapter 6's GAN loop) and scan generation. Each run is a
separate process killed with SIGKILL (no clean-up code runs) at a random moment,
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

AG3D_TRAIN = """
import sys, numpy as np, torch
from avatarlib.ag3d.model import AG3D, AG3DConfig
from avatarlib.ag3d.discriminator import AG3DDiscriminator
from avatarlib.ag3d.training import AG3DRecipe, ImageData, train_ag3d
from avatarlib.body.lbs import relative_bones
from data_synth.body import stick_figure_body
from data_synth.images import world_to_camera
from data_synth.poses import sample_poses
from data_synth.skeleton import DA_POSE
torch.set_num_threads(1)
body = stick_figure_body()
rest = body(torch.zeros(1, body.num_betas), torch.as_tensor(DA_POSE[None], dtype=torch.float32))
poses = torch.as_tensor(sample_poses(np.random.default_rng(0), 2), dtype=torch.float32)
bones = relative_bones(body(torch.zeros(2, body.num_betas), poses).bones, rest.bones)
cameras = torch.stack([world_to_camera(0.3, 0.05), world_to_camera(2.5, -0.05)])
g = torch.Generator().manual_seed(4)
data = ImageData(torch.rand(2, 3, 32, 32, generator=g), torch.rand(2, 3, 16, 16, generator=g),
                 bones, cameras, torch.randn(2, 5, generator=g), torch.zeros(2, 2))
torch.manual_seed(0)
config = AG3DConfig(channels=8, plane_resolution=16, features=8, resolution=16, focal=32.0,
                    coarse=16, fine=16)
model = AG3D(rest.vertices[0], body.faces, body.weights, config)
disc = AG3DDiscriminator(16, 5, 16, channels=(8, 8, 8))
ema, history = train_ag3d(model, disc, data, AG3DRecipe(steps=20, batch=2, every=1, r1_every=2),
                          sys.argv[1])
torch.save({"ema": ema.state_dict(), "disc": disc.state_dict(), "history": history}, sys.argv[2])
"""


def _run(code: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-c", code, *args],
        env=env,
        cwd=ROOT,
        start_new_session=True,
        stderr=subprocess.PIPE,
    )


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


def _straight_and_resumed(code: str, folder: Path, high: float):
    """``code`` (args: its checkpoint, its output) run once through, and once killed at random
    and resumed: the two outputs, and the delay of the kill."""
    _finish(_run(code, str(folder / "straight.pt"), str(folder / "straight_out.pt")))
    killed = _run(code, str(folder / "run.pt"), str(folder / "out.pt"))
    delay = _kill_at_random(killed, (folder / "run.pt").exists, high)
    _finish(_run(code, str(folder / "run.pt"), str(folder / "out.pt")))
    return torch.load(folder / "straight_out.pt"), torch.load(folder / "out.pt"), delay


def test_training_killed_at_a_random_moment_resumes_to_the_same_weights(tmp_path):
    a, b, delay = _straight_and_resumed(TRAIN, tmp_path, 2.0)
    for name in a:
        assert torch.equal(a[name], b[name]), f"{name} differs after a kill at {delay:.2f} s"


def test_gan_training_killed_at_a_random_moment_resumes_to_the_same_models(tmp_path):
    """Chapter 6's loop: generator, discriminator, EMA, both optimisers and the noise."""
    a, b, delay = _straight_and_resumed(AG3D_TRAIN, tmp_path, 2.0)
    for part in ("ema", "disc"):
        for name in a[part]:
            assert torch.equal(a[part][name], b[part][name]), (
                f"{part}.{name} differs after a kill at {delay:.2f} s"
            )
    losses = ("loss_g", "loss_d", "r1", "beta")
    assert [a["history"][k] for k in losses] == [b["history"][k] for k in losses]


def test_scan_generation_killed_at_a_random_moment_resumes_to_the_same_scans(tmp_path):
    from data_synth.scans import scan_set

    folder = tmp_path / "killed"
    killed = _run(SCANS, str(folder))
    delay = _kill_at_random(killed, lambda: len(list(folder.rglob("*.npz"))) > 0, 1.5)
    done = len([p for p in folder.rglob("*.npz") if ".tmp" not in p.name])
    assert done < 10, f"all scans were written before the kill at {delay:.2f} s"
    _finish(_run(SCANS, str(folder)))
    _finish(_run(SCANS, str(tmp_path / "fresh")))  # the uninterrupted run
    for run in (folder, tmp_path / "fresh"):
        assert len([p for p in run.rglob("*.npz") if ".tmp" not in p.name]) == 10
    options = dict(seed=11, n_near=3000, n_box=500, n_surface=500, workers=1)
    resumed = scan_set(10, cache_dir=str(folder), **options)  # both read from the cache
    fresh = scan_set(10, cache_dir=str(tmp_path / "fresh"), **options)
    for a, b in zip(resumed, fresh):
        for name in a:
            assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), (
                f"{name} differs after a kill at {delay:.2f} s ({done} scans were written)"
            )
