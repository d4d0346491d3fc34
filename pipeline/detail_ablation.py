"""The ablation of gDNA supp. Fig. 9 in miniature, on the shipped detail models.

    python -m pipeline ablation          # writes out/gdna_ablation.{json,md}

The coarse shape's normals, the field trained with ``1 - cos`` alone, and with the adversarial
loss as well, each trained with every seed of :data:`pipeline.detail.TRAINING_SEEDS`, on new
people drawn with each of :data:`SAMPLING_SEEDS` (coarse and detail codes from their fitted
Gaussians, in training scans' body shapes and poses) and on the training people. The detail
metric is :func:`pipeline.detail_metrics.detail_distance` (the Frechet distance of the figure's
fine-detail energy quantiles), which puts the held-out people without their wrinkles, blurred
or noised far above two sets of real people (``metric_sanity``, checked in the same run); an
order is read only where a gap exceeds twice the spread (max - min over all trainings and
samplings). Beside it, the two Frechet distances this ablation used before (chapter 5's random
``FeatureNet`` and the world's feature network), which could not tell real maps from the same
maps without wrinkles, and the other measures: normal consistency with the training people's
maps, the banding ratio (:func:`pipeline.detail_metrics.banding_ratio`), the wavelength and the
strength of what each detail model adds against what the wrinkles add to the scans.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn.functional import normalize

from avatarlib.frechet import FeatureNet, frechet_distance
from avatarlib.gdna.detail import normal_consistency
from avatarlib.normals import figure_of

from . import coarse, write_report
from .detail import (
    TRAINING_SEEDS,
    all_maps,
    checkpoint,
    load,
    population_cache,
    real_maps,
    sample_cache,
    unwrinkled_maps,
)
from .detail_metrics import (
    DETAIL_BAND,
    WRINKLE_BAND,
    banding_ratio,
    cell_frequency,
    detail_distance,
    detail_energy_features,
    detail_spectrum,
    detail_wavelengths,
)

SAMPLING_SEEDS = (0, 1, 2)
MODELS = ("coarse", "cosine", "adversarial")


def band_strength(maps: torch.Tensor, base: torch.Tensor, band: tuple = WRINKLE_BAND) -> float:
    """The power of what maps (B, 3, H, W) add to base maps of the same surfaces within a band
    of wavelengths (pixels): the sum of :func:`pipeline.detail_metrics.detail_spectrum` over
    the frequencies 1 / band[1] to 1 / band[0]. Compare a detail model's over the coarse shape's
    with the scans' over the scans without wrinkles."""
    frequencies, power = detail_spectrum(maps, base)
    inside = (frequencies >= 1 / band[1]) & (frequencies <= 1 / band[0])
    return float(power[inside].sum())


def spread(values: list) -> dict:
    """mean, spread (max - min) and the values themselves."""
    return {"mean": float(np.mean(values)), "spread": float(np.ptp(values)), "values": values}


