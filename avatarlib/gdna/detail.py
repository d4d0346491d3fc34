"""gDNA's detail stage (supp. Sec. 1.2): normals with a detail code, on the frozen coarse shape.

The coarse occupancy surface is smooth. A normal field N(x_n, z_detail, f, n_coarse) predicts the
canonical normal at each surface point; skinned to posed space (:func:`avatarlib.normals.
skin_normals`) and seen from a camera, it is a normal map. It is trained with ``1 - cos`` against
the true normals (Eq. 5) and, so that the detail is sharp rather than the blurry average of all
the detail it cannot predict, with a non-saturating adversarial loss on the normal maps (Eqs. 6-10,
:mod:`avatarlib.adversarial`).

The geometry is frozen in this stage, so everything but the normal field is computed once: for
every training image the surface point seen by each pixel, its shape-neutral position x_n, the
coarse features f there, the coarse normal and the transform from a canonical normal to the
camera (gDNA's ``precompute.py`` caches the canonical point per pixel the same way). gDNA finds
the points by ray marching the posed occupancy through the deformer (128 steps + 8 secant steps,
:func:`avatarlib.gdna.raymarch.raymarch`); on a CPU the course meshes the canonical shape once,
poses the mesh by LBS with its predicted weights (gDNA's reposing) and rasterises it
(:mod:`avatarlib.rasterize`), which finds the same surface to well under a pixel (measured
in the course's detail chapter) far faster.

Differences from gDNA, for a CPU budget: the field predicts a correction to the coarse normal,
its last layer starting at zero (so training starts at the coarse shape); its coarse features
are the feature volume's (16 channels) and the coarse normal, not the occupancy network's 229
last-layer features; the normal loss is on the surface points seen by the training views (gDNA
samples 2000 scan points and finds them by root finding); 128 x 128 maps instead of 256 x 256;
the discriminator sees the pixels that the fake and the real map both cover, since the
course's coarse outlines are further from the scans' than gDNA's (``DetailRecipe.shared_figure``),
and sees them high-passed (``DetailRecipe.high_pass``, :class:`DiscriminatorInput`): on the
maps themselves a discriminator this size never leaves chance against the coarse maps; it
learns for its first 300 steps before the field feels it (``DetailRecipe.warmup``: a field that
starts at the coarse shape gives it nothing else to learn from) with R1 at StyleGAN2-ADA's rule
of thumb for 128 x 128 maps in batches of 8 (gamma 0.4, gDNA's 10 is for 256 x 256).

Legend: ``S`` subjects, ``I`` images (subject, view), ``P`` cached pixels of all images,
``M`` pixels of a batch, ``B`` batch of images, ``Z`` detail code size, ``C`` features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn.functional import normalize

from .. import adversarial as gan
from .._checks import check_number, check_tensor
from ..body.lbs import blend_transforms
from ..checkpoint import Checkpointed
from ..discriminator import STDDEV_GROUP, Discriminator
from ..distributed import ONE, Ranks
from ..encoding import PositionalEncoding
from ..meshing import field_normals
from ..mlp import ImplicitMLP
from ..normals import BACKGROUND, aggregate_normals, figure_of
from ..rasterize import rasterize, view_rotation
from ..training import check_finite, descend
from .generator import sample_volume
from .latent_codes import LatentCodes
from .spectrum import gaussian_high_pass


class NormalField(nn.Module):
    """(x_n (N, 3), z (N, Z), features (N, C), coarse normals (N, 3)) -> unit normals (N, 3).

    gDNA's is 8 x 256 with a skip, 4 frequencies (6 for THuman), inputs gamma(x_n), z_detail and
    229 occupancy features. This one predicts n = normalize(n_coarse + MLP(...)), the MLP's
    last layer at zero, so an untrained field returns the coarse normal.
    """

    def __init__(
        self,
        code_dim: int = 32,
        feature_dim: int = 16,
        width: int = 128,
        depth: int = 4,
        frequencies: int = 6,
    ):
        super().__init__()
        self.code_dim, self.feature_dim = code_dim, feature_dim
        self.encoding = PositionalEncoding(3, frequencies)
        self.mlp = ImplicitMLP(
            self.encoding.out_features + code_dim + feature_dim + 3,
            3,
            width,
            depth,
            weight_norm=False,
        )
        with torch.no_grad():
            self.mlp.layers[-1].weight.zero_()
            self.mlp.layers[-1].bias.zero_()

    def forward(
        self, x: torch.Tensor, z: torch.Tensor, features: torch.Tensor, coarse: torch.Tensor
    ) -> torch.Tensor:
        dims = {}
        check_tensor("x", x, ("N", 3), dims)
        check_tensor("z", z, ("N", self.code_dim), dims)
        check_tensor("features", features, ("N", self.feature_dim), dims)
        check_tensor("coarse", coarse, ("N", 3), dims)
        h = torch.cat([self.encoding(x), z, features, coarse], -1)
        return normalize(coarse + self.mlp(h), dim=-1)


class SurfaceCache(NamedTuple):
    """The surface seen by every pixel of a set of images, flattened over images.

    image_subject, image_view: (I,) long; offsets: (I + 1,) long, image i owns rows
    offsets[i]:offsets[i + 1]; pixel: (P,) long, the row-major pixel index in its image;
    neutral (P, 3), features (P, C), coarse (P, 3) canonical unit normals; to_camera (P, 3, 3)
    takes a canonical normal to camera axes (the view rotation times M^-T);
    resolution: the image side.
    """

    image_subject: torch.Tensor
    image_view: torch.Tensor
    offsets: torch.Tensor
    pixel: torch.Tensor
    neutral: torch.Tensor
    features: torch.Tensor
    coarse: torch.Tensor
    to_camera: torch.Tensor
    resolution: int

    def rows(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M,) the cache rows of images (B,) long, and (M,) the batch position of each."""
        images_held = len(self.offsets) - 1
        if len(images) and not (0 <= int(images.min()) and int(images.max()) < images_held):
            raise ValueError(
                f"images: expected indices in [0, {images_held}), got "
                f"{int(images.min())} to {int(images.max())}"
            )
        start, stop = self.offsets[images], self.offsets[images + 1]
        counts = stop - start
        batch = torch.repeat_interleave(torch.arange(len(images), device=images.device), counts)
        first = torch.repeat_interleave(start - torch.cumsum(counts, 0) + counts, counts)
        return first + torch.arange(int(counts.sum()), device=images.device), batch

    @classmethod
    def concatenate(cls, caches: list) -> SurfaceCache:
        """One cache of the images of several caches (same resolution), in order."""
        sizes = torch.tensor([0] + [int(c.offsets[-1]) for c in caches]).cumsum(0)
        offsets = torch.cat([c.offsets[:-1] + s for c, s in zip(caches, sizes)] + [sizes[-1:]])
        cat = {
            k: torch.cat([getattr(c, k) for c in caches])
            for k in (
                "image_subject",
                "image_view",
                "pixel",
                "neutral",
                "features",
                "coarse",
                "to_camera",
            )
        }
        return cls(offsets=offsets, resolution=caches[0].resolution, **cat)


