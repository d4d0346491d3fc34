"""Posed scans with SMPL fits in a folder: the input gDNA and SNARF train on, read and written.

    python -m data_synth export --format scans DIR   # the world's training scans, in this layout
    python -m pipeline train --scans DIR             # the coarse stage on them

A folder holds, for each scan ``<name>``:

- ``<name>.ply`` or ``<name>.obj``: the scan, a watertight triangle mesh, metres;
- ``<name>.npz`` or ``<name>.pkl``: its SMPL fit, ``betas`` (K,), ``global_orient`` (3,),
  ``body_pose`` (69,), ``transl`` (3,), optionally ``scale`` (): the scan is
  ``scale * (body(betas, pose) + transl)``, so the reader takes the scan back to the body's
  frame, ``x / scale - transl``;
- optionally ``<name>_samples.npz``: training points already labelled (``near_points`` (P, 3),
  ``near_occupancy`` (P,), ``box_points`` (Q, 3), ``box_occupancy`` (Q,), in the body's frame).
  The world's export writes them, so the folder trains exactly as the world does. Without them
  the reader samples the mesh as the world samples its scans: area-uniform surface points
  moved by N(0, 1 cm), and points uniform in the mesh's box grown by 10 cm, labelled inside
  or outside by the mesh (ray tests, which is why it must be watertight).

A bad file stops the reading with one line naming the file and the field (a missing key, a
wrong shape, NaN, a mesh with holes, and how to repair it).
"""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import torch

FIT_SHAPES = {"global_orient": (3,), "body_pose": (69,), "transl": (3,)}
SAMPLE_KEYS = ("near_points", "near_occupancy", "box_points", "box_occupancy")
MESH_SUFFIXES = (".ply", ".obj")
SIGMA, BOX_PADDING = 0.01, 0.1  # as the world samples its scans (data_synth.scans.make_scan)


class ScanFolderError(ValueError):
    """A scan folder that cannot be read: names the file and what is wrong with it."""


def write_scan_folder(folder: str, scans: list[dict]) -> list[str]:
    """Write the world's scans (:func:`data_synth.scans.scan_set`'s dicts) as a scan folder:
    mesh, SMPL fit and labelled samples per scan. The folder appears whole or not at all.

    Returns:
        list[str]: the meshes written.
    """
    import trimesh

    partial = folder.rstrip("/") + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(partial)
    names = []
    for i, scan in enumerate(scans):
        name = f"scan_{i:04d}"
        mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
        mesh.export(os.path.join(partial, f"{name}.ply"))
        pose = np.asarray(scan["pose"], dtype=np.float32)
        np.savez(
            os.path.join(partial, f"{name}.npz"),
            betas=scan["betas"],
            global_orient=pose[0],
            body_pose=pose[1:].reshape(-1),
            transl=scan["transl"],
        )
        np.savez(
            os.path.join(partial, f"{name}_samples.npz"), **{key: scan[key] for key in SAMPLE_KEYS}
        )
        names.append(os.path.join(folder, f"{name}.ply"))
    if os.path.exists(folder):
        shutil.rmtree(folder)
    os.replace(partial, folder)
    return names


def _read_fields(path: str) -> dict:
    """The arrays of an ``.npz`` or a ``.pkl`` fit or samples file."""
    try:
        if path.endswith(".pkl"):
            with open(path, "rb") as file:
                fields = pickle.load(file)
            if not isinstance(fields, dict):
                raise ValueError(f"a {type(fields).__name__}, expected a dict of arrays")
            return {key: np.asarray(value) for key, value in fields.items()}
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError, pickle.UnpicklingError) as error:
        raise ScanFolderError(f"{path}: cannot be read ({error})") from None


def _field(fields: dict, key: str, shape: tuple, path: str) -> np.ndarray:
    if key not in fields:
        raise ScanFolderError(f"{path}: no {key!r} (an SMPL fit has {', '.join(FIT_SHAPES)})")
    value = np.asarray(fields[key], dtype=np.float64)
    if value.shape != shape:
        raise ScanFolderError(f"{path}: {key} is {value.shape}, expected {shape}")
    if not np.isfinite(value).all():
        raise ScanFolderError(f"{path}: {key} holds NaN or infinite values")
    return value