def ablation(
    subjects: int = coarse.SUBJECTS,
    samples: int = 24,
    held_out: int = 32,
    sampling_seeds: tuple = SAMPLING_SEEDS,
    training_seeds: tuple = TRAINING_SEEDS,
    progress: bool = True,
    files: dict | None = None,
) -> dict:
    """gDNA supp. Fig. 9 in miniature (see the module text).

    ``files``: {"cosine" or "adversarial": [path, ...]}, detail models to score in place of the
    shipped ones of those variants (each path one training), e.g. a run of another recipe.

    Returns:
        dict: ``fd_random`` (the detail metric of new people, mean over trainings and samplings,
        of ``coarse``, ``cosine``, ``adversarial``), ``fd_random_spread`` (max - min, same keys),
        ``fd_training`` and ``fd_training_spread`` (the same on the training people, against
        their own real maps); ``metric_sanity`` (``unwrinkled``, ``blurred``, ``noised``: the
        held-out people's damaged maps' distance to the training people's over the undamaged
        ones', the floor); ``floor``; ``previous`` (the two feature-network distances of new
        people, ``random_net`` and ``world``, with spreads); ``nc``, ``banding`` (training
        people, mean and spread); ``wavelengths_px``, ``wavelengths_band_px``,
        ``wavelength_ratio``, ``wavelength_ratio_band`` (of what the detail adds to new people,
        against the scans' wrinkles), ``band_strength`` and ``band_strength_ratio`` (the power
        added in the wrinkle band, 4 to 8 pixels); ``fd_random_trained_codes`` (and its
        spread: new people with training people's detail codes, to tell the field from the
        sampled codes); ``paired`` (:func:`_paired`: the models' differences on the same
        people, where the spread between samplings of people cancels); ``energy_excess``
        (per detail-energy feature, the mean over a model's new people minus the real maps');
        ``d_loss_tail`` and ``g_loss_tail`` (the
        shipped adversarial run's mean L_D and L_G over its second half); ``runs``, every
        value by model, training seed and sampling seed.
    """
    from kornia.filters import gaussian_blur2d

    from . import feature_net
    from .metric_sanity import silhouettes

    model, codes, _ = coarse.load()
    real = real_maps(subjects, progress=progress)
    held = real_maps(held_out, first=subjects, progress=progress)
    unwrinkled = unwrinkled_maps(held_out, subjects, progress)
    on_figure = figure_of(held)[:, None]
    noise = 0.3 * torch.randn(held.shape, generator=torch.Generator().manual_seed(0))
    damaged = {
        "unwrinkled": unwrinkled,
        "blurred": gaussian_blur2d(held, (5, 5), (1.0, 1.0)),
        "noised": normalize(held + noise, dim=1),
        "silhouettes": silhouettes(held, "normals"),
    }
    floor = detail_distance(held, real)
    sanity = {
        k: detail_distance(torch.where(on_figure, m, held), real) / floor
        for k, m in damaged.items()
    }
    previous_nets = {
        "random_net": FeatureNet(),
        "world": lambda maps: feature_net.features("scan_normals", maps),
    }
    references = {k: net(real) for k, net in previous_nets.items()}

    train_cache = population_cache(model, codes, subjects, progress=progress)
    new_caches = {s: sample_cache(model, codes, samples, subjects, seed=s) for s in sampling_seeds}
    runs = {"coarse": {None: (None, None, None)}}
    files = {
        name: (files or {}).get(name) or [checkpoint(name, t) for t in training_seeds]
        for name in MODELS[1:]
    }
    for name, paths in files.items():
        runs[name] = {t: load(path) for t, path in enumerate(paths)}
    coarse_train = all_maps(None, train_cache)
    coarse_new = {s: all_maps(None, c) for s, c in new_caches.items()}
    frequency = cell_frequency(model)
    measured, added = {}, {}
    for name, trained in runs.items():
        measured[name] = {}
        for t, (field, detail_codes, _) in trained.items():
            fake_train = (
                coarse_train if field is None else all_maps(field, train_cache, detail_codes.codes)
            )
            row = {
                "fd_training": detail_distance(fake_train, real),
                "nc": normal_consistency(fake_train, real),
                "banding": banding_ratio(fake_train, real, frequency),
                "new": {},
            }
            for s, cache in new_caches.items():
                sampled = None
                if detail_codes is not None:
                    generator = torch.Generator().manual_seed(100 + s)
                    sampled = detail_codes.sample(samples, generator=generator)
                fake = coarse_new[s] if field is None else all_maps(field, cache, sampled)
                row["new"][s] = {
                    "fd_random": detail_distance(fake, real),
                    "energy_excess": _energy_excess(fake, real),
                    **{
                        k: frechet_distance(n(fake), references[k])
                        for k, n in previous_nets.items()
                    },
                }
                if field is not None:
                    added.setdefault(name, []).append((fake, coarse_new[s]))
                    picked = torch.randint(len(detail_codes.codes), (samples,), generator=generator)
                    trained_codes = detail_codes.codes.detach()[picked]
                    row["new"][s]["fd_random_trained_codes"] = detail_distance(
                        all_maps(field, cache, trained_codes), real
                    )
            measured[name][str(t)] = row
    return _summary(measured, added, held, unwrinkled, floor, sanity, runs)


