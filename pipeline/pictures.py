"""Pictures a person would show: lit meshes and normal maps in grids with their labels.

The world's renderer (:func:`data_synth.render.render_meshes`) draws the meshes, lit and
smooth-shaded; this module colours them (grey, by their normals, or by their bones' skinning
weights), lays pictures out in labelled grids and writes the labelled GIF.

Legend: ``V`` vertices, ``F`` faces, ``J`` bones.
"""

from __future__ import annotations

import numpy as np
import torch

COLOURS = ("grey", "normals", "bones")


def bone_colours(weights: torch.Tensor) -> np.ndarray:
    """(V, 3) uint8: each vertex in the blend of its bones' colours, to show the learned
    skinning weights (V, J)."""
    import matplotlib

    palette = np.concatenate(
        [matplotlib.colormaps["tab20"].colors, matplotlib.colormaps["Set2"].colors]
    )[: weights.shape[1]]
    return (255 * np.clip(weights.numpy() @ palette, 0, 1)).astype(np.uint8)


def normal_colours(vertices: torch.Tensor, faces) -> np.ndarray:
    """(V, 3) uint8: each vertex in the colour of its area-weighted normal, RGB = (n + 1) / 2
    (x right, y up, z towards the front), the convention of the normal maps."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False)
    return (255 * (mesh.vertex_normals + 1) / 2).clip(0, 255).astype(np.uint8)


def mesh_colours(colour: str, vertices: torch.Tensor, faces, weights: torch.Tensor):
    """The colours of one mesh (V, 3) under ``colour`` (one of :data:`COLOURS`; ``grey``:
    None, the renderer's lit grey)."""
    if colour not in COLOURS:
        raise ValueError(f"colour: expected one of {COLOURS}, got {colour!r}")
    if colour == "bones":
        return bone_colours(weights)
    if colour == "normals":
        return normal_colours(vertices, faces)
    return None


def _text(width: int, height: int, labels, positions, vertical: bool = False) -> np.ndarray:
    """(height, width, 3) uint8 white strip with ``labels`` centred at ``positions`` (pixels
    along the strip)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width / 100, height / 100), dpi=100, facecolor="white")
    canvas = FigureCanvasAgg(figure)
    for text, at in zip(labels, positions):
        x, y = (0.5, 1 - at / height) if vertical else (at / width, 0.5)
        figure.text(x, y, text, ha="center", va="center", fontsize=12, rotation=90 * vertical)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def labelled_grid(cells, columns, rows=None, header: int = 30) -> np.ndarray:
    """One picture of a grid of pictures, a label over each column (and left of each row).

    Args:
        cells: list of rows, each a list of (H, W, 3) uint8 pictures, all the same size.
        columns: one label per column.
        rows: one label per row, or None.
        header: the label strips' height (pixels).

    Returns:
        (header + rows x H, [header +] columns x W, 3) uint8.
    """
    if not cells or any(len(row) != len(columns) for row in cells):
        raise ValueError(
            f"cells: expected rows of {len(columns)} pictures (one per column label), got "
            f"{[len(row) for row in cells]}"
        )
    if rows is not None and len(rows) != len(cells):
        raise ValueError(f"rows: expected {len(cells)} labels, got {len(rows)}")
    H, W = cells[0][0].shape[:2]
    body = np.concatenate([np.concatenate(row, 1) for row in cells], 0)
    top = _text(body.shape[1], header, columns, [W * (k + 0.5) for k in range(len(columns))])
    picture = np.concatenate([top, body], 0)
    if rows is not None:
        left = _text(
            header,
            picture.shape[0],
            rows,
            [header + H * (k + 0.5) for k in range(len(rows))],
            vertical=True,
        )
        picture = np.concatenate([left, picture], 1)
    return picture


def captioned(picture: np.ndarray, caption: str, header: int = 30) -> np.ndarray:
    """(header + H, W, 3): a picture (H, W, 3) uint8 under a one-line caption."""
    return np.concatenate(
        [_text(picture.shape[1], header, [caption], [picture.shape[1] / 2]), picture]
    )


def write_gif(pictures, path: str, fps: int = 8) -> str:
    """A looping GIF of pictures (list of (H, W, 3) uint8) at ``path``; returns ``path``."""
    import imageio.v2 as imageio

    imageio.mimsave(path, pictures, duration=1000 / fps, loop=0)
    return path
