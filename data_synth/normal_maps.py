"""Ground-truth normal maps of posed scans from 18 views around the subject (gDNA supp. Sec. 1.2).

A view turns the subject about the vertical axis by its azimuth (0, 20, ..., 340 degrees, gDNA's
18 rotations of the global orientation) and looks at it down -z with an orthographic camera:
``EXTENT`` metres square around ``CENTRE``, ``RESOLUTION`` pixels a side. The scan mesh is
rasterised for the visible surface, the hit is moved onto the exact surface of the figure along
the ray (regula falsi on its distance), and the normal there is the distance gradient, so the
wrinkles are exact rather than smoothed by marching cubes. Normals are in camera axes (x right,
y up, z towards the camera); the background holds ``BACKGROUND`` in every channel, as gDNA's
maps do.

Legend: ``S`` subjects, ``V`` views, ``H`` = ``W`` image side.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from avatarlib.normals import BACKGROUND
from avatarlib.rasterize import pixel_centres, rasterize, view_rotation

from .cache import cached, default_cache_dir, key
from .scans import scan_set, subject, subject_figure

VIEWS = 18
RESOLUTION = 128  # gDNA renders 256 x 256
EXTENT = 2.2  # metres the image spans (every random pose of the world fits)
CENTRE = (0.0, -0.12)  # x, y the image is centred on
SHELL = 0.015  # metres searched on either side of the mesh hit for the exact surface


def azimuths(views: int = VIEWS) -> torch.Tensor:
    """(V,) the views' azimuths in radians, 2 pi v / V."""
    return torch.arange(views, dtype=torch.float32) * (2 * math.pi / views)


def render_normal_map(
    figure,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    azimuth: float,
    resolution: int = RESOLUTION,
    extent: float = EXTENT,
    centre=CENTRE,
    steps: int = 8,
):
    """The normal map of one posed figure from one view.

    Args:
        figure: a :class:`data_synth.figure.Figure`.
        vertices: (V, 3) its scan mesh's vertices.
        faces: (F, 3) the mesh's triangles.
        azimuth: the view's turn about the vertical axis, radians.
        resolution: H = W, pixels a side (gDNA: 256).
        extent: metres the image spans.
        centre: (x, y) the image is centred on.
        steps: regula falsi steps of :func:`exact_hits`.

    Returns:
        tuple: normals (H, W, 3) in camera axes (``BACKGROUND`` off the figure), mask (H, W)
        bool.
    """
    R = view_rotation(float(azimuth))
    fragments = rasterize(vertices @ R.T, faces, resolution, extent, centre)
    mask = fragments.mask
    xy = pixel_centres(resolution, extent, centre)[mask]  # (M, 2)
    hits = torch.cat([xy, fragments.depth[mask][:, None]], -1) @ R  # world axes
    towards = torch.tensor([[0.0, 0.0, 1.0]]).expand_as(hits) @ R
    normals = torch.full((resolution, resolution, 3), BACKGROUND)
    normals[mask] = figure.normals(exact_hits(figure, hits, towards, steps=steps)) @ R.T
    return normals, mask


def exact_hits(
    figure, hits: torch.Tensor, towards: torch.Tensor, shell: float = SHELL, steps: int = 8
) -> torch.Tensor:
    """Mesh hits moved onto the figure's exact surface along their rays: regula falsi on the
    distance between hit + shell * towards (outside) and hit - shell * towards (inside). A hit
    whose shell does not bracket the surface stays where it is.

    Args:
        figure: a :class:`data_synth.figure.Figure`.
        hits: (M, 3) the mesh hits.
        towards: (M, 3) the unit directions back to the camera.
        shell: metres searched on either side of each hit.
        steps: regula falsi steps.

    Returns:
        (M, 3) the points.
    """
    t_out, t_in = torch.full((len(hits),), shell), torch.full((len(hits),), -shell)
    at = lambda t: hits + t[:, None] * towards
    d_out, d_in = figure.sdf(at(t_out)), figure.sdf(at(t_in))
    bracket = (d_out > 0) & (d_in < 0)

    def secant():
        return t_out - d_out * (t_in - t_out) / (d_in - d_out).where(bracket, -1.0)

    for _ in range(steps):
        t_mid = secant()
        d_mid = figure.sdf(at(t_mid))
        outside = d_mid > 0
        t_out, d_out = torch.where(outside, t_mid, t_out), torch.where(outside, d_mid, d_out)
        t_in, d_in = torch.where(outside, t_in, t_mid), torch.where(outside, d_in, d_mid)
    return at(torch.where(bracket, secant(), torch.zeros_like(t_out)))