def _energy_excess(maps: torch.Tensor, real: torch.Tensor) -> list:
    """Per feature of :func:`pipeline.detail_metrics.detail_energy_features` (log10 units), the
    mean over ``maps`` minus the mean over the real maps: above 0, more fine detail than real."""
    excess = detail_energy_features(maps).mean(0) - detail_energy_features(real).mean(0)
    return [round(float(v), 4) for v in excess]


def _summary(measured, added, held, unwrinkled, floor, sanity, runs) -> dict:
    """The report of :func:`ablation` from its measurements by model and seed."""
    over_runs = lambda name, key: [r[key] for r in measured[name].values()]
    over_all = lambda name, key: [
        v[key] for r in measured[name].values() for v in r["new"].values()
    ]
    report = {"floor": floor, "metric_sanity": sanity}
    for key, models in (("fd_random", MODELS), ("fd_random_trained_codes", MODELS[1:])):
        values = {name: spread(over_all(name, key)) for name in models}
        report[key] = {n: v["mean"] for n, v in values.items()}
        report[f"{key}_spread"] = {n: v["spread"] for n, v in values.items()}
    report["paired"] = _paired(measured)
    report["energy_excess"] = {
        name: np.mean(over_all(name, "energy_excess"), axis=0).round(4).tolist() for name in MODELS
    }
    values = {name: spread(over_runs(name, "fd_training")) for name in MODELS}
    report["fd_training"] = {n: v["mean"] for n, v in values.items()}
    report["fd_training_spread"] = {n: v["spread"] for n, v in values.items()}
    report["previous"] = {
        k: {name: spread(over_all(name, k)) for name in MODELS} for k in ("random_net", "world")
    }
    report["nc"] = {name: spread(over_runs(name, "nc")) for name in MODELS}
    report["banding"] = {name: spread(over_runs(name, "banding")) for name in MODELS}
    cat = lambda pairs: tuple(torch.cat(p) for p in zip(*pairs))
    pairs = {name: cat(p) for name, p in added.items()}
    pairs["scans"] = (held, unwrinkled)
    peaks = {k: detail_wavelengths(*p) for k, p in pairs.items()}
    for i, band in enumerate(("", "_band")):
        report[f"wavelengths{band}_px"] = {k: p[i] for k, p in peaks.items()}
        report[f"wavelength_ratio{band}"] = peaks["adversarial"][i] / peaks["scans"][i]
    report["band_strength"] = {k: band_strength(*p) for k, p in pairs.items()}
    report["band_strength_ratio"] = (
        report["band_strength"]["adversarial"] / report["band_strength"]["scans"]
    )
    history = runs["adversarial"][min(runs["adversarial"])][2]
    tail = history[len(history) // 2 :]
    report["d_loss_tail"] = float(np.mean([h["d"] for h in tail]))
    report["g_loss_tail"] = float(np.mean([h["g"] for h in tail]))
    report["runs"] = measured
    return report


def _paired(measured: dict) -> dict:
    """On new people, each detail model's distance minus the coarse shape's and the adversarial
    model's minus the cosine one's, on the same people (sampling seed) and training seed:
    ``{"adversarial - coarse": {"mean", "min", "max", "below_zero"}, ...}``, ``below_zero``
    the share of the pairs where the first is closer."""
    fd = lambda name, t: {s: v["fd_random"] for s, v in measured[name][t]["new"].items()}
    base = fd("coarse", "None")
    pairs = {"adversarial - coarse": [], "cosine - coarse": [], "adversarial - cosine": []}
    for t in measured["adversarial"]:
        a, c = fd("adversarial", t), fd("cosine", t) if t in measured["cosine"] else None
        pairs["adversarial - coarse"] += [a[s] - base[s] for s in a]
        if c is not None:
            pairs["cosine - coarse"] += [c[s] - base[s] for s in c]
            pairs["adversarial - cosine"] += [a[s] - c[s] for s in a]
    return {
        k: {
            "mean": float(np.mean(v)),
            "min": float(np.min(v)),
            "max": float(np.max(v)),
            "below_zero": float(np.mean(np.array(v) < 0)),
        }
        for k, v in pairs.items()
        if v
    }


def order(report: dict, key: str = "fd_random") -> str:
    """The models from closest to farthest on ``key``, each gap marked ``<`` where it exceeds
    twice the larger spread of its two neighbours, ``~`` where it does not."""
    means, spreads = report[key], report[f"{key}_spread"]
    names = sorted(means, key=means.get)
    text = names[0]
    for a, b in zip(names, names[1:]):
        sure = means[b] - means[a] > 2 * max(spreads[a], spreads[b])
        text += f" {'<' if sure else '~'} {b}"
    return text


def markdown(report: dict) -> str:
    """The report's tables."""
    pm = lambda v: f"{v['mean']:.4g} +- {v['spread']:.2g}"
    lines = [
        "Detail metric (`detail_distance`; lower is closer to the real maps): mean and spread "
        "(max - min) over the training seeds x sampling seeds; normal consistency (NC) and "
        "banding on the training people.",
        "",
        "| normals | detail metric, new people | detail metric, training people | NC | banding "
        "| random FeatureNet FD, new | world FD, new |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in MODELS:
        f = {"mean": report["fd_random"][name], "spread": report["fd_random_spread"][name]}
        t = {"mean": report["fd_training"][name], "spread": report["fd_training_spread"][name]}
        p = report["previous"]
        cells = [f, t, report["nc"][name], report["banding"][name]]
        cells += [p["random_net"][name], p["world"][name]]
        lines.append(f"| {name} | " + " | ".join(pm(c) for c in cells) + " |")
    lines += [
        "",
        "Paired on the same new people and training seed (differences of the detail metric):",
    ]
    for k, v in report["paired"].items():
        lines.append(
            f"- {k}: mean {v['mean']:+.4g}, from {v['min']:+.4g} to {v['max']:+.4g}; the first "
            f"closer in {v['below_zero']:.0%} of the pairs"
        )
    t = report["fd_random_trained_codes"]
    lines += [
        "",
        "New people with detail codes of training people instead of sampled ones: "
        + ", ".join(
            f"{n} {t[n]:.4g} +- {report['fd_random_trained_codes_spread'][n]:.2g}" for n in t
        ),
        "",
        "Fine-detail energy over the real maps' (log10; the 5 quantiles at the 3 x 3 box, "
        "then at the 5 x 5), new people: "
        + "; ".join(
            f"{n} " + " ".join(f"{v:+.2f}" for v in report["energy_excess"][n]) for n in MODELS
        ),
    ]
    s = report["metric_sanity"]
    lines += [
        "",
        f"Order on new people: {order(report)}; on the training people: "
        f"{order(report, 'fd_training')} (`<`: the gap exceeds twice the spread).",
        "",
        f"The metric on the held-out people, over the real-vs-real floor ({report['floor']:.4g}): "
        + ", ".join(f"{k} {v:.1f}x" for k, v in s.items()),
        "",
        f"L_D over the second half of the shipped adversarial run {report['d_loss_tail']:.3f} "
        f"(chance 1.386), L_G {report['g_loss_tail']:.3f}",
    ]
    for band, where in (("", "whole spectrum"), ("_band", f"up to {DETAIL_BAND:g} pixels")):
        w = report[f"wavelengths{band}_px"]
        lines.append(
            f"dominant wavelength of the detail on new people ({where}, pixels): adversarial "
            f"{w['adversarial']:.1f}, cosine {w['cosine']:.1f}, the scans' wrinkles "
            f"{w['scans']:.1f}; ratio {report[f'wavelength_ratio{band}']:.2f}"
        )
    b = report["band_strength"]
    lines.append(
        f"power added in the wrinkle band ({WRINKLE_BAND[0]:g}-{WRINKLE_BAND[1]:g} pixels): "
        f"adversarial {b['adversarial']:.3g}, cosine {b['cosine']:.3g}, the scans' wrinkles "
        f"{b['scans']:.3g}; ratio {report['band_strength_ratio']:.2f}"
    )
    return "\n".join(lines) + "\n"


def write_ablation(out_dir: str = "out", files: dict | None = None) -> str:
    """Run :func:`ablation` (``files``: as there), write out/gdna_ablation.json and .md;
    returns the table."""
    report = ablation(files=files)
    report["files"] = {
        name: [checkpoint(name, t) for t in TRAINING_SEEDS] for name in MODELS[1:]
    } | (files or {})
    table = markdown(report)
    write_report(out_dir, "gdna_ablation", report, table)
    return table
