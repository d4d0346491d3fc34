"""avatar: one training step of the SNARF avatar, split into correspondence search, networks
(implicit gradient, occupancy, blend) and backward, for SNARF's batch (8 scans x (2000 + 250)
points) and chapter 3's (4 x (500 + 62))."""

from __future__ import annotations

import time

import torch

from .problems import median, warm_avatar


def _step(model, scans, batch: int, points: int) -> tuple:
    """Seconds of the search, the networks and the backward of one step, and the distinct
    candidates per point."""
    from avatarlib.snarf.occupancy import occupancy_loss
    from avatarlib.snarf.sampling import sample_scans
    from avatarlib.snarf.search import correspondences, unique_candidates

    frames = torch.randint(len(scans), (batch,))
    x, inside = sample_scans(
        scans.near, scans.near_inside, scans.box, scans.box_inside, frames, points
    )
    bones = scans.bones[frames]
    start = time.perf_counter()
    with torch.no_grad():
        corr = unique_candidates(correspondences(x, bones, model.weights))
    search = time.perf_counter() - start
    start = time.perf_counter()
    logits = model(x, bones).logits  # the search again, then the networks
    forward = time.perf_counter() - start
    start = time.perf_counter()
    occupancy_loss(logits.clamp_min(-50), inside).backward()
    backward = time.perf_counter() - start
    return search, forward - search, backward, corr.valid.sum(-1).double().mean().item()


def run(repeats: int = 3) -> list[dict]:
    model, scans = warm_avatar()
    out = []
    for batch, points in ((8, 2000), (4, 500)):
        rows = [_step(model, scans, batch, points) for _ in range(repeats)]
        s, n, b, valid = (median(c) for c in zip(*rows))
        out.append(
            {
                "batch": batch,
                "points": points + points // 8,
                "search_s": s,
                "networks_s": n,
                "backward_s": b,
                "step_s": s + n + b,
                "candidates_per_point": valid,
            }
        )
    return out


def report(rows: list[dict]) -> None:
    for r in rows:
        print(
            f"avatar step, {r['batch']} scans x {r['points']} points: search "
            f"{r['search_s']:.2f} s, networks {r['networks_s']:.2f} s, backward "
            f"{r['backward_s']:.2f} s, step {r['step_s']:.2f} s; "
            f"{r['candidates_per_point']:.2f} distinct candidates per point"
        )
