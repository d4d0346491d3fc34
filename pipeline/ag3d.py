"""AG3D at CPU size on the world's image collection: data, model, training (the measurements
are :mod:`pipeline.ag3d_measure`).

    python -m pipeline ag3d                 # trains both shipped models (resumable)
    python -m pipeline ag3d --variant fast  # the first again, with Fast-SNARF's search (ch. 7)
    python -m pipeline ag3d-measure         # the measurements of chapter 6's closing experiment

The shipped models: ``checkpoints/ag3d.pt`` (all four discriminators) and
``checkpoints/ag3d_no_normal.pt`` (the image and face discriminators only), the EMA generators
with their training curves. ``--variant fast`` trains the first with Fast-SNARF's search in the
deformer (chapter 7) into ``checkpoints/ag3d_fast.pt``, which is not shipped.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import torch
from torch.nn import functional as F

from avatarlib.ag3d.body_sdf import BodySdf
from avatarlib.ag3d.deformer import BodyDeformer
from avatarlib.ag3d.discriminator import AG3DDiscriminator
from avatarlib.ag3d.model import AG3D, AG3DConfig, project
from avatarlib.ag3d.training import AG3DRecipe, ImageData, train_ag3d
from avatarlib.body.lbs import relative_bones
from avatarlib.checkpoint import applying, load_checkpoint, save_atomic
from avatarlib.distributed import current
from data_synth import images
from data_synth.body import stick_figure_body
from data_synth.skeleton import DA_POSE, JOINT

from . import CHECKPOINTS_DIR
from .coarse import body_fingerprint, trained_body
from .devices import moved
from .remedies import variant_remedy

CONFIG = AG3DConfig()
RECIPE = AG3DRecipe(steps=5000, normal_from=1000)  # AG3D: the normal heads in a second stage
SUBJECTS = 256  # training people, 4 views each
HELD_OUT = (256, 64)  # the first held-out person, and how many the measurements use
VIEWS = 4
FACE = 16  # face crop side (the crop window is a quarter of the image)
CHECKPOINTS = {
    "normal": os.path.join(CHECKPOINTS_DIR, "ag3d.pt"),
    "no_normal": os.path.join(CHECKPOINTS_DIR, "ag3d_no_normal.pt"),
    "fast": os.path.join(CHECKPOINTS_DIR, "ag3d_fast.pt"),
}


def canonical_body(body=None):
    """The body model (None: the world's stick figure) and its canonical body: mean shape in the
    Da-pose (AG3D: SMPL's T-pose)."""
    body = body if body is not None else stick_figure_body()
    rest = body(torch.zeros(1, body.num_betas), torch.as_tensor(DA_POSE[None], dtype=torch.float32))
    return body, rest


def _body_sdf(body=None):
    body, rest = canonical_body(body)
    return BodySdf(rest.vertices[0], body.faces)


def _body_deformer(threshold: float, search: str, body=None):
    body, rest = canonical_body(body)
    return BodyDeformer(rest.vertices[0], body.weights, threshold=threshold, search=search)


_world_sdf = functools.lru_cache(maxsize=1)(_body_sdf)
_world_deformer = functools.lru_cache(maxsize=4)(_body_deformer)


def build(
    config: AG3DConfig = CONFIG,
    normal: bool = True,
    seed: int = 0,
    search: str = "snarf",
    body=None,
):
    """The model and its discriminators. search: the deformer's, chapter 2's or Fast-SNARF's
    (``"fast"``). body: the body model (None: the world's, whose distance grid and deformer are
    built once per process and shared; :func:`data_synth.body.load_body` reads SMPL's file)."""
    if body is None:
        sdf, deformer = _world_sdf(), _world_deformer(config.threshold, search)
    else:
        sdf, deformer = _body_sdf(body), _body_deformer(config.threshold, search, body)
    body, rest = canonical_body(body)
    torch.manual_seed(seed)
    model = AG3D(rest.vertices[0], body.faces, body.weights, config, sdf, deformer)
    disc = AG3DDiscriminator(config.resolution, condition_dim(body), FACE, normal=normal)
    return model, disc


def condition_dim(body) -> int:
    return 12 + 3 * body.num_joints + body.num_betas


def labels(
    betas: torch.Tensor,
    poses: torch.Tensor,
    cameras: torch.Tensor,
    config: AG3DConfig = CONFIG,
    body=None,
):
    """Bones (N, J, 4, 4) from the canonical body, discriminator conditions (N, c) and face
    centres (N, 2) of people with betas (N, K) and poses (N, J, 3) seen by cameras (N, 4, 4);
    body: their body model (None: the world's)."""
    body, rest = canonical_body(body)
    posed = body(betas, poses)
    bones = relative_bones(posed.bones, rest.bones)
    head = posed.joints[:, JOINT["head"]] + posed.bones[:, JOINT["head"], :3, 1] * 0.08
    faces = project(head, cameras, config.focal, config.resolution)
    condition = torch.cat([cameras[:, :3].flatten(1), poses.flatten(1), betas], 1)
    return bones, condition, faces


def image_data(
    subjects: int = SUBJECTS,
    first: int = 0,
    views: int = VIEWS,
    config: AG3DConfig = CONFIG,
    progress: bool = False,
) -> ImageData:
    """The collection's images at twice the rendered side, normals at the rendered side.

    Args:
        subjects: people in the collection, from ``first`` on.
        first: the first person's index (held-out people come after the training ones).
        views: pictures of each person.
        config: gives the rendered side r (``config.resolution``) and the camera's focal length.
        progress: show a progress bar while images are rendered (they are cached).

    Returns:
        :class:`~avatarlib.ag3d.training.ImageData`: rgb (N, 3, 2r, 2r), normals (N, 3, r, r),
        bones (N, J, 4, 4), cameras (N, 4, 4), condition (N, c) and faces (N, 2), N =
        subjects x views, subject-major.
    """
    shots = images.image_set(
        subjects, views, first=first, resolution=2 * config.resolution, progress=progress
    )
    bones, condition, faces = labels(shots["betas"], shots["poses"], shots["cameras"], config)
    normals = F.avg_pool2d(shots["normals"].permute(0, 3, 1, 2), 2)
    return ImageData(
        shots["rgb"].permute(0, 3, 1, 2).contiguous(),
        normals,
        bones,
        shots["cameras"],
        condition,
        faces,
    )


def train(
    variant: str = "normal",
    recipe: AG3DRecipe = RECIPE,
    subjects: int = SUBJECTS,
    work: str = "out",
    out: str | None = None,
    progress: bool = True,
    images: str | None = None,
    body=None,
    device: torch.device | str = "cpu",
) -> dict:
    """Train one shipped model, resumable, and save its EMA generator.

    Args:
        variant: ``"normal"`` (all four discriminators), ``"no_normal"`` (the image and face
            discriminators only) or ``"fast"`` (as ``"normal"``, with Fast-SNARF's search).
        recipe: the training recipe (:class:`~avatarlib.ag3d.training.AG3DRecipe`).
        subjects: training people, ``VIEWS`` images each.
        work: the folder of the resumable training state (``ag3d_<variant>_train.pt``, removed
            once the model is saved).
        out: where to save the model (None: the shipped checkpoint of ``variant``).
        progress: show a progress bar (on rank 0 alone under torchrun, where rank 0 alone
            saves).
        images: a collection in EG3D's layout to train on instead of the world's
            (:mod:`pipeline.image_folder`).
        body: with ``images``, the body model of its SMPL fits (None: the world's); the
            checkpoint records it.
        device: where to train (:mod:`pipeline.devices`); the pictures, read on the CPU,
            move there.

    Returns:
        dict: the training history (lists per logged quantity, such as ``loss_g`` and
        ``loss_d``).
    """
    ranks = current()  # under torchrun: each rank renders its share of every batch
    progress = progress and ranks.main
    if body is not None and not images:
        raise ValueError("--body-model needs --images: the world's pictures show its body")
    with ranks.main_first():  # rank 0 builds a missing cache; the others then read it
        if images:
            from .image_folder import read_image_folder

            data = read_image_folder(images, normals=variant != "no_normal", body=body)
        else:
            data = image_data(subjects, progress=progress)
    model, disc = build(normal=variant != "no_normal", search=_search(variant), body=body)
    model, disc, data = model.to(device), disc.to(device), moved(data, device)
    state = os.path.join(work, f"ag3d_{variant}_train.pt")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=recipe.steps, desc=f"AG3D ({variant})")

    def log(step, history):
        if bar is not None:
            bar.n = step + 1
            bar.set_postfix(
                g=f"{history['loss_g'][-1]:.2f}", d=f"{history['loss_d'][-1]:.2f}", refresh=False
            )
            bar.update(0)

    ema, history = train_ag3d(model, disc, data, recipe, state, log=log)
    if ranks.main:
        save(out or CHECKPOINTS[variant], ema, history, recipe, variant, body)
        os.remove(state)
    return history


def _search(variant: str) -> str:
    if variant not in CHECKPOINTS:
        raise ValueError(f"variant: expected one of {sorted(CHECKPOINTS)}, got {variant!r}")
    return "fast" if variant == "fast" else "snarf"


def save(
    path: str, model: AG3D, history: dict, recipe: AG3DRecipe, variant: str, body=None
) -> None:
    """Write a trained model (its weights and config), its training history, recipe, variant
    and the fingerprint of its body model (:func:`pipeline.coarse.body_fingerprint`).

    Args:
        path: the file, written atomically.
        model: the trained (EMA) generator.
        history: its training history.
        recipe: the recipe it was trained with.
        variant: one of :data:`CHECKPOINTS`'s keys.
        body: the body model it was trained with (None: the world's).

    Returns:
        None.
    """
    save_atomic(
        path,
        {
            "model": model.state_dict(),
            "config": dataclasses.asdict(model.config),
            "recipe": dataclasses.asdict(recipe),
            "history": history,
            "variant": variant,
            "body": body_fingerprint(body if body is not None else stick_figure_body()),
        },
    )


def remedy(variant: str = "normal", path: str | None = None) -> str:
    """What to do when the checkpoint of ``variant`` at ``path`` (default: the shipped one) is
    missing or damaged."""
    return variant_remedy(
        path or CHECKPOINTS[variant], CHECKPOINTS, "python -m pipeline ag3d", variant
    )


def load(variant: str = "normal", path: str | None = None, body=None) -> tuple[AG3D, dict]:
    """A shipped EMA generator and its training history (``path``: another file of
    ``variant``; ``body``: the body model it was trained with, None: the world's). A damaged
    file is a :class:`~avatarlib.checkpoint.DamagedFileError` saying what to do; a model of
    another body than ``body`` a ValueError."""
    _search(variant)
    path, fix = path or CHECKPOINTS[variant], remedy(variant, path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no trained AG3D model at {path}: {fix}")
    state = load_checkpoint(path, fix, keys=("model", "config", "history", "variant"))
    trained_body(path, state, body)
    with applying(path, fix):
        # models saved before the padding was a setting were trained with zero padding
        config = AG3DConfig(**{"superres_padding": "zeros", **state["config"]})
        model, _ = build(config, search=_search(state["variant"]), body=body)
        model.load_state_dict(state["model"])
    return model.eval().requires_grad_(False), state["history"]


def held_out_data(
    people: int = HELD_OUT[1], views: int = VIEWS, config: AG3DConfig = CONFIG
) -> ImageData:
    """Real images of people the models never saw (subjects 256..), ``views`` each from
    cameras drawn as the collection's."""
    return image_data(people, first=HELD_OUT[0], views=views, config=config)


@torch.no_grad()
def generate(model: AG3D, data: ImageData, seed: int = 0, batch: int = 8, **render):
    """New people (random latents) rendered with the labels of ``data``: rgb (N, 3, 2r, 2r),
    normals (N, 3, r, r)."""
    g = torch.Generator().manual_seed(seed)
    rgb, normals = [], []
    for i in range(0, len(data.bones), batch):
        j = slice(i, i + batch)
        z = torch.randn(len(data.bones[j]), model.config.latent_dim, generator=g)
        out = model(z, data.bones[j], data.cameras[j], generator=g, **render)
        rgb.append(out.rgb.clamp(0, 1))
        normals.append(out.normals)
    return torch.cat(rgb), torch.cat(normals)
