"""The README's picture, small, from the main job's grid: ``make readme-picture``.

    .venv/bin/python -m pipeline run --out out                 # writes out/gdna_samples.png
    .venv/bin/python book/readme_picture.py [out/gdna_samples.png] [book/images/people.png]

The job's grid has one row per person: the canonical mesh, then frames of the walk, under a
strip of column labels and right of a strip of row labels (``pipeline.pictures.labelled_grid``,
cells of ``pipeline.job.CELL``). This keeps, for every person, the canonical mesh (top row) and
the second walk frame shown (bottom row), the people side by side, and writes them at
``WIDTH`` pixels wide as a palette PNG, well under 200 KB, for the README and the book's
landing page.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
WIDTH = 720  # pixels: the picture in the README
HEADER = 30  # labelled_grid's default label strips (pixels)


def people_picture(grid: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """(2 H, P W, 3): each person's canonical mesh over one walk frame, from the job's grid.

    Args:
        grid: (HEADER + P H, HEADER + C W, 3) uint8, the job's ``gdna_samples.png``.
        cell: (W, H), the size of one mesh's picture in it.
    """
    W, H = cell
    rows, columns = (grid.shape[0] - HEADER) / H, (grid.shape[1] - HEADER) / W
    if rows != int(rows) or columns != int(columns) or columns < 3:
        raise ValueError(
            f"grid: expected ({HEADER} + people x {H}, {HEADER} + columns x {W}, 3) with at "
            f"least 3 columns (the job's gdna_samples.png), got {grid.shape}"
        )
    body = grid[HEADER:, HEADER:]
    people = [body[i * H : (i + 1) * H] for i in range(int(rows))]
    canonical = np.concatenate([person[:, :W] for person in people], 1)
    walking = np.concatenate([person[:, 2 * W : 3 * W] for person in people], 1)
    return np.concatenate([canonical, walking], 0)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    source = Path(argv[0]) if argv else ROOT / "out" / "gdna_samples.png"
    target = Path(argv[1]) if len(argv) > 1 else ROOT / "book" / "images" / "people.png"
    if not source.exists():
        raise SystemExit(f"no {source}: run `make run` (the main job) first")
    from pipeline.job import CELL

    picture = Image.fromarray(people_picture(np.asarray(Image.open(source).convert("RGB")), CELL))
    height = round(picture.height * WIDTH / picture.width)
    small = picture.resize((WIDTH, height), Image.Resampling.LANCZOS)
    target.parent.mkdir(parents=True, exist_ok=True)
    small.quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(target, optimize=True)
    print(f"wrote {target}: {WIDTH} x {height}, {target.stat().st_size / 1000:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
