"""lbs: the stick-figure body posed by avatarlib, batch 64, against smplx's own ``lbs`` on the
same arrays (goal: ratio <= 1)."""

from __future__ import annotations

import torch

from benchmarks import median_time


def _case(name: str, plain, posedirs, betas, pose, repeats: int) -> dict:
    from smplx.lbs import lbs as smplx_lbs

    from avatarlib import BodyModel

    batch = len(betas)
    body = BodyModel(
        plain.v_template,
        plain.shapedirs,
        plain.J_regressor,
        plain.weights,
        plain.parents,
        plain.faces,
        posedirs.numpy(),
    )
    ours = lambda: body(betas, pose)
    theirs = lambda: smplx_lbs(
        betas,
        pose.reshape(batch, -1),
        body.v_template,
        body.shapedirs,
        posedirs,
        body.J_regressor,
        body.parents,
        body.weights,
    )
    with torch.no_grad():
        err = (ours().vertices - theirs()[0]).abs().max().item()
        t_ours, t_theirs = 0.0, 0.0
        for _ in range(3):  # interleaved rounds, so that machine noise hits both
            t_ours += median_time(ours, repeats // 3)
            t_theirs += median_time(theirs, repeats // 3)
    return {
        "case": name,
        "batch": batch,
        "avatarlib_ms": 1e3 * t_ours / 3,
        "smplx_ms": 1e3 * t_theirs / 3,
        "ratio": t_ours / t_theirs,
        "max_vertex_difference": err,
    }


def run(batch: int = 64, repeats: int = 30) -> list[dict]:
    """Two cases: the stick figure as it is (no pose correctives, which avatarlib skips and
    smplx computes anyway as zeros), and with random pose correctives given to both."""
    from data_synth.body import stick_figure_body

    plain = stick_figure_body()
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(batch, 10, generator=g)
    pose = 0.5 * torch.randn(batch, 24, 3, generator=g)
    cases = (
        ("no pose correctives", torch.zeros(207, 3 * len(plain.v_template))),
        ("pose correctives", 1e-3 * torch.randn(207, 3 * len(plain.v_template), generator=g)),
    )
    return [_case(name, plain, posedirs, betas, pose, repeats) for name, posedirs in cases]


def report(rows: list[dict]) -> None:
    for r in rows:
        print(
            f"lbs    batch {r['batch']}, {r['case']}: avatarlib {r['avatarlib_ms']:.2f} ms,"
            f" smplx {r['smplx_ms']:.2f} ms, ratio {r['ratio']:.2f} (goal <= 1); "
            f"max vertex difference {r['max_vertex_difference']:.1e} m"
        )