def surface_cache(
    model,
    z: torch.Tensor,
    betas: torch.Tensor,
    bones: torch.Tensor,
    azimuths: torch.Tensor,
    bounds: torch.Tensor,
    resolution: int,
    extent: float,
    centre=(0.0, 0.0),
    subject: int = 0,
    mesh_resolution: int = 128,
    mesh=None,
) -> SurfaceCache:
    """The surface seen by every pixel of one posed coarse avatar from several views.

    model: a :class:`avatarlib.gdna.coarse.CoarseModel`; z (1, Z) shape code, betas (1, K), bones
    (1, J, 4, 4) of the pose; azimuths (V,) radians; bounds (2, 3) of its canonical space for
    meshing (MISE at ``mesh_resolution``), or ``mesh`` = (vertices (V, 3), faces (F, 3)) if
    already extracted; the camera as in :func:`avatarlib.rasterize.rasterize`.
    """
    check_tensor("bones", bones, (1, len(model.parents), 4, 4))
    check_tensor("azimuths", azimuths, ("V",))
    if mesh is None:
        mesh = model.mesh(z, betas, bounds, mesh_resolution)
        mesh = mesh.vertices, mesh.faces
    canonical = torch.as_tensor(mesh[0], dtype=torch.float32)
    faces = torch.as_tensor(mesh[1], dtype=torch.long)
    posed = model.repose(canonical, z, bones)[0]
    volume = model.generator(z).detach()
    parts = []
    for azimuth in azimuths.tolist():
        R = view_rotation(azimuth)
        fragments = rasterize(posed @ R.T, faces, resolution, extent, centre)
        x = fragments.interpolate(canonical, faces)  # (M, 3) on the mesh
        with torch.no_grad():
            weights = model.weights(x, z.expand(len(x), -1))
            neutral = model.warp(x[None], betas)[0]
            features = sample_volume(volume, neutral[None], model.bounds)[0]
            M = blend_transforms(weights[None], bones)[0, :, :, :3]  # (M, 3, 3)
        coarse = field_normals(lambda p: model.canonical(p[None], z, betas, volume)[0], x)
        parts.append(
            dict(
                pixel=fragments.mask.flatten().nonzero()[:, 0],
                neutral=neutral,
                features=features,
                coarse=coarse,
                to_camera=R @ torch.linalg.inv(M).transpose(-1, -2),
            )
        )
    counts = torch.tensor([0] + [len(p["pixel"]) for p in parts])
    cat = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    return SurfaceCache(
        torch.full((len(azimuths),), subject),
        torch.arange(len(azimuths)),
        counts.cumsum(0),
        resolution=resolution,
        **cat,
    )


