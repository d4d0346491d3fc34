"""The stick figure's skeleton: SMPL's 24 joints, their order, parents and rest positions.

Coordinates follow SMPL: metres, ``y`` up, ``x`` towards the figure's left, ``z`` forward. The
rest pose (all joint rotations zero) is a T-pose; the canonical pose of SNARF and gDNA is the
"Da-pose" (:data:`DA_POSE`), the T-pose with the legs spread by 30 degrees each.
"""

import numpy as np

JOINT_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
JOINT = {name: i for i, name in enumerate(JOINT_NAMES)}
PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
)
NUM_JOINTS = 24


def _mirror(left: dict) -> dict:
    """Right-side copies (x negated) of left-side entries."""
    return {k.replace("left", "right"): (-v[0], *v[1:]) for k, v in left.items()}


_LEFT_JOINTS = {
    "left_hip": (0.09, -0.08, 0.0),
    "left_knee": (0.10, -0.50, 0.01),
    "left_ankle": (0.10, -0.90, -0.02),
    "left_foot": (0.10, -0.96, 0.10),
    "left_collar": (0.07, 0.45, -0.01),
    "left_shoulder": (0.18, 0.46, -0.01),
    "left_elbow": (0.44, 0.46, -0.02),
    "left_wrist": (0.68, 0.46, -0.01),
    "left_hand": (0.76, 0.46, -0.01),
}
_JOINTS = {
    "pelvis": (0.0, 0.0, 0.0),
    "spine1": (0.0, 0.10, -0.01),
    "spine2": (0.0, 0.23, -0.01),
    "spine3": (0.0, 0.36, -0.01),
    "neck": (0.0, 0.52, -0.01),
    "head": (0.0, 0.60, 0.01),
    **_LEFT_JOINTS,
    **_mirror(_LEFT_JOINTS),
}
#: (24, 3) rest (T-pose) joint positions of the neutral body.
REST_JOINTS = np.array([_JOINTS[n] for n in JOINT_NAMES], dtype=np.float64)

_LEFT_ENDS = {"left_foot": (0.10, -0.97, 0.16), "left_hand": (0.83, 0.46, -0.01)}
_ENDS = {
    "head": (0.0, 0.76, 0.01),
    "pelvis": (0.0, 0.10, -0.01),
    "spine3": (0.0, 0.52, -0.01),
    **_LEFT_ENDS,
    **_mirror(_LEFT_ENDS),
}


def bone_segments(joints: np.ndarray = REST_JOINTS) -> np.ndarray:
    """(24, 2, 3) the segment each joint rotates: from the joint to its child.

    Joints with several children (pelvis, spine3) and leaves (head, hands, feet) use the fixed
    end points above, expressed relative to the joint so that they follow a reshaped skeleton.
    """
    children = {p: j for j, p in reversed(list(enumerate(PARENTS))) if p >= 0}
    seg = np.zeros((NUM_JOINTS, 2, 3))
    for j, name in enumerate(JOINT_NAMES):
        seg[j, 0] = joints[j]
        if name in _ENDS:
            seg[j, 1] = joints[j] + np.array(_ENDS[name]) - REST_JOINTS[j]
        else:
            seg[j, 1] = joints[children[j]]
    return seg


#: (24, 3) axis-angle of the canonical Da-pose: hips rotated +-pi/6 about z (SNARF, gDNA).
DA_POSE = np.zeros((NUM_JOINTS, 3))
DA_POSE[JOINT["left_hip"], 2] = np.pi / 6
DA_POSE[JOINT["right_hip"], 2] = -np.pi / 6
