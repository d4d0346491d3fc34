"""Training AG3D: the non-saturating GAN on an image collection, with R1, eikonal and EMA.

Each step draws a batch of real images and, independently, a batch of labels (pose, body shape
and camera) from the same collection (EG3D draws the generator's conditioning from the data);
the generator renders new people with those labels. Then:

* G step: softplus(-D(fake)) + lambda_eik mean (|grad d| - 1)^2, the discriminator's logit
  being the sum of its heads (AG3D);
* D step: softplus(D(fake)) + softplus(-D(real)), with the lazy R1 penalty on the real inputs
  (gamma / 2 sum of squared gradients, every ``r1_every`` steps, weighted by the interval);
* an exponential moving average of the generator's weights (EG3D's G_ema) is what is sampled.

The fakes of the D step are the G step's, detached, which saves a second rendering.
The run saves a checkpoint every ``every`` steps and resumes from it to the same result.

Legend: ``N`` images, ``B`` batch, ``r`` rendered side.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import time
from typing import NamedTuple

import torch
from torch.nn.functional import softplus

from ._checks import check_tensor
from .adversarial import ADAM_BETAS
from .ag3d import AG3D, AG3DDiscriminator, discriminator_inputs
from .checkpoint import applying, load_checkpoint, save_atomic
from .triplane import eikonal_loss


class ImageData(NamedTuple):
    rgb: torch.Tensor  # (N, 3, 2r, 2r) in [0, 1], white background
    normals: torch.Tensor  # (N, 3, r, r) camera-axes normals, background BACKGROUND
    bones: torch.Tensor  # (N, J, 4, 4) canonical body to the image's pose
    cameras: torch.Tensor  # (N, 4, 4) world to camera
    condition: torch.Tensor  # (N, c) the discriminators' label
    faces: torch.Tensor  # (N, 2) face centre in [-1, 1] image coordinates

    def inputs(self, index: torch.Tensor, face: int) -> dict:
        """The discriminator inputs of real images ``index`` (the raw image: the image halved)."""
        rgb = self.rgb[index]
        return discriminator_inputs(
            rgb,
            torch.nn.functional.avg_pool2d(rgb, 2),
            self.normals[index],
            self.faces[index],
            face,
        )


@dataclasses.dataclass
class AG3DRecipe:
    steps: int = 2000
    batch: int = 4
    g_lr: float = 1e-3  # below D's: the issue's and our runs' experience (EG3D: 2.5e-3)
    d_lr: float = 2e-3
    gamma: float = 1.0  # R1 weight
    r1_every: int = 16
    eikonal: float = 0.1  # AG3D's default lambda_eikonal
    ema: float = 0.998  # per step (EG3D's 10 kimg at batch 32, scaled to batch 4)
    every: int = 50  # checkpoint interval


def r1_penalty_dict(disc: AG3DDiscriminator, real: dict, condition: torch.Tensor) -> torch.Tensor:
    """The mean over the batch of the squared gradient of the summed logits with respect to all
    the heads' real inputs (EG3D / AG3D's R1)."""
    real = {k: v.detach().requires_grad_(True) for k, v in real.items() if k in disc.heads}
    logits = disc(real, condition)
    grads = torch.autograd.grad(logits.sum(), list(real.values()), create_graph=True)
    return sum(g.square().flatten(1).sum(1) for g in grads).mean()


def train_ag3d(
    model: AG3D,
    disc: AG3DDiscriminator,
    data: ImageData,
    recipe: AG3DRecipe = AG3DRecipe(),
    checkpoint: str | None = None,
    seed: int = 0,
    face: int = 16,
    log=None,
) -> tuple[AG3D, dict]:
    """Train ``model`` and ``disc`` in place; returns the EMA model and the history (per step:
    loss_g, loss_d, eikonal, r1 (0 when not computed), beta, opacity, seconds)."""
    N = check_tensor("rgb", data.rgb, ("N", 3, "H", "H")).shape[0]
    if recipe.steps < 0 or recipe.batch < 1:
        raise ValueError(
            f"steps, batch: expected >= 0 and >= 1, got {recipe.steps}, {recipe.batch}"
        )
    # beta is one number that Adam would move by about g_lr a step: a tenth of the pace
    density = list(model.density.parameters())
    others = [p for p in model.parameters() if all(p is not q for q in density)]
    opt_g = torch.optim.Adam(
        [{"params": others}, {"params": density, "lr": recipe.g_lr / 10}],
        recipe.g_lr,
        betas=ADAM_BETAS,
    )
    opt_d = torch.optim.Adam(disc.parameters(), recipe.d_lr, betas=ADAM_BETAS)
    ema = copy.deepcopy(model).requires_grad_(False)
    gen = torch.Generator().manual_seed(seed)
    history = {k: [] for k in ("loss_g", "loss_d", "eikonal", "r1", "beta", "opacity", "seconds")}
    start = 0
    if checkpoint and os.path.exists(checkpoint):
        fix = "delete it to train from the start, or pass another path"
        state = load_checkpoint(
            checkpoint,
            fix,
            keys=("model", "ema", "disc", "opt_g", "opt_d", "rng", "step", "history"),
        )
        with applying(checkpoint, fix):
            model.load_state_dict(state["model"])
            ema.load_state_dict(state["ema"])
            disc.load_state_dict(state["disc"])
            opt_g.load_state_dict(state["opt_g"])
            opt_d.load_state_dict(state["opt_d"])
            gen.set_state(state["rng"])
        start, history = state["step"], state["history"]
    for step in range(start, recipe.steps):
        tic = time.perf_counter()
        real_idx = torch.randint(N, (recipe.batch,), generator=gen)
        fake_idx = torch.randint(N, (recipe.batch,), generator=gen)
        z = torch.randn(recipe.batch, model.config.latent_dim, generator=gen)
        c_fake, c_real = data.condition[fake_idx], data.condition[real_idx]

        out = model(z, data.bones[fake_idx], data.cameras[fake_idx], generator=gen)
        fake = discriminator_inputs(out.rgb, out.raw, out.normals, data.faces[fake_idx], face)
        eik = eikonal_loss(out.gradients) if len(out.gradients) else out.rgb.new_zeros(())
        loss_g = softplus(-disc(fake, c_fake)).mean() + recipe.eikonal * eik
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        opt_g.step()

        real = data.inputs(real_idx, face)
        fake = {k: v.detach() for k, v in fake.items()}
        loss_d = softplus(disc(fake, c_fake)).mean() + softplus(-disc(real, c_real)).mean()
        r1 = torch.zeros(())
        if step % recipe.r1_every == 0 and recipe.gamma > 0:
            r1 = r1_penalty_dict(disc, real, c_real)
            loss_d = loss_d + recipe.gamma / 2 * recipe.r1_every * r1
        opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        opt_d.step()

        with torch.no_grad():
            for p_ema, p in zip(ema.parameters(), model.parameters()):
                p_ema.lerp_(p, 1 - recipe.ema)
        for k, v in (
            ("loss_g", loss_g.detach()),
            ("loss_d", loss_d.detach()),
            ("eikonal", eik.detach()),
            ("r1", r1.detach()),
            ("beta", model.density.sharpness.detach()),
            ("opacity", out.opacity.detach().mean()),
            ("seconds", time.perf_counter() - tic),
        ):
            history[k].append(float(v))
        if log is not None:
            log(step, history)
        if checkpoint and ((step + 1) % recipe.every == 0 or step + 1 == recipe.steps):
            save_atomic(
                checkpoint,
                {
                    "model": model.state_dict(),
                    "ema": ema.state_dict(),
                    "disc": disc.state_dict(),
                    "opt_g": opt_g.state_dict(),
                    "opt_d": opt_d.state_dict(),
                    "rng": gen.get_state(),
                    "step": step + 1,
                    "history": history,
                },
            )
    return ema, history
