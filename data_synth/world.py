"""The stick-figure world as a picture grid and an animation (``python -m data_synth world``)."""

from __future__ import annotations

import os

from .render import vertex_colours, write_animation, write_grid
from .scans import scan_set


def render_world(
    out_dir: str,
    subjects: int = 4,
    frames: int = 8,
    motion: str = "walk",
    seed: int = 0,
    cache_dir: str | None = None,
) -> dict:
    """Write ``world.png`` (subjects x poses along ``motion``) and ``world.gif`` to ``out_dir``.

    Args:
        out_dir: the folder written to (created if missing).
        subjects: subjects, one row each.
        frames: poses along the motion.
        motion: the name of a scripted motion (:data:`data_synth.poses.MOTIONS`).
        seed: the world.
        cache_dir: the scans' cache folder (None: the default cache).

    Returns:
        dict: the paths written, ``grid`` and ``animation``.
    """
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
    meshes = [(s["vertices"], s["faces"], vertex_colours(s)) for s in scans]
    rows = [meshes[i * frames : (i + 1) * frames] for i in range(subjects)]
    return {
        "grid": write_grid(rows, os.path.join(out_dir, "world.png")),
        "animation": write_animation(
            list(zip(*rows)), os.path.join(out_dir, "world.gif"), size=(200 * subjects, 320)
        ),
    }
