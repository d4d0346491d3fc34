"""gdna: gDNA's coarse stage: a training step of the course's CPU-size model (4 scans x (500 +
62) points) against gDNA's network sizes at the same batch; sampling and meshing one new person
(MISE) at 128^3 and 256^3; reposing its 128^3 mesh, per frame. The shipped checkpoint is used,
so the search meets a trained skinning field."""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks import median_time

from .problems import median


def timed_recipe(steps: int):
    """``steps`` steps of the occupancy loss alone (no warm-up, bootstrapping or warp fit) at
    the course's batch: what a timed training step does."""
    from avatarlib.gdna.coarse import CoarseRecipe

    return CoarseRecipe(
        steps=steps,
        warmup=0,
        bootstrap_steps=0,
        batch=4,
        points=500,
        warp_steps=0,
        freeze_warp=False,
    )


def _step_seconds(scans, body, repeats: int) -> dict:
    """Seconds a training step, for the trained, a fresh and a gDNA-size model."""
    from avatarlib.gdna.coarse import CoarseModel, train_coarse
    from avatarlib.gdna.latent_codes import LatentCodes
    from data_synth.skeleton import DA_POSE, PARENTS
    from pipeline import coarse

    trained, _, _ = coarse.load()

    def seconds(model, dim, steps):
        start = time.perf_counter()
        train_coarse(
            model,
            LatentCodes(len(scans), dim),
            scans,
            body,
            torch.as_tensor(DA_POSE),
            timed_recipe(steps),
            progress=False,
        )
        return time.perf_counter() - start

    out = {}
    for name, model, dim in (
        ("course, trained", trained, coarse.CODE_DIM),
        ("course, fresh", coarse.build(body), coarse.CODE_DIM),
        ("gDNA sizes, fresh", CoarseModel(PARENTS, trained.bounds), 64),
    ):
        # the difference of two runs leaves out the setup (and the first, slower step)
        out[name] = (seconds(model, dim, 2 + 2 * repeats) - seconds(model, dim, 2)) / (2 * repeats)
    return out


def _mesh_and_repose(body, repeats: int) -> dict:
    """Seconds to sample and mesh one person at 128^3 and 256^3, and to repose a frame."""
    from data_synth.identity import sample_betas
    from data_synth.skeleton import DA_POSE
    from data_synth.subject import canonical_bones
    from pipeline import coarse

    trained, codes, _ = coarse.load()
    rng = np.random.default_rng(0)
    z = codes.sample(repeats, generator=torch.Generator().manual_seed(0))
    out = {}
    for resolution in (128, 256):
        times, vertices = [], []
        for i in range(repeats):
            betas = torch.as_tensor(sample_betas(rng), dtype=torch.float32)[None]
            start = time.perf_counter()
            mesh = trained.mesh(z[i : i + 1], betas, coarse.body_bounds(body, betas), resolution)
            times.append(time.perf_counter() - start)
            vertices.append(len(mesh.vertices))
        out[f"mesh_{resolution}_s"] = median(times)
        out[f"vertices_{resolution}"] = int(np.median(vertices))
        if resolution == 128:
            poses = torch.as_tensor(np.stack([DA_POSE] * 8), dtype=torch.float32)
            poses[:, 16, 2] = torch.linspace(-1, 0, 8)
            bones = canonical_bones(body, betas.expand(8, -1), poses)[0]
            v = torch.as_tensor(mesh.vertices)
            out["repose_frame_s"] = median_time(
                lambda: trained.repose(v, z[i : i + 1], bones), repeats
            ) / len(bones)
    return out


def run(repeats: int = 3) -> dict:
    from data_synth.body import stick_figure_body
    from data_synth.subject import load_population

    scans = load_population(16)
    body = stick_figure_body()
    out = {"step_s": _step_seconds(scans, body, repeats)}
    out.update(_mesh_and_repose(body, repeats))  # a fresh load: training moved the weights
    return out


def report(r: dict) -> None:
    steps = ", ".join(f"{k} {v:.2f} s" for k, v in r["step_s"].items())
    print(
        f"gdna   training step, 4 scans x 562 points: {steps}; gDNA sizes / course (both "
        f"fresh) {r['step_s']['gDNA sizes, fresh'] / r['step_s']['course, fresh']:.1f}"
    )
    print(
        f"gdna   sample + mesh one person: {r['mesh_128_s']:.2f} s at 128^3 "
        f"({r['vertices_128']} vertices), {r['mesh_256_s']:.2f} s at 256^3 "
        f"({r['vertices_256']}); repose the 128^3 mesh {1e3 * r['repose_frame_s']:.1f} ms "
        f"per frame"
    )
