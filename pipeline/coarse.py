"""gDNA's coarse stage at CPU size: the networks, their training on the world, the checkpoint.

gDNA's sizes (code 64; generator 256 -> 128 -> 64 -> 64 channels to a 16 x 64 x 64 volume;
occupancy 256 x 4; skinning and warp 128 x 4) are slow on a CPU (the benchmark's ``gdna``
section times a step of both). The course scales them down: code 32, generator 32 -> 16 -> 16
channels to a 16 x 32 x 32 volume, occupancy 128 x 5 with one skip, skinning and warp 64 wide;
4 scans of 500 near points a step instead of 16 of 2000. The feature volume spans the
shape-neutral Da-pose body with 15 cm to spare, 45 cm front and back: the world's skirts flare
up to 39 cm beyond the naked body in depth (gDNA leaves skirts out), and a box that cuts them
leaves the occupancy beyond it to the volume's border features, so that meshes come out open
(chapter 4's people showed their insides through the cut). Its cells are about 6 cm on every
axis.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import torch

from avatarlib.body.model import BodyModel
from avatarlib.checkpoint import applying, load_checkpoint, save_atomic
from avatarlib.gdna.coarse import CoarseModel, CoarseRecipe, train_coarse
from avatarlib.gdna.generator import ShapeGenerator
from avatarlib.gdna.latent_codes import LatentCodes
from avatarlib.gdna.warp import WarpField
from avatarlib.snarf.occupancy import OccupancyNetwork
from avatarlib.snarf.skinning_field import SkinningField
from data_synth.body import stick_figure_body
from data_synth.skeleton import DA_POSE, PARENTS

from . import CHECKPOINTS_DIR
from .devices import moved
from .remedies import shipped_remedy

CODE_DIM = 32
MARGIN = (0.15, 0.15, 0.45)  # metres around the naked body that the volume and meshes span
RECIPE = CoarseRecipe(steps=8000, warmup=300, batch=4, points=500, lr=3e-3)
SUBJECTS = 64  # training subjects 0..63 of world 0; 64.. are held out
CHECKPOINT = os.path.join(CHECKPOINTS_DIR, "gdna_coarse.pt")


def body_fingerprint(body) -> str:
    """A hash of a body model's arrays: the body a checkpoint was trained with."""
    digest = hashlib.sha256()
    for key, value in sorted(body.smpl_arrays().items()):
        digest.update(key.encode() + np.ascontiguousarray(value).tobytes())
    return digest.hexdigest()[:16]


def trained_body(path: str, state: dict, body=None) -> BodyModel:
    """``body`` (None: the world's) when the checkpoint ``state`` read from ``path`` was trained
    with it (its ``"body"`` fingerprint; files without one were trained with the world's); a
    ValueError saying which body to give otherwise."""
    world = stick_figure_body()
    body = body if body is not None else world
    trained_with = state.get("body") or body_fingerprint(world)
    if trained_with != body_fingerprint(body):
        raise ValueError(
            f"{path} was trained with another body model (fingerprint {trained_with}, this one "
            f"{body_fingerprint(body)}): give the one it was trained with (--body-model), or "
            "train a model on this body"
        )
    return body


def body_bounds(body, betas: torch.Tensor, margin=MARGIN) -> torch.Tensor:
    """(2, 3) box around the Da-pose body of shape betas (1, K), with ``margin`` (metres, one
    or one per axis) to spare."""
    da = torch.as_tensor(DA_POSE, dtype=betas.dtype, device=betas.device)[None]
    vertices = body(betas, da).vertices[0]
    margin = torch.as_tensor(margin, dtype=betas.dtype, device=betas.device)
    return torch.stack([vertices.min(0).values - margin, vertices.max(0).values + margin])


