"""An image collection of the world for AG3D (chapter 6): RGB, mask and normal map of posed
clothed figures, with the pose, body shape and camera of each.

AG3D learns from fashion photographs, which show people mostly from the front; the backs it
generates are therefore poorly learned. The collection reproduces that bias: a camera's azimuth
is drawn, with probability ``FRONTAL``, from a von Mises distribution around the front (kappa 4,
a standard deviation of about 30 degrees) and otherwise uniformly; its elevation from
N(0, 5 degrees). Cameras are pinholes ``DISTANCE`` metres from the middle height of the posed
bodies, looking at it, ``FOCAL`` pixels at ``RESOLUTION``: the image spans 2.24 m at the
subject, and the tallest posed figure of the world (2.04 m, arms raised) fits.

Each pixel's surface point is the scan mesh's hit moved onto the figure's exact surface along
the ray (:func:`data_synth.normal_maps.exact_hits`); its colour is the colour of the part there
(the subject's palette), shaded by a light at the camera (ambient 0.35, Lambertian 0.65); its
normal is the distance gradient, in camera axes (x right, y up, z towards the camera). The
background is white in the image and ``BACKGROUND`` in the normal map.

Legend: ``N`` images, ``H`` = ``W`` image side.
"""

from __future__ import annotations

import json
import math

import numpy as np
import torch

from avatarlib.normals import BACKGROUND
from avatarlib.rasterize import pixel_rays, rasterize_perspective

from .normal_maps import exact_hits, per_scan
from .scans import subject, subject_figure

RESOLUTION = 128
FOCAL = 256.0  # pixels at RESOLUTION: a vertical field of view of 28 degrees
DISTANCE = 4.5  # metres from the camera to the look-at point
TARGET_Y = -0.12  # height (m) the camera looks at, the middle of the posed bodies
FRONTAL = 0.8  # share of cameras drawn around the front
KAPPA = 4.0  # concentration of the frontal von Mises
ELEVATION_SD = math.radians(5.0)


def sample_cameras(rng: np.random.Generator, n: int, frontal: float = FRONTAL) -> np.ndarray:
    """(n, 2) azimuth (0 = the front, in (-pi, pi]) and elevation, radians."""
    front = rng.random(n) < frontal
    azimuth = np.where(front, rng.vonmises(0.0, KAPPA, n), rng.uniform(-np.pi, np.pi, n))
    return np.stack([azimuth, rng.normal(0.0, ELEVATION_SD, n)], 1)


def world_to_camera(
    azimuth: float, elevation: float, distance: float = DISTANCE, target_y: float = TARGET_Y
) -> torch.Tensor:
    """(4, 4) the camera's extrinsics: the camera on a sphere around (0, target_y, 0), at
    ``azimuth`` about y from the front (+z) and ``elevation`` above, looking at its centre."""
    ca, sa, ce, se = math.cos(azimuth), math.sin(azimuth), math.cos(elevation), math.sin(elevation)
    turn = torch.tensor([[ca, 0.0, -sa], [0.0, 1.0, 0.0], [sa, 0.0, ca]])  # camera to the front
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, ce, -se], [0.0, se, ce]])
    T = torch.eye(4)
    T[:3, :3] = tilt @ turn
    T[:3, 3] = -T[:3, :3] @ torch.tensor([0.0, target_y, 0.0]) - torch.tensor([0, 0, distance])
    return T


def render_image(
    figure,
    colours: torch.Tensor,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: torch.Tensor,
    resolution: int = RESOLUTION,
    focal: float = FOCAL,
):
    """One picture of a posed figure.

    Args:
        figure: a :class:`data_synth.figure.Figure`.
        colours: (P, 3) the subject's palette by part.
        vertices: (V, 3) its scan mesh's vertices.
        faces: (F, 3) the mesh's triangles.
        camera: (4, 4) world to camera.
        resolution: H = W, the image side.
        focal: the focal length in pixels at ``RESOLUTION`` (scaled with ``resolution``).

    Returns:
        tuple: rgb (H, W, 3) in [0, 1], mask (H, W) bool, normals (H, W, 3) in camera axes.
    """
    focal = focal * resolution / RESOLUTION
    R, t = camera[:3, :3], camera[:3, 3]
    fragments = rasterize_perspective(vertices @ R.T + t, faces, resolution, focal)
    mask = fragments.mask
    hits = (fragments.interpolate(vertices @ R.T + t, faces) - t) @ R  # world
    towards = -pixel_rays(resolution, focal)[mask] @ R
    points = exact_hits(figure, hits, towards)
    normals_cam = figure.normals(points) @ R.T
    shade = 0.35 + 0.65 * normals_cam[:, 2].clamp_min(0)  # light at the camera
    rgb = torch.ones(resolution, resolution, 3)
    rgb[mask] = (colours[figure.parts(points)] * shade[:, None]).clamp(0, 1)
    normals = torch.full((resolution, resolution, 3), BACKGROUND)
    normals[mask] = normals_cam
    return rgb, mask, normals


