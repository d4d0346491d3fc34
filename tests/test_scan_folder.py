"""Scan folders (meshes with SMPL fits): the world's scans written and read back equal its own
loader, one training step on either is the same step, a folder without samples is labelled by
its meshes as the world labels its scans, and bad files are named in one line."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from avatarlib.gdna.coarse import CoarseRecipe
from data_synth.scans import scan_set, subject, subject_figure
from data_synth.subject import load_population
from pipeline.scan_folder import ScanFolderError, read_scan_folder, write_scan_folder

SUBJECTS = 3


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("scans") / "folder")
    write_scan_folder(path, scan_set(SUBJECTS, 0, "random", 1, 20_000, 2_500, 0))
    return path


def test_the_worlds_scans_come_back_as_its_loader_gives_them(folder):
    assert not os.path.exists(folder + ".partial")
    assert sorted(os.listdir(folder))[:3] == [
        "scan_0000.npz",
        "scan_0000.ply",
        "scan_0000_samples.npz",
    ]
    read, world = read_scan_folder(folder), load_population(SUBJECTS)
    for field in dataclasses.fields(world):
        a, b = getattr(read, field.name), getattr(world, field.name)
        assert a.shape == b.shape and a.dtype == b.dtype, field.name
        assert torch.allclose(a.float(), b.float(), atol=1e-6), field.name


def test_one_training_step_from_the_folder_is_the_worlds(folder):
    from pipeline import coarse

    recipe = CoarseRecipe(steps=2, warp_steps=2, warmup=1, batch=2, points=64)
    runs = [
        coarse.train(scans, recipe, progress=False)[2]
        for scans in (read_scan_folder(folder), load_population(SUBJECTS))
    ]
    assert runs[0] == runs[1] and len(runs[0]) > 0


@pytest.mark.slow
def test_a_folder_without_samples_is_labelled_by_its_meshes(folder, tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("scan_0000.ply", "scan_0000.npz"):
        (bare / name).write_bytes(open(os.path.join(folder, name), "rb").read())
    scans = read_scan_folder(str(bare), n_near=4000, n_box=500)
    pose = scan_set(1, 0, "random", 1, 20_000, 2_500, 0)[0]["pose"]
    figure = subject_figure(subject(0, 0), pose)
    for points, labels in ((scans.near, scans.near_inside), (scans.box, scans.box_inside)):
        truth = figure.sdf(points[0]) < 0  # the world's own labels of the same points
        agree = (truth == labels[0]).float().mean()
        assert agree > 0.98, agree  # the mesh is the world's surface meshed at 1 cm
    assert 0.2 < scans.near_inside.float().mean() < 0.8  # both sides of the surface


def broken(folder, tmp_path, change):
    """A copy of scan 0 of ``folder`` (mesh, fit) with ``change(name, path)`` applied."""
    out = tmp_path / "broken"
    out.mkdir(exist_ok=True)
    for name in ("scan_0000.ply", "scan_0000.npz"):
        target = out / name
        target.write_bytes(open(os.path.join(folder, name), "rb").read())
        change(name, target)
    return str(out)


def rewrite_fit(**fields):
    def change(name, path):
        if name.endswith(".npz"):
            data = dict(np.load(path))
            data.update(fields)
            for key, value in fields.items():
                if value is None:
                    del data[key]
            np.savez(path, **data)

    return change


def with_a_hole(name, path):
    if name.endswith(".ply"):
        mesh = trimesh.load(path, process=False)
        trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False).export(path)


@pytest.mark.parametrize(
    "change, message",
    [
        (rewrite_fit(body_pose=None), "no 'body_pose'"),
        (rewrite_fit(global_orient=np.zeros(4)), r"global_orient is \(4,\), expected \(3,\)"),
        (rewrite_fit(transl=np.array([0.0, np.nan, 0.0])), "transl holds NaN"),
        (rewrite_fit(scale=np.array(-1.0)), "scale is -1.0"),
        (with_a_hole, "not watertight"),
    ],
)
def test_bad_files_are_named_with_what_is_wrong(folder, tmp_path, change, message):
    with pytest.raises(ScanFolderError, match=message) as error:
        read_scan_folder(broken(folder, tmp_path, change), n_near=100, n_box=10)
    assert "scan_0000" in str(error.value) and "\n" not in str(error.value)


@pytest.mark.slow
def test_the_command_line_exports_and_refuses_a_bad_folder(tmp_path):
    out = tmp_path / "exported"
    done = subprocess.run(
        [sys.executable, "-m", "data_synth", "export", "--format", "scans", "--subjects", "2",
         str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0 and "wrote 2 scans" in done.stdout, done.stderr
    (out / "scan_0001.npz").unlink()
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "train", "--scans", str(out), "--steps", "1"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 2 and "scan_0001.ply: no SMPL fit beside it" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