def camera_normals(cache: SurfaceCache, rows: torch.Tensor, canonical: torch.Tensor):
    """Unit camera-axis normals (M, 3) of canonical normals (M, 3) at cache rows (M,)."""
    return normalize((cache.to_camera[rows] @ canonical[..., None])[..., 0], dim=-1)


def paint(
    cache: SurfaceCache, images: torch.Tensor, rows_batch: tuple, normals: torch.Tensor
) -> torch.Tensor:
    """Normal maps (B, 3, H, W): ``normals`` (M, 3) at their pixels, BACKGROUND elsewhere."""
    rows, batch = rows_batch
    r = cache.resolution
    flat = normals.new_full((len(images) * r * r, 3), BACKGROUND)
    flat = flat.index_put((batch * r * r + cache.pixel[rows],), normals)
    return flat.view(len(images), r, r, 3).permute(0, 3, 1, 2)


def render_normal_maps(
    field: NormalField | None,
    cache: SurfaceCache,
    images: torch.Tensor,
    codes: torch.Tensor | None = None,
    sigma: float | None = None,
) -> torch.Tensor:
    """Normal maps (B, 3, H, W) of cached images (B,) long: the field's normals with detail codes
    (S, Z) of the cache's subjects, or the coarse shape's normals when ``field`` is None; with
    ``sigma``, the field's normals aggregated with the coarse ones (gDNA supp. Eq. 11, as at
    inference)."""
    check_tensor("images", images, ("B",), floating=False)
    rows, batch = cache.rows(images)
    n = cache.coarse[rows]
    if field is not None:
        if codes is None:
            raise ValueError("codes: the normal field needs the detail codes (S, Z)")
        z = codes[cache.image_subject[images][batch]]
        n = field(cache.neutral[rows], z, cache.features[rows], n)
        if sigma is not None:
            n = aggregate_normals(n, cache.coarse[rows], sigma)
    return paint(cache, images, (rows, batch), camera_normals(cache, rows, n))


def cosine_loss(fake: torch.Tensor, real: torch.Tensor, ranks: Ranks = ONE) -> torch.Tensor:
    """gDNA supp. Eq. 5, mean 1 - cos over the pixels where both maps (B, 3, H, W) see the
    figure (a pixel off the figure holds BACKGROUND in every channel); 0 where none does. On
    several ``ranks``, this rank's share of the mean over all ranks' pixels
    (:meth:`~avatarlib.distributed.Ranks.mean_over`)."""
    both = figure_of(fake) & figure_of(real)  # (B, H, W)
    cos = (normalize(fake, dim=1) * normalize(real, dim=1)).sum(1)
    return ranks.mean_over(1 - cos[both])


@dataclass
class DetailRecipe:
    """How to train the detail stage (gDNA's values in brackets)."""

    steps: int = 2000
    batch: int = 8  # images a step [8 scans, one view each]
    lr: float = gan.LEARNING_RATE  # both networks [2e-3]
    adversarial: float = 0.2  # weight of Eq. 6; 0: Eq. 5 alone [1; at 1 here, more noise]
    gamma: float = 0.4  # R1; StyleGAN2-ADA's rule 0.0002 x 128^2 / 8 [10 at 256^2]
    r1_every: int = gan.R1_EVERY  # [16]
    code_reg: float = 1e-3  # the detail codes' mean square [1e-3]
    shared_figure: bool = True  # D sees the pixels both maps cover, not the coarse outline [no]
    high_pass: float = 2.0  # D sees the maps minus a blur of this many pixels; 0: the maps [0]
    warmup: int = 300  # first steps: D learns, the field takes 1 - cos alone [0]
    g_betas: tuple = (0.9, 0.999)  # the field's and codes' Adam; D's is (0, 0.99) [same]
    every: int = 100  # steps between checkpoints


