"""Does the metric see what matters? The Frechet distance on cases whose order is known.

    python -m pipeline feature-net-sanity   # out/feature_net_sanity.{json,md}

The floor is the distance between two sets of real people, measured as ``ag3d-measure``
measures a model: the held-out people's pictures (64 people, 16 each) against those AG3D
learned from (the collection: 256 people, 4 each). Every other row changes the held-out
people's pictures in one way that matters, and a metric that sees it puts the row far above
the floor:

* ``untrained``: the untrained AG3D, the body model in grey, with the held-out labels;
* ``colours_permuted``: the same people, their skin, top, bottom and hair colours passed round
  (skin takes the top's, the top the bottom's, the bottom the hair's, the hair the skin's);
* ``all_trousers``: the same people, every one in long trousers (scanned again);
* ``blurred``: a Gaussian blur of 1 pixel; ``noised``: N(0, 0.1) added to every channel;
* ``silhouettes``: the figure one flat colour (the real figures' mean colour; in a normal map,
  facing the camera), the background as it was.

The same rows are measured with chapter 5's fixed random ``FeatureNet``, the metric this one
replaces.
"""

from __future__ import annotations

import dataclasses
import json
import os

import kornia
import numpy as np
import torch
from torch.nn import functional as F

from avatarlib.frechet import FeatureNet, frechet_distance
from avatarlib.normals import BACKGROUND
from data_synth import images
from data_synth.identity import PARTS
from data_synth.normal_maps import per_scan
from data_synth.scans import make_scan, subject, subject_figure

from . import ag3d, ag3d_measure, feature_net, write_report

KINDS = ("images", "normals")  # AG3D's pictures and normal maps (the scans' maps: ``ablation``)

ROWS = (
    "real",
    "untrained",
    "colours_permuted",
    "all_trousers",
    "blurred",
    "noised",
    "silhouettes",
)
RESTYLES = ("colours_permuted", "all_trousers")
ROTATION = (1, 2, 3, 0)  # skin <- top <- bottom <- hair <- skin: indices into COLOURED


def _restyle(identity, change: str):
    if change == "all_trousers":
        return dataclasses.replace(identity, bottom="trousers", leg=0.95)
    colours = [list(c) for c in identity.colours]
    parts = [PARTS.index(k) for k in feature_net.COLOURED]
    for to, source in zip(parts, ROTATION, strict=True):
        colours[to] = identity.colours[parts[source]]
    return dataclasses.replace(identity, colours=tuple(map(tuple, colours)))


def restyled(change: str, people: int, first: int, views: int = ag3d_measure.MEASURE_VIEWS) -> dict:
    """The collection's pictures of subjects first.. (same poses and cameras) after ``change``
    (one of ``RESTYLES``): images (N, 3, 64, 64) and normal maps (N, 3, 32, 32), cached."""
    if change not in RESTYLES:
        raise ValueError(f"change: expected one of {RESTYLES}, got {change!r}")
    r = 2 * ag3d.CONFIG.resolution

    def pictures(i, scan):
        identity = _restyle(subject(0, i), change)
        if change == "all_trousers":  # a new garment: a new mesh
            scan = make_scan(identity, scan["pose"], 0, 0, 0)
        figure = subject_figure(identity, scan["pose"])
        colours = torch.tensor(identity.colours, dtype=torch.float32)
        angles = images.sample_cameras(np.random.default_rng([0, i, 2]), views)
        shots = [
            images.render_image(
                figure,
                colours,
                torch.as_tensor(scan["vertices"]),
                torch.as_tensor(scan["faces"]).long(),
                images.world_to_camera(a, e),
                r,
            )
            for a, e in angles
        ]
        return {
            "rgb": torch.stack([s[0] for s in shots]).numpy(),
            "normals": torch.stack([s[2] for s in shots]).numpy(),
        }

    _, shots = per_scan(
        f"restyled_{change}", people, 0, first, None, False, pictures, resolution=r, views=views
    )
    stack = lambda k: torch.as_tensor(np.concatenate([s[k] for s in shots])).permute(0, 3, 1, 2)
    return {"images": stack("rgb").contiguous(), "normals": F.avg_pool2d(stack("normals"), 2)}