def build(body=None, seed: int = 0) -> CoarseModel:
    """The CPU-size coarse model, its volume over the shape-neutral body."""
    body = body if body is not None else stick_figure_body()
    torch.manual_seed(seed)
    generator = ShapeGenerator(CODE_DIM, channels=(32, 16, 16), start=(4, 8, 8))
    return CoarseModel(
        PARENTS,
        body_bounds(body, torch.zeros(1, body.num_betas)),
        CODE_DIM,
        generator,
        OccupancyNetwork(
            frequencies=4, width=128, depth=5, skips=(2,), cond_features=generator.out_features
        ),
        SkinningField(len(PARENTS), width=64, cond_features=CODE_DIM),
        WarpField(body.num_betas, width=64),
    )


def train(
    scans,
    recipe: CoarseRecipe = RECIPE,
    checkpoint: str | None = None,
    progress: bool = True,
    seed: int = 0,
    body=None,
    every: int = 50,
    device: torch.device | str = "cpu",
):
    """Train the CPU-size model and one code per scan (on every rank under torchrun).

    Args:
        scans: the training scans (see :func:`avatarlib.gdna.coarse.train_coarse`), such as
            :class:`data_synth.subject.PopulationScans`.
        recipe: the training recipe (:data:`RECIPE`: the course's values).
        checkpoint: a file to resume from and save to.
        progress: show a progress bar.
        seed: seeds the networks' initial weights.
        body: the body model the scans are fitted with (None: the world's; see
            :func:`data_synth.body.load_body`).
        every: steps between saves of ``checkpoint``.
        device: where to train (:mod:`pipeline.devices`); the scans and the body move there.

    Returns:
        tuple: the :class:`~avatarlib.gdna.coarse.CoarseModel`, the
        :class:`~avatarlib.gdna.latent_codes.LatentCodes` (one per scan), both on ``device``, and
        the history (list of dicts).
    """
    body = body if body is not None else stick_figure_body()
    model = build(body, seed).to(device)  # built on the CPU: the same weights on any device
    body = body.to(device)
    codes = LatentCodes(len(scans), CODE_DIM).to(device)
    da_pose = torch.as_tensor(DA_POSE, device=device)
    scans = moved(scans, device)
    history = train_coarse(model, codes, scans, body, da_pose, recipe, checkpoint, progress, every)
    return model, codes, history


def save(
    path: str, model: CoarseModel, codes: LatentCodes, history: list, recipe, body=None
) -> None:
    """Write the trained weights and codes alone (no optimiser state), with the recipe, the
    losses and the fingerprint of the body model (:func:`body_fingerprint`).

    Args:
        path: the file, written atomically.
        model: the trained coarse model.
        codes: its training codes.
        history: the training history.
        recipe: the recipe it was trained with (a dataclass).
        body: the body model it was trained with (None: the world's).

    Returns:
        None.
    """
    body = body if body is not None else stick_figure_body()
    save_atomic(
        path,
        {
            "model": model.state_dict(),
            "codes": codes.state_dict(),
            "recipe": vars(recipe),
            "history": history,
            "body": body_fingerprint(body),
        },
    )


def remedy(path: str = CHECKPOINT) -> str:
    """What to do when the coarse checkpoint at ``path`` is missing or damaged."""
    command = "python -m pipeline train"
    if os.path.abspath(path) != os.path.abspath(CHECKPOINT):
        command += f" --out {path}"
    return shipped_remedy(path, CHECKPOINT, command)


def load(path: str = CHECKPOINT, body=None):
    """(model, codes, info) from :func:`save`'s file; info holds the recipe and the losses.
    A damaged file is a :class:`~avatarlib.checkpoint.DamagedFileError` saying what to do;
    a model trained with another body model than ``body`` (None: the world's) a ValueError."""
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"no trained coarse model at {path}: train one with `python -m pipeline train`"
        )
    state = load_checkpoint(path, remedy(path), keys=("model", "codes", "recipe", "history"))
    body = trained_body(path, state, body)
    model = build(body)
    with applying(path, remedy(path)):
        model.load_state_dict(state["model"])
        codes = LatentCodes(len(state["codes"]["codes"]), CODE_DIM)
        codes.load_state_dict(state["codes"])
    return model.eval(), codes, {"recipe": state["recipe"], "history": state["history"]}
