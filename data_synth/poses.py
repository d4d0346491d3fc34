"""Poses: a sampler within joint limits, and scripted motions.

A pose is (24, 3) axis-angle per joint, joint 0 being the global orientation. Joint limits are
boxes on the three axis-angle components of each joint (radians), a simple stand-in for the
anatomical limits of a pose prior. Motions are functions of a phase in [0, 1) that loop.
"""

from __future__ import annotations

import numpy as np

from .skeleton import JOINT, NUM_JOINTS

_L = {  # (low, high) per axis-angle component for left joints; right joints mirror y and z
    "hip": ((-1.2, 0.4), (-0.4, 0.4), (-0.2, 0.6)),
    "knee": ((0.0, 1.6), (0, 0), (0, 0)),
    "ankle": ((-0.4, 0.4), (-0.2, 0.2), (-0.2, 0.2)),
    "collar": ((-0.1, 0.1), (-0.2, 0.2), (-0.15, 0.3)),
    "shoulder": ((-0.6, 0.6), (-0.8, 0.8), (-1.2, 0.6)),
    "elbow": ((0, 0), (-1.8, 0.0), (0, 0)),
    "wrist": ((-0.3, 0.3), (-0.3, 0.3), (-0.6, 0.6)),
}
_C = {
    "spine1": ((-0.2, 0.4), (-0.3, 0.3), (-0.2, 0.2)),
    "spine2": ((-0.1, 0.2), (-0.2, 0.2), (-0.1, 0.1)),
    "spine3": ((-0.1, 0.2), (-0.2, 0.2), (-0.1, 0.1)),
    "neck": ((-0.3, 0.3), (-0.5, 0.5), (-0.2, 0.2)),
    "head": ((-0.2, 0.2), (-0.3, 0.3), (-0.1, 0.1)),
}


def joint_limits() -> np.ndarray:
    """(24, 3, 2) low and high bound of each axis-angle component (global orientation free)."""
    lim = np.zeros((NUM_JOINTS, 3, 2))
    lim[0] = [(-np.pi, np.pi)] * 3
    for name, box in _C.items():
        lim[JOINT[name]] = box
    for name, box in _L.items():
        lim[JOINT["left_" + name]] = box
        # mirroring x -> -x keeps the x component of a rotation and negates y and z
        lim[JOINT["right_" + name]] = [box[0], (-box[1][1], -box[1][0]), (-box[2][1], -box[2][0])]
    return lim


def sample_poses(
    rng: np.random.Generator, n: int, spread: float = 0.6, global_orient: bool = False
) -> np.ndarray:
    """(n, 24, 3) random poses within the joint limits.

    Each component is drawn uniformly within ``spread`` of its range, centred on the middle of
    the range clamped to include zero (so ``spread=0`` gives the rest pose). The global
    orientation is zero unless ``global_orient``, then a turn about the vertical axis.
    """
    lim = joint_limits()
    lo, hi = lim[..., 0], lim[..., 1]
    centre = np.clip(0.0, lo, hi)
    low, high = centre + spread * (lo - centre), centre + spread * (hi - centre)
    pose = rng.uniform(low, high, size=(n, NUM_JOINTS, 3))
    pose[:, 0] = 0
    if global_orient:
        pose[:, 0, 1] = rng.uniform(-np.pi, np.pi, n)
    return pose


def _pose(**joints) -> np.ndarray:
    p = np.zeros((NUM_JOINTS, 3))
    for name, value in joints.items():
        p[JOINT[name]] = value
    return p


def walk(t: float) -> np.ndarray:
    """One gait cycle: legs and arms swing in opposition, knees bend on the swing."""
    s = np.sin(2 * np.pi * t)
    knee = lambda phase: 0.6 * max(0.0, np.sin(2 * np.pi * t + phase))
    return _pose(
        left_hip=(-0.5 * s, 0, 0),
        right_hip=(0.5 * s, 0, 0),
        left_knee=(knee(0.0), 0, 0),
        right_knee=(knee(np.pi), 0, 0),
        left_shoulder=(0, 0, -1.2),
        right_shoulder=(0, 0, 1.2),
        left_elbow=(0, -0.3 - 0.2 * s, 0),
        right_elbow=(0, 0.3 - 0.2 * s, 0),
        spine1=(0.05, 0.1 * s, 0),
    )


def wave(t: float) -> np.ndarray:
    """The right arm raised, the forearm waving side to side."""
    s = np.sin(2 * np.pi * t)
    return _pose(
        right_shoulder=(0, 0, -0.3),
        right_elbow=(0, 1.2 + 0.4 * s, 0),
        right_wrist=(0, 0, 0.2 * s),
        left_shoulder=(0, 0, -1.2),
        neck=(0, -0.2, 0),
    )


def squat(t: float) -> np.ndarray:
    """Down and up once: hips and knees flex, arms reach forward."""
    d = 0.5 - 0.5 * np.cos(2 * np.pi * t)
    return _pose(
        left_hip=(-1.2 * d, 0, 0.1),
        right_hip=(-1.2 * d, 0, -0.1),
        left_knee=(1.6 * d, 0, 0),
        right_knee=(1.6 * d, 0, 0),
        left_ankle=(-0.4 * d, 0, 0),
        right_ankle=(-0.4 * d, 0, 0),
        left_shoulder=(0, -1.0 * d, -0.5),
        right_shoulder=(0, 1.0 * d, 0.5),
        spine1=(0.3 * d, 0, 0),
    )


MOTIONS = {"walk": walk, "wave": wave, "squat": squat}


def motion(name: str, frames: int) -> np.ndarray:
    """(frames, 24, 3) poses along a scripted motion."""
    if name not in MOTIONS:
        raise ValueError(f"motion: expected one of {sorted(MOTIONS)}, got {name!r}")
    return np.stack([MOTIONS[name](i / frames) for i in range(frames)])
