"""AG3D's closing experiment: how close the models' people come to the world's, on the world's
feature network (:mod:`pipeline.feature_net`), and what empty-space skipping saves.

    python -m pipeline ag3d-measure         # writes out/ag3d_measurements.{json,md}

- :func:`measure`: Frechet distances of images and normal maps (all views, exactly the front,
  exactly the back), the attributes the samples wear against the training people's, and the
  brightness of the images' border, for any set of models beside the real held-out people;
- :func:`skipping`: field evaluations, speed and PSNR of the renderer with and without
  empty-space skipping;
- :func:`goals`: chapter 6's goals, judged on a measurement;
- :func:`write_measurements`: all three, on the shipped models and the untrained body.
"""

from __future__ import annotations

import json
import math
import os

import torch
from torch.nn import functional as F

from avatarlib.ag3d.model import AG3D, AG3DConfig
from avatarlib.ag3d.training import ImageData
from avatarlib.frechet import frechet_distance
from data_synth import images
from data_synth.identity import BOTTOMS

from . import write_report
from .ag3d import (
    CHECKPOINTS,
    CONFIG,
    HELD_OUT,
    SUBJECTS,
    build,
    generate,
    held_out_data,
    image_data,
    labels,
    load,
)

# pictures of each held-out person the measurements render: 1024 a set with 64 people. The
# Frechet distance of two sets of N pictures from one distribution is not 0 but about c / N
# (measured on the feature network's pictures, 4 of each person: 121, 26 and 7.4 at N = 64,
# 256 and 1024), so the floor every other distance is read against falls with N (FID takes
# 50 000). More pictures of the same people lower it less: 64 held-out people against 64
# others scored 18.0 at 4 pictures each and 16.9 at 16; their 64 poses and outfits stay 64.
MEASURE_VIEWS = 16


def fixed_views(
    azimuth: float, people: int, first: int = HELD_OUT[0], config: AG3DConfig = CONFIG
) -> ImageData:
    """Real pictures of each person from one camera at ``azimuth`` (0: the front, pi: the
    back), level, cached; for measuring front and back separately."""
    from data_synth.normal_maps import per_scan
    from data_synth.scans import subject, subject_figure

    def picture(i, scan):
        figure = subject_figure(subject(0, i), scan["pose"])
        colours = torch.tensor(json.loads(str(scan["identity"]))["colours"], dtype=torch.float32)
        rgb, _, normals = images.render_image(
            figure,
            colours,
            torch.as_tensor(scan["vertices"]),
            torch.as_tensor(scan["faces"]).long(),
            images.world_to_camera(azimuth, 0.0),
            2 * config.resolution,
        )
        return {"rgb": rgb.numpy(), "normals": normals.numpy()}

    scans, shots = per_scan(
        "ag3d_views",
        people,
        0,
        first,
        None,
        False,
        picture,
        azimuth=round(azimuth, 6),
        resolution=2 * config.resolution,
        focal=images.FOCAL,
        distance=images.DISTANCE,
    )
    stack = lambda k: torch.stack([torch.as_tensor(s[k]) for s in shots]).permute(0, 3, 1, 2)
    betas = torch.stack([torch.as_tensor(s["betas"]) for s in scans]).float()
    poses = torch.stack([torch.as_tensor(s["pose"]) for s in scans]).float()
    cameras = images.world_to_camera(azimuth, 0.0).expand(people, 4, 4).clone()
    bones, condition, faces = labels(betas, poses, cameras, config)
    return ImageData(
        stack("rgb").contiguous(),
        F.avg_pool2d(stack("normals"), 2),
        bones,
        cameras,
        condition,
        faces,
    )


def border(rgb: torch.Tensor, width: int = 2) -> float:
    """The mean of the outermost ``width`` pixels of images (N, 3, H, W): 1 when the border is
    the white background, lower where a frame is drawn round it."""
    inner = rgb[..., width:-width, width:-width]
    return float(
        (rgb.sum((1, 2, 3)) - inner.sum((1, 2, 3))).sum()
        / (rgb[0].numel() - inner[0].numel())
        / len(rgb)
    )