def subject_images(
    seed: int, index: int, scan: dict, views: int, resolution: int = RESOLUTION
) -> dict:
    """``views`` pictures of one scan from cameras drawn for it.

    Args:
        seed: the world.
        index: the subject's index (with ``seed``, it seeds the cameras).
        scan: the subject's scan (:func:`data_synth.scans.make_scan`).
        views: V, the pictures.
        resolution: H = W, the image side.

    Returns:
        dict of numpy arrays: rgb (V, H, W, 3) uint8, masks (V, H, W), normals (V, H, W, 3)
        float16, cameras (V, 4, 4), angles (V, 2).
    """
    identity = subject(seed, index)
    figure = subject_figure(identity, scan["pose"])
    colours = torch.tensor(json.loads(str(scan["identity"]))["colours"], dtype=torch.float32)
    vertices = torch.as_tensor(scan["vertices"])
    faces = torch.as_tensor(scan["faces"]).long()
    angles = sample_cameras(np.random.default_rng([seed, index, 2]), views)
    cameras = torch.stack([world_to_camera(a, e) for a, e in angles])
    shots = [render_image(figure, colours, vertices, faces, c, resolution) for c in cameras]
    return {
        "rgb": (255 * torch.stack([s[0] for s in shots])).round().byte().numpy(),
        "masks": torch.stack([s[1] for s in shots]).numpy(),
        "normals": torch.stack([s[2] for s in shots]).numpy().astype(np.float16),
        "cameras": cameras.numpy(),
        "angles": angles.astype(np.float32),
    }


def image_set(
    num_subjects: int,
    views: int = 4,
    seed: int = 0,
    first: int = 0,
    resolution: int = RESOLUTION,
    cache_dir: str | None = None,
    progress: bool = False,
) -> dict:
    """The image collection: ``views`` pictures of each of subjects first.. in their scan pose
    (the scans of :func:`data_synth.subject.load_population`), cached.

    Args:
        num_subjects: subjects, >= 1.
        views: pictures of each, >= 1.
        seed: the world.
        first: the first subject's index.
        resolution: H = W, the image side, >= 8.
        cache_dir: the cache's folder (None: the default cache).
        progress: show a progress bar.

    Returns:
        dict: rgb (N, H, W, 3) float in [0, 1], masks (N, H, W) bool, normals (N, H, W, 3),
        cameras (N, 4, 4) world to camera, angles (N, 2) azimuth and elevation, poses
        (N, 24, 3), betas (N, K), subject (N,) long; subject-major.
    """
    if views < 1 or resolution < 8:
        raise ValueError(f"views, resolution: expected >= 1 and >= 8, got {views}, {resolution}")
    scans, shots = per_scan(
        "images",
        num_subjects,
        seed,
        first,
        cache_dir,
        progress,
        lambda i, scan: subject_images(seed, i, scan, views, resolution),
        views=views,
        resolution=resolution,
        focal=FOCAL,
        distance=DISTANCE,
    )

    def stack(name, dtype=torch.float32):
        return torch.as_tensor(np.concatenate([s[name] for s in shots])).to(dtype)

    repeat = lambda name: (
        torch.as_tensor(np.stack([s[name] for s in scans])).float().repeat_interleave(views, 0)
    )
    return {
        "rgb": stack("rgb") / 255,
        "masks": stack("masks", torch.bool),
        "normals": stack("normals"),
        "cameras": stack("cameras"),
        "angles": stack("angles"),
        "poses": repeat("pose"),
        "betas": repeat("betas"),
        "subject": torch.arange(first, first + num_subjects).repeat_interleave(views),
    }
