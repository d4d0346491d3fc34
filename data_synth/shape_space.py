"""Shape parameters that act linearly and mean something.

Each shape component stretches bones: along a bone by a *length* rate, across it by a *girth*
rate, or by an explicit 3x3 rate. Bone ``j`` with rest joint ``p_j`` then maps a rest point by

    x -> p_j + Delta_j + (I + M_j) (x - p_j),   M_j = sum_k beta_k M_jk          (affine in x)
    Delta_j = Delta_parent + M_parent (p_j - p_parent)                            (joints follow)

which is linear in ``beta``. The body model's shape directions are these displacements blended
with the skinning weights; the figures of the world (scans, images) apply the same per-bone map
to their primitives, so a scan of shape ``beta`` matches the body model of shape ``beta``.
"""

import numpy as np

from .skeleton import JOINT, NUM_JOINTS, PARENTS, REST_JOINTS, bone_segments

_SPINE = ("spine1", "spine2", "spine3")
_LEGS = ("left_hip", "right_hip", "left_knee", "right_knee")
_ARMS = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow")

#: (name, {bone: (length rate, girth rate) or 3x3 rate}) for each shape parameter, in order.
COMPONENTS = (
    ("height", {b: (0.08, 0.0) for b in _SPINE + _LEGS + ("neck",)}),
    (
        "girth",
        {
            **{b: (0.0, 0.12) for b in _SPINE + ("pelvis",)},
            **{b: (0.0, 0.07) for b in _LEGS + _ARMS + ("neck",)},
        },
    ),
    ("leg_length", {b: (0.10, 0.0) for b in _LEGS}),
    ("arm_length", {b: (0.10, 0.0) for b in _ARMS}),
    (
        "shoulder_width",
        {
            "left_collar": (0.3, 0.0),
            "right_collar": (0.3, 0.0),
            "spine3": np.diag([0.08, 0.0, 0.0]),
        },
    ),
    ("hip_width", {"pelvis": np.diag([0.12, 0.0, 0.0]), "spine1": np.diag([0.06, 0.0, 0.0])}),
    ("head_size", {"head": (0.08, 0.08)}),
    (
        "belly",
        {
            "pelvis": np.diag([0.0, 0.0, 0.1]),
            "spine1": np.diag([0.0, 0.0, 0.25]),
            "spine2": np.diag([0.0, 0.0, 0.2]),
            "spine3": np.diag([0.0, 0.0, 0.08]),
        },
    ),
    ("torso_length", {b: (0.10, 0.0) for b in _SPINE}),
    ("limb_thickness", {b: (0.0, 0.10) for b in _LEGS + _ARMS}),
)
SHAPE_NAMES = tuple(name for name, _ in COMPONENTS)
NUM_BETAS = len(COMPONENTS)


def bone_rates() -> np.ndarray:
    """(K, 24, 3, 3) the rate M_jk of each component on each bone."""
    seg = bone_segments()
    u = seg[:, 1] - seg[:, 0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    M = np.zeros((NUM_BETAS, NUM_JOINTS, 3, 3))
    for k, (_, rates) in enumerate(COMPONENTS):
        for bone, rate in rates.items():
            j = JOINT[bone]
            if isinstance(rate, np.ndarray):
                M[k, j] = rate
            else:
                uu = np.outer(u[j], u[j])
                M[k, j] = rate[0] * uu + rate[1] * (np.eye(3) - uu)
    return M


def joint_rates(M: np.ndarray) -> np.ndarray:
    """(K, 24, 3) the rate Delta_jk at which each joint moves with each component."""
    delta = np.zeros((M.shape[0], NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        delta[:, j] = delta[:, p] + M[:, p] @ (REST_JOINTS[j] - REST_JOINTS[p])
    return delta


def bone_affines(betas: np.ndarray) -> np.ndarray:
    """(B, 24, 4, 4) the per-bone map from the neutral rest frame to the rest frame of ``betas``.

    betas: (B, K') with K' <= K.
    """
    betas = np.atleast_2d(betas)
    M = bone_rates()[: betas.shape[1]]
    lin = np.eye(3) + np.einsum("bk,kjcd->bjcd", betas, M)
    shift = np.einsum("bk,kjc->bjc", betas, joint_rates(M))
    out = np.zeros((len(betas), NUM_JOINTS, 4, 4))
    out[..., :3, :3] = lin
    out[..., :3, 3] = REST_JOINTS + shift - np.einsum("bjcd,jd->bjc", lin, REST_JOINTS)
    out[..., 3, 3] = 1
    return out


def shape_directions(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(V, 3, K) displacement per unit of each shape parameter, blended by skinning weights.

    points: (V, 3) neutral rest points; weights: (V, 24).
    """
    M = bone_rates()
    delta = joint_rates(M)
    rel = points[:, None] - REST_JOINTS[None]  # (V, 24, 3)
    per_bone = delta[:, None] + np.einsum("kjcd,vjd->kvjc", M, rel)  # (K, V, 24, 3)
    return np.einsum("vj,kvjc->vck", weights, per_bone)
