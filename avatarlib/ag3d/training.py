"""Training AG3D: the non-saturating GAN on an image collection, with R1, eikonal and EMA.

Each step draws a batch of real images and, independently, a batch of labels (pose, body shape
and camera) from the same collection (EG3D draws the generator's conditioning from the data);
the generator renders new people with those labels. Then:

* G step: sum_i lambda_i softplus(-D_i(fake)) + lambda_eik mean (|grad d| - 1)^2;
* D step: sum_i lambda_i [softplus(D_i(fake)) + softplus(-D_i(real)) + gamma / 2 R1_i], R1_i
  the squared gradient of head i on its real input, lazily (every ``r1_every`` steps, weighted
  by the interval);
* an exponential moving average of the generator's weights (EG3D's G_ema) is what is sampled.

That is AG3D supp. Eq. 1: one loss per discriminator i (image, face, normal, face normal), each
with its weight lambda_i (1, 1, 0.05, 0.05) and R1 weight 5 (gamma = 10); and in two stages, the
normal discriminators joining at step ``normal_from`` (heads whose weight is 0 are not run).

AG3D's released code does otherwise (``recipe.summed``): the heads' logits, lambda_i times each,
are summed into one logit S under one loss, softplus(-S) for G and softplus(S_fake) +
softplus(-S_real) for D, with one R1 on S, |grad S|^2 = sum_i lambda_i^2 R1_i (the heads see
disjoint inputs). Under Adam a head with its own loss trains at full strength whatever lambda_i
multiplies it (Adam divides the scale out), so in Eq. 1's form lambda_i only scales the
generator's gradient; in the summed form it scales the head's logit, its gradient and its R1
(by lambda_i^2), and sigma(-S) gates every head's push on G by how real the whole is judged.

Every ``recipe.probe_every`` steps the history records the cosine between the generator's
gradients through the normal heads and through the image heads (``grad_cosine``; NaN on other
steps): below 0, the two kinds of discriminator pull the generator apart.

The fakes of the D step are the G step's, detached, which saves a second rendering.

Under torchrun each rank renders its share of every batch (whole minibatch-deviation groups of
the discriminators, :meth:`~avatarlib.distributed.Ranks.shard`), each image's ray samples from
its own stream, seeded from the run's; the gradients are averaged (``descend``), and the steps
and EMA are then the same on every rank: the run equals one process's on the whole batch.

The run saves a checkpoint every ``every`` steps (:class:`~avatarlib.checkpoint.Checkpointed`)
and resumes from it to the same result; its recipe (but the number of steps), seed and face
size are its config, and resuming it with others is an error.

Legend: ``N`` images, ``B`` batch, ``r`` rendered side.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import NamedTuple

import torch

from .. import adversarial as gan
from .._checks import check_tensor
from ..checkpoint import Checkpointed
from ..discriminator import STDDEV_GROUP
from ..training import descend
from .discriminator import AG3DDiscriminator, discriminator_inputs
from .model import AG3D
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


def _weights() -> dict:
    return {"image": 1.0, "face": 1.0, "normal": 0.05, "face_normal": 0.05}


@dataclasses.dataclass
class AG3DRecipe:
    steps: int = 2000
    batch: int = 4
    g_lr: float = 1e-3  # below D's: the issue's and our runs' experience (EG3D: 2.5e-3)
    d_lr: float = 2e-3
    weights: dict = dataclasses.field(default_factory=_weights)  # lambda_i per head (supp. Eq. 1)
    normal_from: int = 0  # the step the normal heads join at (the second stage)
    gamma: float = 10.0  # R1 weight: gamma / 2 = 5 on each head's squared gradient (AG3D)
    r1_every: int = 16
    eikonal: float = 0.1  # AG3D's default lambda_eikonal
    ema: float = 0.998  # per step (EG3D's 10 kimg at batch 32, scaled to batch 4)
    every: int = 50  # checkpoint interval
    summed: bool = False  # AG3D's code: the heads' weighted logits summed, one loss, one R1
    probe_every: int = 0  # steps between gradient cosines of normal and image heads (0: none)


HISTORY = ("loss_g", "loss_d", "eikonal", "r1", "beta", "opacity", "grad_cosine", "seconds")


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
    """``recipe.steps`` steps of G then D.

    Args:
        model, disc: the generator and its discriminator (on ``data.condition``), trained in place.
        data: the N training images and their labels.
        recipe: the steps, batch, learning rates and regularisers.
        checkpoint: the resume file, saved every ``recipe.every`` steps (None: none); a later
            call with it continues where the run stopped. The recipe (but its steps), seed and
            face are its config: resuming with others is an error.
        seed, face: of the generator of the batches, codes and ray samples; face crops' side.
        log: called as ``log(step, history)`` after every step, or None.

    Returns:
        The EMA model and the history, a dict of lists (per step: loss_g, loss_d, eikonal, r1
        (0 when not computed), beta, opacity, grad_cosine (NaN when not probed), seconds).
    """
    N = check_tensor("rgb", data.rgb, ("N", 3, "H", "H")).shape[0]
    if recipe.steps < 0 or recipe.batch < 1:
        raise ValueError(
            f"steps, batch: expected >= 0 and >= 1, got {recipe.steps}, {recipe.batch}"
        )
    opt_g, opt_d = _optimisers(model, disc, recipe)
    ema = copy.deepcopy(model).requires_grad_(False)
    gen = torch.Generator().manual_seed(seed)
    parts = {"model": model, "ema": ema, "disc": disc, "opt_g": opt_g, "opt_d": opt_d}
    config = {"model": "AG3D", **dataclasses.asdict(recipe), "steps": None}
    config.update(seed=seed, face=face)
    run = Checkpointed(checkpoint, parts, config, gen, recipe.every, {k: [] for k in HISTORY})
    ranks = run.ranks
    mine = ranks.shard(recipe.batch, STDDEV_GROUP)  # this rank's share of every batch
    drawn = dict(generator=gen, device=gen.device)  # the whole batch's draws, on every rank
    for step in run.steps(recipe.steps):
        tic = time.perf_counter()
        real_idx = torch.randint(N, (recipe.batch,), **drawn)[mine]
        fake_idx = torch.randint(N, (recipe.batch,), **drawn)[mine]
        z = torch.randn(recipe.batch, model.config.latent_dim, **drawn)[mine].to(data.rgb)
        seeds = torch.randint(2**62, (recipe.batch,), **drawn)[mine]
        rays = [torch.Generator().manual_seed(int(s)) for s in seeds]  # one stream an image
        out = model(z, data.bones[fake_idx], data.cameras[fake_idx], generator=rays)
        fake = discriminator_inputs(out.rgb, out.raw, out.normals, data.faces[fake_idx], face)
        fake = (fake, data.condition[fake_idx])
        weights = head_weights(disc, recipe, step)
        probe = recipe.probe_every > 0 and step % recipe.probe_every == 0
        loss_g, eik, cosine = _generator_step(
            model, disc, opt_g, out, fake, weights, recipe, ranks, probe
        )
        real = (data.inputs(real_idx, face), data.condition[real_idx])
        loss_d, r1 = _discriminator_step(disc, opt_d, real, fake, weights, step, recipe)
        with torch.no_grad():
            for p_ema, p in zip(ema.parameters(), model.parameters()):
                p_ema.lerp_(p, 1 - recipe.ema)
        values = [loss_g, loss_d, eik, r1, model.density.sharpness, out.opacity.mean(), cosine]
        values = ranks.mean([float(v.detach()) for v in values] + [time.perf_counter() - tic])
        for k, v in zip(HISTORY, values):
            run.history[k].append(v)
        if log is not None:
            log(step, run.history)
    return ema, run.history


def _optimisers(model: AG3D, disc: AG3DDiscriminator, recipe: AG3DRecipe):
    """Adam (0, 0.99) for G at ``g_lr`` and D at ``d_lr``. The density's beta is one number
    that Adam would move by about g_lr a step: it goes at a tenth of the pace."""
    density = list(model.density.parameters())
    others = [p for p in model.parameters() if all(p is not q for q in density)]
    opt_g = torch.optim.Adam(
        [{"params": others}, {"params": density, "lr": recipe.g_lr / 10}],
        recipe.g_lr,
        betas=gan.ADAM_BETAS,
    )
    return opt_g, torch.optim.Adam(disc.parameters(), recipe.d_lr, betas=gan.ADAM_BETAS)


def head_weights(disc: AG3DDiscriminator, recipe: AG3DRecipe, step: int) -> dict:
    """lambda_i of each of ``disc``'s heads at ``step``: the recipe's, the normal heads' 0
    before ``recipe.normal_from``; heads of weight 0 are left out."""
    weights = {}
    for k in disc.heads:
        if k not in recipe.weights:
            raise ValueError(f"recipe.weights: no weight for the head {k!r}")
        if recipe.weights[k] and ("normal" not in k or step >= recipe.normal_from):
            weights[k] = recipe.weights[k]
    return weights


def generator_objective(logits: dict, weights: dict, summed: bool) -> tuple:
    """The generator's adversarial loss on the heads' logits ``{name: (B,)}`` with weights
    ``{name: lambda_i}``, and its part through each head: ``(loss, {name: part})``, the parts'
    gradients summing to the loss's.

    Eq. 1's form: loss = sum_i lambda_i softplus(-D_i), part_i its ith term. The summed form:
    loss = softplus(-S), S = sum_i lambda_i D_i, part_i = -sigma(-S) lambda_i D_i with sigma(-S)
    held fixed (the chain rule's split of d softplus(-S) = -sigma(-S) dS).
    """
    if not summed:
        parts = {k: w * gan.generator_loss(logits[k]) for k, w in weights.items()}
        return sum(parts.values()), parts
    total = sum(w * logits[k] for k, w in weights.items())
    gate = torch.sigmoid(-total).detach()
    parts = {k: -(gate * w * logits[k]).mean() for k, w in weights.items()}
    return gan.generator_loss(total), parts


def _generator_step(model, disc, optimiser, out, fake: tuple, weights, recipe, ranks, probe):
    """One step of G on the adversarial loss (:func:`generator_objective`) + eikonal x mean
    (|grad d| - 1)^2; fake: (``out``'s discriminator inputs, (B, c) their condition). Returns
    (the loss, the eikonal term; on several ``ranks``, this rank's share of them; with
    ``probe``, the cosine of the gradients through the normal and the image heads, else NaN)."""
    eik = eikonal_loss(out.gradients, ranks)
    loss, parts = generator_objective(disc.logits(*fake, weights), weights, recipe.summed)
    cosine = _gradient_cosine(model, parts) if probe else eik.new_full((), float("nan"))
    loss = loss + recipe.eikonal * eik
    descend(optimiser, loss)
    return loss, eik, cosine


def _gradient_cosine(model, parts: dict) -> torch.Tensor:
    """The cosine between the gradients in ``model``'s weights of the normal heads' parts and of
    the others' (NaN when one side has no head); the graph is kept for the step."""
    sides = [[v for k, v in parts.items() if ("normal" in k) == normal] for normal in (True, False)]
    if not all(sides):
        return next(iter(parts.values())).new_full((), float("nan"))
    params = [p for p in model.parameters() if p.requires_grad]
    flat = []
    for side in sides:
        grads = torch.autograd.grad(sum(side), params, retain_graph=True, materialize_grads=True)
        flat.append(torch.cat([g.flatten() for g in grads]))
    return torch.nn.functional.cosine_similarity(*flat, dim=0)


def _discriminator_step(disc, optimiser, real: tuple, fake: tuple, weights: dict, step, recipe):
    """One step of D: Eq. 1's sum_i lambda_i [softplus(D_i(fake)) + softplus(-D_i(real))] with
    the lazy R1 of each head on its real input inside its lambda_i, or (``recipe.summed``)
    softplus(S(fake)) + softplus(-S(real)) with R1 on S, sum_i lambda_i^2 R1_i; real, fake:
    (the inputs, (B, c) their condition), the fakes then detached. Returns (the loss, the R1
    term: 0 on the steps it is off)."""
    (real, c_real), (fake, c_fake) = real, fake
    fake = {k: v.detach() for k, v in fake.items()}
    fake_logits = disc.logits(fake, c_fake, weights)
    real_logits = disc.logits(real, c_real, weights)
    if recipe.summed:
        total = lambda logits: sum(w * logits[k] for k, w in weights.items())
        loss = gan.discriminator_loss(total(real_logits), total(fake_logits))
    else:
        loss = sum(
            w * gan.discriminator_loss(real_logits[k], fake_logits[k]) for k, w in weights.items()
        )
    r1 = loss.new_zeros(())
    r1_weight = gan.r1_weight(step, recipe.gamma, recipe.r1_every)
    if r1_weight:
        power = 2 if recipe.summed else 1  # |grad sum_i lambda_i D_i|^2 over disjoint inputs
        r1 = sum(
            w**power * gan.r1_penalty(disc.heads[k], real[k], c_real) for k, w in weights.items()
        )
        loss = loss + r1_weight * r1
    descend(optimiser, loss)
    return loss, r1
