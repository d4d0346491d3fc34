"""The main job until gDNA lands: the stick-figure world as a picture grid and an animation."""

from __future__ import annotations

import os

import numpy as np

from .render import render_meshes, vertex_colours
from .scans import scan_set

SIDE = (1.0, 0.2, 0.9)  # a three-quarter view that shows the legs moving


def render_world(
    out_dir: str,
    subjects: int = 4,
    frames: int = 8,
    motion: str = "walk",
    seed: int = 0,
    cache_dir: str | None = None,
) -> dict:
    """Write ``world.png`` (subjects x poses along ``motion``) and ``world.gif`` to ``out_dir``.

    returns: the paths written.
    """
    import imageio.v2 as imageio
    import pyvista as pv

    os.makedirs(out_dir, exist_ok=True)
    scans = scan_set(
        subjects,
        seed=seed,
        poses=motion,
        frames=frames,
        n_near=0,
        n_box=0,
        n_surface=0,
        cache_dir=cache_dir,
        progress=True,
    )
    scans = [scans[i * frames : (i + 1) * frames] for i in range(subjects)]
    mesh = lambda s: (s["vertices"], s["faces"], vertex_colours(s))
    plotter = pv.Plotter(off_screen=True, window_size=[220, 300])
    rows = [
        np.concatenate([render_meshes([mesh(s)], plotter=plotter, view=SIDE) for s in row], 1)
        for row in scans
    ]
    plotter.close()
    grid_path = os.path.join(out_dir, "world.png")
    imageio.imwrite(grid_path, np.concatenate(rows, axis=0))
    plotter = pv.Plotter(off_screen=True, window_size=[200 * subjects, 320])
    movie = [
        render_meshes([mesh(row[t]) for row in scans], plotter=plotter, view=SIDE)
        for t in range(frames)
    ]
    plotter.close()
    gif_path = os.path.join(out_dir, "world.gif")
    imageio.mimsave(gif_path, movie, duration=1000 / 8, loop=0)
    return {"grid": grid_path, "animation": gif_path}
