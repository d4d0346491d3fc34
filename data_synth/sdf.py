"""Signed distance primitives of the stick-figure world, batched over primitives.

Legend: ``P`` primitives, ``N`` points.

A figure is a set of primitives, each attached to one bone and given in the *neutral* rest
frame (T-pose, average shape). Two kinds cover everything: tapered capsules (limbs, sleeves,
skirts, nose) and ellipsoids (torso, head, hands, hair). Each primitive may be cut by a plane
(``n . x <= c`` is kept), which makes sleeve ends and hems; garments carry wrinkles, a sum of
plane waves subtracted from their distance. The values are exact distances for capsules and a
close bound for ellipsoids; only the sign and the zero level set are used downstream.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

CAPSULE, ELLIPSOID = 0, 1
BODY, CLOTH, CARVE = 0, 1, 2
NO_CLIP = 1e3


@dataclass
class Primitives:
    kind: torch.Tensor  # (P,) CAPSULE or ELLIPSOID
    a: torch.Tensor  # (P, 3) capsule start or ellipsoid centre
    b: torch.Tensor  # (P, 3) capsule end (unused for ellipsoids)
    r: torch.Tensor  # (P, 2) capsule radius at a and b
    radii: torch.Tensor  # (P, 3) ellipsoid radii, or a capsule's coordinate scale
    clip_n: torch.Tensor  # (P, 3) cut plane normal (zero: no cut)
    clip_c: torch.Tensor  # (P,) cut plane offset
    bone: torch.Tensor  # (P,) bone index
    group: torch.Tensor  # (P,) BODY, CLOTH or CARVE
    part: torch.Tensor  # (P,) colour part index
    wrinkled: torch.Tensor  # (P,) bool
    follow: torch.Tensor  # (P,) share of the thigh's motion a skirt's hem takes (0: rigid)

    @classmethod
    def from_list(cls, items: list[dict]) -> Primitives:
        """Stack primitive descriptions (dicts with the field names; missing fields get defaults).

        The primitives are ordered capsules first, so that each kind is one slice.
        """
        default = dict(
            b=(0, 0, 0),
            r=(0, 0),
            radii=(1, 1, 1),
            clip_n=(0, 0, 0),
            clip_c=NO_CLIP,
            group=BODY,
            wrinkled=False,
            follow=0.0,
        )
        rows = sorted(({**default, **it} for it in items), key=lambda row: row["kind"])
        out = {}
        for f in fields(cls):
            vals = [row[f.name] for row in rows]
            if f.name in ("kind", "bone", "group", "part"):
                out[f.name] = torch.tensor(vals, dtype=torch.long)
            elif f.name == "wrinkled":
                out[f.name] = torch.tensor(vals, dtype=torch.bool)
            else:
                out[f.name] = torch.tensor(vals, dtype=torch.float32)
        return cls(**out)


# The point coordinates arrive as three (P, N) arrays, one per axis: every operation below is
# then on contiguous (P, N) arrays, several times faster on a CPU than reductions over a last
# axis of size 3.


def capsule(x, y, z, a, b, ra, rb, scale) -> torch.Tensor:
    """Distance to a tapered capsule from ``a`` (radius ``ra``) to ``b`` (radius ``rb``), one per
    primitive, in coordinates divided by ``scale`` per axis.

    Args:
        x: (P, N) the points' x in each primitive's frame.
        y: (P, N) their y.
        z: (P, N) their z.
        a: (P, 3) the capsules' starts.
        b: (P, 3) their ends.
        ra: (P,) their radii at ``a``.
        rb: (P,) their radii at ``b``.
        scale: (P, 3) each capsule's coordinate scale.

    Returns:
        (P, N) distances.
    """
    a, b = a / scale, b / scale
    px, py, pz = (
        x / scale[:, :1] - a[:, :1],
        y / scale[:, 1:2] - a[:, 1:2],
        z / scale[:, 2:] - a[:, 2:],
    )
    ba = b - a
    h = (
        (px * ba[:, :1] + py * ba[:, 1:2] + pz * ba[:, 2:])
        / (ba * ba).sum(1, keepdim=True).clamp_min(1e-12)
    ).clamp(0, 1)
    dist = (
        (px - h * ba[:, :1]).square()
        + (py - h * ba[:, 1:2]).square()
        + (pz - h * ba[:, 2:]).square()
    ).sqrt()
    return dist - (ra[:, None] + h * (rb - ra)[:, None])


def ellipsoid(x, y, z, centre, radii) -> torch.Tensor:
    """Ellipsoid distance bound k0 (k0 - 1) / k1 (Quilez).

    Args:
        x: (P, N) the points' x in each primitive's frame.
        y: (P, N) their y.
        z: (P, N) their z.
        centre: (P, 3) the ellipsoids' centres.
        radii: (P, 3) their radii.

    Returns:
        (P, N) distance bounds.
    """
    q = [c - centre[:, i : i + 1] for i, c in enumerate((x, y, z))]
    k0 = sum((qi / radii[:, i : i + 1]).square() for i, qi in enumerate(q)).sqrt()
    k1 = sum((qi / radii[:, i : i + 1].square()).square() for i, qi in enumerate(q)).sqrt()
    return k0 * (k0 - 1) / k1.clamp_min(1e-9)


def smooth_min(d: torch.Tensor, k: float, dim: int = 0) -> torch.Tensor:
    """Log-sum-exp smooth minimum; blends surfaces within about ``k`` of each other.

    The exponent is clamped at -30: the terms it cuts are below 1e-13 of the sum, and exp of
    arguments under -87 returns float32 denormals, which are much slower on a CPU.
    """
    m = d.min(dim, keepdim=True).values
    return (m - k * torch.exp(((m - d) / k).clamp_min(-30)).sum(dim, keepdim=True).log()).squeeze(
        dim
    )


def primitive_distances(prims: Primitives, x, y, z, wrinkles=None) -> torch.Tensor:
    """Distance to every primitive.

    Args:
        prims: the primitives (capsules first).
        x: (P, N) the points' x in each primitive's neutral bone frame.
        y: (P, N) their y.
        z: (P, N) their z.
        wrinkles: None or (amplitude, k (W, 3), phase (W,)): plane waves on wrinkled
            primitives.

    Returns:
        (P, N) distances.
    """
    c = int((prims.kind == CAPSULE).sum())  # capsules come first (see Primitives.from_list)
    d = torch.cat(
        [
            capsule(
                x[:c],
                y[:c],
                z[:c],
                prims.a[:c],
                prims.b[:c],
                prims.r[:c, 0],
                prims.r[:c, 1],
                prims.radii[:c],
            ),
            ellipsoid(x[c:], y[c:], z[c:], prims.a[c:], prims.radii[c:]),
        ]
    )
    n = prims.clip_n
    d = torch.maximum(d, x * n[:, :1] + y * n[:, 1:2] + z * n[:, 2:] - prims.clip_c[:, None])
    if wrinkles is not None:
        amp, k, phase = wrinkles
        w = prims.wrinkled
        xw, yw, zw = x[w, None], y[w, None], z[w, None]  # (Pw, 1, N)
        wave = torch.sin(xw * k[:, :1] + yw * k[:, 1:2] + zw * k[:, 2:] + phase[:, None]).mean(1)
        d[w] -= amp * wave
    return d


def combine(
    prims: Primitives,
    d: torch.Tensor,
    blend: float = 0.01,
    seam: float = 0.003,
    with_owner: bool = False,
):
    """Figure distance, and optionally the primitive that owns each point. Carved primitives are
    subtracted.

    Args:
        prims: the primitives.
        d: (P, N) primitive distances.
        blend: body primitives are blended smoothly within about this distance (metres).
        seam: garments are joined to the body with this narrow blend (metres).
        with_owner: also return the owning primitive of each point.

    Returns:
        distance (N,), or (distance (N,), owner primitive index (N,)).
    """
    body, cloth, carve = (prims.group == g for g in (BODY, CLOTH, CARVE))
    total = smooth_min(d[body], blend)
    owner = torch.where(body)[0][d[body].argmin(0)] if with_owner else None
    if cloth.any():
        dc, ic = d[cloth].min(0)
        if with_owner:
            owner = torch.where(dc < total, torch.where(cloth)[0][ic], owner)
        total = smooth_min(torch.stack([total, dc]), seam)
    if carve.any():
        dv, iv = d[carve].min(0)
        if with_owner:
            owner = torch.where(-dv > total, torch.where(carve)[0][iv], owner)
        total = torch.maximum(total, -dv)
    return (total, owner) if with_owner else total
