"""Benchmarks, each reported as a ratio against a baseline measured in the same run.

    python -m benchmarks [--only lbs,scans] [--subjects 64]

One module per benchmark, each with ``run()`` (its measurements) and ``report(result)``; what
each measures is in its module's docstring: lbs, scans, snarf, meshing, avatar, gdna, detail,
fast_snarf, ag3d, distributed.
"""

from __future__ import annotations

import argparse
import importlib
import os

import torch

from avatarlib.runtime import flush_denormals

flush_denormals()

BENCHMARKS = (
    "lbs",
    "scans",
    "snarf",
    "meshing",
    "avatar",
    "gdna",
    "detail",
    "fast_snarf",
    "ag3d",
    "distributed",
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("--only", default="lbs,scans")
    parser.add_argument("--subjects", type=int, default=64)
    args = parser.parse_args(argv)
    only = set(args.only.split(","))
    unknown = only - set(BENCHMARKS)
    if unknown:
        parser.error(f"--only: unknown benchmarks {sorted(unknown)}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")
    for name in BENCHMARKS:
        if name in only:
            module = importlib.import_module(f"benchmarks.{name}")
            module.report(module.run(args.subjects) if name == "scans" else module.run())


if __name__ == "__main__":
    main()
