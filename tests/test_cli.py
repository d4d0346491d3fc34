"""The command line: help works, bad arguments get one line and exit status 2."""

import subprocess
import sys

import pytest


def run(*args, cache):
    return subprocess.run(
        [sys.executable, "-m", "data_synth", "--cache", str(cache), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_help(tmp_path):
    out = run("--help", cache=tmp_path)
    assert out.returncode == 0 and "scans" in out.stdout and "world" in out.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["scans", "--subjects", "0"],
        ["scans", "--subjects", "many"],
        ["scans", "--near", "-5"],
        ["scans", "--poses", "moonwalk"],
        ["world", "--frames", "0"],
        ["teleport"],
        [],
    ],
)
def test_bad_arguments_one_line_exit_2(tmp_path, args):
    out = run(*args, cache=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in out.stderr, out.stderr


@pytest.mark.slow
def test_body_file_loads(tmp_path):
    out = run("body", "--out", str(tmp_path / "SMPL_NEUTRAL.pkl"), cache=tmp_path)
    assert out.returncode == 0, out.stderr
    from avatarlib import BodyModel

    assert BodyModel.from_file(str(tmp_path / "SMPL_NEUTRAL.pkl")).num_joints == 24


@pytest.mark.slow
def test_scans_command(tmp_path):
    out = run(
        "scans", "--subjects", "1", "--near", "100", "--box", "10", "--workers", "1", cache=tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert len(list((tmp_path / "scans").iterdir())) == 1


@pytest.mark.slow
def test_images_command(tmp_path):
    out = run(
        "images", "--subjects", "1", "--views", "2", "--out", str(tmp_path / "out"), cache=tmp_path
    )
    assert out.returncode == 0, out.stderr
    import imageio.v2 as imageio

    sheet = imageio.imread(tmp_path / "out" / "images.png")
    assert sheet.shape == (2 * 2 * 128, 128, 3)  # 2 views x (RGB over normals)
    assert len(list((tmp_path / "images").iterdir())) == 1


def test_ag3d_arms_refuses_a_seed_without_an_arm_and_an_unknown_arm(capsys):
    from pipeline.__main__ import main

    assert main(["ag3d-arms", "--seed", "1"]) == 2
    assert "--seed needs --arm" in capsys.readouterr().err
    assert main(["ag3d-arms", "--arm", "both"]) == 2
    assert "arm: expected one of ['control', 'separate', 'summed', 'summed_r1']" in (
        capsys.readouterr().err
    )
