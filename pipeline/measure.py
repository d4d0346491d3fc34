"""What generated and fitted people look like, in numbers: height, garments, fit to a scan.

Garments are read from an inside test (a field: (N, 3) -> (N,) bool) of a person in the
canonical Da-pose, with probes placed by the skeleton of their body shape, so the same code
measures the world's true figures and the learned model:

- **skirt**: the fraction of the middle third of the segment between the thighs, 40 % down from
  hip to knee, that is inside (a skirt fills it, trousers and shorts leave it empty);
- **sleeve**: the fraction of the arm, shoulder to wrist, whose radius exceeds the naked arm's
  by more than 4 mm (garments are at least 6 mm thick), averaged over both arms;
- **long hair**: the fraction of a segment behind the neck that is inside.

Legend: ``J`` joints, ``K`` shape parameters, ``V`` vertices.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from avatarlib.training import descend
from data_synth.anatomy import body_primitives
from data_synth.body import shaped_joints, stick_figure_body
from data_synth.figure import Figure
from data_synth.scans import subject_figure
from data_synth.sdf import Primitives
from data_synth.skeleton import DA_POSE, JOINT

GARMENTS = ("skirt", "sleeve", "long_hair")
_ARM = np.linspace(0.05, 0.95, 19)  # fractions along shoulder -> wrist
_RAYS = torch.tensor([[0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=torch.float32)
_RADII = torch.linspace(0.0, 0.15, 151)  # 1 mm steps out from the arm's axis


def canonical_joints(betas: torch.Tensor) -> torch.Tensor:
    """(J, 3) joints of the Da-pose body of shape betas (1, K)."""
    da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
    return stick_figure_body()(betas, da).joints[0]


def _segment(a: torch.Tensor, b: torch.Tensor, n: int = 21) -> torch.Tensor:
    return a + torch.linspace(0, 1, n)[:, None] * (b - a)


def _arm_axes(joints: torch.Tensor) -> torch.Tensor:
    """(2, 19, 3) points along both arms' axes (upper arm, then forearm, half the arm each)."""
    out = []
    for side in ("left", "right"):
        s, e, w = (joints[JOINT[f"{side}_{j}"]] for j in ("shoulder", "elbow", "wrist"))
        out.append(
            torch.stack(
                [s + 2 * f * (e - s) if f < 0.5 else e + (2 * f - 1) * (w - e) for f in _ARM]
            )
        )
    return torch.stack(out)


def arm_radii(inside, joints: torch.Tensor) -> torch.Tensor:
    """(2, 19) the radius of both arms along their axes: the first step out of the body along
    four rays across the arm (up, down, front, back), averaged."""
    axes = _arm_axes(joints)  # (2, A, 3)
    x = axes[:, :, None, None] + _RAYS[:, None] * _RADII[:, None]  # (2, A, 4, R, 3)
    solid = inside(x.reshape(-1, 3)).view(x.shape[:-1])
    first_out = (~solid).float().argmax(-1)  # (2, A, 4)
    return _RADII[first_out].mean(-1)


@functools.lru_cache(maxsize=64)
def _naked_radii(betas: tuple) -> torch.Tensor:
    naked = Figure(Primitives.from_list(body_primitives()), betas, DA_POSE, shaped_joints)
    b = torch.tensor([betas], dtype=torch.float32)
    return arm_radii(lambda x: naked.sdf(x) < 0, canonical_joints(b))


def garments(inside, betas: torch.Tensor) -> dict:
    """The three garment measurements (see the module docstring) of the person whose inside
    test in the canonical Da-pose is ``inside``, of body shape betas (1, K)."""
    joints = canonical_joints(betas)
    hips, knees = ([joints[JOINT[f"{s}_{j}"]] for s in ("left", "right")] for j in ("hip", "knee"))
    thigh = [h + 0.4 * (k - h) for h, k in zip(hips, knees)]
    between = _segment(*thigh)[7:14]  # the middle third of the gap
    neck, head = joints[JOINT["neck"]], joints[JOINT["head"]]
    behind = _segment(neck + torch.tensor([0, 0, -0.06]), neck + torch.tensor([0, 0, -0.12]), 7)
    behind = behind + 0.3 * (head - neck)
    excess = arm_radii(inside, joints) - _naked_radii(tuple(betas[0].tolist()))
    return {
        "skirt": inside(between).float().mean().item(),
        "sleeve": (excess > 0.004).float().mean().item(),
        "long_hair": inside(behind).float().mean().item(),
    }


def true_garments(identity) -> dict:
    """:func:`garments` of a world subject's true clothed figure."""
    figure = subject_figure(identity, DA_POSE)
    return garments(
        lambda x: figure.sdf(x) < 0, torch.tensor([identity.betas], dtype=torch.float32)
    )


def model_garments(model, z: torch.Tensor, betas: torch.Tensor) -> dict:
    """:func:`garments` of the coarse model's person with code z (1, Z) and shape betas (1, K)."""
    with torch.no_grad():
        volume = model.generator(z)
        return garments(lambda x: model.canonical(x[None], z, betas, volume)[0] > 0, betas)


def height(vertices) -> float:
    """Top of the head to the soles of a Da-pose mesh (V, 3), metres."""
    y = np.asarray(vertices)[:, 1]
    return float(y.max() - y.min())


def _trimesh(vertices, faces):
    import trimesh

    return trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False)