def subject_normal_maps(
    seed: int, index: int, scan: dict, views: int = VIEWS, resolution: int = RESOLUTION
) -> dict:
    """All views of one scan of subject ``index``.

    Args:
        seed: the world.
        index: the subject's index.
        scan: its scan (:func:`data_synth.scans.make_scan`).
        views: V, views evenly spaced in azimuth (gDNA: 18).
        resolution: H = W, pixels a side.

    Returns:
        dict of numpy arrays: normals (V, H, W, 3) float16, masks (V, H, W).
    """
    figure = subject_figure(subject(seed, index), scan["pose"])
    vertices = torch.as_tensor(scan["vertices"])
    faces = torch.as_tensor(scan["faces"]).long()
    maps = [render_normal_map(figure, vertices, faces, a, resolution) for a in azimuths(views)]
    return {
        "normals": torch.stack([n for n, _ in maps]).numpy().astype(np.float16),
        "masks": torch.stack([m for _, m in maps]).numpy(),
    }


def per_scan(
    kind: str, num_subjects: int, seed: int, first: int, cache_dir, progress: bool, build, **config
) -> tuple[list, list]:
    """For each scan of :func:`data_synth.subject.load_population`'s set, ``build``'s arrays,
    cached.

    Args:
        kind: the cache's subfolder, and the progress bar's label.
        num_subjects: subjects, >= 1.
        seed: the world.
        first: the first subject's index.
        cache_dir: the cache's folder (None: the default cache).
        progress: show a progress bar.
        build: ``build(index, scan)`` -> dict of arrays.
        **config: what else ``build``'s result depends on, put in the cache key.

    Returns:
        tuple: the scans (dicts) and the results (dicts of arrays), subject-major.
    """
    if num_subjects < 1:
        raise ValueError(f"num_subjects: expected >= 1, got {num_subjects}")
    scans = scan_set(
        num_subjects, seed, "random", 1, 20_000, 2_500, 0, first=first, cache_dir=cache_dir
    )
    folder = os.path.join(cache_dir or default_cache_dir(), kind)
    items = range(first, first + num_subjects)
    if progress:
        from tqdm.auto import tqdm

        items = tqdm(items, desc=kind.replace("_", " "))
    return scans, [
        cached(
            os.path.join(folder, key(seed=seed, index=i, **config) + ".npz"), lambda: build(i, scan)
        )
        for i, scan in zip(items, scans)
    ]


def normal_map_set(
    num_subjects: int,
    seed: int = 0,
    first: int = 0,
    views: int = VIEWS,
    resolution: int = RESOLUTION,
    cache_dir: str | None = None,
    progress: bool = False,
) -> dict:
    """The normal maps of the scans of :func:`data_synth.subject.load_population`, cached.

    Args:
        num_subjects: S, the subjects, >= 1.
        seed: the world.
        first: the first subject's index.
        views: V, views evenly spaced in azimuth, >= 1 (gDNA: 18).
        resolution: H = W, pixels a side, >= 8 (gDNA: 256).
        cache_dir: the cache's folder (None: the default cache).
        progress: show a progress bar.

    Returns:
        dict: normals (S, V, H, W, 3) float32 tensor, masks (S, V, H, W) bool tensor,
        azimuths (V,).
    """
    if views < 1 or resolution < 8:
        raise ValueError(f"views, resolution: expected >= 1 and >= 8, got {views}, {resolution}")
    _, maps = per_scan(
        "normal_maps",
        num_subjects,
        seed,
        first,
        cache_dir,
        progress,
        lambda i, scan: subject_normal_maps(seed, i, scan, views, resolution),
        views=views,
        resolution=resolution,
        extent=EXTENT,
        centre=CENTRE,
    )
    return {
        "normals": torch.as_tensor(np.stack([m["normals"] for m in maps])).float(),
        "masks": torch.as_tensor(np.stack([m["masks"] for m in maps])),
        "azimuths": azimuths(views),
    }
