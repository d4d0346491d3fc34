"""Identities: garments, hair, face features, wrinkles and colours of a subject.

An :class:`Identity` is a handful of numbers sampled from a seed; :func:`dress` turns it into
primitives on the neutral skeleton: the body (with its face features), a top with sleeves, trousers,
shorts or a skirt, hair, shoes. Garments are the body's primitives inflated by their thickness and
looseness, cut at their hems; a skirt is one flared cone hung from the pelvis, its hem following the
thighs in part.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from .anatomy import body_primitives, mirror
from .sdf import CAPSULE, CLOTH, ELLIPSOID, Primitives
from .skeleton import JOINT

PARTS = ("skin", "eyes", "top", "bottom", "hair", "shoes")
TOP, BOTTOM, HAIR, SHOES = 2, 3, 4, 5
BOTTOMS = ("trousers", "shorts", "skirt")
# Wrinkles are three plane waves per subject. Their wavelengths (m) are at least 4 pixels of the
# 128 x 128 normal maps (2.2 m across, 1.7 cm a pixel), so that the maps resolve them: the world's
# first waves, 3 to 6 cm, were 1.7 to 3.5 pixels a period and aliased into a checked texture.
WRINKLE_WAVELENGTH = (0.07, 0.12)
WRINKLE_AMPLITUDE = (0.004, 0.008)  # depth (m): slopes, amplitude 2 pi / wavelength, 0.2 to 0.7
# A skirt hangs from the waist and is pushed by the thighs: its hem takes this share of their
# motion (see :meth:`data_synth.figure.Figure._skirt_frame`).
SKIRT_FOLLOW = 0.5


@dataclass(frozen=True)
class Identity:
    """Everything about a subject but its pose. Lengths in metres, colours RGB in [0, 1]."""

    betas: tuple  # body shape parameters
    sleeve: float  # sleeve length, fraction of the arm (0: sleeveless)
    top_hem: float  # height of the top's hem (rest frame y)
    looseness: float  # extra garment offset
    bottom: str  # one of BOTTOMS
    leg: float  # trouser/short length, fraction of the leg
    skirt_hem: float  # skirt length below the waist
    skirt_flare: float  # skirt radius gained from waist to hem
    hair: float  # hair volume (thickness)
    long_hair: bool
    nose: float  # nose length scale
    wrinkle_amplitude: float
    wrinkle_waves: tuple  # (3, 4): wave vector (rad/m) and phase per wave
    colours: tuple  # (len(PARTS), 3)

    def to_dict(self) -> dict:
        return asdict(self)


def sample_betas(rng: np.random.Generator, num_betas: int = 10) -> np.ndarray:
    """(num_betas,) a random body shape: normal, clipped at 2 standard deviations; the first
    four shape parameters (height, girth, leg and arm length) vary twice as much as the rest."""
    spread = np.r_[np.ones(4), np.full(num_betas - 4, 0.5)]
    return np.clip(rng.normal(0, 1, num_betas), -2, 2) * spread


def sample_identity(rng: np.random.Generator, num_betas: int = 10) -> Identity:
    """A random subject."""
    betas = sample_betas(rng, num_betas)
    bottom = BOTTOMS[rng.choice(3, p=[0.45, 0.25, 0.3])]
    sleeve = float(rng.choice([0.0, rng.uniform(0.15, 0.45), rng.uniform(0.8, 1.0)]))
    directions = rng.normal(size=(3, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    waves = directions * (2 * np.pi / rng.uniform(*WRINKLE_WAVELENGTH, (3, 1)))
    skin = np.array([0.95, 0.78, 0.65]) * rng.uniform(0.45, 1.0)
    colours = np.stack(
        [
            skin,
            [0.08, 0.06, 0.05],
            rng.uniform(0.1, 0.95, 3),
            rng.uniform(0.05, 0.7, 3),
            np.array([0.25, 0.15, 0.07]) * rng.uniform(0.3, 3.0),
            [0.12, 0.12, 0.14],
        ]
    ).clip(0, 1)
    return Identity(
        betas=tuple(float(b) for b in betas),
        sleeve=sleeve,
        top_hem=float(rng.uniform(-0.12, 0.02)),
        looseness=float(rng.uniform(0.0, 0.025)),
        bottom=bottom,
        leg=float(rng.uniform(0.85, 1.0) if bottom == "trousers" else rng.uniform(0.25, 0.5)),
        skirt_hem=float(rng.uniform(0.3, 0.6)),
        skirt_flare=float(rng.uniform(0.03, 0.15)),
        hair=float(rng.uniform(0.008, 0.04)),
        long_hair=bool(rng.random() < 0.35),
        nose=float(rng.uniform(0.8, 1.3)),
        wrinkle_amplitude=float(rng.uniform(*WRINKLE_AMPLITUDE)),
        wrinkle_waves=tuple(map(tuple, np.c_[waves, rng.uniform(0, 2 * np.pi, 3)])),
        colours=tuple(map(tuple, colours)),
    )


def _inflate(p: dict, by: float, part: int, cut=None) -> dict:
    """A garment piece: body primitive ``p`` grown by ``by`` and optionally cut by a plane."""
    g = dict(p, group=CLOTH, part=part, wrinkled=True)
    if p["kind"] == CAPSULE:
        g["r"] = (p["r"][0] + by, p["r"][1] + by)
    else:
        g["radii"] = tuple(r + by for r in p["radii"])
    if cut is not None:
        g["clip_n"], g["clip_c"] = cut
    return g


def _along(p: dict, fraction: float):
    """Cut plane across capsule ``p``, keeping it from ``a`` to ``fraction`` of its length."""
    a, b = np.array(p["a"]), np.array(p["b"])
    n = (b - a) / np.linalg.norm(b - a)
    return tuple(n), float(n @ (a + fraction * (b - a)))


def dress(identity: Identity) -> Primitives:
    """Primitives of the dressed subject (neutral rest frame)."""
    body = body_primitives()
    for p in body:  # the nose is the capsule carried by the head
        if p["bone"] == JOINT["head"] and p["kind"] == CAPSULE:
            a, b = np.array(p["a"]), np.array(p["b"])
            p["b"] = tuple(a + identity.nose * (b - a))
    by_bone = {}
    for p in body:
        by_bone.setdefault(p["bone"], []).append(p)

    def piece(bone):  # the main body primitive of a bone
        return by_bone[JOINT[bone]][0]

    t = 0.006 + identity.looseness
    cloth = []
    for bone in ("spine1", "spine2", "spine3"):
        cloth.append(_inflate(piece(bone), t, TOP))
    cloth.append(_inflate(piece("pelvis"), t, TOP, cut=((0, -1, 0), -identity.top_hem)))
    arm = 0.0  # sleeves: the fraction of the arm covered by upper arm then forearm pieces
    left = [_inflate(piece("left_collar"), t, TOP)]
    for bone, share in (("left_shoulder", 0.5), ("left_elbow", 0.5)):
        cover = min(max(identity.sleeve - arm, 0.0) / share, 1.0)
        if cover > 0:
            left.append(_inflate(piece(bone), t, TOP, cut=_along(piece(bone), cover)))
        arm += share
    if identity.bottom == "skirt":
        flare = 0.165 + t + identity.skirt_flare
        left.append(_inflate(piece("left_hip"), 0.004, BOTTOM, cut=_along(piece("left_hip"), 0.2)))
        cloth.append(
            dict(
                kind=CAPSULE,
                bone=JOINT["pelvis"],
                a=(0, 0.02, -0.01),
                b=(0, -identity.skirt_hem, -0.01),
                r=(0.165 + t, flare),
                radii=(1.0, 1.0, 1.5),
                clip_n=(0, -1, 0),
                clip_c=identity.skirt_hem,
                group=CLOTH,
                part=BOTTOM,
                wrinkled=True,
                follow=SKIRT_FOLLOW,
            )
        )
    else:
        cloth.append(_inflate(piece("pelvis"), t + 0.002, BOTTOM, cut=((0, 1, 0), 0.0)))
        leg = 0.0
        for bone, share in (("left_hip", 0.5), ("left_knee", 0.5)):
            cover = min(max(identity.leg - leg, 0.0) / share, 1.0)
            if cover > 0:
                left.append(
                    _inflate(piece(bone), t + 0.002, BOTTOM, cut=_along(piece(bone), cover))
                )
            leg += share
    for bone in ("left_ankle", "left_foot"):
        left.append(_inflate(piece(bone), 0.008, SHOES))
    head = piece("head")
    h = identity.hair
    cloth.append(
        dict(
            kind=ELLIPSOID,
            bone=head["bone"],
            a=(0, 0.69 + h / 2, -0.01 - h / 2),
            radii=tuple(r + h for r in head["radii"]),
            clip_n=(0, -0.6, 0.8),
            clip_c=-0.6 * 0.70 + 0.8 * 0.03,
            group=CLOTH,
            part=HAIR,
        )
    )
    if identity.long_hair:
        cloth.append(
            dict(
                kind=CAPSULE,
                bone=head["bone"],
                a=(0, 0.66, -0.05),
                b=(0, 0.45, -0.08),
                r=(0.07 + h, 0.05 + h),
                radii=(1.0, 1.0, 0.6),
                group=CLOTH,
                part=HAIR,
            )
        )
    return Primitives.from_list(body + cloth + left + [mirror(p) for p in left])


def wrinkles(identity: Identity):
    """The wrinkle waves of :func:`data_synth.sdf.primitive_distances`."""
    w = torch.tensor(identity.wrinkle_waves, dtype=torch.float32)
    return identity.wrinkle_amplitude, w[:, :3], w[:, 3]