def train_detail(
    field: NormalField,
    codes: LatentCodes,
    discriminator: Discriminator | None,
    cache: SurfaceCache,
    real: torch.Tensor,
    recipe: DetailRecipe = DetailRecipe(),
    checkpoint: str | None = None,
    progress: bool = True,
    seed: int = 0,
) -> list[dict]:
    """Train the normal field and the detail codes (the only trainable parts, gDNA's
    ``configure_optimizers`` of the fine stage) on cached images: each step draws ``batch``
    images, the discriminator (none when ``recipe.adversarial`` is 0) takes one step on them and
    their fakes (Eq. 10, lazy R1), then the field and codes take one on Eq. 9: 1 - cos +
    adversarial x Eq. 6 + code_reg x |z|^2, without Eq. 6 during the first ``recipe.warmup``
    steps. Adam ``recipe.g_betas`` for the field and codes, (0, 0.99) for the discriminator.

    The discriminator sees both maps as :class:`DiscriminatorInput` shows them: with
    ``recipe.shared_figure`` cut to the pixels both cover (:func:`shared_figure`; the field
    cannot move the coarse outline, so a discriminator that sees it would push the field to
    paint over outline errors instead of drawing detail), with ``recipe.high_pass`` minus their
    blur; R1 is taken on the real maps as it sees them.

    Under torchrun each rank renders its share of every batch (whole minibatch-deviation
    groups of the discriminator, :meth:`~avatarlib.distributed.Ranks.shard`) and the gradients
    are averaged: the run equals one process's on the whole batch (``tests/test_distributed.py``).

    Args:
        field, codes: trained in place.
        discriminator: on (B, 3, H, W) normal maps, trained in place; None when
            ``recipe.adversarial`` is 0.
        cache: the surface seen by every pixel of I training images.
        real: (I, 3, H, W) the true normal map of every cached image, in the cache's order.
        recipe: the steps, batch, learning rate and loss weights.
        checkpoint: the resume file, saved every ``recipe.every`` steps (None: none); a later
            call with it continues where the run stopped.
        progress: show a progress bar.
        seed: of the generator the batches are drawn from.

    Returns:
        The history: per step, a dict of its losses over the whole batch (``step``,
        ``normal``, and with the adversarial loss ``d``, ``g``, and ``r1`` on the steps that
        compute it).
    """
    images = len(cache.offsets) - 1
    check_tensor("real", real, (images, 3, cache.resolution, cache.resolution))
    if recipe.adversarial > 0 and discriminator is None:
        raise ValueError("discriminator: needed when recipe.adversarial > 0")
    discriminator = discriminator if recipe.adversarial > 0 else None  # no D steps without Eq. 6
    shown = DiscriminatorInput(real, recipe) if discriminator is not None else None
    parts = _trained_parts(field, codes, discriminator, recipe)
    g_opt, d_opt = parts["g_opt"], parts.get("d_opt")
    config = {"model": "NormalField", **vars(recipe), "steps": None, "seed": seed}
    generator = torch.Generator().manual_seed(seed)
    run = Checkpointed(checkpoint, parts, config, generator, recipe.every)
    bar = run.steps(recipe.steps, "gDNA detail", progress and run.ranks.main)
    mine = run.ranks.shard(recipe.batch, STDDEV_GROUP if discriminator is not None else 1)
    for step in bar:
        batch = torch.randint(images, (recipe.batch,), generator=generator, device=generator.device)
        batch = batch[mine]
        fake = render_normal_maps(field, cache, batch, codes.codes)
        normal = cosine_loss(fake, real[batch], run.ranks)
        loss = normal + recipe.code_reg * codes.regulariser(cache.image_subject[batch])
        logs = {}
        if discriminator is not None:
            shown_real, shown_fake = shown(real[batch], fake)
            logs = _discriminator_step(discriminator, d_opt, shown_real, shown_fake, step, recipe)
            g_adv = _adversarial_loss(discriminator, shown_fake)
            if step >= recipe.warmup:
                loss = loss + recipe.adversarial * g_adv
            logs["g"] = g_adv.item()
        total, normal, *values = run.ranks.mean([loss.item(), normal.item(), *logs.values()])
        logs = dict(zip(logs, values))  # the whole batch's, on every rank
        check_finite(total, step, logs, "detail loss")
        descend(g_opt, loss)
        run.history.append({"step": step, "normal": normal, **logs})
        bar.set_postfix(normal=f"{normal:.4f}", refresh=False)
    return run.history


