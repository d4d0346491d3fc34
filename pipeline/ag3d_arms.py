"""AG3D's second stage, the official way: the normal discriminators join an already trained model.

    python -m pipeline ag3d-arms --arm summed --seed 0   # one fine-tune (resumable)
    python -m pipeline ag3d-arms                         # every arm and seed still missing
    python -m pipeline ag3d-arms --measure               # their table: out/ag3d_arms.md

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
from avatarlib.frechet import frechet_distance
from data_synth.body import stick_figure_body

from .ag3d import CONFIG, FACE, RECIPE, condition_dim, held_out_data, image_data, load, save
from .detail_metrics import auroc

STEPS = 500
SEEDS = (0, 1)  # training seeds
PROBE_EVERY = 50
SAMPLING_SEEDS = (0, 1, 2)
KINDS = ("images", "normals")
MEASURE_VIEWS = 8  # pictures of each held-out person a sampling seed renders (64 x 8 = 512)
CACHED_VIEWS = 16  # the held-out pictures ag3d-measure renders (and caches): the first 8 each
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


def first_views(data, views: int, of: int):
    """The first ``views`` of each person's ``of`` pictures in ``data`` (subject-major)."""
    people = len(data.bones) // of
    index = (torch.arange(people)[:, None] * of + torch.arange(views)).flatten()
    return type(data)(*(t[index] for t in data))


def measure(work: str = WORK, views: int = MEASURE_VIEWS, people: int = 64) -> dict:
    """The arms on the world's feature network: the Frechet distance (FD) of their images and
    normal maps (new people with the labels of ``people`` held-out people, ``views`` each) to
    the training people's pictures, for every trained (arm, seed) and sampling seed.

    Returns:
        dict: ``"fd"`` ``{kind: {arm: {"mean", "spread", "values"}}}`` (spread: max - min over
        training and sampling seeds), ``"paired"`` ``{kind: {arm: {"mean", "spread",
        "values"}}}`` the arm's FD minus the control's on the same training seed, sampling
        seed, latents and labels; ``"real"`` ``{kind: FD}`` the held-out people's own pictures
        (the floor); ``"alignment"`` ``{arm: ...}`` (:func:`alignment`); ``"probes"`` ``{arm:
        ...}`` the runs' held-out AUROCs and gradient cosines; ``"runs"`` the (arm, seed)
        measured.
    """
    from . import feature_net as fn
    from .ag3d import generate

    held = first_views(held_out_data(people, CACHED_VIEWS), views, CACHED_VIEWS)
    reference = image_data()
    feats = {k: fn.features(k, getattr(reference, "rgb" if k == "images" else k)) for k in KINDS}
    real = {"images": held.rgb, "normals": held.normals}
    out = {"fd": {k: {} for k in KINDS}, "paired": {k: {} for k in KINDS}, "alignment": {}}
    out["real"] = {k: frechet_distance(fn.features(k, real[k]), feats[k]) for k in KINDS}
    out["probes"], out["runs"], values = {}, [], {}
    for arm in ARMS:
        seeds = [s for s in SEEDS if os.path.exists(path(arm, s, work))]
        for seed in seeds:
            model, history = load("normal", path(arm, seed, work))
            out["runs"].append((arm, seed))
            out["probes"].setdefault(arm, []).append(probes(history))
            for sampling in SAMPLING_SEEDS:
                rgb, normals = generate(model, held, seed=sampling)
                pictures = {"images": rgb, "normals": normals}
                for k in KINDS:
                    fd = frechet_distance(fn.features(k, pictures[k]), feats[k])
                    values.setdefault((k, arm), {})[(seed, sampling)] = fd
                if sampling == 0:
                    out["alignment"].setdefault(arm, []).append(alignment(normals, held.normals))
    for (k, arm), by_run in values.items():
        out["fd"][k][arm] = _summary(list(by_run.values()))
        control = values.get((k, "control"), {})
        pairs = [v - control[key] for key, v in by_run.items() if key in control]
        if arm != "control" and pairs:
            out["paired"][k][arm] = _summary(pairs)
    return out


def _summary(values: list) -> dict:
    return {
        "mean": sum(values) / len(values),
        "spread": max(values) - min(values),
        "values": values,
    }


