"""The numbers of chapter 4 at full size: disentanglement, diversity, fitting held-out scans.

    python -m pipeline evaluate          # writes out/gdna_evaluation.json and .md

- **Disentanglement**: meshes of 6 sampled codes x beta_1 in {-2, -1, 0, 1, 2} (the other
  betas 0); the share of the variance of height that follows beta_1, and of each garment
  measurement that follows the code (:func:`pipeline.measure.variance_share`).
- **Diversity**: garment measurements of 50 sampled people (codes and body shapes) against the
  64 training subjects' true figures.
- **Fitting**: held-out subjects 64 on, one random pose each: gDNA's fit (8 starts, 500 steps)
  against the naked body fitted alone, Chamfer distance and normal consistency to the scan.
- **The warp**: the mean distance (mm) from 200 random bodies' warped Da-pose vertices to the
  neutral body's (:func:`avatarlib.gdna.warp.warp_error`).
- **Banding**: the coarse normal maps of the first training people against their real maps,
  the vertical detail power at the feature volume's cell frequency
  (:func:`pipeline.detail_metrics.banding_ratio`; 1 is the real maps' own), and, to show that
  the ratio sees banding, the real maps with stripes of that period added.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch.nn.functional import normalize

from avatarlib.gdna.warp import warp_error
from avatarlib.normals import BACKGROUND
from data_synth.identity import sample_betas
from data_synth.scans import scan_set, subject
from data_synth.skeleton import DA_POSE

from . import coarse, detail, detail_metrics, measure, write_report


def _summary(values) -> dict:
    return {
        "mean": float(np.mean(values)),
        "sd": float(np.std(values)),
        "histogram": np.histogram(values, np.linspace(0, 1, 6))[0].tolist(),
    }


def evaluate(
    out_dir: str = "out",
    held_out: int = 4,
    starts: int = 8,
    steps: int = 500,
    samples: int = 50,
    codes_in_grid: int = 6,
    resolution: int = 128,
    banding_people: int = 16,
    checkpoint: str = coarse.CHECKPOINT,
    progress: bool = True,
) -> dict:
    """Measure the shipped coarse model; write ``gdna_evaluation.{json,md}`` to ``out_dir``.

    Args:
        out_dir: the folder the report goes to.
        held_out: held-out scans fitted (subjects after the training ones).
        starts, steps: codes fitted at once per scan, and Adam steps (gDNA: 8 starts).
        samples: sampled people whose garments are measured against the training people's.
        codes_in_grid: codes of the code x beta_1 grid (5 values of beta_1 each).
        resolution: MISE resolution of the meshes.
        banding_people: training people whose coarse normal maps (18 views) are scored for
            banding.
        checkpoint: the coarse model.
        progress: show progress bars.

    Returns:
        the report: ``disentanglement`` (variance shares of height and garments between the
        code and beta_1), ``diversity`` (garment statistics of samples against training
        people), ``fitting`` (Chamfer distances of gDNA's fits and of the naked body model),
        ``warp_error_mm``, ``banding`` and its ``banding_ratio``, and ``sleeve_share_code``
        (the disentanglement's).
    """
    model, codes, info = coarse.load(checkpoint)
    start = time.perf_counter()
    disentanglement = _disentanglement(model, codes, codes_in_grid, resolution, progress)
    banding = _banding(model, codes, banding_people, checkpoint, progress)
    report = {
        "checkpoint_steps": len(info["history"]),
        "warp_error_mm": _warp_error_mm(model),
        "banding_ratio": banding["coarse"],
        "sleeve_share_code": disentanglement["sleeve_share_code"],
        "banding": banding,
        "disentanglement": disentanglement,
        "diversity": _diversity(model, codes, samples, progress),
        "fitting": _fitting(model, codes, held_out, starts, steps, resolution, progress),
        "seconds": time.perf_counter() - start,
    }
    write_report(out_dir, "gdna_evaluation", report, markdown(report))
    return report


def _warp_error_mm(model, bodies: int = 200) -> float:
    """:func:`~avatarlib.gdna.warp.warp_error` over the Da-pose bodies of ``bodies`` shapes
    from the world's prior, in mm."""
    body = measure.stick_figure_body()
    betas = torch.as_tensor(
        np.stack([sample_betas(np.random.default_rng(i), body.num_betas) for i in range(bodies)]),
        dtype=torch.float32,
    )
    da = torch.as_tensor(DA_POSE, dtype=torch.float32)[None]
    neutral = body(torch.zeros(1, body.num_betas), da).vertices[0]
    shaped = body(betas, da.expand(bodies, -1, -1)).vertices
    return 1000 * float(warp_error(model.warp, shaped, neutral, betas))


def _banding(model, codes, people: int, checkpoint: str, progress: bool) -> dict:
    """The banding ratio of the coarse maps of training people 0..people-1 (their scan poses,
    18 views), and of their real maps with stripes of the cell's period (amplitude 0.1 in
    n_y, renormalised) as a check that the ratio sees banding."""
    frequency = detail_metrics.cell_frequency(model)
    cache = detail.population_cache(model, codes, people, checkpoint, progress)
    real = detail.real_maps(people)
    y = torch.arange(real.shape[2], dtype=torch.float32)[:, None].expand(-1, real.shape[3])
    zero = torch.zeros_like(y)
    wave = torch.stack([zero, torch.sin(2 * np.pi * frequency * y), zero])
    striped = torch.where(
        (real != BACKGROUND).any(1, keepdim=True), normalize(real + 0.1 * wave, dim=1), real
    )
    return {
        "cell_frequency": frequency,
        "people": people,
        "coarse": detail_metrics.banding_ratio(detail.all_maps(None, cache), real, frequency),
        "real_with_stripes": detail_metrics.banding_ratio(striped, real, frequency),
    }


def _disentanglement(model, codes, codes_in_grid: int, resolution: int, progress: bool) -> dict:
    """Height and garments of a grid of codes x beta_1, and the share of their variance that
    each axis explains."""
    from tqdm.auto import tqdm

    body = measure.stick_figure_body()
    z = codes.sample(codes_in_grid, generator=torch.Generator().manual_seed(5))
    b1 = (-2.0, -1.0, 0.0, 1.0, 2.0)
    heights = np.zeros((codes_in_grid, len(b1)))
    garments = {name: np.zeros_like(heights) for name in measure.GARMENTS}
    for r in tqdm(range(codes_in_grid), desc="code x beta_1 grid", disable=not progress):
        for c, value in enumerate(b1):
            betas = torch.zeros(1, body.num_betas)
            betas[0, 0] = value
            mesh = model.mesh(z[r : r + 1], betas, coarse.body_bounds(body, betas), resolution)
            heights[r, c] = measure.height(mesh.vertices)
            for name, v in measure.model_garments(model, z[r : r + 1], betas).items():
                garments[name][r, c] = v
    return {
        "beta_1": list(b1),
        "height_m": heights.round(4).tolist(),
        "height_share_beta_1": measure.variance_share(heights, 1),
        "height_share_code": measure.variance_share(heights, 0),
        "height_slope_m_per_beta_1": float(
            np.polyfit(np.tile(b1, codes_in_grid), heights.ravel(), 1)[0]
        ),
        **{f"{name}_share_code": measure.variance_share(t, 0) for name, t in garments.items()},
        **{f"{name}_share_beta_1": measure.variance_share(t, 1) for name, t in garments.items()},
        "garments": {name: t.round(3).tolist() for name, t in garments.items()},
    }


def _diversity(model, codes, samples: int, progress: bool) -> dict:
    """Garment statistics of sampled people against the training people's true garments."""
    from tqdm.auto import tqdm

    rng = np.random.default_rng(1)
    sampled = [
        measure.model_garments(
            model, zi[None], torch.as_tensor(sample_betas(rng), dtype=torch.float32)[None]
        )
        for zi in tqdm(
            codes.sample(samples, generator=torch.Generator().manual_seed(1)),
            desc="samples",
            disable=not progress,
        )
    ]
    truth = [measure.true_garments(subject(0, i)) for i in range(len(codes.codes))]
    return {
        name: {
            "training": _summary([t[name] for t in truth]),
            "samples": _summary([s[name] for s in sampled]),
        }
        for name in measure.GARMENTS
    }


def _fitting(model, codes, held_out, starts, steps, resolution, progress) -> dict:
    """gDNA's fits of held-out scans (supp. Sec. 1.5) and the naked body model's, by Chamfer
    distance."""
    rows = []
    first = len(codes.codes)
    scans = scan_set(
        held_out, 0, first=first, n_near=20_000, n_box=2_500, n_surface=0, progress=progress
    )
    for i, scan in enumerate(scans):
        t = time.perf_counter()
        fit = measure.fit_coarse(
            model, codes, scan, starts, steps, resolution=resolution, progress=progress
        )
        naked = measure.fit_naked_body(scan)
        identity = subject(0, first + i)
        rows.append(
            {
                "subject": first + i,
                "bottom": identity.bottom,
                "sleeve": identity.sleeve,
                "gdna": fit["distances"]._asdict(),
                "naked_body": naked["distances"]._asdict(),
                "seconds": time.perf_counter() - t,
            }
        )
    return {"starts": starts, "steps": steps, "rows": rows}


def markdown(report: dict) -> str:
    """The report's tables."""
    d, b = report["disentanglement"], report["banding"]
    lines = [
        f"warp error: {report['warp_error_mm']:.1f} mm (mean vertex distance to the neutral body)",
        "",
        f"banding ratio (coarse maps against real ones at {b['cell_frequency']:.3f} cycles a "
        f"pixel, the volume's cell): {b['coarse']:.2f}; real maps with stripes of that period: "
        f"{b['real_with_stripes']:.2f}",
        "",
        "| share of variance | follows beta_1 | follows the code |",
        "|---|---|---|",
        f"| height | {d['height_share_beta_1']:.1%} | {d['height_share_code']:.1%} |",
    ]
    lines += [
        f"| {name} | {d[f'{name}_share_beta_1']:.1%} | {d[f'{name}_share_code']:.1%} |"
        for name in measure.GARMENTS
    ]
    lines += [
        "",
        f"height slope: {1000 * d['height_slope_m_per_beta_1']:.0f} mm per unit of beta_1",
        "",
        "| garment | training mean (sd) | samples mean (sd) |",
        "|---|---|---|",
    ]
    for name, v in report["diversity"].items():
        lines.append(
            f"| {name} | {v['training']['mean']:.2f} ({v['training']['sd']:.2f}) | "
            f"{v['samples']['mean']:.2f} ({v['samples']['sd']:.2f}) |"
        )
    lines += [
        "",
        "| held-out subject | gDNA Chamfer (mm) | naked body Chamfer (mm) | gDNA NC | "
        "naked body NC |",
        "|---|---|---|---|---|",
    ]
    for r in report["fitting"]["rows"]:
        lines.append(
            f"| {r['subject']} ({r['bottom']}, sleeves {r['sleeve']:.2f}) | "
            f"{1000 * r['gdna']['chamfer']:.1f} | {1000 * r['naked_body']['chamfer']:.1f}"
            f" | {r['gdna']['normal_consistency']:.3f} | "
            f"{r['naked_body']['normal_consistency']:.3f} |"
        )
    rows = report["fitting"]["rows"]
    lines.append(
        f"| mean | {1000 * np.mean([r['gdna']['chamfer'] for r in rows]):.1f} | "
        f"{1000 * np.mean([r['naked_body']['chamfer'] for r in rows]):.1f} | "
        f"{np.mean([r['gdna']['normal_consistency'] for r in rows]):.3f} | "
        f"{np.mean([r['naked_body']['normal_consistency'] for r in rows]):.3f} |"
    )
    return "\n".join(lines) + "\n"
