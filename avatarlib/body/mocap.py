"""Motion capture in AMASS's file format: read a clip, resample it, write one.

An AMASS clip is an ``.npz`` with (the fields this module reads or writes):

    poses             (T, 156) SMPL-H axis-angle, 52 joints: the root, 21 body joints, 30 hand
                      joints; or (T, 72), SMPL's 24 joints
    trans             (T, 3) the root's translation, metres
    mocap_framerate   frames per second
    betas             (16,) or (10,) the body shape (not used here: the course samples its own)
    gender            "male", "female" or "neutral"

SMPL-H's first 22 joints are SMPL's; SMPL's last two (the hands) stand where SMPL-H's finger
joints are, so a 156-number pose becomes a 24-joint pose with the hands at rest (the finger
joints dropped, :func:`read_amass` says so). AMASS's world is z-up, SMPL's (and the world's) is
y-up: the root orientation is turned by -90 degrees about x on reading and back on writing.

Resampling to another frame rate interpolates each joint's rotation by quaternion slerp (a
linear blend of axis-angle vectors is not a rotation between the two).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

SMPL_JOINTS, SMPLH_JOINTS, BODY_JOINTS = 24, 52, 22
# AMASS's z-up world to SMPL's y-up one: -90 degrees about x, as a matrix and a quaternion
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
Z_UP_TO_Y_UP_Q = np.array([np.cos(-np.pi / 4), np.sin(-np.pi / 4), 0.0, 0.0])


class MotionFileError(ValueError):
    """An AMASS file that cannot be read: names the file and the field."""


@dataclass
class Motion:
    """A clip in the course's convention: y-up, SMPL's 24 joints.

    poses: (T, 24, 3) axis-angle; trans: (T, 3) metres; fps: frames per second; notes: what
    reading changed (hand joints dropped, the z-up world turned).
    """

    poses: np.ndarray
    trans: np.ndarray
    fps: float
    notes: list


def read_amass(path: str | os.PathLike, z_up: bool = True) -> Motion:
    """Read an AMASS-style ``.npz`` (see the module's docstring).

    Args:
        path: the file.
        z_up: the file's world is z-up, as AMASS's is (turned to y-up); False: already y-up.

    Returns:
        Motion: the clip, (T, 24, 3) poses.

    Raises:
        MotionFileError: one line naming the file and the field (missing, wrong shape, NaN).
    """
    name = os.fspath(path)
    try:
        data = np.load(name, allow_pickle=False)
        fields = {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError) as error:
        raise MotionFileError(f"{name}: not a readable .npz file ({error})") from None
    for key in ("poses", "mocap_framerate"):
        if key not in fields:
            raise MotionFileError(
                f"{name}: no {key!r} field (an AMASS clip has poses, trans, mocap_framerate)"
            )
    poses, notes = np.asarray(fields["poses"], dtype=np.float64), []
    if poses.ndim != 2 or poses.shape[1] not in (3 * SMPL_JOINTS, 3 * SMPLH_JOINTS):
        raise MotionFileError(f"{name}: poses is {poses.shape}, expected (T, 156) or (T, 72)")
    if len(poses) == 0:
        raise MotionFileError(f"{name}: poses has no frames")
    trans = np.asarray(fields.get("trans", np.zeros((len(poses), 3))), dtype=np.float64)
    if trans.shape != (len(poses), 3):
        raise MotionFileError(f"{name}: trans is {trans.shape}, expected ({len(poses)}, 3)")
    fps = float(np.asarray(fields["mocap_framerate"]).reshape(-1)[0])
    for key, value in (("poses", poses), ("trans", trans), ("mocap_framerate", fps)):
        if not np.isfinite(value).all():
            raise MotionFileError(f"{name}: {key} holds NaN or infinite values")
    if not fps > 0:
        raise MotionFileError(f"{name}: mocap_framerate is {fps}, expected > 0")
    joints = poses.reshape(len(poses), -1, 3)
    if joints.shape[1] == SMPLH_JOINTS:
        hands = np.zeros((len(poses), SMPL_JOINTS - BODY_JOINTS, 3))
        joints = np.concatenate([joints[:, :BODY_JOINTS], hands], 1)
        notes.append("SMPL-H's 30 finger joints dropped; SMPL's two hand joints at rest")
    if z_up:
        joints = joints.copy()
        joints[:, 0] = _turn(Z_UP_TO_Y_UP_Q, joints[:, 0])
        trans = trans @ Z_UP_TO_Y_UP.T
        notes.append("AMASS's z-up world turned to y-up")
    return Motion(joints, trans, fps, notes)


def write_amass(
    path: str | os.PathLike,
    poses: np.ndarray,
    fps: float,
    trans: np.ndarray | None = None,
    smplh: bool = True,
    z_up: bool = True,
) -> None:
    """Write a clip as AMASS does, atomically (nothing half-written).

    Args:
        path: the ``.npz`` to write.
        poses: (T, 24, 3) axis-angle, y-up (the course's convention).
        fps: frames per second.
        trans: (T, 3) metres, y-up, or None (zeros).
        smplh: write SMPL-H's (T, 156), hands and fingers at rest; False: SMPL's (T, 72).
        z_up: turn the world to AMASS's z-up.

    Returns:
        None.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (SMPL_JOINTS, 3):
        raise ValueError(f"poses: expected (T, 24, 3) axis-angle, got {poses.shape}")
    trans = np.zeros((len(poses), 3)) if trans is None else np.asarray(trans, dtype=np.float64)
    if trans.shape != (len(poses), 3):
        raise ValueError(f"trans: expected ({len(poses)}, 3), got {trans.shape}")
    if z_up:
        poses = poses.copy()
        poses[:, 0] = _turn(Z_UP_TO_Y_UP_Q * [1, -1, -1, -1], poses[:, 0])  # the inverse
        trans = trans @ Z_UP_TO_Y_UP
    if smplh:
        fingers = np.zeros((len(poses), SMPLH_JOINTS - BODY_JOINTS, 3))
        poses = np.concatenate([poses[:, :BODY_JOINTS], fingers], 1)
    fields = {
        "poses": poses.reshape(len(poses), -1),
        "trans": trans,
        "mocap_framerate": np.array(float(fps)),
        "betas": np.zeros(16),
        "gender": np.array("neutral"),
    }
    partial = f"{os.fspath(path)}.partial.npz"
    np.savez(partial, **fields)
    os.replace(partial, path)


def resample(motion: Motion, fps: float) -> Motion:
    """The clip at ``fps`` frames per second over the same duration (slerp per joint, linear
    translation); its first frame is the clip's first."""
    if not fps > 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    count = len(motion.poses)
    duration = (count - 1) / motion.fps
    times = np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps * motion.fps
    low = np.minimum(np.floor(times).astype(int), count - 1)
    high = np.minimum(low + 1, count - 1)
    t = (times - low)[:, None]  # (T', 1)
    start, end = (axis_angle_to_quaternion(motion.poses[i]) for i in (low, high))
    q = slerp(start, end, t[..., None])  # (T', 24, 4)
    trans = motion.trans[low] * (1 - t) + motion.trans[high] * t
    notes = [*motion.notes, f"resampled from {motion.fps:g} to {fps:g} frames per second"]
    return Motion(quaternion_to_axis_angle(q), trans, fps, notes)


def axis_angle_to_quaternion(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle to (..., 4) unit quaternions (w, x, y, z)."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = angle / 2
    # sin(angle / 2) / angle, with its limit 1/2 at zero
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle**2 / 48)
    return np.concatenate([np.cos(half), v * scale], -1)


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) to (..., 3) axis-angle, angles in [0, pi]."""
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)  # the same rotation with w >= 0
    sine = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(sine, q[..., :1])
    scale = np.where(sine > 1e-8, angle / np.maximum(sine, 1e-12), 2.0)
    return q[..., 1:] * scale


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4) at ``t`` in [0, 1], the short way."""
    dot = (a * b).sum(-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    wa = np.where(small, 1 - t, np.sin((1 - t) * theta) / sin)
    wb = np.where(small, t, np.sin(t * theta) / sin)
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _turn(rotation: np.ndarray, axis_angle: np.ndarray) -> np.ndarray:
    """(T, 3): ``rotation`` (a quaternion (4,)) applied after each rotation of ``axis_angle``."""
    q = axis_angle_to_quaternion(axis_angle)
    return quaternion_to_axis_angle(_multiply(np.broadcast_to(rotation, q.shape), q))


def _multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The Hamilton product p q of quaternions (..., 4) (w, x, y, z)."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        -1,
    )
