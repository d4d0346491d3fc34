"""A licensed SMPL file through gDNA's path: a fake official pickle (chumpy arrays, a sparse
regressor) of a body unlike the world's trains the coarse stage on a scan folder fitted with
it, the checkpoint remembers the body, and the main job runs with it and refuses without it."""

import subprocess
import sys

import pytest
import torch
from smpl_files import official_pickle

from avatarlib.gdna_coarse import CoarseRecipe
from data_synth.body import stick_figure_body
from data_synth.scans import scan_set
from pipeline import coarse
from pipeline.scan_folder import read_scan_folder, write_scan_folder


@pytest.fixture(scope="module")
def tall(tmp_path_factory):
    """(pickle path, its body): the world's body 5% taller, in an official-style file."""
    arrays = stick_figure_body().smpl_arrays()
    arrays["v_template"] = arrays["v_template"] * 1.05
    path = tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.pkl"
    official_pickle(path, arrays)
    return str(path), coarse.load_body(str(path))


def test_the_file_is_another_body(tall):
    path, body = tall
    world = stick_figure_body()
    assert coarse.body_fingerprint(body) != coarse.body_fingerprint(world)
    assert torch.allclose(body.v_template, world.v_template * 1.05)


def test_train_save_and_run_with_the_body_model(tall, tmp_path):
    path, body = tall
    folder = str(tmp_path / "scans")
    write_scan_folder(folder, scan_set(2, 0, "random", 1, 20_000, 2_500, 0))
    scans = read_scan_folder(folder, body)
    world = read_scan_folder(folder)
    assert not torch.allclose(scans.joints, world.joints)  # the fits read with the tall body
    recipe = CoarseRecipe(steps=2, warp_steps=2, warmup=1, batch=2, points=64)
    model, codes, history = coarse.train(scans, recipe, progress=False, body=body)
    checkpoint = str(tmp_path / "tall.pt")
    coarse.save(checkpoint, model, codes, history, recipe, body)
    with pytest.raises(ValueError, match="trained with another body model"):
        coarse.load(checkpoint)  # the world's body by default
    loaded, _, _ = coarse.load(checkpoint, body)
    for a, b in zip(loaded.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a, b)

    out = tmp_path / "job"
    command = [sys.executable, "-m", "pipeline", "run", "--checkpoint", checkpoint, "--avatars",
               "1", "--frames", "2", "--resolution", "32", "--out", str(out)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 2 and "--body-model" in done.stderr
    done = subprocess.run(
        [*command, "--body-model", path], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "meshes" / "avatar_0_walk.glb").exists() and not (
        out / "gdna_detail.png"
    ).exists()


def test_a_body_with_another_skeleton_is_refused(tmp_path):
    arrays = stick_figure_body().smpl_arrays()
    kintree = arrays["kintree_table"].copy()
    kintree[0, 5] = 0  # the right knee hangs from the pelvis
    arrays["kintree_table"] = kintree
    path = tmp_path / "odd.pkl"
    official_pickle(path, arrays)
    with pytest.raises(ValueError, match="kinematic tree"):
        coarse.load_body(str(path))


def test_the_world_scans_refuse_another_body(tall):
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "train", "--body-model", tall[0], "--steps", "1"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and "--body-model needs --scans" in done.stderr


def test_ag3d_trains_on_pictures_fitted_with_the_body_model(tall, tmp_path):
    import dataclasses

    from data_synth.__main__ import export_images
    from pipeline import ag3d

    path, body = tall
    folder = str(tmp_path / "pictures")
    assert export_images(folder, 1) == 4
    out = str(tmp_path / "ag3d_no_normal.pt")
    recipe = dataclasses.replace(ag3d.RECIPE, steps=1)
    ag3d.train("no_normal", recipe, 1, str(tmp_path), out, False, folder, body)
    with pytest.raises(ValueError, match="trained with another body model"):
        ag3d.load("no_normal", out)  # the world's body by default
    model, _ = ag3d.load("no_normal", out, body)
    # the model's canonical body, prior and deformer are the file's body, not the world's
    for b, expected in ((body, True), (stick_figure_body(), False)):
        vertices = ag3d.canonical_body(b)[1].vertices[0]
        centre = (vertices.min(0).values + vertices.max(0).values) / 2
        assert torch.allclose(model.centre, centre) == expected
        fresh = ag3d.build(normal=False, body=b)[0]
        assert torch.equal(fresh.prior.grid, model.prior.grid) == expected


def test_the_worlds_pictures_refuse_another_body(tall, capsys):
    from pipeline.__main__ import main

    assert main(["ag3d", "--body-model", tall[0], "--steps", "1"]) == 2
    assert "--body-model needs --images" in capsys.readouterr().err
