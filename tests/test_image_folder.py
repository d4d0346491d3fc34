"""Image collections in EG3D's layout: the world's collection written and read back equals its
own loader (up to 8-bit pictures), one training step on either agrees, pictures of another
size are resized, EG3D's camera convention checked by projection, bad files named in one line."""

import json
import os
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from data_synth.images import FOCAL, RESOLUTION, image_set
from pipeline.ag3d import CONFIG, image_data
from pipeline.image_folder import ImageFolderError, read_image_folder, write_image_folder

SUBJECTS, VIEWS = 2, 4


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("images") / "collection")
    shots = image_set(SUBJECTS, VIEWS, resolution=2 * CONFIG.resolution)
    write_image_folder(path, shots, FOCAL / RESOLUTION)
    return path


def test_the_worlds_collection_comes_back_as_its_loader_gives_it(folder):
    read, world = read_image_folder(folder), image_data(SUBJECTS)
    assert (read.rgb - world.rgb).abs().max() <= 0.5 / 255 + 1e-6  # 8-bit pictures
    assert (read.normals - world.normals).abs().max() <= 1 / 255 + 1e-6
    for name in ("bones", "cameras", "condition", "faces"):
        assert torch.allclose(getattr(read, name), getattr(world, name), atol=1e-5), name


def test_eg3d_cameras_are_camera_to_world_in_opencv_axes(folder):
    """A world point in front of the camera: EG3D's inverse extrinsics put it at z > 0 (OpenCV
    looks down +z), and its intrinsics project it where the course's camera does."""
    with open(os.path.join(folder, "dataset.json")) as file:
        name, label = json.load(file)["labels"][0]
    cam2world, K = np.array(label[:16]).reshape(4, 4), np.array(label[16:]).reshape(3, 3)
    world = image_data(SUBJECTS)
    head = np.array([0.0, 1.5, 0.0, 1.0])
    x = np.linalg.inv(cam2world) @ head
    assert x[2] > 0
    u, v = (K @ (x[:3] / x[2]))[:2]  # in [0, 1] image coordinates, v down
    ours = world.cameras[0].double().numpy() @ head  # OpenGL: looks down -z, y up
    f = CONFIG.focal / CONFIG.resolution
    assert np.allclose([u, v], [0.5 + f * ours[0] / -ours[2], 0.5 - f * ours[1] / -ours[2]])


@pytest.mark.slow
def test_one_training_step_on_the_folder_agrees_with_the_world(folder):
    from avatarlib.ag3d.training import AG3DRecipe, train_ag3d
    from pipeline import ag3d

    recipe = AG3DRecipe(steps=1, batch=2, every=1)
    losses = []
    for data in (read_image_folder(folder), image_data(SUBJECTS)):
        model, disc = ag3d.build()
        torch.manual_seed(0)
        _, history = train_ag3d(model, disc, data, recipe)
        losses.append((history["loss_g"][0], history["loss_d"][0]))
    assert np.allclose(losses[0], losses[1], rtol=2e-3), losses


def test_larger_pictures_are_resized_by_area(folder, tmp_path):
    big = tmp_path / "big"
    os.makedirs(big / "normals")
    for name in ("dataset.json", "smpl.json"):
        (big / name).write_bytes(open(os.path.join(folder, name), "rb").read())
    for name in sorted(os.listdir(folder)):
        if name.endswith(".png"):
            for sub in ("", "normals"):
                picture = imageio.imread(os.path.join(folder, sub, name))
                imageio.imwrite(big / sub / name, picture.repeat(2, 0).repeat(2, 1))
    small, large = read_image_folder(folder), read_image_folder(str(big))
    assert torch.allclose(small.rgb, large.rgb, atol=1e-6)
    assert torch.allclose(small.normals, large.normals, atol=1e-6)


def edited(folder, tmp_path, edit):
    out = tmp_path / "edited"
    os.makedirs(out / "normals")
    for root, _, files in os.walk(folder):
        for name in files:
            source = os.path.join(root, name)
            (out / os.path.relpath(source, folder)).write_bytes(open(source, "rb").read())
    edit(out)
    return str(out)


def change_json(name, change):
    def edit(out):
        data = json.loads((out / name).read_text())
        change(data)
        (out / name).write_text(json.dumps(data))

    return edit


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            change_json("dataset.json", lambda d: d["labels"][0][1].__setitem__(16, 3.0)),
            "normalised focal length 3",
        ),  # fmt: skip
        (change_json("dataset.json", lambda d: d["labels"][0][1].pop()), "24 numbers, expected 25"),
        (change_json("smpl.json", lambda d: d.pop("00000.png")), "no SMPL fit for 00000.png"),
        (
            change_json("smpl.json", lambda d: d["00000.png"]["body_pose"].__setitem__(0, "nan")),
            "body_pose: NaN",
        ),  # fmt: skip
        (lambda out: (out / "normals" / "00003.png").unlink(), "no_normal variant"),
        (lambda out: (out / "dataset.json").unlink(), "dataset.json: missing"),
        (change_json("dataset.json", lambda d: d["labels"].append(7)), "label 8 is 7"),
    ],
)
def test_bad_files_are_named_with_what_is_wrong(folder, tmp_path, edit, message):
    with pytest.raises(ImageFolderError, match=message) as error:
        read_image_folder(edited(folder, tmp_path, edit))
    assert "\n" not in str(error.value)


@pytest.mark.slow
def test_ag3d_trains_from_an_exported_folder(tmp_path):
    out = tmp_path / "exported"
    done = subprocess.run(
        [sys.executable, "-m", "data_synth", "export", "--format", "images", "--subjects", "1",
         str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0 and "wrote 4 pictures" in done.stdout, done.stderr
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "ag3d", "--images", str(out), "--variant",
         "no_normal", "--steps", "2", "--out", str(tmp_path), "--work", str(tmp_path)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "ag3d_no_normal.pt").exists()