def fit_coarse(
    model,
    codes,
    scan: dict,
    starts: int = 8,
    steps: int = 500,
    code_reg: float = 1.0,
    resolution: int = 128,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """gDNA's fit of the coarse model to one posed scan whose pose is known: ``starts`` codes
    from the codes' Gaussian, each fitted with its body shape
    (:func:`avatarlib.gdna.coarse.fit_scan`), meshed, reposed and compared with the scan; the
    start of lowest Chamfer distance wins.

    Args:
        model: the coarse model.
        codes: its training codes.
        scan: a dict of :func:`data_synth.scans.make_scan`.
        starts: codes fitted at once (gDNA: 8).
        steps: Adam steps of the fit.
        code_reg: weight of |z|^2 (see :func:`avatarlib.gdna.coarse.fit_scan`).
        resolution: the meshes' cells per axis.
        seed: seeds the starting codes, the point batches and the meshes' samples.
        progress: show a progress bar.

    Returns:
        dict of the winner: ``vertices`` (V, 3) posed, ``faces`` (F, 3), ``z`` (1, Z),
        ``betas`` (1, K) and ``distances``, a :class:`avatarlib.shape_metrics.SurfaceDistances`.

    Raises:
        ValueError: if no start gave a surface.
    """
    from avatarlib.gdna.coarse import fit_scan
    from avatarlib.shape_metrics import mesh_distances
    from data_synth.subject import canonical_bones

    from .coarse import body_bounds

    body = stick_figure_body()
    pose = torch.as_tensor(scan["pose"], dtype=torch.float32)[None]
    points = torch.as_tensor(np.concatenate([scan["near_points"], scan["box_points"]]))
    inside = torch.as_tensor(np.concatenate([scan["near_occupancy"], scan["box_occupancy"]]))
    g = torch.Generator().manual_seed(seed)
    fit = fit_scan(
        model,
        codes.sample(starts, generator=g),
        points,
        inside,
        lambda betas: canonical_bones(body, betas, pose.expand(len(betas), -1, -1))[0],
        steps,
        code_reg=code_reg,
        rng=g,
        progress=progress,
    )
    target, best = _trimesh(scan["vertices"], scan["faces"]), None
    for z, betas in zip(fit.z, fit.betas):
        z, betas = z[None], betas[None]
        mesh = model.mesh(z, betas, body_bounds(body, betas), resolution)
        if len(mesh.faces) == 0:
            continue
        posed = model.repose(
            torch.as_tensor(mesh.vertices), z, canonical_bones(body, betas, pose)[0]
        )[0]
        distances = mesh_distances(_trimesh(posed, mesh.faces), target, seed=seed)
        if best is None or distances.chamfer < best["distances"].chamfer:
            best = {
                "vertices": posed,
                "faces": mesh.faces,
                "z": z,
                "betas": betas,
                "distances": distances,
            }
    if best is None:
        raise ValueError("fit_coarse: no start gave a surface")
    return best


def fit_naked_body(
    scan: dict, steps: int = 300, lr: float = 0.05, points: int = 4000, seed: int = 0
) -> dict:
    """The baseline: the naked body model in the scan's pose, its shape fitted by Adam on the
    symmetric Chamfer distance between its vertices and the scan's surface points.

    Args:
        scan: a dict of :func:`data_synth.scans.make_scan`.
        steps: Adam steps.
        lr: Adam's learning rate.
        points: surface points sampled on the scan.
        seed: seeds those samples and the meshes' samples.

    Returns:
        dict: ``vertices`` (V, 3) posed, ``faces`` (F, 3), ``betas`` (1, K) and ``distances``,
        a :class:`avatarlib.shape_metrics.SurfaceDistances`.
    """
    import trimesh

    from avatarlib.shape_metrics import mesh_distances

    body = stick_figure_body()
    pose = torch.as_tensor(scan["pose"], dtype=torch.float32)[None]
    target = _trimesh(scan["vertices"], scan["faces"])
    surface = torch.as_tensor(
        np.asarray(trimesh.sample.sample_surface(target, points, seed=seed)[0]), dtype=torch.float32
    )
    betas = torch.zeros(1, body.num_betas, requires_grad=True)
    optimiser = torch.optim.Adam([betas], lr=lr)
    for _ in range(steps):
        vertices = body(betas, pose).vertices[0, ::2]
        with torch.no_grad():  # the matches; the distances carry gradients
            d = torch.cdist(vertices, surface)
            to_scan, to_body = d.argmin(1), d.argmin(0)
        loss = 0.5 * (
            (vertices - surface[to_scan]).norm(dim=-1).mean()
            + (surface - vertices[to_body]).norm(dim=-1).mean()
        )
        descend(optimiser, loss)
    with torch.no_grad():
        vertices = body(betas, pose).vertices[0]
    return {
        "vertices": vertices,
        "faces": body.faces.numpy(),
        "betas": betas.detach(),
        "distances": mesh_distances(_trimesh(vertices, body.faces.numpy()), target, seed=seed),
    }


def variance_share(table: np.ndarray, axis: int) -> float:
    """The share of the variance of a (codes, betas) table that its means along one axis
    explain: axis 0 the codes' (row) means, axis 1 the betas' (column) means."""
    table = np.asarray(table, dtype=float)
    return float(np.var(table.mean(axis=1 - axis)) / max(np.var(table), 1e-12))
