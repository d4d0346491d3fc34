"""A licensed SMPL file through gDNA's path: a fake official pickle (chumpy arrays, a sparse
regressor) of a body unlike the world's trains the coarse stage on a scan folder fitted with
it, the checkpoint remembers the body, and the main job runs with it and refuses without it;
chapters 1 and 2 run on another body named by ``AVATAR_BODY_MODEL``."""

import subprocess
import sys

import pytest
import torch
from smpl_files import official_pickle, subdivided

from avatarlib.gdna.coarse import CoarseRecipe
from data_synth.body import load_body, stick_figure_body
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
    return str(path), load_body(str(path))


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
        load_body(str(path))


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


def test_the_course_body_is_the_variables_file(tall, monkeypatch):
    from course import BODY_MODEL, course_body

    path, body = tall
    monkeypatch.delenv(BODY_MODEL, raising=False)
    assert torch.equal(course_body().v_template, stick_figure_body().v_template)
    monkeypatch.setenv(BODY_MODEL, path)
    assert torch.equal(course_body().v_template, body.v_template)
    monkeypatch.setenv(BODY_MODEL, path + ".missing")
    with pytest.raises(FileNotFoundError, match=f"{BODY_MODEL}=.*missing: no such file; unset"):
        course_body()


def test_the_later_chapters_keep_the_world_body_and_say_why(tall, monkeypatch, capsys):
    from course import BODY_MODEL, world_body

    monkeypatch.delenv(BODY_MODEL, raising=False)
    assert torch.equal(world_body().v_template, stick_figure_body().v_template)
    assert capsys.readouterr().out == ""
    monkeypatch.setenv(BODY_MODEL, tall[0])
    assert torch.equal(world_body().v_template, stick_figure_body().v_template)
    assert "made of the stick figure, so it uses the stick figure" in capsys.readouterr().out


@pytest.mark.slow
def test_chapters_1_and_2_run_on_another_body(tmp_path, monkeypatch):
    """On a body with four times the world's vertices, the chapters' solutions get full marks
    and the body their cells see is that one."""
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path

    import nbformat

    from course import BODY_MODEL
    from course.grade import grade_and_run
    from course.release import read_solution

    arrays = subdivided(stick_figure_body().smpl_arrays())
    official_pickle(tmp_path / "SMPL_FINE.pkl", arrays)
    monkeypatch.setenv(BODY_MODEL, str(tmp_path / "SMPL_FINE.pkl"))
    paths = []
    for chapter in ("ch01_lbs", "ch02_snarf"):
        nb = read_solution(Path(__file__).parents[1] / "solutions" / f"{chapter}.py")
        nb.cells.append(
            nbformat.v4.new_code_cell(f"assert len(body.v_template) == {len(arrays['v_template'])}")
        )
        nbformat.write(nb, tmp_path / f"{chapter}.ipynb")
        paths.append(tmp_path / f"{chapter}.ipynb")
    with ThreadPoolExecutor(2) as pool:
        graded = list(pool.map(lambda p: grade_and_run(p, timeout=300), paths))
    for (report, run), path in zip(graded, paths):
        assert run.failure is None and run.errors == {}, (path.name, run.failure, run.errors)
        assert report["total"] == report["max_total"] > 0, report
