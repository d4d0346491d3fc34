"""Posed scans of clothed subjects: watertight meshes with exact occupancy labels.

Legend: ``V`` mesh vertices, ``F`` faces, ``S`` surface samples, ``N`` labelled points.

A scan holds the posed mesh (narrow-band marching cubes of the figure's distance), surface
samples projected onto the exact surface with their normals (the distance gradient), points near
the surface (surface samples plus N(0, sigma^2), sigma = 0.01 as in SNARF and gDNA) and points
uniform in the padded bounding box, each labelled inside / outside by the exact distance. The
subject's identity, shape and pose come with it.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os

import numpy as np
import torch
import trimesh

from avatarlib.runtime import flush_denormals

from .body import shaped_joints, stick_figure_body
from .cache import cached, default_cache_dir, key
from .figure import Figure
from .identity import dress, sample_identity, wrinkles
from .meshing import extract_mesh
from .poses import motion, sample_poses

MESH_STEP = 0.01  # marching cubes spacing of scan meshes (metres)
# The meshing box is the posed naked body's, grown by this (metres): the widest skirts flare
# 39 cm beyond the naked body (the first 64 subjects, Da-pose), and a box of 15 cm cut them
# with flat walls, in the scans and every picture made from them.
MESH_MARGIN = 0.5
BOX_PADDING = 0.1  # the uniform box is the body's bounding box grown by this


def subject_figure(identity, pose, transl=None, wrinkled: bool = True) -> Figure:
    """The posed figure of a subject (``wrinkled=False``: its garments without their wrinkles,
    to measure what the wrinkles add)."""
    return Figure(
        dress(identity),
        identity.betas,
        pose,
        shaped_joints,
        wrinkles(identity) if wrinkled else None,
        transl,
    )


@functools.lru_cache(maxsize=1)
def _body():
    return stick_figure_body().double()


def posed_body_bounds(betas, pose, margin: float = MESH_MARGIN):
    """Bounding box (2, 3) of the posed body model, grown by ``margin``, in whole millimetres.

    The box places the meshing grid of a scan, so it must not depend on the process that builds
    it: in float32 the body's matrix products round differently with one thread and with two,
    which moves the box by a rounding error, the mesh by more, and the area-weighted surface
    samples (which pick faces by cumulative area) by centimetres. Float64 and rounding outwards
    to millimetres make it the same box in every process.
    """
    out = _body()(
        torch.tensor([betas], dtype=torch.float64), torch.tensor(pose[None], dtype=torch.float64)
    )
    v = out.vertices[0].numpy()
    return np.stack([np.floor((v.min(0) - margin) * 1e3), np.ceil((v.max(0) + margin) * 1e3)]) / 1e3


def make_scan(
    identity,
    pose,
    n_near: int = 80_000,
    n_box: int = 20_000,
    n_surface: int = 20_000,
    seed: int = 0,
    sigma: float = 0.01,
) -> dict:
    """One scan as a dict of arrays (see the module docstring).

    Args:
        identity: the subject (:func:`subject`).
        pose: (24, 3) axis-angle, a numpy array.
        n_near: near-surface points, >= 0.
        n_box: points uniform in the padded bounding box, >= 0.
        n_surface: surface samples, >= 0.
        seed: seeds the samples.
        sigma: the near points' N(0, sigma^2) offset per axis (SNARF and gDNA: 0.01).

    Returns:
        dict of numpy arrays: ``vertices`` (V, 3), ``faces`` (F, 3), ``vertex_parts`` (V,),
        ``surface_points`` and ``surface_normals`` (S, 3), ``near_points`` (n_near, 3) and
        ``near_occupancy`` (n_near,) bool, ``box_points`` (n_box, 3) and ``box_occupancy``
        (n_box,) bool, ``box_bounds`` (2, 3), ``betas`` (K,), ``pose`` (24, 3), ``transl``
        (3,) and ``identity`` (its JSON).
    """
    rng = np.random.default_rng(seed)
    figure = subject_figure(identity, pose)
    lo, hi = posed_body_bounds(identity.betas, pose)
    v, f = extract_mesh(figure.sdf, lo, hi, MESH_STEP)
    mesh = trimesh.Trimesh(v, f, process=False)
    # surface samples: area-uniform on the mesh, then onto the exact surface
    samples = (
        np.asarray(trimesh.sample.sample_surface(mesh, n_surface + n_near, seed=seed)[0])
        if n_surface + n_near
        else np.zeros((0, 3))
    )
    surface, normals = figure.project(torch.as_tensor(samples[:n_surface], dtype=torch.float32))
    near = samples[n_surface:] + rng.normal(0, sigma, (n_near, 3))
    box_lo, box_hi = v.min(0) - BOX_PADDING, v.max(0) + BOX_PADDING
    box = rng.uniform(box_lo, box_hi, (n_box, 3))
    near_t, box_t = (torch.as_tensor(p, dtype=torch.float32) for p in (near, box))
    return {
        "vertices": v.astype(np.float32),
        "faces": f.astype(np.int32),
        "vertex_parts": figure.parts(torch.as_tensor(v, dtype=torch.float32))
        .numpy()
        .astype(np.uint8),
        "surface_points": surface.numpy(),
        "surface_normals": normals.numpy(),
        "near_points": near_t.numpy(),
        "near_occupancy": (figure.sdf(near_t) < 0).numpy(),
        "box_points": box_t.numpy(),
        "box_occupancy": (figure.sdf(box_t) < 0).numpy(),
        "box_bounds": np.stack([box_lo, box_hi]).astype(np.float32),
        "betas": np.asarray(identity.betas, np.float32),
        "pose": pose.astype(np.float32),
        "transl": np.zeros(3, np.float32),
        "identity": np.array(json.dumps(identity.to_dict())),
    }


def subject(seed: int, index: int):
    """The identity of subject ``index`` of the world with ``seed``."""
    return sample_identity(np.random.default_rng([seed, index]))


def scan_poses(seed: int, index: int, poses: str, frames: int) -> np.ndarray:
    """(frames, 24, 3) the poses a subject is scanned in: random, or a scripted motion."""
    if poses == "random":
        return sample_poses(np.random.default_rng([seed, index, 1]), frames)
    return motion(poses, frames)


def _job(args) -> dict:
    path, seed, index, poses, frames, frame, n_near, n_box, n_surface = args
    pose = scan_poses(seed, index, poses, frames)[frame]
    scan_seed = (seed * 100_003 + index) * 1_009 + frame
    return cached(
        path,
        lambda: make_scan(subject(seed, index), pose, n_near, n_box, n_surface, seed=scan_seed),
    )


def scan_set(
    num_subjects: int,
    seed: int = 0,
    poses: str = "random",
    frames: int = 1,
    n_near: int = 80_000,
    n_box: int = 20_000,
    n_surface: int = 20_000,
    cache_dir: str | None = None,
    workers: int | None = None,
    progress: bool = False,
    first: int = 0,
) -> list[dict]:
    """Scans of ``num_subjects`` subjects from index ``first`` on, ``frames`` poses each, cached.

    The same subject (seed, index) is the same person whatever ``num_subjects`` is.

    Args:
        num_subjects: subjects, >= 1.
        seed: the world.
        poses: ``"random"`` or the name of a scripted motion (:data:`data_synth.poses.MOTIONS`).
        frames: poses per subject, >= 1.
        n_near: near-surface points per scan, >= 0.
        n_box: box points per scan, >= 0.
        n_surface: surface samples per scan, >= 0.
        cache_dir: the cache's folder (None: the default cache).
        workers: processes building the missing scans (None: one per core).
        progress: show a progress bar.
        first: the first subject's index, >= 0.

    Returns:
        list[dict]: the scans (see :func:`make_scan`), subject-major.
    """
    if num_subjects < 1 or frames < 1 or first < 0:
        raise ValueError(
            f"num_subjects, frames, first: expected >= 1, >= 1, >= 0, got "
            f"{num_subjects}, {frames}, {first}"
        )
    if min(n_near, n_box, n_surface) < 0:
        raise ValueError("n_near, n_box, n_surface: expected >= 0")
    if poses != "random":
        motion(poses, 1)  # fails early on an unknown motion name
    folder = os.path.join(cache_dir or default_cache_dir(), "scans")
    jobs = []
    for i in range(first, first + num_subjects):
        for t in range(frames):
            config = dict(
                seed=seed,
                index=i,
                poses=poses,
                frames=frames,
                frame=t,
                n_near=n_near,
                n_box=n_box,
                n_surface=n_surface,
            )
            path = os.path.join(folder, key(**config) + ".npz")
            jobs.append((path, seed, i, poses, frames, t, n_near, n_box, n_surface))
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers == 1:
        results = map(_job, jobs)
        pool = None
    else:
        pool = multiprocessing.get_context("fork").Pool(workers, initializer=flush_denormals)
        results = pool.imap(_job, jobs)
    if progress:
        from tqdm.auto import tqdm

        results = tqdm(results, total=len(jobs), desc="scans")
    try:
        return list(results)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