def read_fit(path: str, num_betas: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """An SMPL fit: betas (num_betas,) (zero-padded or cut), pose (24, 3), transl (3,), scale."""
    fields = _read_fields(path)
    betas = np.asarray(fields.get("betas", np.zeros(0)), dtype=np.float64).reshape(-1)
    if "betas" not in fields or not np.isfinite(betas).all():
        raise ScanFolderError(f"{path}: no 'betas', or NaN in them")
    betas = np.concatenate([betas, np.zeros(max(0, num_betas - len(betas)))])[:num_betas]
    orient, body_pose, transl = (_field(fields, k, s, path) for k, s in FIT_SHAPES.items())
    scale = float(_field(fields, "scale", (), path)) if "scale" in fields else 1.0
    if not scale > 0:
        raise ScanFolderError(f"{path}: scale is {scale}, expected > 0")
    return betas, np.concatenate([orient, body_pose]).reshape(24, 3), transl, scale


def _mesh(path: str, transl: np.ndarray, scale: float):
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as error:  # trimesh raises many kinds on a malformed file
        raise ScanFolderError(f"{path}: not a readable mesh ({error})") from None
    if len(mesh.faces) == 0:
        raise ScanFolderError(f"{path}: the mesh has no faces")
    if not mesh.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        raise ScanFolderError(
            f"{path}: not watertight ({open_edges} edges on a hole): inside and outside are "
            "undefined; close it first (trimesh.repair.fill_holes for small holes, a Poisson "
            "reconstruction for large ones) or give labelled samples in <name>_samples.npz"
        )
    return trimesh.Trimesh(mesh.vertices / scale - transl, mesh.faces, process=False)


def sample_mesh(mesh, n_near: int, n_box: int, seed: int) -> dict:
    """Labelled training points of a watertight mesh, as the world samples a scan."""
    import trimesh

    rng = np.random.default_rng(seed)
    surface = np.asarray(trimesh.sample.sample_surface(mesh, n_near, seed=seed)[0])
    near = surface + rng.normal(0, SIGMA, (n_near, 3))
    lo, hi = mesh.vertices.min(0) - BOX_PADDING, mesh.vertices.max(0) + BOX_PADDING
    box = rng.uniform(lo, hi, (n_box, 3))
    return {
        "near_points": near.astype(np.float32),
        "near_occupancy": mesh.contains(near),
        "box_points": box.astype(np.float32),
        "box_occupancy": mesh.contains(box),
    }


def _samples(path: str, counts: tuple[int, int]) -> dict:
    fields = _read_fields(path)
    for key in SAMPLE_KEYS:
        if key not in fields:
            raise ScanFolderError(f"{path}: no {key!r} (samples have {', '.join(SAMPLE_KEYS)})")
    for points, labels, count in zip(SAMPLE_KEYS[::2], SAMPLE_KEYS[1::2], counts):
        p, o = fields[points], fields[labels]
        if p.ndim != 2 or p.shape[1] != 3 or o.shape != (len(p),) or len(p) < count:
            raise ScanFolderError(
                f"{path}: {points} {p.shape} and {labels} {o.shape}: expected ({count} or more, "
                f"3) and as many labels"
            )
        if not np.isfinite(p).all():
            raise ScanFolderError(f"{path}: {points} holds NaN or infinite values")
    return fields


def scan_names(folder: str) -> list[tuple[str, str, str]]:
    """(name, mesh path, fit path) of every scan of ``folder``, sorted by name."""
    if not os.path.isdir(folder):
        raise ScanFolderError(f"{folder}: not a folder")
    found = []
    for entry in sorted(os.listdir(folder)):
        stem, suffix = os.path.splitext(entry)
        if suffix.lower() not in MESH_SUFFIXES:
            continue
        fits = [os.path.join(folder, stem + s) for s in (".npz", ".pkl")]
        fit = next((path for path in fits if os.path.exists(path)), None)
        if fit is None:
            raise ScanFolderError(
                f"{os.path.join(folder, entry)}: no SMPL fit beside it ({stem}.npz or {stem}.pkl)"
            )
        found.append((stem, os.path.join(folder, entry), fit))
    if not found:
        raise ScanFolderError(f"{folder}: no scans (<name>.ply or <name>.obj with <name>.npz)")
    return found


def read_scan_folder(folder: str, body=None, n_near: int = 20_000, n_box: int = 2_500, seed=0):
    """A scan folder as the training data of the coarse stage.

    Args:
        folder: the folder (see the module's docstring).
        body: the body model of the fits (None: the world's stick figure).
        n_near: near-surface points per scan (the first ones of a samples file).
        n_box: box points per scan.
        seed: seeds the sampling of scans without samples (scan i: seed + i).

    Returns:
        :class:`data_synth.subject.PopulationScans`: the fields
        :func:`data_synth.subject.load_population` gives.
    """
    from data_synth.body import stick_figure_body
    from data_synth.subject import PopulationScans, canonical_bones

    body = body or stick_figure_body()
    rows = []
    for i, (name, mesh_path, fit_path) in enumerate(scan_names(folder)):
        betas, pose, transl, scale = read_fit(fit_path, body.num_betas)
        samples_path = os.path.join(folder, f"{name}_samples.npz")
        if os.path.exists(samples_path):
            samples = _samples(samples_path, (n_near, n_box))
        else:
            samples = sample_mesh(_mesh(mesh_path, transl, scale), n_near, n_box, seed + i)
        rows.append((betas, pose, samples))

    def stack(key, count, dtype):
        return torch.as_tensor(np.stack([s[key][:count] for _, _, s in rows])).to(dtype)

    betas = torch.as_tensor(np.stack([b for b, _, _ in rows]), dtype=torch.float32)
    poses = torch.as_tensor(np.stack([p for _, p, _ in rows]), dtype=torch.float32)
    bones, joints = canonical_bones(body, betas, poses)
    return PopulationScans(
        stack("near_points", n_near, torch.float32),
        stack("near_occupancy", n_near, torch.bool),
        stack("box_points", n_box, torch.float32),
        stack("box_occupancy", n_box, torch.bool),
        bones,
        poses,
        betas,
        joints,
    )
