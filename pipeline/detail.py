"""gDNA's detail stage at CPU size, on the shipped coarse model: caches, training, the ablation.

    python -m pipeline detail            # trains both detail models, writes the ablation

gDNA's normal field is 8 x 256 with 4 encoding frequencies on 64-d detail codes with 256 x 256
maps; the course's is 4 x 128 with 8 frequencies (the world's wrinkles are 7 to 12 cm long, wave
numbers up to 90 rad/m, and sin(2^l x) reaches 128 rad/m at l = 7; more would reach waves
shorter than 4 pixels of the maps, which the maps cannot show) on 32-d codes with 128 x 128 maps
(:mod:`avatarlib.gdna_detail` lists the other differences). The ablation of gDNA supp. Fig. 9
in miniature: the coarse shape's normals, the field trained with ``1 - cos`` alone, and with
the adversarial loss as well; each scored by the Frechet distance of its normal maps (sampled
new people, and the training people) to the real ones, on chapter 5's fixed random high-pass
``FeatureNet`` (which sees the surface detail) and on the world's feature network
(:mod:`pipeline.feature_net`, which reads garments and poses but not the wrinkles), by normal
consistency with the true maps of the training people, by the banding ratio
(:func:`pipeline.detail_metrics.banding_ratio`) and by the wavelength of what each detail model
adds (:func:`pipeline.detail_metrics.detail_wavelength`) against the scans' wrinkles, over
the whole spectrum and within the detail band (up to 16 pixels, where a detail model's larger
corrections of the coarse shape do not count).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os

import numpy as np
import torch
from torch.nn.functional import normalize

from avatarlib.checkpoint import (
    DamagedFileError,
    applying,
    load_checkpoint,
    save_atomic,
    variant_remedy,
    warn,
)
from avatarlib.discriminator import Discriminator
from avatarlib.frechet import FeatureNet, frechet_distance
from avatarlib.gdna_detail import (
    DetailRecipe,
    NormalField,
    SurfaceCache,
    normal_consistency,
    render_normal_maps,
    surface_cache,
    train_detail,
)
from avatarlib.latent_codes import LatentCodes
from avatarlib.normals import BACKGROUND
from data_synth import normal_maps
from data_synth.body import stick_figure_body
from data_synth.cache import default_cache_dir
from data_synth.subject import load_population

from . import CHECKPOINTS_DIR, coarse, write_report
from .detail_metrics import DETAIL_BAND, banding_ratio, cell_frequency, detail_wavelength

DETAIL_DIM = 32
RECIPE = DetailRecipe(steps=2000, batch=8)
CHECKPOINTS = {
    "cosine": os.path.join(CHECKPOINTS_DIR, "gdna_detail_cosine.pt"),
    "adversarial": os.path.join(CHECKPOINTS_DIR, "gdna_detail.pt"),
}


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
        :class:`~avatarlib.gdna_detail.SurfaceCache` of subjects x 18 images.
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
):
    """Train a detail model on the shipped coarse model.

    Args:
        adversarial: train with the adversarial loss (False: ``1 - cos`` alone).
        subjects: the training subjects, from 0.
        recipe: the training recipe (:class:`~avatarlib.gdna_detail.DetailRecipe`).
        work: a file to save to and resume from (None: no checkpoints).
        progress: show progress bars.

    Returns:
        tuple: the :class:`~avatarlib.gdna_detail.NormalField`, its
        :class:`~avatarlib.latent_codes.LatentCodes` (one per subject) and the history (see
        :func:`avatarlib.gdna_detail.train_detail`).
    """
    model, codes, _ = coarse.load()
    cache = population_cache(model, codes, subjects, progress=progress)
    real = real_maps(subjects, progress=progress)
    field, discriminator = build()
    detail_codes = LatentCodes(subjects, DETAIL_DIM)
    recipe = recipe if adversarial else dataclasses.replace(recipe, adversarial=0.0)
    history = train_detail(
        field,
        detail_codes,
        discriminator if adversarial else None,
        cache,
        real,
        recipe,
        work,
        progress,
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
        :class:`~avatarlib.gdna_detail.SurfaceCache` of n x 18 images, person-major.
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
    :func:`~avatarlib.gdna_detail.render_normal_maps` in batches of 64 (field None: the coarse
    shape's normals)."""
    with torch.no_grad():
        return torch.cat(
            [
                render_normal_maps(field, cache, images, codes)
                for images in torch.arange(len(cache.offsets) - 1).split(64)
            ]
        )