def _paired_bootstrap(front: tuple, back: tuple, draws: int = 200, seed: int = 0) -> dict:
    """FD(front) - FD(back) over people drawn again with replacement, ``draws`` times, the same
    people from the front and from the back: its mean and 5th and 95th percentiles. front,
    back: (the measured set's features (P, D), the reference's (Q, D)), one row per person,
    in the same order from both sides."""
    g = torch.Generator().manual_seed(seed)
    (P, Q), diffs = (len(front[0]), len(front[1])), []
    for _ in range(draws):
        i, j = torch.randint(P, (P,), generator=g), torch.randint(Q, (Q,), generator=g)
        diffs.append(
            frechet_distance(front[0][i], front[1][j]) - frechet_distance(back[0][i], back[1][j])
        )
    d = torch.tensor(diffs)
    return {"mean": float(d.mean()), "p05": float(d.quantile(0.05)), "p95": float(d.quantile(0.95))}


def measure(
    models: dict,
    people: int = HELD_OUT[1],
    views: int = MEASURE_VIEWS,
    training: int = SUBJECTS,
    progress: bool = False,
) -> dict:
    """The closing experiment, on the world's feature network (:mod:`pipeline.feature_net`).

    For each model: new people rendered with the labels of ``people`` held-out people; the
    Frechet distance (FD) of their images and of their normal maps to the real pictures of
    the ``training`` people the models learned from (the collection's, 4 each), and of their
    normal maps from exactly the front and exactly the back to those people's from there; the
    attributes its samples wear (read by the network's heads) against the training people's,
    as a total-variation distance, with the shares of skirts and of long hair; and the
    brightness of their outermost 2 pixels (1: the white background). The row ``real`` is the
    floor: the held-out people's own pictures, measured the same way. FID's convention is the
    same (against the training set), and the training set's 256 people make a lower floor than
    64 others: with 64 people a set, 64 poses and 64 outfits set the floor, however many
    pictures are taken of each.

    Args:
        models: name -> an AG3D model; ``"real"`` is taken.
        people: held-out people.
        views: pictures of each (cameras drawn as the collection's; see ``MEASURE_VIEWS``).
        training: the training people whose attributes are the reference.
        progress: show a progress bar over the models.

    Returns:
        dict: ``{"fd": {"images" | "normals" | "normals_front" | "normals_back": {row: FD}},
        "attributes": {row: tv, "skirt_share": {row: share}, "long_hair_share": {...}},
        "border": {row: mean}, "front_minus_back": {row: {"mean", "p05", "p95"}}}``, rows
        ``"real"`` and the models' names.
    """
    from . import feature_net as fn

    if "real" in models:
        raise ValueError("models: 'real' names the floor; call the model something else")
    held = held_out_data(people, views)
    reference = image_data(training)
    views = {"front": 0.0, "back": float(torch.pi)}
    fixed = {v: fixed_views(a, people) for v, a in views.items()}
    real = {"images": held.rgb, "normals": held.normals}
    real.update({f"normals_{v}": fixed[v].normals for v in views})
    others = {"images": reference.rgb, "normals": reference.normals}
    others.update(
        {f"normals_{v}": fixed_views(a, training, first=0).normals for v, a in views.items()}
    )
    kind = lambda key: "images" if key == "images" else "normals"
    feats = {k: fn.features(kind(k), v) for k, v in others.items()}
    shared = fn.attribute_shares(reference.rgb)
    out = {"fd": {k: {} for k in real}, "attributes": {}, "border": {}, "front_minus_back": {}}
    out["attributes"]["skirt_share"] = {"training": shared["bottom"][BOTTOMS.index("skirt")]}
    out["attributes"]["long_hair_share"] = {"training": shared["long_hair"][1]}
    rows = {"real": None, **models}.items()
    if progress:
        from tqdm.auto import tqdm

        rows = tqdm(rows, desc="models")
    for name, model in rows:
        if model is None:
            pictures = real
        else:
            rgb, normals = generate(model, held)
            pictures = {"images": rgb, "normals": normals}
            pictures.update({f"normals_{v}": generate(model, fixed[v])[1] for v in views})
        mine = {k: fn.features(kind(k), v) for k, v in pictures.items()}
        for k in real:
            out["fd"][k][name] = frechet_distance(mine[k], feats[k])
        shares = fn.attribute_shares(pictures["images"])
        out["attributes"][name] = fn.attribute_tv(shares, shared)
        out["attributes"]["skirt_share"][name] = shares["bottom"][BOTTOMS.index("skirt")]
        out["attributes"]["long_hair_share"][name] = shares["long_hair"][1]
        out["border"][name] = border(pictures["images"])
        out["front_minus_back"][name] = _paired_bootstrap(
            (mine["normals_front"], feats["normals_front"]),
            (mine["normals_back"], feats["normals_back"]),
        )
    return out


