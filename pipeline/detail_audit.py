"""Diagnostics of gDNA's detail stage before any long training (issue 42, section 1).

    python -m pipeline.detail_audit                  # all three parts
    python -m pipeline.detail_audit --part cue       # or metric, or ladder
    python -m pipeline.detail_audit --part ladder --rungs R1,R2

writes ``out/detail_audit.json`` and ``out/detail_audit.md`` (each part updates its own entry,
so partial results survive). The parts:

1. **cue**: on the 64 training people's 1152 maps, each map's figure-masked high-pass energy
   and its 4-8 pixel band power, for the real maps, the coarse shape's maps of the same people
   and views, and the real maps without their wrinkles; the AUROC of each against real
   (:func:`pipeline.detail_metrics.auroc`). The world's cue exists if real vs unwrinkled
   reaches 0.95.
2. **metric**: :func:`pipeline.detail_metrics.detail_distance` on held-out people (32,
   from subject 64), split by subject into disjoint halves: the real-vs-real floor against
   the same people without wrinkles, blurred and noised, over several random splits; the
   mean band-power Frechet distance and the chapter-5 random ``FeatureNet`` FD beside it.
3. **ladder**: discriminators trained alone against fixed fakes, on subjects 0-47, scored on
   subjects 48-63 (held-out L_D and accuracy every 50 steps), rung by rung (:data:`RUNGS`).

Legend: ``I`` images (subject-major, 18 views a subject), ``H`` = ``W`` map side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np
import torch
from torch.nn import functional as F
from torch.nn.functional import normalize

from avatarlib import adversarial as gan
from avatarlib.discriminator import Discriminator
from avatarlib.gdna.detail import DetailRecipe, DiscriminatorInput, shared_figure
from avatarlib.gdna.spectrum import high_pass
from avatarlib.normals import BACKGROUND
from data_synth import normal_maps

from . import coarse
from .detail_metrics import (
    WRINKLE_BAND,
    auroc,
    band_powers,
    detail_band_features,
    detail_energy_features,
    figure_of,
)

VIEWS = normal_maps.VIEWS
SUBJECTS = coarse.SUBJECTS  # the training people, 0..63, whose coarse caches exist
HELD_OUT = (64, 32)  # first subject and count of the metric's held-out people
LADDER_SPLIT = 48  # the ladder's discriminators train on subjects 0..47, are scored on 48..63
NAME = "detail_audit"
HELD_STRIDE = 2  # the ladder scores every other view of its held-out people (16 x 9 pairs)


# --- the data ------------------------------------------------------------------------------


def training_sets(progress: bool = False) -> dict:
    """The training people's maps (I = 1152, 3, H, W): ``real``, ``unwrinkled`` and ``coarse``
    (the shipped coarse model's normals at the pixels of the same people and views), and the
    coarse model's ``cell_frequency``."""
    from .detail import all_maps, population_cache, real_maps, unwrinkled_maps
    from .detail_metrics import cell_frequency

    model, codes, _ = coarse.load()
    cache = population_cache(model, codes, SUBJECTS, progress=progress)
    return {
        "real": real_maps(SUBJECTS, progress=progress),
        "unwrinkled": unwrinkled_maps(SUBJECTS, progress=progress),
        "coarse": all_maps(None, cache),
        "cache": cache,
        "cell_frequency": cell_frequency(model),
    }


# --- 1. cue audit --------------------------------------------------------------------------


QUANTILES = (0.1, 0.25, 0.5)  # of the per-pixel high-pass energy, robust to sparse edges


def cue_statistics(maps: torch.Tensor, mask: torch.Tensor) -> dict:
    """Per map (I,) numpy: ``high_pass_energy``, the mean over the figure's inner pixels of the
    squared 5 x 5 high-pass (summed over channels); ``band_4_8``, its power in 4-8 pixel waves
    (:func:`pipeline.detail_metrics.band_powers`); ``band_share``, the second over the first;
    and ``high_pass_q10``, ``_q25``, ``_q50``: quantiles over the inner pixels of the squared
    high-pass, which the few strong edges inside a figure (hems, occluding limbs, the face)
    that dominate the mean do not move."""
    energy, band, quantiles = [], [], []
    for chunk, m in zip(maps.split(64), mask.split(64)):
        residual, inner = high_pass(chunk.permute(0, 2, 3, 1), m)
        count = inner.flatten(1).sum(1).clamp_min(1)
        pixel = residual.square().sum(-1)  # (B, H, W)
        energy.append(pixel.sum((1, 2)) / count)
        band.append(band_powers(chunk, m, WRINKLE_BAND)[:, 0].sum(-1))
        q = torch.tensor(QUANTILES, dtype=pixel.dtype)
        for k in range(len(pixel)):
            values = pixel[k][inner[k]]
            quantiles.append(torch.quantile(values, q) if len(values) else torch.zeros(len(q)))
    energy, band = torch.cat(energy).double().numpy(), torch.cat(band).double().numpy()
    quantiles = torch.stack(quantiles).double().numpy()
    return {
        "high_pass_energy": energy,
        "band_4_8": band,
        "band_share": band / np.maximum(energy, 1e-12),
        **{f"high_pass_q{round(100 * q):02d}": quantiles[:, j] for j, q in enumerate(QUANTILES)},
    }


def cue_audit(sets: dict) -> dict:
    """Part 1 (see the module text), on each map's own figure and on the pixels the real and
    the coarse map both cover (``shared``, the same mask for all three sets)."""
    real, unwrinkled, coarse_maps = sets["real"], sets["unwrinkled"], sets["coarse"]
    shared = figure_of(real) & figure_of(coarse_maps) & figure_of(unwrinkled)
    report = {"images": len(real), "cell_frequency": sets["cell_frequency"]}
    for where in ("own", "shared"):
        stats = {
            name: cue_statistics(maps, figure_of(maps) if where == "own" else shared)
            for name, maps in (("real", real), ("unwrinkled", unwrinkled), ("coarse", coarse_maps))
        }
        block = {}
        for stat in stats["real"]:
            block[stat] = {
                "median": {k: float(np.median(s[stat])) for k, s in stats.items()},
                "auroc_real_vs_unwrinkled": auroc(stats["real"][stat], stats["unwrinkled"][stat]),
                "auroc_real_vs_coarse": auroc(stats["real"][stat], stats["coarse"][stat]),
            }
        # the pairs: how often a real map beats the other map of the same person and view
        for other in ("unwrinkled", "coarse"):
            block[f"paired_real_above_{other}"] = {
                stat: float((stats["real"][stat] > stats[other][stat]).mean())
                for stat in stats["real"]
            }
        report[where] = block
    return report


# --- 2. the metric -------------------------------------------------------------------------


def held_out_sets(first: int = HELD_OUT[0], count: int = HELD_OUT[1]) -> dict:
    """Held-out people's maps (count x 18, 3, H, W): ``real`` and ``unwrinkled``."""
    from .detail import real_maps, unwrinkled_maps

    return {"real": real_maps(count, first=first), "unwrinkled": unwrinkled_maps(count, first)}


def damaged(real: torch.Tensor, unwrinkled: torch.Tensor, seed: int) -> dict:
    """The metric's cases of ``real`` maps (I, 3, H, W), each kept off the figure: without
    wrinkles, blurred (Gaussian sigma 1 pixel), noised (N(0, 0.3^2), as the ablation, and a
    faint N(0, 0.05^2)) and renormalised."""
    from kornia.filters import gaussian_blur2d

    on = figure_of(real)[:, None]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(real.shape, generator=g)
    cases = {
        "unwrinkled": unwrinkled,
        "blurred": gaussian_blur2d(real, (5, 5), (1.0, 1.0)),
        "noised": normalize(real + 0.3 * noise, dim=1),
        "noised_faint": normalize(real + 0.05 * noise, dim=1),
    }
    return {k: torch.where(on, v, real) for k, v in cases.items()}


def metric_audit(held: dict, train: dict | None = None, splits: int = 5) -> dict:
    """Part 2: per random split of the held-out people into disjoint halves A and B, the floor
    d(real_A, real_B) and d(case_A, real_B) for each :func:`damaged` case, for the course's
    detail metric :func:`pipeline.detail_metrics.detail_distance` (``energy``), for the
    Frechet distance on :func:`pipeline.detail_metrics.detail_band_features` (``band``, the
    mean band powers) and for the FD on chapter 5's fixed random FeatureNet (``random_fd``);
    with ``train``, also the coarse maps of 16 training people against real_B, over the floor
    of their real maps."""
    from avatarlib.frechet import FeatureNet, frechet_distance

    net = FeatureNet()
    features = {
        "energy": detail_energy_features,
        "band": detail_band_features,
        "random_fd": lambda maps: torch.cat([net(x) for x in maps.split(64)]),
    }
    people = len(held["real"]) // VIEWS
    pick = lambda subjects: (subjects[:, None] * VIEWS + torch.arange(VIEWS)).flatten()
    rows = []
    for split in range(splits):
        order = torch.randperm(people, generator=torch.Generator().manual_seed(split))
        a, b = pick(order[: people // 2]), pick(order[people // 2 :])
        sets = {"floor": held["real"][a]}
        sets.update(damaged(held["real"][a], held["unwrinkled"][a], seed=split))
        if train is not None:
            tr = torch.randperm(SUBJECTS, generator=torch.Generator().manual_seed(100 + split))
            t = pick(tr[: people // 2])
            sets.update(train_floor=train["real"][t], coarse=train["coarse"][t])
        row = {"split": split}
        for m, feature in features.items():
            reference = feature(held["real"][b])
            row[m] = {k: frechet_distance(feature(v), reference) for k, v in sets.items()}
        rows.append(row)
    summary = {}
    for m in features:
        cases = [k for k in rows[0][m] if k not in ("floor", "train_floor")]
        summary[m] = {}
        for k in cases:
            base = "train_floor" if k == "coarse" else "floor"
            ratios = np.array([r[m][k] / r[m][base] for r in rows])
            summary[m][k] = {
                "ratio_mean": float(ratios.mean()),
                "ratio_sd": float(ratios.std(ddof=1)),
                "ratio_min": float(ratios.min()),
                "distance_mean": float(np.mean([r[m][k] for r in rows])),
            }
        summary[m]["floor"] = {
            "mean": float(np.mean([r[m]["floor"] for r in rows])),
            "sd": float(np.std([r[m]["floor"] for r in rows], ddof=1)),
        }
    return {"splits": rows, "summary": summary, "people_per_half": people // 2}


# --- 3. the discriminator ladder -----------------------------------------------------------


def crude_maps(cache, seed: int = 0) -> torch.Tensor:
    """gDNA's start: the maps (I, 3, H, W) of an untrained normal field that is not a residual
    of the coarse normal (the course's NormalField with its last layer at PyTorch's default
    initialisation, its output normalised without the coarse normal added), random codes."""
    from avatarlib.gdna.detail import render_normal_maps

    from .detail import DETAIL_DIM, build

    field, _ = build(seed)
    field.mlp.layers[-1].reset_parameters()

    class NonResidual(torch.nn.Module):
        code_dim, feature_dim = field.code_dim, field.feature_dim

        def forward(self, x, z, features, coarse_normals):
            h = torch.cat([field.encoding(x), z, features, coarse_normals], -1)
            return normalize(field.mlp(h), dim=-1)

    codes = torch.randn(int(cache.image_subject.max()) + 1, DETAIL_DIM)
    with torch.no_grad():
        return torch.cat(
            [
                render_normal_maps(NonResidual(), cache, images, codes)
                for images in torch.arange(len(cache.offsets) - 1).split(64)
            ]
        )


def patch_corners(real: torch.Tensor, fake: torch.Tensor, size: int = 32, share: float = 0.6):
    """Per image (I, 3, H, W) pair, the top-left corners (list of (n, 2) long) of the
    ``size``-pixel windows of which at least ``share`` is on both figures (or, where no window
    is, at least 0.9 of the best window's share: a narrow side view)."""
    both = (figure_of(real) & figure_of(fake))[:, None].float()
    cover = F.avg_pool2d(both, size, 1)[:, 0]  # (I, H - size + 1, W - size + 1)
    best = cover.flatten(1).amax(1)
    return [(c >= min(share, 0.9 * float(b))).nonzero() for c, b in zip(cover, best)]


def crop(maps: torch.Tensor, images: torch.Tensor, corners: torch.Tensor, size: int):
    """(B, 3, size, size) windows of maps[images] at corners (B, 2) (row, column)."""
    r = torch.arange(size)
    rows = (corners[:, 0, None] + r)[:, :, None].expand(-1, size, size)
    cols = (corners[:, 1, None] + r)[:, None, :].expand(-1, size, size)
    picked = maps[images]  # (B, 3, H, W)
    b = torch.arange(len(images))[:, None, None].expand(-1, size, size)
    return picked.permute(0, 2, 3, 1)[b, rows, cols].permute(0, 3, 1, 2)


class Pairs:
    """Fixed (real, fake) training and held-out pairs for a rung: ``batch(generator)`` draws a
    training batch, ``held`` holds the held-out ones (real (N, C, h, h), fake (N, C, h, h))."""

    def __init__(
        self, real, fake, train_idx, held_idx, patch: int | None = None, per=4, corners=None
    ):
        self.real, self.fake, self.train_idx, self.patch, self.per = (
            real,
            fake,
            train_idx,
            patch,
            per,
        )
        if patch is None:
            self.held = real[held_idx], fake[held_idx]
        else:
            self.corners = patch_corners(real, fake, patch) if corners is None else corners
            g = torch.Generator().manual_seed(1234)
            images, corners = self._sample(held_idx.repeat_interleave(2), g)
            self.held = crop(real, images, corners, patch), crop(fake, images, corners, patch)

    def _sample(self, images, g):
        corners = []
        for i in images.tolist():
            c = self.corners[i]
            corners.append(c[torch.randint(len(c), (1,), generator=g)][0])
        return images, torch.stack(corners)

    def batch(self, g, size=8):
        images = self.train_idx[torch.randint(len(self.train_idx), (size,), generator=g)]
        if self.patch is None:
            return self.real[images], self.fake[images]
        images, corners = self._sample(images.repeat_interleave(self.per), g)
        return crop(self.real, images, corners, self.patch), crop(
            self.fake, images, corners, self.patch
        )


def evaluate(discriminator, real: torch.Tensor, fake: torch.Tensor, batch: int = 8) -> dict:
    """Held-out L_D (Eq. 10 without R1, mean over batches of ``batch`` reals and as many
    fakes, as in training, so the minibatch deviation sees batches alike) and accuracy (the
    share of reals with a positive logit and fakes with a negative one)."""
    with torch.no_grad():
        lr = torch.cat([discriminator(x) for x in real.split(batch)])
        lf = torch.cat([discriminator(x) for x in fake.split(batch)])
    return {
        "loss": float(F.softplus(-lr).mean() + F.softplus(lf).mean()),
        "accuracy": float(((lr > 0).float().mean() + (lf < 0).float().mean()) / 2),
    }


def train_discriminator(
    discriminator,
    pairs: Pairs,
    steps: int = 500,
    gamma: float = 0.4,
    every: int = 50,
    batch: int = 8,
    lr: float = gan.LEARNING_RATE,
    seed: int = 0,
    log: list | None = None,
    offset: int = 0,
    extra_eval: dict | None = None,
) -> list:
    """Train a discriminator alone on ``pairs`` (Eq. 10 with the lazy R1 of weight gamma / 2 x
    16 every 16 steps, Adam (0, 0.99) at ``lr``, as the detail recipe's D); held-out L_D and
    accuracy at step 0 and every ``every`` steps. ``extra_eval``: more held-out (real, fake)
    pairs scored beside, by name."""
    optimiser = torch.optim.Adam(discriminator.parameters(), lr=lr, betas=gan.ADAM_BETAS)
    g = torch.Generator().manual_seed(seed)
    log = [] if log is None else log
    for step in range(steps + 1):
        if step % every == 0 or step == steps:
            row = {"step": offset + step, **evaluate(discriminator, *pairs.held)}
            for name, held in (extra_eval or {}).items():
                row[name] = evaluate(discriminator, *held)
            log.append(row)
        if step == steps:
            break
        real, fake = pairs.batch(g, batch)
        loss = gan.discriminator_loss(discriminator(real), discriminator(fake))
        weight = gan.r1_weight(step, gamma, gan.R1_EVERY)
        if weight:
            loss = loss + weight * gan.r1_penalty(discriminator, real)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return log


NARROW = (16, 32, 64, 128, 128, 128)  # the shipped recipe's (pipeline.detail.build)
WIDE = tuple(4 * c for c in NARROW[:4])  # x 4, gDNA's 64 -> 512


@dataclasses.dataclass(frozen=True)
class Rung:
    """One rung of the ladder: what it is, its fakes (``unwrinkled``, ``coarse``, ``noised``
    for a control), the input
    (``maps``, ``high_pass``, ``paired`` [map, coarse map], ``patches`` of 32 x 32,
    ``high_pass_patches``), the
    discriminator's widths, gamma, its steps and the warm-up steps against crude fakes."""

    what: str
    fake: str = "coarse"
    input: str = "maps"
    widths: tuple = NARROW
    gamma: float = 0.4
    steps: int = 300
    shared: bool = True
    warmup: int = 0
    per: int = 4  # patches a batch image
    seed: int = 0  # of the discriminator's weights and the batches


# Full 128 x 128 maps cost 1.2-1.3 s a step on one contended core (the course's 16 -> 128 D,
# batch 8 real + 8 fake): those rungs take 300 steps, the cheap patch rungs 500.
RUNGS = {
    "R0": Rung(
        "control: real vs coarse, outlines visible (no shared figure)", shared=False, steps=100
    ),
    "R1": Rung("real vs unwrinkled", fake="unwrinkled"),
    "R2": Rung("real vs coarse"),
    "R2g10": Rung("real vs coarse, gamma 10 (the shipped recipe's)", gamma=10.0),
    "R3": Rung(
        "real vs coarse, both high-passed (minus a masked Gaussian, sigma 2 px)", input="high_pass"
    ),
    "R3u": Rung("real vs unwrinkled, both high-passed", fake="unwrinkled", input="high_pass"),
    "R3g10": Rung(
        "real vs coarse, both high-passed, gamma 10 (the shipped recipe's)",
        input="high_pass",
        gamma=10.0,
    ),
    "R3s1": Rung("real vs coarse, both high-passed, seed 1", input="high_pass", seed=1),
    "R4": Rung(
        "[map, coarse map] as 6 channels: real vs coarse (fake = [coarse, coarse])",
        input="paired",
        steps=150,
    ),
    "R4u": Rung(
        "[map, coarse map] as 6 channels: real vs unwrinkled", fake="unwrinkled", input="paired"
    ),
    "R5": Rung(
        "32 x 32 figure patches, real vs coarse (8 images x 4 patches a step)",
        input="patches",
        steps=500,
    ),
    "R5u": Rung(
        "32 x 32 figure patches, real vs unwrinkled", fake="unwrinkled", input="patches", steps=500
    ),
    "R3p": Rung(
        "32 x 32 patches, both high-passed, real vs coarse", input="high_pass_patches", steps=500
    ),
    "R3pu": Rung(
        "32 x 32 patches, both high-passed, real vs unwrinkled",
        fake="unwrinkled",
        input="high_pass_patches",
        steps=500,
    ),
    "R3pg0": Rung(
        "32 x 32 patches, both high-passed, real vs coarse, gamma 0",
        input="high_pass_patches",
        gamma=0.0,
        steps=500,
    ),
    "R3pg10": Rung(
        "32 x 32 patches, both high-passed, real vs coarse, gamma 10 (the shipped recipe's)",
        input="high_pass_patches",
        gamma=10.0,
        steps=500,
    ),
    "R3ps1": Rung(
        "32 x 32 patches, both high-passed, real vs coarse, seed 1",
        input="high_pass_patches",
        steps=500,
        seed=1,
    ),
    "Chp": Rung(
        "control: high-passed 32 x 32 patches, real vs real with N(0, 0.1^2) noise",
        fake="noised",
        input="high_pass_patches",
        steps=300,
    ),
    "C": Rung(
        "control: 32 x 32 patches, real vs real with N(0, 0.1^2) noise",
        fake="noised",
        input="patches",
        steps=300,
    ),
    "R6": Rung(
        "32 x 32 patches with widths x 4 (64 -> 512; 8 patches a step, full maps at "
        "x 4 cost 9 s a step here), real vs coarse",
        input="patches",
        widths=WIDE,
        per=1,
    ),
    "R7": Rung(
        "100 steps against crude fakes (an untrained non-residual field), then 200 "
        "against coarse fakes, real vs coarse",
        warmup=100,
    ),
}
DEFAULT_RUNGS = (
    "C", "Chp", "R5", "R5u", "R3pu", "R3p", "R3ps1", "R3pg0", "R3pg10", "R3", "R3s1", "R3u",
    "R3g10", "R1", "R2", "R4u", "R4", "R0", "R7", "R6",
)  # fmt: skip


def rung_data(name: str, sets: dict, crude: torch.Tensor | None = None) -> dict:
    """The pairs and discriminator maker of rung ``name`` (:data:`RUNGS`)."""
    rung = RUNGS[name]
    real, coarse_maps = sets["real"], sets["coarse"]
    if rung.fake == "noised":  # a control: real maps with N(0, 0.1^2) on the figure
        noise = 0.1 * torch.randn(real.shape, generator=torch.Generator().manual_seed(0))
        fake_of = torch.where(figure_of(real)[:, None], normalize(real + noise, dim=1), real)
    else:
        fake_of = sets[rung.fake]
    people = len(real) // VIEWS
    train_idx = torch.arange(LADDER_SPLIT * VIEWS)
    held_idx = torch.arange(LADDER_SPLIT * VIEWS, people * VIEWS)[::HELD_STRIDE]
    resolution, patch, in_channels = real.shape[-1], None, 3
    r, f = shared_figure(real, fake_of) if rung.shared else (real, fake_of)
    corners = patch_corners(r, f) if "patches" in rung.input else None
    if rung.input in ("high_pass", "high_pass_patches"):
        r, f = DiscriminatorInput(r[train_idx], DetailRecipe(shared_figure=False))(r, f)
    elif rung.input == "paired":
        on = (figure_of(real) & figure_of(fake_of) & figure_of(coarse_maps))[:, None]
        keep = lambda maps: torch.where(on, maps, BACKGROUND)
        r, f, c = keep(real), keep(fake_of), keep(coarse_maps)
        r, f = torch.cat([r, c], 1), torch.cat([f, c], 1)
        in_channels = 6
    if rung.input in ("patches", "high_pass_patches"):
        patch, resolution = 32, 32
    data = {"pairs": Pairs(r, f, train_idx, held_idx, patch, rung.per, corners)}
    data["make"] = lambda seed=0: (
        torch.manual_seed(seed),
        Discriminator(resolution, rung.widths, in_channels),
    )[1]
    if rung.warmup:
        rc, fc = shared_figure(real, crude)
        data["crude"] = Pairs(rc, fc, train_idx, held_idx)
    return data


def run_rung(name: str, sets: dict, steps: int | None = None, crude=None) -> dict:
    """Train rung ``name``'s discriminator (``steps``: None, the rung's own); its log, wall
    time and parameter count. A rung passes when its held-out accuracy reaches 0.7 against
    its own fakes (after the warm-up, for a rung that has one)."""
    rung = RUNGS[name]
    steps = rung.steps if steps is None else steps
    data = rung_data(name, sets, crude)
    discriminator = data["make"](rung.seed)
    start = time.perf_counter()
    log = []
    if rung.warmup:
        train_discriminator(
            discriminator,
            data["crude"],
            rung.warmup,
            rung.gamma,
            log=log,
            extra_eval={"coarse": data["pairs"].held},
            seed=rung.seed,
        )
        log.pop()  # the last row is the first of the next phase's
    log = train_discriminator(
        discriminator,
        data["pairs"],
        steps - rung.warmup,
        rung.gamma,
        log=log,
        offset=rung.warmup,
        seed=1 + rung.seed,
    )
    wall = time.perf_counter() - start
    held = data["pairs"].held[0]
    return {
        **dataclasses.asdict(rung),
        "steps": steps,
        "held_out_pairs": len(held),
        "input_shape": list(held.shape[1:]),
        "parameters": sum(p.numel() for p in discriminator.parameters()),
        "wall_s": wall,
        "log": log,
        "passes": any(r["accuracy"] >= 0.7 for r in log if r["step"] >= max(rung.warmup, 1)),
    }


def ladder(sets: dict, rungs=DEFAULT_RUNGS, steps=None, report=None, out=None) -> dict:
    """Part 3: each rung of :data:`RUNGS` in turn (written after each when ``out`` is given)."""
    report = {} if report is None else report
    crude = crude_maps(sets["cache"]) if any(RUNGS[r].warmup for r in rungs) else None
    for name in rungs:
        print(f"rung {name}: {RUNGS[name].what}", flush=True)
        report[name] = run_rung(name, sets, steps, crude)
        last = report[name]["log"][-1]
        print(
            f"  {report[name]['wall_s']:.0f} s, held-out L_D {last['loss']:.3f}, "
            f"accuracy {last['accuracy']:.3f}",
            flush=True,
        )
        if out is not None:
            write(out, {"ladder": report})
    return report


# --- the report ----------------------------------------------------------------------------


def _load(out: str) -> dict:
    path = os.path.join(out, f"{NAME}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    return {}


def write(out: str, parts: dict) -> dict:
    """Merge ``parts`` into out/detail_audit.json (the ladder rung by rung) and rewrite the
    markdown from everything it holds."""
    from . import write_report

    report = _load(out)
    for key, value in parts.items():
        if key == "ladder":
            report.setdefault("ladder", {}).update(value)
        else:
            report[key] = value
    write_report(out, NAME, report, markdown(report))
    return report


def markdown(report: dict) -> str:
    """The readable tables of a report."""
    lines = ["# gDNA detail stage: cue audit, detail metric, discriminator ladder", ""]
    walls = report.get("wall_s", {})
    if "cue" in report:
        cue = report["cue"]
        lines += [
            f"## 1. Cue audit ({cue['images']} training maps; {walls.get('cue', 0):.0f} s)",
            "",
            "AUROC of each per-map statistic, real against the other set (0.5: chance; below "
            "0.5: the other set scores higher). `paired`: share of (person, view) pairs where "
            "the real map scores above the other.",
            "",
            "| mask | statistic | median real | median unwrinkled | median coarse "
            "| AUROC real vs unwrinkled | AUROC real vs coarse | paired > unwrinkled "
            "| paired > coarse |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for where in ("own", "shared"):
            block = cue[where]
            for stat in block["paired_real_above_coarse"]:
                s = block[stat]
                lines.append(
                    f"| {where} | {stat} | {s['median']['real']:.4g} | "
                    f"{s['median']['unwrinkled']:.4g} | {s['median']['coarse']:.4g} | "
                    f"{s['auroc_real_vs_unwrinkled']:.3f} | {s['auroc_real_vs_coarse']:.3f} | "
                    f"{block['paired_real_above_unwrinkled'][stat]:.3f} | "
                    f"{block['paired_real_above_coarse'][stat]:.3f} |"
                )
        lines += [
            "",
            f"The coarse volume's cell frequency: {cue['cell_frequency']:.3f} cycles a pixel "
            f"({1 / cue['cell_frequency']:.1f} px a period).",
            "",
        ]
    if "metric" in report:
        metric = report["metric"]
        lines += [
            f"## 2. Detail metric ({len(metric['splits'])} random splits of the held-out "
            f"people into halves of {metric['people_per_half']}; {walls.get('metric', 0):.0f} s)",
            "",
            "Each case's distance to the other half's real maps over the real-vs-real floor "
            "(coarse: 16 training people's coarse maps, over their real maps' distance): "
            "mean +- sd (min) over splits.",
            "",
            "| metric | floor (mean +- sd) | unwrinkled | blurred | noised 0.3 | noised 0.05 "
            "| coarse |",
            "|---|---|---|---|---|---|---|",
        ]
        for m, s in metric["summary"].items():
            cell = lambda k: (
                f"{s[k]['ratio_mean']:.3g} +- {s[k]['ratio_sd']:.2g} ({s[k]['ratio_min']:.3g})"
                if k in s
                else "-"
            )
            lines.append(
                f"| {m} | {s['floor']['mean']:.3g} +- {s['floor']['sd']:.2g} | "
                + " | ".join(
                    cell(k) for k in ("unwrinkled", "blurred", "noised", "noised_faint", "coarse")
                )
                + " |"
            )
        lines.append("")
    if "ladder" in report:
        lines += [
            "## 3. Discriminator ladder (fixed fakes; trained on subjects 0-47, scored on 48-63)",
            "",
            "Held-out L_D / accuracy (chance: 1.386 / 0.5); pass: accuracy >= 0.7 by step 500.",
            "",
        ]
        rungs = report["ladder"]
        steps = sorted({r["step"] for rung in rungs.values() for r in rung["log"]})
        lines += [
            "| rung | what | gamma | params | wall s | "
            + " | ".join(str(s) for s in steps)
            + " | pass |",
            "|---" * (len(steps) + 6) + "|",
        ]
        notes = []
        for name, rung in rungs.items():
            by_step = {r["step"]: r.get("coarse", r) for r in rung["log"]}
            crude = [r for r in rung["log"] if "coarse" in r]
            if crude:
                notes.append(
                    f"{name}: steps {crude[0]['step']}-{crude[-1]['step']} train against crude "
                    "fakes; the table shows those steps' scores against coarse fakes; against "
                    "the crude ones: "
                    + ", ".join(
                        f"step {r['step']} {r['loss']:.3f} / {r['accuracy']:.2f}" for r in crude
                    )
                )
            cells = [
                f"{by_step[s]['loss']:.3f} / {by_step[s]['accuracy']:.2f}" if s in by_step else "-"
                for s in steps
            ]
            lines.append(
                f"| {name} | {rung['what']} | {rung['gamma']:g} | {rung['parameters']} | "
                f"{rung['wall_s']:.0f} | " + " | ".join(cells) + f" | {rung['passes']} |"
            )
        passing = [
            (rung["wall_s"] / max(rung["steps"], 1), name)
            for name, rung in rungs.items()
            if rung["passes"] and rung["fake"] == "coarse"
        ]
        lines += ["", *notes, ""]
        if passing:
            lines += [
                "Rungs that pass on real vs coarse, cheapest step first: "
                + ", ".join(
                    f"{n} ({t:.2f} s a step, scoring included)" for t, n in sorted(passing)
                ),
                "",
            ]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", choices=("cue", "metric", "ladder", "all"), default="all")
    parser.add_argument("--out", default="out")
    parser.add_argument("--rungs", default=",".join(DEFAULT_RUNGS))
    parser.add_argument("--steps", type=int, default=None, help="every rung's (default: its own)")
    parser.add_argument("--splits", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_flush_denormal(True)
    torch.set_num_threads(1)
    parts = ("cue", "metric", "ladder") if args.part == "all" else (args.part,)
    sets = training_sets()
    for part in parts:
        start = time.perf_counter()
        if part == "cue":
            result = cue_audit(sets)
        elif part == "metric":
            result = metric_audit(held_out_sets(), sets, args.splits)
        else:
            ladder(sets, args.rungs.split(","), args.steps, out=args.out)
            result = None
        wall = time.perf_counter() - start
        walls = {**_load(args.out).get("wall_s", {}), part: wall}
        write(args.out, {"wall_s": walls, **({part: result} if result is not None else {})})
        print(f"{part}: {wall:.0f} s", flush=True)


if __name__ == "__main__":
    main()
