"""The ablation of gDNA supp. Fig. 9 in miniature, on the shipped detail models.

    python -m pipeline ablation          # writes out/gdna_ablation.{json,md}

The coarse shape's normals, the field trained with ``1 - cos`` alone, and with the adversarial
loss as well; each scored by the Frechet distance of its normal maps (sampled new people, and
the training people) to the real ones, on chapter 5's fixed random high-pass ``FeatureNet``
(which sees the surface detail) and on the world's feature network (:mod:`pipeline.feature_net`,
which reads garments and poses but not the wrinkles), by normal consistency with the true maps
of the training people, by the banding ratio (:func:`pipeline.detail_metrics.banding_ratio`) and
by the wavelength of what each detail model adds (:func:`pipeline.detail_metrics.
detail_wavelengths`) against the scans' wrinkles, over the whole spectrum and within the detail
band (up to 16 pixels, where a detail model's larger corrections of the coarse shape do not
count).
"""

from __future__ import annotations

import torch
from torch.nn.functional import normalize

from avatarlib.frechet import FeatureNet, frechet_distance
from avatarlib.gdna_detail import normal_consistency
from avatarlib.normals import BACKGROUND

from . import coarse, write_report
from .detail import (
    CHECKPOINTS,
    all_maps,
    load,
    population_cache,
    real_maps,
    sample_cache,
    unwrinkled_maps,
)
from .detail_metrics import DETAIL_BAND, banding_ratio, cell_frequency, detail_wavelengths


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
        row["wavelength_px"], row["wavelength_band_px"] = detail_wavelengths(
            train_maps[name], train_maps["coarse"]
        )
    named = {"coarse": "coarse", "cosine": "detail, cosine", "adversarial": "detail, adversarial"}
    named["real"] = "real, held-out people"
    pairs = {k: (new_maps[k], new_maps["coarse"]) for k in CHECKPOINTS}
    peaks = {
        k: detail_wavelengths(*pair) for k, pair in {**pairs, "scans": (held, unwrinkled)}.items()
    }
    wavelengths = {
        band: {k: p[i] for k, p in peaks.items()} for i, band in enumerate(("", "_band"))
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
