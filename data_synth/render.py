"""Pictures of the world: posed, coloured scan meshes rendered headless with pyvista.

Pyvista renders off screen through EGL (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``), which
this module sets before VTK is imported, so no display is needed.
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


def vertex_colours(scan: dict) -> np.ndarray:
    """(V, 3) uint8 colour of each mesh vertex, from its part and the subject's palette."""
    import json

    palette = np.asarray(json.loads(str(scan["identity"]))["colours"])
    return (palette[scan["vertex_parts"]] * 255).astype(np.uint8)


def _pv_mesh(vertices, faces, offset=(0.0, 0.0, 0.0)):
    import pyvista as pv

    f = np.hstack([np.full((len(faces), 1), 3), faces]).astype(np.int64)
    return pv.PolyData(np.asarray(vertices, np.float64) + np.asarray(offset), f.ravel())


def render_meshes(
    meshes,
    size=(512, 512),
    spacing: float = 1.2,
    view=(0.35, 0.15, 1.0),
    plotter=None,
    centre=(0.0, -0.15, 0.0),
    extent: float = 2.1,
) -> np.ndarray:
    """Render meshes side by side along x.

    Args:
        meshes: list of (vertices (V, 3), faces (F, 3), colours (V, 3) uint8 or None); None
            colours are a light grey.
        size: (width, height) of the picture in pixels (ignored with a ``plotter``).
        spacing: metres between neighbouring meshes.
        view: direction from the centre to the camera (SMPL axes: y up, z forward).
        plotter: an off-screen ``pyvista.Plotter`` to reuse (None: one made and closed here).
        centre: the point looked at.
        extent: the height (metres) that fills the view.

    Returns:
        (H, W, 3) uint8 image.
    """
    import pyvista as pv

    own = plotter is None
    p = plotter or pv.Plotter(off_screen=True, window_size=list(size))
    p.clear_actors()  # clear() would remove the lights too: flat, unshaded pictures
    p.set_background("white")
    for i, (v, f, c) in enumerate(meshes):
        mesh = _pv_mesh(v, f, (spacing * (i - (len(meshes) - 1) / 2), 0.0, 0.0))
        if c is None:
            p.add_mesh(mesh, color=(0.8, 0.8, 0.82), smooth_shading=True)
        else:
            mesh.point_data["rgb"] = c
            p.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
    centre = np.asarray(centre, dtype=float)
    width, height = spacing * (len(meshes) - 1) + extent, extent  # metres to fit in view
    aspect = size[0] / size[1]
    distance = 0.55 * max(height, width / aspect) / np.tan(np.radians(15))
    direction = np.asarray(view, float) / np.linalg.norm(view)
    p.camera_position = [tuple(centre + distance * direction), tuple(centre), (0, 1, 0)]
    p.camera.view_angle = 30
    image = p.screenshot(return_img=True)
    if own:
        p.close()
    return image


SIDE = (1.0, 0.2, 0.9)  # a three-quarter view that shows the legs moving


def write_grid(rows, path: str, cell=(220, 300), view=SIDE) -> str:
    """A picture grid at ``path``: one row per list in ``rows``, one meshes' picture per cell.

    rows: list of rows, each a list of meshes (vertices (V, 3), faces (F, 3), colours or None).
    cell: (width, height) of one picture in pixels.
    """
    import imageio.v2 as imageio
    import pyvista as pv

    plotter = pv.Plotter(off_screen=True, window_size=list(cell))
    pictures = [
        np.concatenate([render_meshes([m], plotter=plotter, view=view) for m in row], 1)
        for row in rows
    ]
    plotter.close()
    imageio.imwrite(path, np.concatenate(pictures, axis=0))
    return path


def write_animation(frames, path: str, size, view=SIDE, fps: int = 8) -> str:
    """A looping GIF at ``path``: each frame the meshes of ``frames[t]`` side by side.

    Args:
        frames: list over time of lists of meshes (as :func:`render_meshes` takes them).
        path: the GIF's file.
        size: (width, height) of the GIF in pixels.
        view: direction from the centre to the camera (default: a three-quarter view).
        fps: frames per second.

    Returns:
        str: ``path``.
    """
    import imageio.v2 as imageio
    import pyvista as pv

    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    movie = [render_meshes(meshes, plotter=plotter, view=view) for meshes in frames]
    plotter.close()
    imageio.mimsave(path, movie, duration=1000 / fps, loop=0)
    return path
