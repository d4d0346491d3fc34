"""gDNA's detail stage at CPU size, on the shipped coarse model: caches and training.

    python -m pipeline detail            # trains both detail models
    python -m pipeline ablation          # scores them (:mod:`pipeline.detail_ablation`)

gDNA's normal field is 8 x 256 with 4 encoding frequencies on 64-d detail codes with 256 x 256
maps; the course's is 4 x 128 with 8 frequencies (the world's wrinkles are 7 to 12 cm long, wave
numbers up to 90 rad/m, and sin(2^l x) reaches 128 rad/m at l = 7; more would reach waves
shorter than 4 pixels of the maps, which the maps cannot show) on 32-d codes with 128 x 128 maps
(:mod:`avatarlib.gdna.detail` lists the other differences).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os

import numpy as np
import torch

from avatarlib.checkpoint import DamagedFileError, applying, load_checkpoint, save_atomic, warn
from avatarlib.discriminator import Discriminator
from avatarlib.distributed import current
from avatarlib.gdna.detail import (
    DetailRecipe,
    NormalField,
    SurfaceCache,
    render_normal_maps,
    surface_cache,
    train_detail,
)
from avatarlib.gdna.latent_codes import LatentCodes
from data_synth import normal_maps
from data_synth.body import stick_figure_body
from data_synth.cache import default_cache_dir
from data_synth.subject import load_population

from . import CHECKPOINTS_DIR, coarse
from .devices import moved
from .remedies import variant_remedy

DETAIL_DIM = 32
RECIPE = DetailRecipe(steps=2000, batch=8)
CHECKPOINTS = {
    "cosine": os.path.join(CHECKPOINTS_DIR, "gdna_detail_cosine.pt"),
    "adversarial": os.path.join(CHECKPOINTS_DIR, "gdna_detail.pt"),
}
# The training seeds shipped: seed 0 is the model above, the others measure the spread between
# trainings (``python -m pipeline ablation``).
TRAINING_SEEDS = (0, 1)


def checkpoint(variant: str, seed: int = 0) -> str:
    """The shipped file of ``variant`` ("cosine" or "adversarial") trained with ``seed``."""
    path = CHECKPOINTS[variant]
    return path if seed == 0 else path.replace(".pt", f"_seed{seed}.pt")


def build(seed: int = 0) -> tuple[NormalField, Discriminator]:
    """The CPU-size normal field and discriminator."""
    torch.manual_seed(seed)
    return (
        NormalField(DETAIL_DIM, feature_dim=16, width=128, depth=4, frequencies=8),
        Discriminator(normal_maps.RESOLUTION),
    )


def _coarse_key(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:12]


def population_cache(
    model, codes, subjects: int, checkpoint: str = coarse.CHECKPOINT, progress: bool = False
) -> SurfaceCache:
    """The surface cache of training subjects 0..subjects-1 in their scan poses, 18 views each
    (subject-major), kept on disk next to the world's cache and renewed with the coarse model.

    Args:
        model: the coarse model.
        codes: its training codes (subject i's is row i).
        subjects: the training subjects cached, from 0.
        checkpoint: the coarse model's file; its hash names the cache folder, so a new model
            gets new caches.
        progress: show a progress bar.

    Returns:
        :class:`~avatarlib.gdna.detail.SurfaceCache` of subjects x 18 images.
    """
    folder = os.path.join(default_cache_dir(), "detail_cache", _coarse_key(checkpoint))
    os.makedirs(folder, exist_ok=True)
    scans = load_population(subjects)
    body = stick_figure_body()
    azimuths = normal_maps.azimuths()
    items = range(subjects)
    if progress:
        from tqdm.auto import tqdm

        items = tqdm(items, desc="surface caches")
    caches = []
    for i in items:
        path = os.path.join(folder, f"subject{i}_r{normal_maps.RESOLUTION}.pt")
        if os.path.exists(path):  # a cache: a damaged entry is rebuilt, with a warning
            try:
                state = load_checkpoint(
                    path, "rebuilding it", keys=SurfaceCache._fields, weights_only=True
                )
                with applying(path, "rebuilding it"):
                    caches.append(SurfaceCache(**state))
                continue
            except DamagedFileError as error:
                warn(error)
        z, betas = codes.codes[i : i + 1].detach(), scans.betas[i : i + 1]
        cache = surface_cache(
            model,
            z,
            betas,
            scans.bones[i : i + 1],
            azimuths,
            coarse.body_bounds(body, betas),
            normal_maps.RESOLUTION,
            normal_maps.EXTENT,
            normal_maps.CENTRE,
            subject=i,
        )
        save_atomic(path, cache._asdict())
        caches.append(cache)
    return SurfaceCache.concatenate(caches)


def real_maps(subjects: int, first: int = 0, progress: bool = False) -> torch.Tensor:
    """(subjects x 18, 3, H, W) the true normal maps, subject-major like the caches."""
    maps = normal_maps.normal_map_set(subjects, first=first, progress=progress)["normals"]
    return maps.flatten(0, 1).permute(0, 3, 1, 2).contiguous()


def unwrinkled_maps(subjects: int, first: int = 0, progress: bool = False) -> torch.Tensor:
    """:func:`real_maps` of the same scans with the clothes' wrinkles smoothed away: each map
    found on the scan's mesh, its hits moved onto the figure drawn without its wrinkles (the
    wrinkles are 4 to 8 mm deep, inside the 15 mm the exact hits search), cached. What the
    detail stage adds, taken away from the real maps: a metric of detail must see it."""
    from data_synth.scans import subject, subject_figure

    def build(i, scan):
        figure = subject_figure(subject(0, i), scan["pose"], wrinkled=False)
        mesh = torch.as_tensor(scan["vertices"]), torch.as_tensor(scan["faces"]).long()
        maps = [normal_maps.render_normal_map(figure, *mesh, a)[0] for a in normal_maps.azimuths()]
        return {"normals": torch.stack(maps).numpy().astype(np.float16)}

    _, maps = normal_maps.per_scan(
        "normal_maps_unwrinkled",
        subjects,
        0,
        first,
        None,
        progress,
        build,
        views=normal_maps.VIEWS,
        resolution=normal_maps.RESOLUTION,
        extent=normal_maps.EXTENT,
        centre=normal_maps.CENTRE,
    )
    maps = torch.as_tensor(np.stack([m["normals"] for m in maps])).float()
    return maps.flatten(0, 1).permute(0, 3, 1, 2).contiguous()


def train(
    adversarial: bool = True,
    subjects: int = coarse.SUBJECTS,
    recipe: DetailRecipe = RECIPE,
    work: str | None = None,
    progress: bool = True,
    device: torch.device | str = "cpu",
    seed: int = 0,
):
    """Train a detail model on the shipped coarse model.

    Args:
        adversarial: train with the adversarial loss (False: ``1 - cos`` alone).
        subjects: the training subjects, from 0.
        recipe: the training recipe (:class:`~avatarlib.gdna.detail.DetailRecipe`).
        work: a file to save to and resume from (None: no checkpoints).
        progress: show progress bars.
        device: where to train (:mod:`pipeline.devices`); the caches, built on the CPU, move
            there.
        seed: of the networks' initialisation, the detail codes' and the batches.

    Returns:
        tuple: the :class:`~avatarlib.gdna.detail.NormalField`, its
        :class:`~avatarlib.gdna.latent_codes.LatentCodes` (one per subject), both on ``device``, and
        the history (see :func:`avatarlib.gdna.detail.train_detail`).
    """
    ranks = current()  # under torchrun: each rank renders its share of every batch
    model, codes, _ = coarse.load()
    with ranks.main_first():  # rank 0 builds the missing caches; the others then read them
        cache = population_cache(model, codes, subjects, progress=progress and ranks.main)
        real = real_maps(subjects, progress=progress and ranks.main)
    field, discriminator = (part.to(device) for part in build(seed))
    detail_codes = LatentCodes(subjects, DETAIL_DIM).to(device)
    recipe = recipe if adversarial else dataclasses.replace(recipe, adversarial=0.0)
    history = train_detail(
        field,
        detail_codes,
        discriminator if adversarial else None,
        moved(cache, device),
        real.to(device),
        recipe,
        work,
        progress,
        seed,
    )
    return field, detail_codes, history


def save(path: str, field: NormalField, codes: LatentCodes, history: list) -> None:
    """The trained field and detail codes with their losses (written atomically)."""
    save_atomic(
        path, {"field": field.state_dict(), "codes": codes.state_dict(), "history": history}
    )


def remedy(path: str) -> str:
    """What to do when the detail checkpoint at ``path`` is missing or damaged."""
    return variant_remedy(path, CHECKPOINTS, "python -m pipeline detail", "adversarial")


def load(path: str) -> tuple[NormalField, LatentCodes, list]:
    """(field, codes, history) from :func:`save`'s file. A damaged file is a
    :class:`~avatarlib.checkpoint.DamagedFileError` saying what to do."""
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"no trained detail model at {path}: train one with `python -m pipeline detail`"
        )
    state = load_checkpoint(path, remedy(path), keys=("field", "codes", "history"))
    field, _ = build()
    with applying(path, remedy(path)):
        field.load_state_dict(state["field"])
        codes = LatentCodes(len(state["codes"]["codes"]), DETAIL_DIM)
        codes.load_state_dict(state["codes"])
    return field.eval(), codes, state["history"]


def sample_cache(model, codes, n: int, subjects: int, seed: int = 0) -> SurfaceCache:
    """Surface caches of n new coarse people, each in the body shape and pose of a random
    training scan, 18 views each.

    Args:
        model: the coarse model.
        codes: its training codes; new codes are drawn from their fitted Gaussian.
        n: new people.
        subjects: the training scans to draw body shapes and poses from.
        seed: seeds the codes and the scans drawn.

    Returns:
        :class:`~avatarlib.gdna.detail.SurfaceCache` of n x 18 images, person-major.
    """
    generator = torch.Generator().manual_seed(seed)
    scans = load_population(subjects)
    body = stick_figure_body()
    z = codes.sample(n, generator=generator)
    pick = torch.randint(subjects, (n,), generator=generator)
    return SurfaceCache.concatenate(
        [
            surface_cache(
                model,
                z[k : k + 1],
                scans.betas[i : i + 1],
                scans.bones[i : i + 1],
                normal_maps.azimuths(),
                coarse.body_bounds(body, scans.betas[i : i + 1]),
                normal_maps.RESOLUTION,
                normal_maps.EXTENT,
                normal_maps.CENTRE,
                subject=k,
            )
            for k, i in enumerate(pick.tolist())
        ]
    )


def all_maps(field, cache: SurfaceCache, codes=None) -> torch.Tensor:
    """Every image of a cache (I, 3, H, W), by
    :func:`~avatarlib.gdna.detail.render_normal_maps` in batches of 64 (field None: the coarse
    shape's normals)."""
    with torch.no_grad():
        return torch.cat(
            [
                render_normal_maps(field, cache, images, codes)
                for images in torch.arange(len(cache.offsets) - 1).split(64)
            ]
        )
