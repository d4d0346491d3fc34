"""The neutral nude body as primitives (rest T-pose, metres), and each bone's thickness.

Left-side parts are written once and mirrored. Every primitive names the bone that carries it.
"""

from .sdf import CAPSULE, CARVE, ELLIPSOID
from .skeleton import JOINT, JOINT_NAMES

SKIN, EYES = 0, 1  # colour parts of the body; garments add theirs in identity.py


def mirror(item: dict) -> dict:
    """The right-side copy of a left-side primitive."""
    out = dict(item)
    for key in ("a", "b", "clip_n"):
        if key in out:
            out[key] = (-out[key][0], *out[key][1:])
    out["bone"] = JOINT[JOINT_NAMES[item["bone"]].replace("left", "right")]
    return out


def _cap(bone, a, b, ra, rb, **kw):
    return dict(kind=CAPSULE, bone=JOINT[bone], a=a, b=b, r=(ra, rb), part=SKIN, **kw)


def _ell(bone, centre, radii, **kw):
    return dict(kind=ELLIPSOID, bone=JOINT[bone], a=centre, radii=radii, part=SKIN, **kw)


_CENTRE = [
    _ell("pelvis", (0, -0.05, -0.01), (0.165, 0.11, 0.11)),
    _ell("spine1", (0, 0.14, -0.01), (0.14, 0.12, 0.10)),
    _ell("spine2", (0, 0.26, -0.005), (0.155, 0.11, 0.105)),
    _ell("spine3", (0, 0.38, -0.01), (0.175, 0.11, 0.11)),
    _cap("neck", (0, 0.46, -0.01), (0, 0.62, -0.005), 0.048, 0.045),
    _ell("head", (0, 0.68, 0.01), (0.085, 0.105, 0.095)),
    _cap("head", (0, 0.675, 0.09), (0, 0.655, 0.112), 0.011, 0.015),  # nose
]
_LEFT = [
    _cap("left_collar", (0.05, 0.45, -0.01), (0.19, 0.46, -0.01), 0.055, 0.052),
    _cap("left_shoulder", (0.18, 0.46, -0.01), (0.44, 0.46, -0.02), 0.05, 0.038),
    _cap("left_elbow", (0.44, 0.46, -0.02), (0.68, 0.46, -0.01), 0.037, 0.028),
    _ell("left_wrist", (0.735, 0.46, -0.005), (0.05, 0.021, 0.04)),
    _cap("left_hand", (0.76, 0.46, -0.005), (0.82, 0.46, -0.005), 0.018, 0.012),
    _cap("left_hip", (0.09, -0.08, 0.0), (0.10, -0.50, 0.01), 0.078, 0.052),
    _cap("left_knee", (0.10, -0.50, 0.01), (0.10, -0.90, -0.02), 0.05, 0.036),
    _cap("left_ankle", (0.10, -0.93, -0.03), (0.10, -0.945, 0.10), 0.035, 0.03),
    _cap("left_foot", (0.10, -0.95, 0.10), (0.10, -0.955, 0.15), 0.028, 0.022),
    _ell("head", (0.085, 0.68, 0.0), (0.012, 0.026, 0.018)),  # ear
    dict(_ell("head", (0.032, 0.705, 0.09), (0.014, 0.012, 0.012)), group=CARVE, part=EYES),
]


def body_primitives() -> list[dict]:
    """The nude body: torso, head, face features, arms, hands, legs, feet (fresh copies)."""
    return [dict(p) for p in _CENTRE + _LEFT] + [mirror(p) for p in _LEFT]


#: Thickness of the body at the start and the end of each bone (metres), for skinning weights.
BONE_RADIUS = {
    "pelvis": (0.13, 0.12),
    "spine1": (0.12, 0.12),
    "spine2": (0.12, 0.13),
    "spine3": (0.13, 0.13),
    "neck": (0.046, 0.046),
    "head": (0.09, 0.09),
    "collar": (0.054, 0.05),
    "shoulder": (0.05, 0.038),
    "elbow": (0.037, 0.028),
    "wrist": (0.025, 0.02),
    "hand": (0.018, 0.012),
    "hip": (0.078, 0.052),
    "knee": (0.05, 0.036),
    "ankle": (0.035, 0.03),
    "foot": (0.028, 0.022),
}
