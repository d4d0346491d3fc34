"""AG3D's second stage, the official way: the normal discriminators join an already trained model.

    python -m pipeline ag3d-arms --arm summed --seed 0   # one fine-tune (resumable)
    python -m pipeline ag3d-arms                         # every arm and seed still missing

AG3D trains its image and face discriminators first and adds the normal ones in a second run
that resumes the trained generator (its ``train.py``: ``--resume`` with ``--normal_gan``; from
scratch the normal GAN collapses, zj-dong/AG3D#14). Every arm here starts from the shipped
model without normal discriminators (``checkpoints/ag3d_no_normal.pt``) with fresh
discriminators and fresh optimisers, for ``STEPS`` steps:

- ``control``: the image and face discriminators only (what fine-tuning alone does);
- ``separate``: and the normal ones, one loss and one R1 each (supp. Eq. 1, as from scratch);
- ``summed``: AG3D's code, the heads' logits summed (0.05 on the normal heads), one R1;
- ``summed_r1``: the same with gamma at StyleGAN2-ADA's rule of thumb, 0.0002 x 64^2 / 4.

Each run logs, every ``PROBE_EVERY`` steps, the cosine between the generator's gradients through
the normal and the image heads (``grad_cosine``) and, on held-out people, how well the image
and the normal head tell real pictures from the generator's (AUROC, ``auroc_image`` and
``auroc_normal`` with ``probe_step``). The trained EMA generators go to ``out/ag3d_arms/``
(``<arm>_seed<S>.pt``, read by :func:`pipeline.ag3d.load`).
"""

from __future__ import annotations

import dataclasses
import os

import torch

from avatarlib.ag3d.discriminator import AG3DDiscriminator, discriminator_inputs
from avatarlib.ag3d.training import train_ag3d
from data_synth.body import stick_figure_body

from .ag3d import CONFIG, FACE, RECIPE, condition_dim, held_out_data, image_data, load, save
from .detail_metrics import auroc

STEPS = 500
SEEDS = (0, 1)
PROBE_EVERY = 50
WORK = os.path.join("out", "ag3d_arms")
_NO_NORMAL = {"image": 1.0, "face": 1.0, "normal": 0.0, "face_normal": 0.0}
_STAGE = dict(steps=STEPS, normal_from=0, probe_every=PROBE_EVERY)
ARMS = {
    "control": dataclasses.replace(RECIPE, weights=_NO_NORMAL, **_STAGE),
    "separate": dataclasses.replace(RECIPE, **_STAGE),
    "summed": dataclasses.replace(RECIPE, summed=True, **_STAGE),
    "summed_r1": dataclasses.replace(
        RECIPE, summed=True, gamma=0.0002 * (2 * CONFIG.resolution) ** 2 / RECIPE.batch, **_STAGE
    ),
}


def path(arm: str, seed: int, work: str = WORK) -> str:
    """The trained EMA generator of ``arm`` and ``seed``."""
    if arm not in ARMS:
        raise ValueError(f"arm: expected one of {sorted(ARMS)}, got {arm!r}")
    return os.path.join(work, f"{arm}_seed{seed}.pt")


def fine_tune(arm: str, seed: int = 0, work: str = WORK, progress: bool = True) -> dict:
    """Fine-tune the shipped model without normal discriminators as ``arm`` (one of
    :data:`ARMS`) from ``seed`` (the discriminators' initialisation and the run's draws);
    resumable from ``<work>/<arm>_seed<S>_train.pt``, which is kept so that a longer run can
    continue it. Saves the EMA generator to :func:`path` and returns the history."""
    out = path(arm, seed, work)
    recipe = ARMS[arm]
    model, _ = load("no_normal")
    model.train().requires_grad_(True)
    torch.manual_seed(seed)
    normal = recipe.weights["normal"] > 0
    disc = AG3DDiscriminator(CONFIG.resolution, condition_dim(stick_figure_body()), FACE, normal)
    data, held = image_data(progress=progress), held_out_data(4)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=recipe.steps, desc=f"AG3D arm {arm}, seed {seed}")

    def log(step, history):
        if step % PROBE_EVERY == 0:
            for k, v in _held_out_auroc(model, disc, held).items():
                history.setdefault(k, []).append(v)
            history.setdefault("probe_step", []).append(step)
        if bar is not None:
            bar.n = step + 1
            bar.set_postfix(d=f"{history['loss_d'][-1]:.2f}", refresh=False)
            bar.update(0)

    state = os.path.join(work, f"{arm}_seed{seed}_train.pt")
    ema, history = train_ag3d(model, disc, data, recipe, state, seed=seed, face=FACE, log=log)
    save(out, ema, history, recipe, "no_normal" if not normal else "normal")
    return history


@torch.no_grad()
def _held_out_auroc(model, disc: AG3DDiscriminator, held, seed: int = 0) -> dict:
    """How well the image head (and the normal head, if any) tells ``held``'s real pictures
    from the generator's with the same labels: AUROC of their logits (1: always, 0.5: chance)."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(len(held.bones), model.config.latent_dim, generator=g)
    out = model(z, held.bones, held.cameras, generator=g)
    fake = discriminator_inputs(out.rgb, out.raw, out.normals, held.faces, FACE)
    real = held.inputs(torch.arange(len(held.bones)), FACE)
    heads = [k for k in ("image", "normal") if k in disc.heads]
    real_logits = disc.logits(real, held.condition, heads)
    fake_logits = disc.logits(fake, held.condition, heads)
    return {f"auroc_{k}": auroc(real_logits[k], fake_logits[k]) for k in heads}


def missing(work: str = WORK) -> list:
    """The (arm, seed) runs not trained yet, seed-major (every arm's first seed first)."""
    runs = [(arm, seed) for seed in SEEDS for arm in ARMS]
    return [(a, s) for a, s in runs if not os.path.exists(path(a, s, work))]
