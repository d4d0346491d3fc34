"""Benchmarks, each reported as a ratio against a baseline measured in the same run.

    python -m benchmarks [--only lbs,scans] [--subjects 64]

- lbs:   the stick-figure body posed by avatarlib, batch 64, against smplx's own ``lbs`` on the
         same arrays (goal: ratio <= 1).
- scans: generating a fresh scan set, 64 subjects with 100k labelled points each, on all cores
         (goal: under 60 s and 2 GB peak memory on 2 cores).
"""
from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

import torch

torch.set_flush_denormal(True)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def bench_lbs(batch: int = 64, repeats: int = 30) -> list[dict]:
    """Two cases: the stick figure as it is (no pose correctives, which avatarlib skips and
    smplx computes anyway as zeros), and with random pose correctives given to both."""
    from smplx.lbs import lbs as smplx_lbs

    from avatarlib import BodyModel
    from data_synth.body import stick_figure_body

    plain = stick_figure_body()
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(batch, 10, generator=g)
    pose = 0.5 * torch.randn(batch, 24, 3, generator=g)
    rows = []
    for name, posedirs in (("no pose correctives", torch.zeros(207, 3 * len(plain.v_template))),
                           ("pose correctives", 1e-3 * torch.randn(207, 3 * len(plain.v_template),
                                                                   generator=g))):
        body = BodyModel(plain.v_template, plain.shapedirs, plain.J_regressor, plain.weights,
                         plain.parents, plain.faces, posedirs.numpy())
        ours = lambda: body(betas, pose)  # noqa: E731
        theirs = lambda: smplx_lbs(betas, pose.reshape(batch, -1), body.v_template,  # noqa
                                   body.shapedirs, posedirs, body.J_regressor, body.parents,
                                   body.weights)
        with torch.no_grad():
            err = (ours().vertices - theirs()[0]).abs().max().item()
            t_ours, t_theirs = 0.0, 0.0
            for _ in range(3):  # interleaved rounds, so that machine noise hits both
                t_ours += _median_time(ours, repeats // 3)
                t_theirs += _median_time(theirs, repeats // 3)
        rows.append({"case": name, "batch": batch, "avatarlib_ms": 1e3 * t_ours / 3,
                     "smplx_ms": 1e3 * t_theirs / 3, "ratio": t_ours / t_theirs,
                     "max_vertex_difference": err})
    return rows


def bench_scans(subjects: int = 64) -> dict:
    from data_synth.scans import scan_set

    with tempfile.TemporaryDirectory() as cache:
        start = time.perf_counter()
        scans = scan_set(subjects, n_near=80_000, n_box=20_000, cache_dir=cache)
        seconds = time.perf_counter() - start
    points = len(scans[0]["near_points"]) + len(scans[0]["box_points"])
    kib = lambda who: resource.getrusage(who).ru_maxrss  # noqa: E731  (KiB on Linux)
    workers = min(os.cpu_count() or 1, subjects)
    return {"subjects": subjects, "points_per_scan": points, "seconds": seconds,
            "seconds_per_subject": seconds / subjects, "workers": workers,
            "peak_parent_mb": kib(resource.RUSAGE_SELF) / 1024,
            "peak_worker_mb": kib(resource.RUSAGE_CHILDREN) / 1024,
            "peak_total_mb_upper_bound": (kib(resource.RUSAGE_SELF)
                                          + workers * kib(resource.RUSAGE_CHILDREN)) / 1024}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("--only", default="lbs,scans")
    parser.add_argument("--subjects", type=int, default=64)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{os.cpu_count()} cores")
    if "lbs" in args.only:
        for r in bench_lbs():
            print(f"lbs    batch {r['batch']}, {r['case']}: avatarlib {r['avatarlib_ms']:.2f} ms,"
                  f" smplx {r['smplx_ms']:.2f} ms, ratio {r['ratio']:.2f} (goal <= 1); "
                  f"max vertex difference {r['max_vertex_difference']:.1e} m")
    if "scans" in args.only:
        r = bench_scans(args.subjects)
        print(f"scans  {r['subjects']} subjects x {r['points_per_scan']} labelled points: "
              f"{r['seconds']:.1f} s ({r['seconds_per_subject']:.2f} s each, {r['workers']} "
              f"workers; goal 60 s for 64), peak memory {r['peak_parent_mb']:.0f} MB + "
              f"{r['workers']} x {r['peak_worker_mb']:.0f} MB "
              f"(<= {r['peak_total_mb_upper_bound']:.0f} MB; goal 2048)")


if __name__ == "__main__":
    main()