def ablation(
    subjects: int = coarse.SUBJECTS, samples: int = 24, held_out: int = 32, progress: bool = True
) -> dict:
    """gDNA supp. Fig. 9 in miniature (see the module text), plus, for scale, the real maps of
    held-out people against the training people's: as they are, without their wrinkles,
    blurred (Gaussian, sigma 1 pixel), noised (N(0, 0.3^2) per channel, renormalised) on the
    figure, and as silhouettes (every figure pixel facing the camera). Each Frechet distance
    twice: on the world's feature network (``fd_*``, :mod:`pipeline.feature_net`) and on
    chapter 5's fixed random ``FeatureNet`` (``fd_*_random``), the one that sees the detail.

    Returns:
        dict: ``rows`` (each set's distances, and the models' normal consistency and banding
        ratio); ``fd`` and ``fd_random`` (new people's distances of ``coarse``, ``cosine`` and
        ``adversarial``, and ``real``, the held-out people's), ``nc`` (normal consistency on the
        training people); ``wavelengths_px`` (the dominant wavelength of what each detail model
        adds to new coarse people, and of what the wrinkles add to the held-out scans) and
        ``wavelength_ratio`` (the adversarial model's over the scans'); the same within the
        detail band, ``wavelengths_band_px`` and ``wavelength_ratio_band``. Each detail row
        also holds ``wavelength_px`` and ``wavelength_band_px`` on the training people.
    """
    from kornia.filters import gaussian_blur2d

    from . import feature_net
    from .metric_sanity import silhouettes

    nets = {
        "": lambda maps: feature_net.features("scan_normals", maps),
        "_random": FeatureNet(),
    }
    model, codes, _ = coarse.load()
    real = real_maps(subjects, progress=progress)
    reference = {k: net(real) for k, net in nets.items()}

    def distances(key, maps):
        return {f"{key}{k}": frechet_distance(net(maps), reference[k]) for k, net in nets.items()}

    held = real_maps(held_out, first=subjects, progress=progress)
    on_figure = (held != BACKGROUND).any(1, keepdim=True)
    noise = 0.3 * torch.randn(held.shape, generator=torch.Generator().manual_seed(0))
    unwrinkled = unwrinkled_maps(held_out, subjects, progress)
    damaged = {
        "real, held-out people": held,
        "real, held-out, without wrinkles": unwrinkled,
        "real, held-out, blurred": gaussian_blur2d(held, (5, 5), (1.0, 1.0)),
        "real, held-out, noised": normalize(held + noise, dim=1),
        "real, held-out, silhouettes": silhouettes(held, "normals"),
    }
    rows = {
        name: distances("fd_samples", torch.where(on_figure, maps, held))
        for name, maps in damaged.items()
    }
    train_cache = population_cache(model, codes, subjects, progress=progress)
    new_cache = sample_cache(model, codes, samples, subjects)
    variants = {"coarse": (None, None)}
    for name, path in CHECKPOINTS.items():
        field, detail_codes, _ = load(path)
        variants[name] = (field, detail_codes)
    frequency = cell_frequency(model)
    new_maps, train_maps = {}, {}
    for name, (field, detail_codes) in variants.items():
        trained = detail_codes.codes if detail_codes is not None else None
        sampled = (
            detail_codes.sample(samples, generator=torch.Generator().manual_seed(2))
            if detail_codes is not None
            else None
        )
        train_maps[name] = fake_train = all_maps(field, train_cache, trained)
        new_maps[name] = all_maps(field, new_cache, sampled)
        rows[name if name == "coarse" else f"detail, {name}"] = {
            **distances("fd_samples", new_maps[name]),
            **distances("fd_training", fake_train),
            "normal_consistency": normal_consistency(fake_train, real),
            "banding_ratio": banding_ratio(fake_train, real, frequency),
        }
    for name in CHECKPOINTS:
        row = rows[f"detail, {name}"]
        for key, longest in (("wavelength_px", None), ("wavelength_band_px", DETAIL_BAND)):
            row[key] = detail_wavelength(train_maps[name], train_maps["coarse"], longest)
    named = {"coarse": "coarse", "cosine": "detail, cosine", "adversarial": "detail, adversarial"}
    named["real"] = "real, held-out people"
    wavelengths = {
        band: {
            **{k: detail_wavelength(new_maps[k], new_maps["coarse"], longest) for k in CHECKPOINTS},
            "scans": detail_wavelength(held, unwrinkled, longest),
        }
        for band, longest in (("", None), ("_band", DETAIL_BAND))
    }
    return {
        "rows": rows,
        **{
            f"fd{k}": {short: rows[long][f"fd_samples{k}"] for short, long in named.items()}
            for k in nets
        },
        "nc": {k: rows[named[k]]["normal_consistency"] for k in ("coarse", *CHECKPOINTS)},
        **{f"wavelengths{b}_px": w for b, w in wavelengths.items()},
        **{f"wavelength_ratio{b}": w["adversarial"] / w["scans"] for b, w in wavelengths.items()},
    }


def write_ablation(out_dir: str = "out") -> str:
    """Run :func:`ablation`, write out/gdna_ablation.json and .md; returns the table."""
    report = ablation()
    rows = report["rows"]
    lines = [
        "Frechet distance (FD) to the training people's real maps on the world's feature network "
        "(random: on chapter 5's fixed random FeatureNet); normal consistency (NC)",
        "",
        "| normals | FD, new people | FD, training people | random FD, new people "
        "| random FD, training people | NC, training people | banding ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = ("fd_samples", "fd_training", "fd_samples_random", "fd_training_random")
    cell = lambda r, key: f"{r[key]:.4g}" if key in r else "-"
    for name, r in rows.items():
        lines.append(
            f"| {name} | "
            + " | ".join(cell(r, k) for k in (*keys, "normal_consistency", "banding_ratio"))
            + " |"
        )
    lines.append("")
    for band, where in (("", "whole spectrum"), ("_band", f"up to {DETAIL_BAND:g} pixels")):
        w = report[f"wavelengths{band}_px"]
        lines.append(
            f"dominant wavelength of the detail on new people ({where}, pixels): adversarial "
            f"{w['adversarial']:.1f}, cosine {w['cosine']:.1f}, the scans' wrinkles "
            f"{w['scans']:.1f}; ratio {report[f'wavelength_ratio{band}']:.2f}"
        )
    table = "\n".join(lines) + "\n"
    write_report(out_dir, "gdna_ablation", report, table)
    return table
