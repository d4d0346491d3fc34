"""The main job: new people sampled from the trained coarse model, walked and rendered.

1. the coarse model (the shipped checkpoint, or trained now on the world's scans);
2. new avatars: shape codes from the Gaussian of the learned codes, body shapes from the
   world's shape prior; their canonical meshes by MISE;
3. each mesh reposed along a scripted motion by LBS with its predicted skinning weights;
4. a labelled picture grid (canonical, then frames of the motion), a GIF and the meshes (PLY
   canonical, GLB posed, and an animated GLB of the motion) in the output folder, lit grey
   (``colour="normals"``: coloured by their normals; ``"bones"``: by their skinning weights,
   a debugging view);
5. with the detail model (the shipped ``checkpoints/gdna_detail.pt``), each avatar's normal
   maps front and back in the motion's middle frame, coarse against detailed (a sampled detail
   code, aggregated with the coarse normals by gDNA supp. Eq. 11);
6. the share of the posed frames' pixels that see a mesh's inside (four views,
   :func:`avatarlib.shape_metrics.backfacing_share`): where LBS folds a skirt between the legs;
   and the canonical meshes' share, which is not LBS's doing (an open mesh, cut by its box).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import torch

from avatarlib.body.mocap import read_amass, resample
from avatarlib.shape_metrics import backfacing_share
from data_synth import normal_maps
from data_synth.body import load_body, stick_figure_body
from data_synth.identity import sample_betas
from data_synth.poses import motion as motion_poses
from data_synth.render import SIDE, render_meshes
from data_synth.subject import canonical_bones

from . import coarse, detail
from .glb import animated_glb
from .pictures import COLOURS, captioned, labelled_grid, mesh_colours, write_gif

CELL = (320, 440)  # (width, height) of one mesh's picture in the grid
VIEWS = (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)  # the azimuths of the backfacing share
GIF_FPS = 8  # frames per second of the GIF and of the animated meshes


def sample_avatars(
    model, codes, n: int, seed: int = 0, resolution: int = 128, progress: bool = True, body=None
) -> list[dict]:
    """n new avatars, each a code from the codes' fitted Gaussian and a sampled body shape.

    Args:
        model: the coarse model.
        codes: its training codes.
        n: avatars to sample.
        seed: seeds the codes and the body shapes.
        resolution: the canonical meshes' cells per axis.
        progress: show a progress bar.
        body: the body model (None: the world's). Its shapes are drawn from the world's prior.

    Returns:
        list of n dicts: ``z`` (1, Z), ``betas`` (1, K), the canonical mesh's ``vertices``
        (V, 3) and ``faces`` (F, 3), and its skinning ``weights`` (V, J), on the device of
        the model, the codes and the body.
    """
    from tqdm.auto import tqdm

    body = body if body is not None else stick_figure_body()
    rng = np.random.default_rng(seed)
    z = codes.sample(n, generator=torch.Generator().manual_seed(seed))
    avatars = []
    for i in tqdm(range(n), desc="avatars", disable=not progress):
        betas = torch.tensor(sample_betas(rng, body.num_betas), dtype=z.dtype, device=z.device)
        betas = betas[None]
        mesh = model.mesh(z[i : i + 1], betas, coarse.body_bounds(body, betas), resolution)
        vertices = torch.as_tensor(mesh.vertices, device=z.device)
        with torch.no_grad():
            weights = model.weights(vertices, z[i : i + 1].expand(len(vertices), -1))
        avatars.append(
            {
                "z": z[i : i + 1],
                "betas": betas,
                "vertices": vertices,
                "faces": mesh.faces,
                "weights": weights,
            }
        )
    return avatars


def _write_meshes(folder: str, avatars: list, posed: list, colour: str, motion: str) -> list[str]:
    """Each avatar's canonical mesh (PLY), its middle frame (GLB) and its whole motion (an
    animated GLB, :mod:`pipeline.glb`, at the GIF's frame rate)."""
    import trimesh

    os.makedirs(folder, exist_ok=True)
    paths = []
    for i, (a, p) in enumerate(zip(avatars, posed)):
        for name, vertices in (
            (f"avatar_{i}.ply", a["vertices"]),
            (f"avatar_{i}_posed.glb", p[len(p) // 2]),
        ):
            path = os.path.join(folder, name)
            colours = mesh_colours(colour, vertices, a["faces"], a["weights"])
            trimesh.Trimesh(
                vertices.numpy(), a["faces"], vertex_colors=colours, process=False
            ).export(path)
            paths.append(path)
        path = os.path.join(folder, f"avatar_{i}_{motion}.glb")
        colours = mesh_colours(colour, a["vertices"], a["faces"], a["weights"])
        with open(path, "wb") as file:
            file.write(animated_glb(torch.stack(list(p)).numpy(), a["faces"], colours, GIF_FPS))
        paths.append(path)
    return paths


def posed_backfacing_share(people: list, posed: list) -> float:
    """The share of the figure pixels of every mesh of ``posed`` (one list of frames (V, 3)
    per person), over :data:`VIEWS` at the normal maps' camera, whose visible face points away
    from the camera (the mesh's inside shows). Pass ``[[a["vertices"]] for a in people]`` for
    the canonical meshes'."""
    counts = np.array(
        [
            backfacing_share(
                v,
                torch.as_tensor(a["faces"], dtype=torch.long),
                VIEWS,
                normal_maps.RESOLUTION,
                normal_maps.EXTENT,
                normal_maps.CENTRE,
            )
            for a, frames in zip(people, posed)
            for v in frames
        ]
    ).sum(0)
    return float(counts[0] / max(counts[1], 1))


def detail_grid(
    model,
    detail_model: tuple,
    people: list,
    pose: torch.Tensor,
    seed: int = 0,
    progress: bool = True,
) -> np.ndarray:
    """One row per avatar: its normal maps from the front and the back, coarse then detailed.

    Args:
        model: the coarse model.
        detail_model: what :func:`pipeline.detail.load` returns, (field, codes, history).
        people: the avatars of :func:`sample_avatars`.
        pose: (24, 3) the pose they are shown in, axis-angle.
        seed: seeds the detail codes, drawn from their fitted Gaussian.
        progress: show a progress bar.

    Returns:
        (H, W, 3) uint8 picture: one row per avatar, columns labelled, maps at twice their
        resolution.
    """
    from tqdm.auto import tqdm

    from avatarlib.gdna.detail import render_normal_maps, surface_cache
    from data_synth import normal_maps

    field, detail_codes, _ = detail_model
    z_detail = detail_codes.sample(len(people), generator=torch.Generator().manual_seed(seed))
    body = stick_figure_body()
    rows = []
    for i, a in enumerate(tqdm(people, desc="detail", disable=not progress)):
        bones = canonical_bones(body, a["betas"], pose[None])[0]
        cache = surface_cache(
            model,
            a["z"],
            a["betas"],
            bones,
            torch.tensor([0.0, np.pi]),
            None,
            normal_maps.RESOLUTION,
            normal_maps.EXTENT,
            normal_maps.CENTRE,
            subject=i,
            mesh=(a["vertices"], a["faces"]),
        )
        with torch.no_grad():  # the cache's subject i reads row i of the sampled codes
            maps = [
                render_normal_maps(None, cache, torch.tensor([0, 1])),
                render_normal_maps(field, cache, torch.tensor([0, 1]), z_detail, sigma=0.2),
            ]
        images = [maps[0][0], maps[1][0], maps[0][1], maps[1][1]]
        rows.append(
            [
                (255 * (m.permute(1, 2, 0) * 0.5 + 0.5).clamp(0, 1))
                .byte()
                .numpy()
                .repeat(2, 0)
                .repeat(2, 1)
                for m in images
            ]
        )
    columns = ["front, coarse", "front, detail", "back, coarse", "back, detail"]
    return labelled_grid(rows, columns, [f"person {i + 1}" for i in range(len(rows))])


def _motion(motion: str, frames: int) -> tuple[torch.Tensor, str, list[str]]:
    """(T, 24, 3) poses of a scripted motion (``frames`` of them), or of an AMASS clip
    (``.npz``, resampled to the GIF's rate, its first ``frames`` frames); the motion's name;
    what reading the clip changed."""
    if not motion.endswith(".npz"):
        return torch.as_tensor(motion_poses(motion, frames), dtype=torch.float32), motion, []
    clip = resample(read_amass(motion), GIF_FPS)
    notes = list(clip.notes)
    if len(clip.poses) > frames:
        notes.append(f"its first {frames} of {len(clip.poses)} frames (--frames)")
    notes.append("the root's translation left out: the people walk on the spot")
    poses = torch.as_tensor(clip.poses[:frames], dtype=torch.float32)
    return poses, os.path.splitext(os.path.basename(motion))[0], notes


def run(
    out_dir: str = "out",
    avatars: int = 6,
    frames: int = 12,
    motion: str = "walk",
    resolution: int = 128,
    seed: int = 0,
    checkpoint: str = coarse.CHECKPOINT,
    train: bool = False,
    colour: str = "grey",
    progress: bool = True,
    body_model: str | None = None,
    device: torch.device | str = "cpu",
) -> dict:
    """The main job: sample avatars, walk them, write pictures, meshes and ``gdna_job.json``.

    Args:
        out_dir: where everything is written.
        avatars: new avatars to sample.
        frames: frames of the motion (of an AMASS clip: the most to take).
        motion: one of :data:`data_synth.poses.MOTIONS` (``"walk"``, ``"wave"``, ``"squat"``),
            or an AMASS clip (a ``.npz`` path, :func:`avatarlib.body.mocap.read_amass`: SMPL-H's
            finger joints dropped, resampled to the GIF's frame rate, the root's translation
            left out).
        resolution: the canonical meshes' cells per axis.
        seed: seeds the avatars and the detail codes.
        checkpoint: the coarse model's file (trained first if missing).
        train: train the coarse model first even if ``checkpoint`` exists (resumable through
            ``out_dir/gdna_train.pt``).
        colour: how the meshes are coloured, one of :data:`pipeline.pictures.COLOURS`
            (``grey``: lit grey; ``normals``; ``bones``: the blend of their bones' colours).
        progress: show progress bars.
        body_model: SMPL's file of the body the checkpoint was trained with (None: the
            world's; :func:`data_synth.body.load_body`). With another body the detail stage,
            trained on the world's, is left out, and body shapes come from the world's prior.
        device: where to sample, mesh and repose (:mod:`pipeline.devices`); the pictures,
            the meshes' files and the detail stage are made on the CPU.

    Returns:
        dict: the paths written, the time of each stage (seconds) and a summary (with
        ``backfacing_share``), as written to ``gdna_job.json``.
    """
    import imageio.v2 as imageio

    if colour not in COLOURS:
        raise ValueError(f"colour: expected one of {COLOURS}, got {colour!r}")
    poses, motion, motion_notes = _motion(motion, frames)  # a bad clip stops the job here
    frames = len(poses)
    times, start = {}, time.perf_counter()
    body = load_body(body_model)
    if train or not os.path.exists(checkpoint):
        if body_model:
            raise ValueError(f"no model at {checkpoint}: train one on scans fitted with "
                             f"{body_model} first (python -m pipeline train --scans DIR "
                             f"--body-model {body_model})")  # fmt: skip
        times["data"] = _train_first(checkpoint, out_dir, progress)
    model, codes, info = coarse.load(checkpoint, body)
    # the detail model too, before anything is written: a damaged one stops the job here
    detail_path = detail.CHECKPOINTS["adversarial"]
    has_detail = os.path.exists(detail_path) and body_model is None  # it knows the world's body
    detail_model = detail.load(detail_path) if has_detail else None
    times["model"] = time.perf_counter() - start - times.get("data", 0.0)

    t = time.perf_counter()
    model, codes, body, poses = (part.to(device) for part in (model, codes, body, poses))
    people = sample_avatars(model, codes, avatars, seed, resolution, progress, body)
    times["sample_and_mesh"] = time.perf_counter() - t

    t = time.perf_counter()
    posed = [
        model.repose(
            a["vertices"], a["z"], canonical_bones(body, a["betas"].expand(frames, -1), poses)[0]
        ).cpu()
        for a in people
    ]
    people = [{k: v.cpu() if torch.is_tensor(v) else v for k, v in a.items()} for a in people]
    model, body, poses = model.cpu(), body.cpu(), poses.cpu()  # pictures, detail: on the CPU
    times["repose"] = time.perf_counter() - t

    t = time.perf_counter()
    paths = _write_pictures(out_dir, people, posed, colour, motion)
    paths["meshes"] = _write_meshes(os.path.join(out_dir, "meshes"), people, posed, colour, motion)
    times["render_and_write"] = time.perf_counter() - t
    t = time.perf_counter()
    backfacing = posed_backfacing_share(people, posed)
    backfacing_canonical = posed_backfacing_share(people, [[a["vertices"]] for a in people])
    times["backfacing"] = time.perf_counter() - t
    if detail_model is not None:
        t = time.perf_counter()
        paths["detail"] = os.path.join(out_dir, "gdna_detail.png")
        imageio.imwrite(
            paths["detail"],
            detail_grid(model, detail_model, people, poses[frames // 2], seed, progress),
        )
        times["detail"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - start
    report = {
        "paths": paths,
        "seconds": times,
        "avatars": avatars,
        "frames": frames,
        "motion": motion,
        "motion_notes": motion_notes,
        "body_model": body_model or "the world's stick figure",
        "resolution": resolution,
        "checkpoint_steps": len(info["history"]),
        "colour": colour,
        "backfacing_share": backfacing,
        "backfacing_share_canonical": backfacing_canonical,
        "heights_m": [float(a["vertices"][:, 1].max() - a["vertices"][:, 1].min()) for a in people],
    }
    with open(os.path.join(out_dir, "gdna_job.json"), "w") as f:
        json.dump(report, f, indent=1)
    return report


def _train_first(checkpoint: str, out_dir: str, progress: bool) -> float:
    """Train the coarse model on the world's scans into ``checkpoint`` (resumable from
    ``out_dir/gdna_train.pt``); returns the seconds the scans took to load."""
    from data_synth.subject import load_population

    print(
        f"training the coarse model into {checkpoint} first (about 40 minutes on 2 cores; "
        f"an interrupted run resumes from {out_dir}/gdna_train.pt)"
    )
    start = time.perf_counter()
    scans = load_population(coarse.SUBJECTS, progress=progress)
    seconds = time.perf_counter() - start
    work = os.path.join(out_dir, "gdna_train.pt")
    model, codes, history = coarse.train(scans, coarse.RECIPE, work, progress)
    coarse.save(checkpoint, model, codes, history, coarse.RECIPE)
    os.remove(work)
    return seconds


def _write_pictures(out_dir: str, people: list, posed: list, colour: str, motion: str) -> dict:
    """The labelled picture grid (canonical, then 4 frames of the motion, one row per person)
    and the labelled GIF of everyone in motion; returns their paths."""
    import imageio.v2 as imageio
    import pyvista as pv

    os.makedirs(out_dir, exist_ok=True)
    frames = len(posed[0])
    meshes = [
        [
            (v.numpy(), a["faces"], mesh_colours(colour, v, a["faces"], a["weights"]))
            for v in [a["vertices"], *p]
        ]
        for a, p in zip(people, posed)
    ]
    picked = list(range(0, frames, max(1, frames // 4)))
    plotter = pv.Plotter(off_screen=True, window_size=list(CELL))
    cells = [
        [render_meshes([row[k]], plotter=plotter, view=SIDE) for k in [0, *(1 + k for k in picked)]]
        for row in meshes
    ]
    plotter.close()
    grid = os.path.join(out_dir, "gdna_samples.png")
    columns = ["canonical"] + [f"{motion}, frame {k + 1} of {frames}" for k in picked]
    labels = [f"person {i + 1}" for i in range(len(people))]
    imageio.imwrite(grid, labelled_grid(cells, columns, labels))
    size = (CELL[0] * 3 // 4 * len(people), CELL[1])
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    movie = [
        captioned(
            render_meshes([row[1 + k] for row in meshes], plotter=plotter, view=SIDE),
            f"{len(people)} new people, {motion}, frame {k + 1} of {frames}",
        )
        for k in range(frames)
    ]
    plotter.close()
    return {
        "grid": grid,
        "animation": write_gif(movie, os.path.join(out_dir, "gdna_walk.gif"), GIF_FPS),
    }