def skipping(model: AG3D, data: ImageData, count: int = 4, seed: int = 0) -> dict:
    """Empty-space skipping on ``count`` images: field evaluations per image, seconds per
    image and PSNR against the plain renderer (one sphere, every sample), for skipping alone
    (same samples) and for skipping with the body's ray bounds."""
    import time

    out = {}
    z = torch.randn(count, model.config.latent_dim, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        planes, w = model.generator(z)
    for name, kw in (
        ("plain", dict(skip=False, bounds="sphere")),
        ("skipping", dict(skip=True, bounds="sphere")),
        ("skipping + body bounds", dict(skip=True, bounds="body")),
    ):
        tic = time.perf_counter()
        with torch.no_grad():
            r = model.render(
                planes,
                w,
                data.bones[:count],
                data.cameras[:count],
                generator=torch.Generator().manual_seed(seed),
                **kw,
            )
        seconds = (time.perf_counter() - tic) / count
        out[name] = {
            "evaluations": r.evaluations / count,
            "seconds": seconds,
            "rays_per_second": model.config.resolution**2 / seconds,
            "raw": r.raw,
        }
    reference = out["plain"]["raw"]
    for row in out.values():
        mse = float((row.pop("raw") - reference).square().mean())
        row["psnr"] = float("inf") if mse == 0 else -10 * math.log10(mse)
    return out


def goals(report: dict, model: str = "ag3d", without: str = "ag3d_no_normal") -> dict:
    """The goals of chapter 6's closing experiment, judged on a :func:`measure` report that
    has the rows ``untrained``, ``model`` (all four discriminators) and ``without`` (no normal
    discriminators).

    Returns:
        dict: goal -> ``{"met": bool, "measured": str}``, the measured values in words.
    """
    fd, attributes = report["fd"], report["attributes"]
    img, nrm = fd["images"], fd["normals"]
    skirts, hair = attributes["skirt_share"], attributes["long_hair_share"]
    judged = {
        "images: FD at most half the untrained body's": (
            img[model] <= img["untrained"] / 2,
            f"{img[model]:.1f} against {img['untrained']:.1f}",
        ),
        "normal maps: FD below the untrained body's": (
            nrm[model] < nrm["untrained"],
            f"{nrm[model]:.1f} against {nrm['untrained']:.1f}",
        ),
        "attributes: TV at most half the untrained body's": (
            attributes[model] <= attributes["untrained"] / 2,
            f"{attributes[model]:.3f} against {attributes['untrained']:.3f}",
        ),
        "skirts: within 10 points of the training people's share": (
            abs(skirts[model] - skirts["training"]) <= 0.1,
            f"{skirts[model]:.2f} against {skirts['training']:.2f}",
        ),
        "long hair: within 10 points of the training people's share": (
            abs(hair[model] - hair["training"]) <= 0.1,
            f"{hair[model]:.2f} against {hair['training']:.2f}",
        ),
        "the normal discriminators lower the normal maps' FD": (
            nrm[model] < nrm[without],
            f"{nrm[model]:.1f} with them, {nrm[without]:.1f} without",
        ),
        "... and cost at most 10% on images": (
            img[model] <= 1.1 * img[without],
            f"{img[model]:.1f} with them, {img[without]:.1f} without",
        ),
        "no border frame: the outer 2 pixels within 0.02 of white": (
            report["border"][model] >= 0.98,
            f"{report['border'][model]:.3f}",
        ),
    }
    return {goal: {"met": bool(met), "measured": text} for goal, (met, text) in judged.items()}


def write_measurements(out: str = "out", people: int = HELD_OUT[1]) -> str:
    """Measure the shipped models and the untrained one (the body model in grey) and write
    ``ag3d_measurements.{json,md}`` in ``out``; returns the markdown. The JSON's rows are
    ``real``, ``untrained``, ``ag3d`` (all four discriminators), ``ag3d_no_normal`` and, when
    its checkpoint is there, ``ag3d_fast``."""
    from . import feature_net as fn

    models = {
        "untrained": build()[0].eval(),
        "ag3d": load("normal")[0],
        "ag3d_no_normal": load("no_normal")[0],
    }
    if os.path.exists(CHECKPOINTS["fast"]):
        models["ag3d_fast"] = load("fast")[0]
    report = measure(models, people, progress=True)
    report["feature_net"] = {"checkpoint": fn.CHECKPOINT, "held_out_accuracy": fn.load()[1]}
    skip = skipping(models["ag3d"], held_out_data(4, 1), count=4)
    report["skipping"] = skip
    report["goals"] = goals(report)
    fd, attributes = report["fd"], report["attributes"]
    lines = [
        f"Frechet distance (the world's feature network) to {people} held-out people "
        f"({people * MEASURE_VIEWS} pictures from cameras drawn as the collection's; front and "
        "back: one each); attribute "
        "distance (TV) to the training people; skirts and long hair among the samples; the "
        "border's mean brightness (1: white)",
        "",
        "| renders | images | normal maps | normals, front | normals, back | attribute TV "
        "| skirts | long hair | border |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in fd["images"]:
        lines.append(
            f"| {name} | "
            + " | ".join(f"{fd[k][name]:.3f}" for k in fd)
            + f" | {attributes[name]:.3f} | {attributes['skirt_share'][name]:.2f} "
            f"| {attributes['long_hair_share'][name]:.2f} | {report['border'][name]:.3f} |"
        )
    lines.append(
        f"| training people (the heads' reading) | | | | | | "
        f"{attributes['skirt_share']['training']:.2f} | "
        f"{attributes['long_hair_share']['training']:.2f} | |"
    )
    lines += ["", "The goals (`goals`)", "", "| goal | met | measured |", "|---|---|---|"]
    lines += [
        f"| {goal} | {'yes' if g['met'] else 'no'} | {g['measured']} |"
        for goal, g in report["goals"].items()
    ]
    lines += ["", "Front minus back, FD of normal maps (200 bootstrap draws of the people)", ""]
    lines += ["| renders | mean | 5% | 95% |", "|---|---|---|---|"]
    lines += [
        f"| {name} | {d['mean']:.3f} | {d['p05']:.3f} | {d['p95']:.3f} |"
        for name, d in report["front_minus_back"].items()
    ]
    lines += [
        "",
        "Empty-space skipping (4 held-out labels, the shipped model)",
        "",
        "| renderer | evaluations / image | rays / s | PSNR against plain (dB) |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {name} | {r['evaluations']:.0f} | {r['rays_per_second']:.0f} | {r['psnr']:.1f} |"
        for name, r in skip.items()
    ]
    text = "\n".join(lines) + "\n"
    write_report(out, "ag3d_measurements", report, text)
    return text
