"""Command line of the stick-figure world: ``python -m data_synth --help``."""

from __future__ import annotations

import argparse
import sys


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit status 2, never a usage dump or traceback
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(2)


def _integer(minimum: int):
    """An argparse type: an integer of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


_positive, _count = _integer(1), _integer(0)


def build_parser() -> argparse.ArgumentParser:
    from .poses import MOTIONS

    parser = _Parser(
        prog="python -m data_synth",
        description="The stick-figure world: body model, scans, pictures.",
    )
    parser.add_argument(
        "--cache", help="cache folder (default $AVATAR_CACHE or ~/.cache/avatar_course)"
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    body = sub.add_parser("body", help="write the body model as an SMPL pickle (loads in smplx)")
    body.add_argument("--out", default="models/smpl/SMPL_NEUTRAL.pkl")
    scans = sub.add_parser("scans", help="generate (or load from the cache) posed scans")
    scans.add_argument("--subjects", type=_positive, default=64)
    scans.add_argument("--seed", type=int, default=0)
    scans.add_argument("--poses", choices=["random", *MOTIONS], default="random")
    scans.add_argument("--frames", type=_positive, default=1, help="poses per subject")
    scans.add_argument("--near", type=_count, default=80_000, help="near-surface points")
    scans.add_argument("--box", type=_count, default=20_000, help="uniform box points")
    scans.add_argument("--workers", type=_positive, default=None)
    world = sub.add_parser("world", help="render subjects along a motion: PNG grid and GIF")
    world.add_argument("--out", default="out")
    world.add_argument("--subjects", type=_positive, default=4)
    world.add_argument("--frames", type=_positive, default=8)
    world.add_argument("--motion", choices=sorted(MOTIONS), default="walk")
    world.add_argument("--seed", type=int, default=0)
    pictures = sub.add_parser(
        "images",
        help="the image collection (RGB, mask, normals, pose "
        "and camera; cached) and a contact sheet PNG",
    )
    pictures.add_argument("--out", default="out")
    pictures.add_argument("--subjects", type=_positive, default=8)
    pictures.add_argument("--views", type=_positive, default=4, help="pictures per subject")
    pictures.add_argument("--seed", type=int, default=0)
    export = sub.add_parser(
        "export",
        help="write the world in a format of the field: amass (its scripted motions as AMASS "
        "clips, SMPL-H layout, z-up, 30 frames a second) or scans (the coarse stage's training "
        "scans: meshes, SMPL fits, labelled samples)",
    )
    export.add_argument("--format", choices=["amass", "scans", "images"], required=True)
    export.add_argument(
        "--subjects",
        type=_positive,
        default=None,
        help="scans, images: the first subjects (default: gDNA's 64, AG3D's 256)",
    )
    export.add_argument("out", metavar="DIR")
    return parser


EXPORT_FPS = 30  # the exported clips' frame rate, a common one of AMASS's
EXPORT_CYCLES = 2  # cycles of each scripted motion per clip


def export_scans(folder: str, subjects: int) -> list[str]:
    """The training scans of the coarse stage (:func:`data_synth.subject.load_population`'s:
    one random pose per subject) as a scan folder (:mod:`pipeline.scan_folder`: meshes, SMPL
    fits, labelled samples); the meshes written."""
    from pipeline.scan_folder import write_scan_folder  # the format's reader lives there too

    from .scans import scan_set

    return write_scan_folder(folder, scan_set(subjects, 0, "random", 1, 20_000, 2_500, 0))


def export_images(folder: str, subjects: int, views: int = 4) -> int:
    """AG3D's training collection (``views`` pictures of each of the first ``subjects``, at the
    side :func:`pipeline.ag3d.image_data` reads) in EG3D's layout
    (:mod:`pipeline.image_folder`); the number of pictures."""
    from pipeline.ag3d import CONFIG
    from pipeline.image_folder import write_image_folder

    from .images import FOCAL, RESOLUTION, image_set

    shots = image_set(subjects, views, resolution=2 * CONFIG.resolution)
    return write_image_folder(folder, shots, FOCAL / RESOLUTION)


def export_amass(folder: str) -> list[str]:
    """Each scripted motion as an AMASS clip ``<folder>/<motion>.npz``; the paths."""
    import os

    import numpy as np

    from avatarlib.body.mocap import write_amass

    from .poses import MOTIONS, motion

    os.makedirs(folder, exist_ok=True)
    paths = []
    for name in sorted(MOTIONS):
        poses = np.concatenate([motion(name, EXPORT_FPS)] * EXPORT_CYCLES)  # a cycle a second
        path = os.path.join(folder, f"{name}.npz")
        write_amass(path, poses, EXPORT_FPS)
        paths.append(path)
    return paths


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "body":
            from .body import stick_figure_body

            stick_figure_body().save(args.out)
            print(f"wrote {args.out}")
        elif args.command == "scans":
            from .scans import scan_set

            out = scan_set(
                args.subjects,
                seed=args.seed,
                poses=args.poses,
                frames=args.frames,
                n_near=args.near,
                n_box=args.box,
                cache_dir=args.cache,
                workers=args.workers,
                progress=True,
            )
            print(f"{len(out)} scans ready in the cache")
        elif args.command == "world":
            from .world import render_world

            paths = render_world(
                args.out, args.subjects, args.frames, args.motion, args.seed, cache_dir=args.cache
            )
            print("wrote " + ", ".join(paths.values()))
        elif args.command == "images":
            import os

            import imageio.v2 as imageio
            import numpy as np

            from .images import image_set

            data = image_set(
                args.subjects, args.views, args.seed, cache_dir=args.cache, progress=True
            )
            rows = [
                np.concatenate(
                    [
                        np.concatenate([rgb, n * 0.5 + 0.5], 0)
                        for rgb, n in zip(
                            data["rgb"][s :: args.views].numpy(),
                            data["normals"][s :: args.views].numpy(),
                        )
                    ],
                    1,
                )
                for s in range(args.views)
            ]
            os.makedirs(args.out, exist_ok=True)
            path = os.path.join(args.out, "images.png")
            imageio.imwrite(path, (255 * np.concatenate(rows, 0).clip(0, 1)).astype(np.uint8))
            print(f"{len(data['rgb'])} pictures ready in the cache; wrote {path}")
        elif args.command == "export" and args.format == "amass":
            print("wrote " + ", ".join(export_amass(args.out)))
        elif args.command == "export" and args.format == "scans":
            print(f"wrote {len(export_scans(args.out, args.subjects or 64))} scans to {args.out}")
        elif args.command == "export":
            count = export_images(args.out, args.subjects or 256)
            print(f"wrote {count} pictures to {args.out}")
    except (ValueError, OSError) as error:
        sys.stderr.write(f"python -m data_synth: error: {error}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