def silhouettes(pictures: torch.Tensor, kind: str) -> torch.Tensor:
    """Pictures (N, 3, H, W) of ``kind`` ("images" or "normals") with the figure one flat value:
    the figures' mean colour, or a normal map's normal facing the camera; the background kept."""
    if kind == "images":
        inside = (pictures < 0.98).any(1, keepdim=True)
        flat = pictures.permute(1, 0, 2, 3)[:, inside[:, 0]].mean(1)[None, :, None, None]
        return torch.where(inside, flat, pictures)
    inside = (pictures - BACKGROUND).abs().amax(1, keepdim=True) > 0.01
    facing = torch.tensor([0.0, 0.0, 1.0])[None, :, None, None]
    return torch.where(inside, facing, pictures)


def cases(
    people: int = ag3d.HELD_OUT[1], views: int = ag3d_measure.MEASURE_VIEWS, seed: int = 0
) -> tuple[dict, dict]:
    """The reference pictures and each row's: ``({kind: (N, 3, h, h)}, {row: {kind: ...}})``,
    ``views`` pictures of each of ``people``."""
    held = feature_net.collection(people, ag3d.HELD_OUT[0], views)
    reference = feature_net.collection(ag3d.SUBJECTS, 0)
    untrained = ag3d.generate(ag3d.build()[0].eval(), ag3d.held_out_data(people, views), seed=seed)
    g = torch.Generator().manual_seed(seed)
    rows = {"real": held, "untrained": dict(zip(KINDS, untrained, strict=True))}
    for change in RESTYLES:
        rows[change] = restyled(change, people, ag3d.HELD_OUT[0], views)
    rows["blurred"], rows["noised"], rows["silhouettes"] = {}, {}, {}
    for kind in KINDS:
        x = held[kind]
        rows["blurred"][kind] = kornia.filters.gaussian_blur2d(x, (5, 5), (1.0, 1.0))
        noised = x + 0.1 * torch.randn(x.shape, generator=g)
        rows["noised"][kind] = noised.clamp(0, 1) if kind == "images" else noised
        rows["silhouettes"][kind] = silhouettes(x, kind)
    return {k: reference[k] for k in KINDS}, rows


def sanity(people: int = ag3d.HELD_OUT[1], views: int = ag3d_measure.MEASURE_VIEWS) -> dict:
    """``{kind: {metric: {row: FD}}}`` for kind images and normals, metric ``"world"`` (the
    trained networks) and ``"random"`` (``FeatureNet``), and the rows' attribute distance to
    the reference (``{"attributes": {row: tv}}``, images)."""
    reference, rows = cases(people, views)
    random = FeatureNet()
    table = {"attributes": {}}
    for kind in KINDS:
        ref_world = feature_net.features(kind, reference[kind])
        ref_random = random(reference[kind])
        table[kind] = {
            "world": {
                r: frechet_distance(feature_net.features(kind, v[kind]), ref_world)
                for r, v in rows.items()
            },
            "random": {r: frechet_distance(random(v[kind]), ref_random) for r, v in rows.items()},
        }
    shares = feature_net.attribute_shares(reference["images"])
    for r, v in rows.items():
        table["attributes"][r] = feature_net.attribute_tv(
            feature_net.attribute_shares(v["images"]), shares
        )
    return table


def write_sanity(out: str = "out", people: int = ag3d.HELD_OUT[1]) -> str:
    """Measure :func:`sanity`, write ``feature_net_sanity.json`` (the world network's image
    distances, by row), ``feature_net_sanity_all.json`` (everything) and
    ``feature_net_sanity.md`` in ``out``; returns the markdown."""
    table = sanity(people)
    lines = [
        f"Frechet distance of {people} held-out people's pictures "
        f"({ag3d_measure.MEASURE_VIEWS} each), "
        f"as they are (real) and changed, to AG3D's training pictures ({ag3d.SUBJECTS} people, "
        f"{feature_net.VIEWS} each); x floor: the row over the real row",
        "",
        "| row | images, world net | x floor | normals, world net | x floor | images, random net "
        "| x floor | normals, random net | x floor | attribute TV |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in ROWS:
        cells = []
        for metric in ("world", "random"):
            for kind in KINDS:
                v = table[kind][metric]
                cells += [f"{v[r]:.4g}", f"{v[r] / v['real']:.1f}"]
        lines.append(f"| {r} | " + " | ".join(cells) + f" | {table['attributes'][r]:.3f} |")
    text = "\n".join(lines) + "\n"
    write_report(out, "feature_net_sanity", table["images"]["world"], text)
    with open(os.path.join(out, "feature_net_sanity_all.json"), "w") as f:
        json.dump(table, f, indent=1)
    return text
