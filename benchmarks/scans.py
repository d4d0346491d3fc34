"""scans: generating a fresh scan set, 64 subjects with 100k labelled points each, on all cores
(goal: under 60 s and 2 GB peak memory on 2 cores)."""

from __future__ import annotations

import os
import resource
import tempfile
import time


def run(subjects: int = 64) -> dict:
    from data_synth.scans import scan_set

    with tempfile.TemporaryDirectory() as cache:
        start = time.perf_counter()
        scans = scan_set(subjects, n_near=80_000, n_box=20_000, cache_dir=cache)
        seconds = time.perf_counter() - start
    points = len(scans[0]["near_points"]) + len(scans[0]["box_points"])
    kib = lambda who: resource.getrusage(who).ru_maxrss  # (KiB on Linux)
    workers = min(os.cpu_count() or 1, subjects)
    return {
        "subjects": subjects,
        "points_per_scan": points,
        "seconds": seconds,
        "seconds_per_subject": seconds / subjects,
        "workers": workers,
        "peak_parent_mb": kib(resource.RUSAGE_SELF) / 1024,
        "peak_worker_mb": kib(resource.RUSAGE_CHILDREN) / 1024,
        "peak_total_mb_upper_bound": (
            kib(resource.RUSAGE_SELF) + workers * kib(resource.RUSAGE_CHILDREN)
        )
        / 1024,
    }


def report(r: dict) -> None:
    print(
        f"scans  {r['subjects']} subjects x {r['points_per_scan']} labelled points: "
        f"{r['seconds']:.1f} s ({r['seconds_per_subject']:.2f} s each, {r['workers']} "
        f"workers; goal 60 s for 64), peak memory {r['peak_parent_mb']:.0f} MB + "
        f"{r['workers']} x {r['peak_worker_mb']:.0f} MB "
        f"(<= {r['peak_total_mb_upper_bound']:.0f} MB; goal 2048)"
    )