class DiscriminatorInput:
    """What the discriminator sees of a real map and a fake one (B, 3, H, W) each.

    With ``recipe.shared_figure``, both cut to the pixels both cover (:func:`shared_figure`).
    With ``recipe.high_pass`` sigma > 0, both minus their blur over the figure
    (:func:`avatarlib.gdna.spectrum.gaussian_high_pass`), times one gain that gives the training
    maps' residual unit standard deviation: the wrinkles, 4 to 8 pixels a period, are most of
    what is left, while pose, view and the shading of the limbs, which vary far more from map to
    map than the wrinkles do, are taken away. On whole maps the discriminator stayed at chance
    against the coarse maps in every variant tried (learning rates, R1 weights, the outline
    shown, the coarse map as extra channels, patches, 4 x the width); on the residual it tells
    them apart on new people within a few hundred steps (``python -m pipeline.detail_audit
    --part ladder``, ``tests/test_detail_stage.py``).
    """

    def __init__(self, real: torch.Tensor, recipe: DetailRecipe):
        """real: (I, 3, H, W) all training maps, for the gain."""
        self.shared, self.sigma, self.gain = recipe.shared_figure, recipe.high_pass, 1.0
        check_number("recipe.high_pass", self.sigma, 0.0)
        if self.sigma > 0:
            residual = gaussian_high_pass(real, figure_of(real), self.sigma)
            self.gain = 1.0 / float(residual[figure_of(real)[:, None].expand_as(residual)].std())

    def __call__(self, real: torch.Tensor, fake: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.shared:
            real, fake = shared_figure(real, fake)
        if self.sigma > 0:
            real, fake = (
                self.gain * gaussian_high_pass(m, figure_of(m), self.sigma) for m in (real, fake)
            )
        return real, fake


def shared_figure(real: torch.Tensor, fake: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal maps real and fake (B, 3, H, W) with every pixel that is not on the figure in both
    set to the background."""
    check_tensor("real", real, ("B", 3, "H", "W"))
    check_tensor("fake", fake, tuple(real.shape))
    both = (figure_of(real) & figure_of(fake))[:, None]
    return torch.where(both, real, BACKGROUND), torch.where(both, fake, BACKGROUND)


def _trained_parts(
    field: NormalField, codes: LatentCodes, discriminator: Discriminator | None, recipe
) -> dict:
    """The parts a run trains and saves: the field and codes with their Adam (``g_betas``),
    and the discriminator with its own (0, 0.99) unless it is None, both at ``lr``."""
    adam = lambda parameters, betas: torch.optim.Adam(parameters, lr=recipe.lr, betas=betas)
    parts = {
        "field": field,
        "codes": codes,
        "g_opt": adam([*field.parameters(), *codes.parameters()], tuple(recipe.g_betas)),
    }
    if discriminator is not None:
        d_opt = adam(discriminator.parameters(), gan.ADAM_BETAS)
        parts.update(discriminator=discriminator, d_opt=d_opt)
    return parts


def _adversarial_loss(discriminator: Discriminator, fake: torch.Tensor) -> torch.Tensor:
    """Eq. 6 on the fake maps (B, 3, H, W), its gradient reaching them but not D's weights."""
    discriminator.requires_grad_(False)
    loss = gan.generator_loss(discriminator(fake))
    discriminator.requires_grad_(True)
    return loss


def _discriminator_step(
    discriminator: Discriminator,
    optimiser: torch.optim.Optimizer,
    real: torch.Tensor,
    fake: torch.Tensor,
    step: int,
    recipe: DetailRecipe,
) -> dict:
    """One step of the discriminator on Eq. 10 with the lazy R1 on the real maps (B, 3, H, W)
    and the fakes (B, 3, H, W), detached; returns its logs (``r1`` on the steps it is on)."""
    d_loss = gan.discriminator_loss(discriminator(real), discriminator(fake.detach()))
    weight = gan.r1_weight(step, recipe.gamma, recipe.r1_every)
    loss, logs = d_loss, {}
    if weight:
        r1 = gan.r1_penalty(discriminator, real)
        loss = loss + weight * r1
        logs["r1"] = r1.item()
    descend(optimiser, loss)
    logs["d"] = d_loss.item()
    return logs


def normal_consistency(fake: torch.Tensor, real: torch.Tensor) -> float:
    """Mean cosine between two sets of normal maps (B, 3, H, W) where both see the figure."""
    return 1.0 - float(cosine_loss(fake, real))
