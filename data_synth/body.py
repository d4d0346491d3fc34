"""The stick-figure body model in SMPL format.

The template is the neutral nude figure (:mod:`data_synth.anatomy`) meshed in the rest pose.
Skinning weights are a soft assignment of each vertex to the bones by its distance to each
bone's surface; the joint regressor averages the vertices around each joint and reproduces the
rest joints exactly; the shape directions come from :mod:`data_synth.shape_space`.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import scipy.sparse
import trimesh

from avatarlib import BodyModel

from .anatomy import BONE_RADIUS, body_primitives
from .cache import cached, default_cache_dir, key
from .figure import Figure
from .meshing import extract_mesh
from .sdf import Primitives
from .shape_space import NUM_BETAS, shape_directions
from .skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, REST_JOINTS, bone_segments

WEIGHT_TEMPERATURE = 0.015  # metres; the width of the blend between two bones in space
WEIGHT_SMOOTHING = 4  # averaging steps over mesh neighbours (widens blends along the skin)
TEMPLATE_STEP = 0.02  # marching cubes spacing of the template (a few thousand vertices)


def _bone_surface_distance(x: np.ndarray, seg: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N, S) distance from points (N, 3) to tapered capsules: segments (S, 2, 3), radii (S, 2)."""
    a, ba = seg[:, 0], seg[:, 1] - seg[:, 0]
    pa = x[:, None] - a[None]
    h = np.clip((pa * ba).sum(-1) / (ba * ba).sum(-1), 0, 1)
    r = radius[:, 0] + h * (radius[:, 1] - radius[:, 0])
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - r


def skinning_weights(points: np.ndarray, temperature: float = WEIGHT_TEMPERATURE) -> np.ndarray:
    """(N, 24) weights: softmax over bones of minus (distance to the bone's surface) / T.

    Weights under 1e-3 are dropped (as in SMPL, each vertex follows a few bones).
    """
    radius = np.array([BONE_RADIUS[n.split("_")[-1]] for n in JOINT_NAMES])
    d = _bone_surface_distance(points, bone_segments(), radius)
    logits = -(d - d.min(1, keepdims=True)) / temperature
    w = np.exp(logits)
    w /= w.sum(1, keepdims=True)
    w[w < 1e-3] = 0
    return w / w.sum(1, keepdims=True)


def smooth_on_mesh(values: np.ndarray, faces: np.ndarray, steps: int = WEIGHT_SMOOTHING):
    """Average per-vertex values with their mesh neighbours ``steps`` times.

    Smoothing along the surface widens the blend at each joint without letting a bone's
    weight leak across empty space to another limb (fingers never follow the forearm).
    """
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = len(values)
    adjacency = scipy.sparse.coo_matrix(
        (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)
    ).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64) + scipy.sparse.eye(n)
    average = scipy.sparse.diags(1.0 / np.asarray(adjacency.sum(1)).ravel()) @ adjacency
    for _ in range(steps):
        values = average @ values
    return values


def joint_regressor(vertices: np.ndarray, joints: np.ndarray, k: int = 96) -> np.ndarray:
    """(J, V) rows summing to one, over each joint's ``k`` nearest vertices, with J_reg V = joints.

    Each row is the weight vector closest to the uniform average of those vertices that
    reproduces the joint exactly (a least-norm correction with 4 linear constraints).
    """
    reg = np.zeros((len(joints), len(vertices)))
    for j, p in enumerate(joints):
        idx = np.argsort(np.linalg.norm(vertices - p, axis=1))[:k]
        A = np.vstack([vertices[idx].T, np.ones(k)])  # (4, k)
        w0 = np.full(k, 1.0 / k)
        w = w0 + A.T @ np.linalg.solve(A @ A.T, np.append(p, 1.0) - A @ w0)
        reg[j, idx] = w
    return reg


def template_mesh() -> trimesh.Trimesh:
    """The neutral nude figure in the rest pose, meshed."""
    figure = Figure(
        Primitives.from_list(body_primitives()), np.zeros(NUM_BETAS), np.zeros((NUM_JOINTS, 3))
    )
    lo, hi = REST_JOINTS.min(0) - 0.12, REST_JOINTS.max(0) + 0.2
    v, f = extract_mesh(figure.sdf, lo, hi, TEMPLATE_STEP)
    mesh = trimesh.Trimesh(v, f, process=True)
    return max(mesh.split(only_watertight=False), key=lambda m: len(m.vertices))


@functools.lru_cache(maxsize=1)
def stick_figure_arrays() -> dict:
    """The stick-figure body as SMPL arrays (:data:`avatarlib.body.smpl_io.SMPL_KEYS`), cached."""
    path = os.path.join(default_cache_dir(), "body", key() + ".npz")
    return cached(path, build_stick_figure_arrays)


def build_stick_figure_arrays() -> dict:
    """Build the stick-figure SMPL arrays from the anatomy (a few seconds)."""
    mesh = template_mesh()
    v = np.asarray(mesh.vertices, dtype=np.float64)
    w = smooth_on_mesh(skinning_weights(v), np.asarray(mesh.faces))
    w[w < 1e-3] = 0
    w /= w.sum(1, keepdims=True)
    return {
        "v_template": v.astype(np.float32),
        "shapedirs": shape_directions(v, w).astype(np.float32),
        "posedirs": np.zeros((len(v), 3, 9 * (NUM_JOINTS - 1)), np.float32),
        "J_regressor": joint_regressor(v, REST_JOINTS).astype(np.float32),
        "weights": w.astype(np.float32),
        "kintree_table": np.stack([PARENTS, np.arange(NUM_JOINTS)]).astype(np.int64),
        "f": np.asarray(mesh.faces, dtype=np.int64),
    }


def stick_figure_body() -> BodyModel:
    """The stick-figure body model (float32, CPU)."""
    a = stick_figure_arrays()
    return BodyModel(
        a["v_template"],
        a["shapedirs"],
        a["J_regressor"],
        a["weights"],
        a["kintree_table"][0],
        a["f"],
    )


def load_body(path: str | None = None) -> BodyModel:
    """The body model in SMPL's file at ``path`` (an official ``.pkl`` works, read without
    chumpy), or the world's stick figure when None. Its kinematic tree must be SMPL's."""
    if path is None:
        return stick_figure_body()
    body = BodyModel.from_file(path)
    if body.parents.tolist() != PARENTS.tolist():
        raise ValueError(
            f"{path}: a kinematic tree of {body.num_joints} joints unlike SMPL's 24: the "
            "course's coarse model (its skinning field and bootstrapping) assumes SMPL's"
        )
    return body


def shaped_joints(betas: np.ndarray) -> np.ndarray:
    """(24, 3) rest joints of a body shape, from the body model's regressor (float64)."""
    a = stick_figure_arrays()
    v = (
        a["v_template"].astype(np.float64)
        + a["shapedirs"].astype(np.float64)
        @ np.asarray(betas, dtype=np.float64)[: a["shapedirs"].shape[-1]]
    )
    return a["J_regressor"].astype(np.float64) @ v
