"""AMASS clips: rotations against scipy's, resampling against scipy's Slerp, the world's motions
written and read back, SMPL-H's fingers dropped, bad files named in one line."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from avatarlib.body.mocap import (
    Z_UP_TO_Y_UP,
    MotionFileError,
    axis_angle_to_quaternion,
    quaternion_to_axis_angle,
    read_amass,
    resample,
    write_amass,
)
from data_synth.poses import motion


def same_rotations(a, b, atol=1e-7):
    """Axis-angle arrays (..., 3) that are the same rotations (as matrices)."""
    ma = Rotation.from_rotvec(np.reshape(a, (-1, 3))).as_matrix()
    mb = Rotation.from_rotvec(np.reshape(b, (-1, 3))).as_matrix()
    return np.allclose(ma, mb, atol=atol)


def test_quaternions_agree_with_scipy(rng):
    v = rng.normal(size=(200, 3)) * rng.uniform(0, 3, size=(200, 1))
    v[:3] = [[0, 0, 0], [1e-9, 0, 0], [np.pi, 0, 0]]
    q = axis_angle_to_quaternion(v)
    expected = Rotation.from_rotvec(v).as_quat()[:, [3, 0, 1, 2]]  # scipy: (x, y, z, w)
    assert np.allclose(np.abs((q * expected).sum(1)), 1, atol=1e-12)  # equal up to sign
    assert same_rotations(quaternion_to_axis_angle(q), v)
    assert np.allclose(quaternion_to_axis_angle(-q), quaternion_to_axis_angle(q))


def test_resampling_is_scipys_slerp(rng, tmp_path):
    poses = rng.normal(size=(7, 24, 3)) * 0.8
    path = tmp_path / "clip.npz"
    write_amass(path, poses, fps=30, trans=rng.normal(size=(7, 3)), smplh=False, z_up=False)
    clip = read_amass(path, z_up=False)
    slow = resample(clip, 12)
    assert len(slow.poses) == 3 and slow.fps == 12  # 0, 1/12, 2/12 s of a 0.2 s clip
    times = np.arange(7) / 30
    for joint in (0, 5, 23):
        slerp = Slerp(times, Rotation.from_rotvec(poses[:, joint]))
        expected = slerp(np.arange(3) / 12).as_rotvec()
        assert same_rotations(slow.poses[:, joint], expected), joint
    assert np.allclose(slow.trans[:, 0], np.interp(np.arange(3) / 12, times, clip.trans[:, 0]))
    assert "resampled from 30 to 12" in slow.notes[-1]


def test_the_worlds_walk_round_trips_through_an_amass_file(tmp_path):
    walk = motion("walk", 30)
    path = tmp_path / "walk.npz"
    write_amass(path, walk, fps=30)
    raw = np.load(path)
    assert raw["poses"].shape == (30, 156) and float(raw["mocap_framerate"]) == 30
    # in the file, AMASS's z-up world: the root turned by +90 degrees about x
    turned = Rotation.from_matrix(Z_UP_TO_Y_UP.T) * Rotation.from_rotvec(walk[:, 0])
    assert same_rotations(raw["poses"][:, :3], turned.as_rotvec())
    assert not raw["poses"][:, 66:].any()  # the fingers at rest
    clip = read_amass(path)
    assert clip.poses.shape == (30, 24, 3) and clip.fps == 30
    assert same_rotations(clip.poses, walk)
    assert any("finger joints dropped" in note for note in clip.notes)
    assert any("z-up" in note for note in clip.notes)


def test_smpl_layout_and_a_standing_amass_root(tmp_path):
    poses = np.zeros((2, 72))
    path = tmp_path / "smpl.npz"
    np.savez(path, poses=poses, trans=np.array([[0, 0, 1.0]] * 2), mocap_framerate=60.0)
    clip = read_amass(path)
    # standing in AMASS's z-up world is a root turned by -90 degrees about x in SMPL's y-up one
    assert same_rotations(clip.poses[:, 0], [[-np.pi / 2, 0, 0]] * 2)
    assert np.allclose(clip.trans, [[0, 1.0, 0]] * 2)  # up is up
    assert not any("finger" in note for note in clip.notes)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"trans": np.zeros((2, 3)), "mocap_framerate": 30.0}, "no 'poses' field"),
        ({"poses": np.zeros((2, 70)), "mocap_framerate": 30.0}, r"poses is \(2, 70\)"),
        ({"poses": np.full((2, 72), np.nan), "mocap_framerate": 30.0}, "poses holds NaN"),
        ({"poses": np.zeros((2, 72)), "mocap_framerate": 0.0}, "mocap_framerate is 0"),
        (
            {"poses": np.zeros((2, 72)), "trans": np.zeros((3, 3)), "mocap_framerate": 30.0},
            r"trans is \(3, 3\)",
        ),  # fmt: skip
        ({"poses": np.zeros((0, 72)), "mocap_framerate": 30.0}, "no frames"),
    ],
)
def test_bad_files_are_named_with_their_field(tmp_path, fields, message):
    path = tmp_path / "bad.npz"
    np.savez(path, **fields)
    with pytest.raises(MotionFileError, match=message) as error:
        read_amass(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_a_file_that_is_not_npz(tmp_path):
    path = tmp_path / "clip.npz"
    path.write_text("not a zip")
    with pytest.raises(MotionFileError, match="not a readable .npz"):
        read_amass(path)


@pytest.mark.slow
def test_an_exported_world_motion_drives_the_main_job(tmp_path):
    import subprocess
    import sys

    import torch

    from pipeline.job import _motion

    clips = tmp_path / "amass"
    done = subprocess.run(
        [sys.executable, "-m", "data_synth", "export", "--format", "amass", str(clips)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    poses, name, notes = _motion(str(clips / "walk.npz"), 12)
    assert name == "walk" and poses.shape == (12, 24, 3) and poses.dtype == torch.float32
    # 8 frames a second of a walk cycle a second: frame k is the world's walk at t = k / 8, up
    # to slerp's error between the clip's 30 samples a second (2.7e-3 at most, measured)
    assert same_rotations(poses[:8].double().numpy(), motion("walk", 8), atol=5e-3)
    assert not same_rotations(poses[:8].double().numpy(), motion("walk", 8)[::-1], atol=5e-3)
    assert any("first 12 of 16 frames" in note for note in notes)

    out = tmp_path / "job"
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "run", "--motion", str(clips / "wave.npz"),
         "--avatars", "1", "--frames", "3", "--resolution", "32", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert "finger joints dropped" in done.stdout and (out / "meshes/avatar_0_wave.glb").exists()
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=np.zeros((2, 70)), mocap_framerate=30.0)
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "run", "--motion", str(bad), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and "poses is (2, 70)" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
