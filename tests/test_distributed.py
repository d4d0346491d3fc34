"""Training on 2 ranks (torchrun, gloo on 127.0.0.1, one thread each) against 1 process with the
full batch: gDNA's coarse stage on 4 world scans (tests/ddp_worker.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from avatarlib.distributed import ONE, Ranks

WORKER = os.path.join(os.path.dirname(__file__), "ddp_worker.py")


def launch(*args, ranks: int = 2, check: bool = True) -> subprocess.CompletedProcess:
    """The worker under torchrun with ``ranks`` processes (0: plain python, no torchrun)."""
    launcher = [sys.executable]
    if ranks:
        launcher += ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    out = subprocess.run(
        [*launcher, WORKER, *map(str, args)], env=env, capture_output=True, text=True, timeout=900
    )
    if check and out.returncode:
        pytest.fail(f"{' '.join(map(str, args))} on {ranks} ranks failed:\n{out.stderr[-3000:]}")
    return out


def load(path):
    return torch.load(path, weights_only=False)


def test_shards_split_a_batch_evenly_or_say_why():
    assert [Ranks(r, 2).shard(4) for r in (0, 1)] == [slice(0, 2), slice(2, 4)]
    assert ONE.shard(3) == slice(0, 3)
    with pytest.raises(ValueError, match="a batch of 3 does not split over 2 ranks"):
        Ranks(1, 2).shard(3)


def test_the_averaged_gradient_of_2_ranks_is_the_full_batch_gradient(tmp_path):
    # step 3: the first with the search's BCE, the bootstrapping and the warp all in the loss
    launch("grad", "--out", tmp_path / "one.pt", ranks=0)
    launch("grad", "--out", tmp_path / "two.pt")
    one, two = load(tmp_path / "one.pt"), load(tmp_path / "two.pt")
    assert one.keys() == two.keys() and len(one) > 40
    for name, grad in one.items():
        torch.testing.assert_close(two[name], grad, rtol=1e-5, atol=1e-7, msg=name)
    # and the gradient is not trivially alike: half the batch alone gives another one
    assert any(not torch.allclose(g, g * 0) for g in one.values())


def test_20_steps_on_2_ranks_equal_20_on_1_and_a_killed_rank_resumes_bit_identically(tmp_path):
    launch("train", "--out", tmp_path / "one.pt", ranks=0)
    launch("train", "--out", tmp_path / "two.pt", "--checkpoint", tmp_path / "two.ckpt")
    # rank 1 dies at step 13; the last save was at step 10, written by rank 0 alone
    died = launch(
        "train", "--out", tmp_path / "resumed.pt", "--checkpoint", tmp_path / "r.ckpt",
        "--die-at", 13, check=False,
    )  # fmt: skip
    assert died.returncode != 0 and not (tmp_path / "resumed.pt").exists()
    assert load(tmp_path / "r.ckpt")["step"] == 10
    launch("train", "--out", tmp_path / "resumed.pt", "--checkpoint", tmp_path / "r.ckpt")
    one, two, resumed = (load(tmp_path / f) for f in ("one.pt", "two.pt", "resumed.pt"))
    for part in ("model", "codes"):
        for name, value in one[part].items():
            # 20 Adam steps at lr 3e-3: 2 ranks sum the gradient in another order than 1;
            # measured apart by at most 1.8e-5, under 1 % of one step's size
            torch.testing.assert_close(two[part][name], value, rtol=0, atol=1e-4, msg=name)
            assert torch.equal(resumed[part][name], two[part][name]), name
    losses = [[h["loss"] for h in run["history"]] for run in (one, two, resumed)]
    assert len(losses[0]) == 20
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-4, atol=0)  # the ranks' mean
    assert losses[2] == losses[1]


def test_a_rank_that_draws_its_own_random_numbers_is_caught_at_the_first_save(tmp_path):
    out = launch(
        "train", "--out", tmp_path / "x.pt", "--checkpoint", tmp_path / "x.ckpt", "--diverge",
        check=False,
    )  # fmt: skip
    assert out.returncode != 0
    assert "the random stream at step 5 differs between the ranks" in out.stderr
    assert not (tmp_path / "x.ckpt").exists()


def test_the_commands_that_run_in_one_process_refuse_torchrun(monkeypatch, capsys):
    from pipeline.__main__ import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["ag3d-measure"]) == 2
    err = capsys.readouterr().err
    assert "ag3d-measure runs in one process; under torchrun only train trains" in err
