"""An image collection with cameras and SMPL fits in EG3D's layout: AG3D's input, read and
written.

    python -m data_synth export --format images DIR   # the world's collection, in this layout
    python -m pipeline ag3d --images DIR              # AG3D on it

The folder:

- ``dataset.json``, EG3D's labels: ``{"labels": [[file, [16 numbers: the camera-to-world
  matrix, row-major, OpenCV axes (x right, y down, z forward)], [9 numbers: the intrinsics,
  row-major, normalised by the image size]] ...]}`` (EG3D keeps the 25 numbers in one list, as
  here);
- ``smpl.json``: for each file, its SMPL fit ``{"betas": [...], "global_orient": [3],
  "body_pose": [69], "transl": [3]}`` (AG3D fits SMPL to every picture);
- the pictures (PNG, RGB, the person on a white background), any square size: each is
  resized by area averaging to the model's 2r x 2r;
- optionally ``normals/<file>``: each picture's normal map (PNG, ``(n + 1) / 2`` in camera
  axes, OpenGL's: x right, y up, z towards the camera; the background white). AG3D's normal
  discriminators need them: without them, train the ``no_normal`` variant.

The course's cameras look down -z with y up (OpenGL's axes) and take the world to the camera;
EG3D's take the camera to the world with y down and z forward, hence the flip of y and z. The
model renders with its own focal length, so the pictures must have it too: the reader says so
when they do not.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import torch
from torch.nn import functional as F

from avatarlib.normals import BACKGROUND

OPENCV_TO_OPENGL = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))  # flips y and z


class ImageFolderError(ValueError):
    """A collection that cannot be read: names the file and what is wrong."""


def eg3d_label(world_to_camera: torch.Tensor, focal: float) -> list[float]:
    """EG3D's 25 numbers of a camera: (4, 4) world to camera (OpenGL axes), the focal length
    normalised by the image side (pixels / side), the principal point at the centre."""
    cam2world = torch.linalg.inv(world_to_camera.double()) @ OPENCV_TO_OPENGL.double()
    intrinsics = [focal, 0.0, 0.5, 0.0, focal, 0.5, 0.0, 0.0, 1.0]
    return [float(x) for x in cam2world.flatten()] + intrinsics


def _png(path: str, image: np.ndarray) -> None:
    import imageio.v2 as imageio

    imageio.imwrite(path, (255 * np.clip(image, 0, 1) + 0.5).astype(np.uint8))


def write_image_folder(folder: str, shots: dict, focal: float) -> int:
    """The world's collection (:func:`data_synth.images.image_set`'s dict) as an EG3D folder,
    its cameras' focal length ``focal`` normalised by the image side; the folder appears whole
    or not at all. Returns the number of pictures."""
    partial = folder.rstrip("/") + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(os.path.join(partial, "normals"))
    labels, fits = [], {}
    for i in range(len(shots["rgb"])):
        name = f"{i:05d}.png"
        _png(os.path.join(partial, name), shots["rgb"][i].numpy())
        _png(os.path.join(partial, "normals", name), shots["normals"][i].numpy() * 0.5 + 0.5)
        labels.append([name, eg3d_label(shots["cameras"][i], focal)])
        pose = shots["poses"][i].double().numpy()
        fits[name] = {
            "betas": shots["betas"][i].double().tolist(),
            "global_orient": pose[0].tolist(),
            "body_pose": pose[1:].reshape(-1).tolist(),
            "transl": [0.0, 0.0, 0.0],
        }
    with open(os.path.join(partial, "dataset.json"), "w") as file:
        json.dump({"labels": labels}, file)
    with open(os.path.join(partial, "smpl.json"), "w") as file:
        json.dump(fits, file)
    if os.path.exists(folder):
        shutil.rmtree(folder)
    os.replace(partial, folder)
    return len(labels)


def _json(path: str) -> object:
    try:
        with open(path) as file:
            return json.load(file)
    except FileNotFoundError:
        raise ImageFolderError(f"{path}: missing (see pipeline/image_folder.py)") from None
    except (OSError, ValueError) as error:
        raise ImageFolderError(f"{path}: not readable JSON ({error})") from None


def _numbers(values, count: int, where: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.shape != (count,):
        raise ImageFolderError(f"{where}: {array.size} numbers, expected {count}")
    if not np.isfinite(array).all():
        raise ImageFolderError(f"{where}: NaN or infinite values")
    return array


def _picture(path: str, side: int, channels: int = 3) -> torch.Tensor:
    """(channels, side, side) in [0, 1], area-resized from any square picture."""
    import imageio.v2 as imageio

    try:
        image = np.asarray(imageio.imread(path))
    except (OSError, ValueError) as error:
        raise ImageFolderError(f"{path}: not a readable picture ({error})") from None
    if image.ndim != 3 or image.shape[0] != image.shape[1] or image.shape[2] < channels:
        raise ImageFolderError(f"{path}: {image.shape}, expected a square RGB picture")
    scale = np.iinfo(image.dtype).max if image.dtype.kind in "ui" else 1.0
    tensor = torch.as_tensor(image[..., :channels] / scale, dtype=torch.float32).permute(2, 0, 1)
    if tensor.shape[1] != side:
        tensor = F.interpolate(tensor[None], size=(side, side), mode="area")[0]
    return tensor


def read_image_folder(folder: str, config=None, normals: bool = True, body=None):
    """An EG3D folder as AG3D's training data (:class:`~avatarlib.ag3d.training.ImageData`).

    Args:
        folder: the folder (see the module's docstring).
        config: the model's :class:`~avatarlib.ag3d.model.AG3DConfig` (its resolution r and focal
            length; None: the course's).
        normals: read the normal maps (the normal discriminators need them).
        body: the body model of the SMPL fits (None: the world's).

    Returns:
        ImageData: rgb (N, 3, 2r, 2r), normals (N, 3, r, r), bones, cameras, condition, faces.
    """
    from avatarlib.ag3d.training import ImageData

    from .ag3d import CONFIG, canonical_body, labels

    config = config or CONFIG
    body, _ = canonical_body(body)  # the body the fits' betas are padded or cut for
    dataset = _json(os.path.join(folder, "dataset.json"))
    fits = _json(os.path.join(folder, "smpl.json"))
    if not isinstance(dataset, dict) or not isinstance(dataset.get("labels"), list):
        raise ImageFolderError(f"{folder}/dataset.json: expected {{'labels': [[file, [25]], ...]}}")
    if not dataset["labels"]:
        raise ImageFolderError(f"{folder}/dataset.json: no pictures in 'labels'")
    rgb, maps, cameras, betas, poses = [], [], [], [], []
    side, expected_focal = 2 * config.resolution, config.focal / config.resolution
    for number, entry in enumerate(dataset["labels"]):
        if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], str)):
            raise ImageFolderError(
                f"{folder}/dataset.json: label {number} is {str(entry)[:60]}, expected "
                "[file, [25 numbers]]"
            )
        name, numbers = entry
        where = f"{folder}/dataset.json, {name}"
        label = _numbers(numbers, 25, where)
        if abs(label[16] - expected_focal) > 1e-3 or abs(label[20] - expected_focal) > 1e-3:
            raise ImageFolderError(
                f"{where}: normalised focal length {label[16]:.4g}, the model renders with "
                f"{expected_focal:.4g} (AG3DConfig.focal / resolution): crop the pictures or "
                "change the config"
            )
        cam2world = torch.as_tensor(label[:16].reshape(4, 4))
        cameras.append(torch.linalg.inv(cam2world @ OPENCV_TO_OPENGL.double()).float())
        if name not in fits:
            raise ImageFolderError(f"{folder}/smpl.json: no SMPL fit for {name}")
        fit, at = fits[name], f"{folder}/smpl.json, {name}"
        for key in ("betas", "global_orient", "body_pose"):
            if key not in fit:
                raise ImageFolderError(f"{at}: no {key!r}")
        shape = np.asarray(fit["betas"], dtype=np.float64).reshape(-1)  # padded or cut to K
        count = body.num_betas
        betas.append(np.concatenate([shape, np.zeros(max(0, count - len(shape)))])[:count])
        orient = _numbers(fit["global_orient"], 3, f"{at}, global_orient")
        body_pose = _numbers(fit["body_pose"], 69, f"{at}, body_pose")
        poses.append(np.concatenate([orient, body_pose]).reshape(24, 3))
        rgb.append(_picture(os.path.join(folder, name), side))
        if normals:
            path = os.path.join(folder, "normals", name)
            if not os.path.exists(path):
                raise ImageFolderError(
                    f"{path}: missing; the normal discriminators need a normal map of every "
                    "picture (or train the no_normal variant)"
                )
            maps.append(_picture(path, side) * 2 - 1)
    cameras, poses = torch.stack(cameras), torch.as_tensor(np.stack(poses), dtype=torch.float32)
    betas = torch.as_tensor(np.stack(betas), dtype=torch.float32)
    bones, condition, faces = labels(betas, poses, cameras, config, body)
    rgb, r = torch.stack(rgb), config.resolution
    # normal maps at the rendered side, as the world's (averaged from 2r); else the background
    maps = (
        F.avg_pool2d(torch.stack(maps), 2)
        if normals
        else torch.full((len(rgb), 3, r, r), BACKGROUND)
    )
    return ImageData(rgb, maps, bones, cameras, condition, faces)
