"""meshing: an occupancy network (chapter 3's size, fitted to a canonical subject) meshed by MISE
against dense marching cubes at 128^3 and 256^3: network evaluations (goal: at least 10 times
fewer at 256^3), time, and the farthest MISE vertex from the dense mesh in voxels (goal: under
1)."""

from __future__ import annotations

import time

import torch


def _canonical_occupancy(steps: int = 300):
    """Chapter 3's occupancy network fitted to the canonical subject, and the box around it."""
    from avatarlib.snarf.occupancy import OccupancyNetwork, occupancy_loss
    from avatarlib.snarf.sampling import training_points
    from data_synth.subject import load_subject

    subject = load_subject()
    figure = subject.canonical_figure()
    v = subject.canonical_vertices
    bounds = torch.stack([v.min(0).values - 0.1, v.max(0).values + 0.1])
    torch.manual_seed(0)
    net = OccupancyNetwork(width=128, depth=5, skips=(2,))
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        x = training_points(v, bounds, 2000, 0.03)
        loss = occupancy_loss(net(x), figure.sdf(x) < 0)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net.eval(), bounds


def run(resolutions=(128, 256)) -> list[dict]:
    from scipy.spatial import cKDTree

    from avatarlib.meshing import extract_mesh

    net, bounds = _canonical_occupancy()
    out = []
    for r in resolutions:
        times, meshes = {}, {}
        for method in ("dense", "mise"):
            start = time.perf_counter()
            meshes[method] = extract_mesh(net, bounds, r, method, largest=False)
            times[method] = time.perf_counter() - start
        voxel = float((bounds[1] - bounds[0]).max()) / r
        gap = cKDTree(meshes["dense"].vertices).query(meshes["mise"].vertices)[0].max() / voxel
        back = cKDTree(meshes["mise"].vertices).query(meshes["dense"].vertices)[0].max() / voxel
        out.append(
            {
                "resolution": r,
                "dense_evaluations": meshes["dense"].evaluations,
                "mise_evaluations": meshes["mise"].evaluations,
                "dense_s": times["dense"],
                "mise_s": times["mise"],
                "max_gap_voxels": float(gap),
                "max_gap_back_voxels": float(back),
                "vertices": len(meshes["mise"].vertices),
            }
        )
    return out


def report(rows: list[dict]) -> None:
    for r in rows:
        print(
            f"meshing {r['resolution']}^3: dense {r['dense_evaluations']:,} evaluations "
            f"{r['dense_s']:.1f} s, MISE {r['mise_evaluations']:,} {r['mise_s']:.1f} s: "
            f"{r['dense_evaluations'] / r['mise_evaluations']:.1f} times fewer evaluations "
            f"(goal >= 10 at 256), time ratio {r['mise_s'] / r['dense_s']:.2f}; farthest "
            f"MISE vertex from the dense mesh {r['max_gap_voxels']:.2f} voxels, dense from "
            f"MISE {r['max_gap_back_voxels']:.2f} (goal < 1); {r['vertices']} vertices"
        )