def probes(history: dict) -> dict:
    """A run's probes over its second half: the mean held-out AUROC of its image and normal
    heads, and the mean gradient cosine of normal against image heads (None where absent)."""
    import math

    half = len(history["loss_d"]) // 2
    steps = history.get("probe_step", [])
    late = [i for i, s in enumerate(steps) if s >= half]
    mean = lambda xs: sum(xs) / len(xs) if xs else None
    cosines = [c for c in history["grad_cosine"][half:] if not math.isnan(c)]
    out = {
        f"auroc_{k}": mean([history[f"auroc_{k}"][i] for i in late])
        for k in ("image", "normal")
        if f"auroc_{k}" in history
    }
    out["grad_cosine"] = mean(cosines)
    out["loss_d"] = mean(history["loss_d"][half:])
    return out


def alignment(fake: torch.Tensor, real: torch.Tensor) -> dict:
    """Whether generated and real normal maps (N, 3, r, r) frame the figure alike: the IoU of
    their mean masks (a pixel is the figure's where a channel is over 0.25 from the
    background: the renderer's background is composited, never exact; the mean mask
    thresholded at a half), and the difference of the figure's centroid (x, y) and height, in
    pixels, fake minus real."""
    from avatarlib.normals import BACKGROUND

    stats = {}
    for name, maps in (("fake", fake), ("real", real)):
        mask = ((maps - BACKGROUND).abs().amax(1) > 0.25).float()  # (N, r, r)
        mean = mask.mean(0)
        ys, xs = torch.meshgrid(
            *(torch.arange(s, dtype=torch.float32) for s in mean.shape), indexing="ij"
        )
        total = mask.sum((1, 2)).clamp_min(1)
        rows = mask.amax(2)  # (N, r): rows the figure covers
        height = rows.sum(1)
        stats[name] = {
            "mean": mean > 0.5,
            "centroid": torch.stack(
                [(mask * xs).sum((1, 2)) / total, (mask * ys).sum((1, 2)) / total], 1
            ).mean(0),
            "height": height.float().mean(),
        }
    f, r = stats["fake"], stats["real"]
    iou = (f["mean"] & r["mean"]).sum() / (f["mean"] | r["mean"]).sum().clamp_min(1)
    return {
        "mean_mask_iou": float(iou),
        "centroid_px": [float(v) for v in f["centroid"] - r["centroid"]],
        "height_px": float(f["height"] - r["height"]),
    }


def write(out: str = "out", work: str = WORK) -> str:
    """:func:`measure` the trained arms and write ``ag3d_arms.{json,md}`` in ``out``; returns
    the markdown."""
    from . import write_report

    report = measure(work)
    fmt = lambda s: f"{s['mean']:.1f} ± {s['spread']:.1f}" if s else ""
    lines = [
        f"AG3D's second stage, {STEPS} fine-tuning steps from `ag3d_no_normal.pt` (arms: "
        "`pipeline.ag3d_arms`). Frechet distance (the world's feature network) to the training "
        f"people's pictures, 64 held-out people's labels x {MEASURE_VIEWS} views, mean ± spread "
        f"(max - min) over training seeds and sampling seeds {SAMPLING_SEEDS}; paired: the arm "
        "minus the control on the same training seed, sampling seed, latents and labels. "
        f"Real held-out pictures (the floor): images {report['real']['images']:.1f}, normal "
        f"maps {report['real']['normals']:.1f}.",
        "",
        "| arm | runs | images | normal maps | images - control | normals - control "
        "| D(image) AUROC | D(normal) AUROC | cos(grad normal, grad image) | mean mask IoU "
        "| height (px) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm in ARMS:
        if arm not in report["fd"]["images"]:
            continue
        probe = report["probes"][arm]
        avg = lambda key: [p[key] for p in probe if p.get(key) is not None]
        cell = lambda xs: f"{sum(xs) / len(xs):.2f}" if xs else "-"
        align = report["alignment"][arm]
        lines.append(
            f"| {arm} | {len(probe)} | {fmt(report['fd']['images'][arm])} "
            f"| {fmt(report['fd']['normals'][arm])} "
            f"| {fmt(report['paired']['images'].get(arm))} "
            f"| {fmt(report['paired']['normals'].get(arm))} "
            f"| {cell(avg('auroc_image'))} | {cell(avg('auroc_normal'))} "
            f"| {cell(avg('grad_cosine'))} "
            f"| {cell([a['mean_mask_iou'] for a in align])} "
            f"| {cell([a['height_px'] for a in align])} |"
        )
    text = "\n".join(lines) + "\n"
    write_report(out, "ag3d_arms", report, text)
    return text
