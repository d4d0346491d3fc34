"""Training on 2 ranks (torchrun, gloo on 127.0.0.1, one thread each) against 1 process with the
full batch: gDNA's coarse stage on 4 world scans (tests/ddp_worker.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from avatarlib.discriminator import minibatch_stddev
from avatarlib.distributed import ONE, Ranks

# 2 ranks' sums run in another order than 1 process's: tolerances that hold on any CPU path
pytestmark = pytest.mark.float_compare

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
    assert [Ranks(r, 2).shard(4).tolist() for r in (0, 1)] == [[0, 1], [2, 3]]
    assert ONE.shard(3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="a batch of 3 does not split over 2 ranks"):
        Ranks(1, 2).shard(3)


def test_shards_keep_the_discriminators_minibatch_groups_whole():
    # minibatch_stddev(x, 4) on 8 items groups (0, 2, 4, 6) and (1, 3, 5, 7)
    x = torch.randn(8, 5, 2, 2)
    whole = minibatch_stddev(x, 4)[:, -1, 0, 0]
    for r in (0, 1):
        mine = Ranks(r, 2).shard(8, group=4)
        assert sorted(mine.tolist()) == ([0, 2, 4, 6], [1, 3, 5, 7])[r]
        torch.testing.assert_close(minibatch_stddev(x[mine], 4)[:, -1, 0, 0], whole[mine])
    # a contiguous half would mix the groups, and change what the discriminator sees
    half = minibatch_stddev(x[:4], 4)[:, -1, 0, 0]
    assert not torch.allclose(half, whole[:4])
    with pytest.raises(ValueError, match="in whole groups of 4: choose a batch that is a multi"):
        Ranks(0, 2).shard(4, group=4)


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


def runs_on_1_and_2_ranks(mode: str, tmp_path) -> tuple[dict, dict, dict]:
    """What the worker's ``mode`` wrote: trained on 1 process with the full batch, on 2 ranks,
    and on 2 ranks with rank 1 killed at step 13 and the run resumed from the last save
    (step 10, written by rank 0 alone)."""
    launch(mode, "--out", tmp_path / "one.pt", ranks=0)
    launch(mode, "--out", tmp_path / "two.pt", "--checkpoint", tmp_path / "two.ckpt")
    died = launch(
        mode, "--out", tmp_path / "resumed.pt", "--checkpoint", tmp_path / "r.ckpt",
        "--die-at", 13, check=False,
    )  # fmt: skip
    assert died.returncode != 0 and not (tmp_path / "resumed.pt").exists()
    assert load(tmp_path / "r.ckpt")["step"] == 10
    launch(mode, "--out", tmp_path / "resumed.pt", "--checkpoint", tmp_path / "r.ckpt")
    return tuple(load(tmp_path / f) for f in ("one.pt", "two.pt", "resumed.pt"))


def assert_same_runs(one, two, resumed, parts, atol: float, loss: str) -> None:
    """2 ranks' weights within ``atol`` of 1 process's, the resumed run's bit-identical to the
    uninterrupted one's; their logged ``loss`` (the ranks' mean) likewise."""
    for part in parts:
        for name, value in one[part].items():
            torch.testing.assert_close(two[part][name], value, rtol=0, atol=atol, msg=name)
            assert torch.equal(resumed[part][name], two[part][name]), name
    history = [run["history"] for run in (one, two, resumed)]
    losses = [h[loss] if isinstance(h, dict) else [e[loss] for e in h] for h in history]
    assert len(losses[0]) == 20
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-4, atol=0)
    assert losses[2] == losses[1]


def test_20_coarse_steps_on_2_ranks_equal_20_on_1_and_a_killed_rank_resumes_bit_identically(
    tmp_path,
):
    runs = runs_on_1_and_2_ranks("coarse", tmp_path)
    # 20 Adam steps at lr 3e-3: 2 ranks sum the gradient in another order than 1;
    # measured apart by at most 1.8e-5, under 1 % of one step's size
    assert_same_runs(*runs, ("model", "codes"), atol=1e-4, loss="loss")


def test_20_detail_steps_on_2_ranks_equal_20_on_1_and_a_killed_rank_resumes_bit_identically(
    tmp_path,
):
    # the GAN: two optimisers, R1 (every 4 steps), the discriminator's minibatch groups
    # spanning a shard, and images covering unequal numbers of pixels. In float64: in float32
    # 20 GAN steps turn the two orders of summation's last-bit difference into 4e-3 (measured
    # on two machines, and on one between AVX2 and scalar kernels); in float64 they stay
    # within 6e-14 (measured, both kernels). Contiguous shards (groups mixed) move them 0.60,
    # the normal loss as a mean per rank 0.63
    runs = runs_on_1_and_2_ranks("detail", tmp_path)
    assert_same_runs(*runs, ("field", "codes", "discriminator"), atol=1e-9, loss="normal")
    assert any("r1" in h for h in runs[0]["history"][1:])


def test_20_ag3d_steps_on_2_ranks_equal_20_on_1_and_a_killed_rank_resumes_bit_identically(
    tmp_path,
):
    # four discriminators with their minibatch groups and R1, the eikonal term over unequal
    # numbers of samples, each image's ray samples, the EMA. In float64: in float32 the two
    # orders of summation drift apart after 16 GAN steps (by 7e-3 at step 20, measured),
    # in float64 they stay within 2e-14 (measured)
    runs = runs_on_1_and_2_ranks("ag3d", tmp_path)
    assert_same_runs(*runs, ("model", "ema", "disc"), atol=1e-9, loss="loss_d")


def test_a_rank_that_draws_its_own_random_numbers_is_caught_at_the_first_save(tmp_path):
    out = launch(
        "coarse", "--out", tmp_path / "x.pt", "--checkpoint", tmp_path / "x.ckpt", "--diverge",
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
    assert "ag3d-measure runs in one process; the commands that train on several ranks" in err
    assert "under torchrun are train, detail, ag3d" in err


def test_the_batch_of_a_training_command_is_an_option():
    # AG3D's batch of 4 is one discriminator group: 2 ranks need --batch 8
    from pipeline import ag3d, detail
    from pipeline.__main__ import _recipe, build_parser

    args = build_parser().parse_args(["ag3d", "--batch", "8", "--steps", "3"])
    assert (_recipe(ag3d.RECIPE, args).batch, _recipe(ag3d.RECIPE, args).steps) == (8, 3)
    assert ag3d.RECIPE.batch == 4
    args = build_parser().parse_args(["detail"])
    assert _recipe(detail.RECIPE, args) == detail.RECIPE
