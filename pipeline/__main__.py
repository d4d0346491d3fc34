"""Command line of the main job: ``python -m pipeline --help``."""

from __future__ import annotations

import argparse
import os
import sys

from data_synth.__main__ import _Parser, _positive

from . import CHECKPOINTS_DIR
from .pictures import COLOURS


def _motion(text: str) -> str:
    """A scripted motion's name or an existing AMASS clip (.npz)."""
    if text in ("walk", "wave", "squat"):
        return text
    if text.endswith(".npz"):
        if not os.path.isfile(text):
            raise argparse.ArgumentTypeError(f"no AMASS clip at {text}")
        return text
    raise argparse.ArgumentTypeError(
        f"expected walk, wave, squat or an AMASS clip FILE.npz, got {text!r}"
    )


BATCH_HELP = "items a step (default: the recipe's); under torchrun, split over the ranks"


def _device_option(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--device",
        default="cpu",
        help="where to compute: cpu (default), cuda or cuda:N; under torchrun, cuda gives each "
        "rank the GPU of its LOCAL_RANK",
    )


def _training_command(
    sub, name: str, help: str, variants: tuple, files: str, work: str = "out"
) -> argparse.ArgumentParser:
    """A command that trains shipped checkpoints in variants, resumably (the states in
    ``work`` unless told otherwise); its parser."""
    command = sub.add_parser(name, help=help)
    command.add_argument("--variant", choices=[*variants, "both"], default="both")
    command.add_argument("--steps", type=_positive, default=None)
    command.add_argument("--batch", type=_positive, default=None, help=BATCH_HELP)
    command.add_argument("--subjects", type=_positive, default=None)
    _device_option(command)
    command.add_argument("--work", default=work, help="folder of the resumable training states")
    command.add_argument(
        "--out",
        default=None,
        help=f"folder to write {files} to (default: the shipped checkpoints/)",
    )
    return command


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m pipeline",
        description="gDNA on the stick-figure world: train, sample, repose, render.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    train = sub.add_parser(
        "train",
        help="train the coarse model on the world's scans "
        "(resumable) and write the checkpoint the job loads",
    )
    train.add_argument(
        "--out",
        default=None,
        help="checkpoint to write (default: the shipped checkpoints/gdna_coarse.pt)",
    )
    train.add_argument("--steps", type=_positive, default=None)
    train.add_argument("--batch", type=_positive, default=None, help=BATCH_HELP)
    train.add_argument("--subjects", type=_positive, default=None)
    _device_option(train)
    train.add_argument(
        "--scans",
        metavar="DIR",
        default=None,
        help="train on a folder of posed scans with SMPL fits (<name>.ply or .obj, <name>.npz "
        "or .pkl; see pipeline/scan_folder.py) instead of the world's",
    )
    train.add_argument(
        "--body-model",
        metavar="PKL",
        default=None,
        help="with --scans: the SMPL model file their fits use (official .pkl, read without "
        "chumpy; default: the world's stick figure)",
    )
    train.add_argument(
        "--work",
        default="out/gdna_train.pt",
        help="resumable training state (kept until training ends)",
    )
    run = sub.add_parser("run", help="sample new avatars, walk them, write pictures and meshes")
    run.add_argument("--out", default="out")
    run.add_argument("--avatars", type=_positive, default=6)
    run.add_argument(
        "--frames", type=_positive, default=12, help="frames (of a clip: the most to take)"
    )
    run.add_argument(
        "--motion",
        type=_motion,
        default="walk",
        help="walk, wave, squat, or an AMASS clip FILE.npz (poses (T, 156) or (T, 72), "
        "mocap_framerate; resampled to 8 frames a second)",
    )
    run.add_argument("--resolution", type=_positive, default=128, help="meshing grid (MISE)")
    run.add_argument("--seed", type=int, default=0)
    _device_option(run)
    run.add_argument(
        "--colour",
        choices=COLOURS,
        default="grey",
        help="the meshes' colours: lit grey, by their normals, or by their bones' skinning "
        "weights (a debugging view)",
    )
    run.add_argument(
        "--train",
        action="store_true",
        help="train the model first (about 40 minutes) instead of loading it",
    )
    run.add_argument(
        "--checkpoint",
        default=None,
        help="the coarse model to load (default: the shipped checkpoints/gdna_coarse.pt)",
    )
    run.add_argument(
        "--body-model",
        metavar="PKL",
        default=None,
        help="the SMPL model file the checkpoint was trained with (default: the world's)",
    )
    evaluate = sub.add_parser(
        "evaluate",
        help="measure disentanglement, diversity and fitting "
        "of the trained model (about 20 minutes)",
    )
    evaluate.add_argument("--out", default="out")
    evaluate.add_argument("--held-out", type=_positive, default=4, help="scans to fit")
    evaluate.add_argument("--steps", type=_positive, default=500, help="fitting steps")
    evaluate.add_argument("--samples", type=_positive, default=50)
    evaluate.add_argument(
        "--checkpoint", default=None, help="the coarse model to evaluate (default: the shipped one)"
    )
    detail = _training_command(
        sub,
        "detail",
        "train the detail stage (normal field) on the shipped "
        "coarse model, with and without the adversarial loss "
        "(resumable)",
        ("adversarial", "cosine"),
        "gdna_detail.pt and gdna_detail_cosine.pt",
    )
    detail.add_argument(
        "--seed",
        type=int,
        default=0,
        help="of the initialisation, codes and batches; seed S > 0 writes gdna_detail_seedS.pt",
    )
    ablation = sub.add_parser(
        "ablation",
        help="gDNA supp. Fig. 9 in miniature: coarse normals, "
        "detail without and with the adversarial loss",
    )
    ablation.add_argument("--out", default="out")
    for variant in ("adversarial", "cosine"):
        ablation.add_argument(
            f"--{variant}",
            nargs="+",
            default=None,
            metavar="PATH",
            help=f"{variant} detail models to score in place of the shipped ones (one a training)",
        )
    ag3d = _training_command(
        sub,
        "ag3d",
        "train AG3D on the image collection, with and without the "
        "normal discriminators (5000 steps, resumable across sittings: the states "
        "are kept in checkpoints/training/); 'fast': all four with Fast-SNARF's "
        "search",
        ("normal", "no_normal", "fast"),
        "ag3d.pt, ag3d_no_normal.pt and (not shipped) ag3d_fast.pt",
        work=os.path.join(CHECKPOINTS_DIR, "training"),
    )
    ag3d.add_argument(
        "--images",
        metavar="DIR",
        default=None,
        help="train on a collection in EG3D's layout (dataset.json, smpl.json, pictures, "
        "normals/; see pipeline/image_folder.py) instead of the world's",
    )
    ag3d.add_argument(
        "--body-model",
        metavar="PKL",
        default=None,
        help="with --images: the SMPL model file their fits use (official .pkl, read without "
        "chumpy; default: the world's stick figure); the checkpoint records it",
    )
    ag3d_measure = sub.add_parser(
        "ag3d-measure",
        help="chapter 6's closing measurements of the shipped AG3D models (about 10 minutes)",
    )
    ag3d_measure.add_argument("--out", default="out")
    ag3d_measure.add_argument("--people", type=_positive, default=64, help="held-out people")
    arms = sub.add_parser(
        "ag3d-arms",
        help="the second stage: the normal discriminators join the trained model, four ways "
        "(resumable; out/ag3d_arms/)",
    )
    arms.add_argument("--arm", default=None, help="one arm (default: every missing run)")
    arms.add_argument("--seed", type=int, default=None, help="with --arm: its seed (default 0)")
    arms.add_argument(
        "--measure", action="store_true", help="measure the trained arms (out/ag3d_arms.md)"
    )
    reconstruct = sub.add_parser(
        "ag3d-reconstruct",
        help="fit one training person's pictures directly (no GAN): can the model hold them?",
    )
    reconstruct.add_argument("--person", type=int, default=0, help="a training person's index")
    reconstruct.add_argument("--steps", type=_positive, default=400)
    reconstruct.add_argument("--out", default="out")
    features = sub.add_parser(
        "feature-net",
        help="train the world's feature network (the Frechet distance's features, resumable)",
    )
    features.add_argument("--steps", type=_positive, default=None)
    features.add_argument("--work", default="out", help="folder of the resumable training states")
    features.add_argument("--out", default=None, help="checkpoint to write (default: shipped)")
    features.add_argument(
        "--kinds",
        nargs="+",
        choices=("images", "normals", "scan_normals"),
        default=("images", "normals", "scan_normals"),
        help="the networks to train; the others are kept as the checkpoint holds them",
    )
    sanity = sub.add_parser(
        "feature-net-sanity",
        help="the Frechet distance on cases whose order is known (out/feature_net_sanity.*)",
    )
    sanity.add_argument("--out", default="out")
    sanity.add_argument("--people", type=_positive, default=64, help="held-out people")
    return parser


def _recipe(recipe, args):
    """``recipe`` with ``--steps`` and ``--batch`` in place of its own, where given."""
    import dataclasses

    given = {k: getattr(args, k) for k in ("steps", "batch") if getattr(args, k) is not None}
    return dataclasses.replace(recipe, **given)


def _in_folder(path: str, folder: str | None) -> str:
    """``path``, or its file name in ``folder`` if given (``--out``)."""
    import os

    return os.path.join(folder, os.path.basename(path)) if folder else path


def _train(args) -> None:
    import os

    from avatarlib.distributed import current
    from data_synth.body import load_body
    from data_synth.subject import load_population

    from . import coarse

    ranks = current()  # under torchrun: each rank computes its share of every batch
    recipe = _recipe(coarse.RECIPE, args)
    body = load_body(args.body_model)
    if args.body_model and not args.scans:
        raise ValueError("--body-model needs --scans: the world's scans are fitted with its body")
    with ranks.main_first():  # rank 0 builds a missing cache; the others then read it
        if args.scans:
            from .scan_folder import read_scan_folder

            scans = read_scan_folder(args.scans, body)
        else:
            scans = load_population(args.subjects or coarse.SUBJECTS, progress=ranks.main)
    if args.scans and ranks.main:
        print(f"{len(scans)} scans from {args.scans}")
    model, codes, history = coarse.train(
        scans, recipe, args.work, ranks.main, body=body, device=args.device
    )
    if ranks.main:
        out = args.out or coarse.CHECKPOINT
        coarse.save(out, model, codes, history, recipe, body)
        os.remove(args.work)
        print(f"wrote {out}" + _on_ranks(ranks))


def _on_ranks(ranks) -> str:
    """What a written checkpoint's line adds under torchrun."""
    return f" (trained on {ranks.world} ranks)" if ranks.world > 1 else ""


def _run(args) -> None:
    from . import coarse
    from .job import run

    report = run(
        args.out,
        args.avatars,
        args.frames,
        args.motion,
        args.resolution,
        args.seed,
        checkpoint=args.checkpoint or coarse.CHECKPOINT,
        train=args.train,
        colour=args.colour,
        body_model=args.body_model,
        device=args.device,
    )
    for note in report["motion_notes"]:
        print(f"{args.motion}: {note}")
    times = ", ".join(f"{k} {v:.1f} s" for k, v in report["seconds"].items())
    print(
        f"wrote {report['paths']['grid']}, {report['paths']['animation']} and "
        f"{len(report['paths']['meshes'])} meshes in {args.out}/meshes ({times}); "
        f"{report['backfacing_share']:.2%} of the posed frames' pixels see a mesh's inside"
    )


def _evaluate(args) -> None:
    from . import coarse
    from .evaluate import evaluate, markdown

    report = evaluate(
        args.out,
        args.held_out,
        steps=args.steps,
        samples=args.samples,
        checkpoint=args.checkpoint or coarse.CHECKPOINT,
    )
    print(markdown(report))


def _detail(args) -> None:
    import os

    from avatarlib.distributed import current

    from . import coarse, detail

    ranks = current()
    recipe = _recipe(detail.RECIPE, args)
    variants = ["cosine", "adversarial"] if args.variant == "both" else [args.variant]
    for variant in variants:
        work = os.path.join(args.work, f"gdna_detail_{variant}_train.pt")
        field, codes, history = detail.train(
            variant == "adversarial",
            args.subjects or coarse.SUBJECTS,
            recipe,
            work,
            device=args.device,
            seed=args.seed,
        )
        if ranks.main:
            out = _in_folder(detail.checkpoint(variant, args.seed), args.out)
            detail.save(out, field, codes, history)
            os.remove(work)
            print(f"wrote {out}" + _on_ranks(ranks))


def _ag3d(args) -> None:
    from avatarlib.distributed import current
    from data_synth.body import load_body

    from . import ag3d

    ranks = current()
    recipe = _recipe(ag3d.RECIPE, args)
    body = load_body(args.body_model) if args.body_model else None
    variants = ["normal", "no_normal"] if args.variant == "both" else [args.variant]
    for variant in variants:
        out = _in_folder(ag3d.CHECKPOINTS[variant], args.out)
        subjects = args.subjects or ag3d.SUBJECTS
        ag3d.train(
            variant,
            recipe,
            subjects,
            args.work,
            out,
            images=args.images,
            body=body,
            device=args.device,
        )
        if ranks.main:
            print(f"wrote {out}" + _on_ranks(ranks))


def _ag3d_measure(args) -> None:
    from .ag3d_measure import write_measurements

    print(write_measurements(args.out, args.people))


def _ag3d_arms(args) -> None:
    from . import ag3d_arms

    if args.arm is None and args.seed is not None:
        raise ValueError("--seed needs --arm (without it every missing arm and seed is trained)")
    if args.measure:
        print(ag3d_arms.write())
        return
    runs = [(args.arm, args.seed or 0)] if args.arm else ag3d_arms.missing()
    for arm, seed in runs:
        ag3d_arms.fine_tune(arm, seed)
        print(f"wrote {ag3d_arms.path(arm, seed)}")


def _ag3d_reconstruct(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import write_report
    from .ag3d_reconstruct import reconstruct

    fit = reconstruct(args.person, args.steps)
    name = f"ag3d_reconstruct_{args.person}"
    report = {k: fit[k] for k in ("loss", "bottom")}
    text = f"person {args.person}: L1 {fit['loss'][-1]:.4f} after {args.steps} steps; the "
    text += f"feature network reads {fit['bottom']['fit']} (real: {fit['bottom']['real']})\n"
    write_report(args.out, name, report, text)
    fig, axes = plt.subplots(2, len(fit["rgb"]), figsize=(2 * len(fit["rgb"]), 4.2))
    for row, key in enumerate(("real", "rgb")):
        for ax, picture in zip(axes[row], fit[key]):
            ax.imshow(picture.permute(1, 2, 0).numpy())
            ax.axis("off")
        axes[row, 0].set_title("real" if key == "real" else "fitted", fontsize=9, loc="left")
    fig.savefig(f"{args.out}/{name}.png", dpi=100, bbox_inches="tight")
    print(text + f"wrote {args.out}/{name}.{{json,md,png}}")


def _feature_net(args) -> None:
    import json

    from . import feature_net

    out = args.out or feature_net.CHECKPOINT
    table = feature_net.train(out, args.work, args.steps or feature_net.STEPS, tuple(args.kinds))
    print(json.dumps(table, indent=1))
    print(f"wrote {out}")


def _feature_net_sanity(args) -> None:
    from .metric_sanity import write_sanity

    print(write_sanity(args.out, args.people))


def _ablation(args) -> None:
    from .detail_ablation import write_ablation

    files = {k: getattr(args, k) for k in ("adversarial", "cosine") if getattr(args, k)}
    print(write_ablation(args.out, files))


COMMANDS = {
    "train": _train,
    "run": _run,
    "evaluate": _evaluate,
    "detail": _detail,
    "ag3d": _ag3d,
    "ag3d-measure": _ag3d_measure,
    "ag3d-arms": _ag3d_arms,
    "ag3d-reconstruct": _ag3d_reconstruct,
    "ablation": _ablation,
    "feature-net": _feature_net,
    "feature-net-sanity": _feature_net_sanity,
}


DISTRIBUTED = ("train", "detail", "ag3d")  # the commands that train on several ranks under torchrun


def main(argv=None) -> int:
    from avatarlib import distributed

    from .devices import resolve

    args = build_parser().parse_args(argv)
    try:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1 and args.command not in DISTRIBUTED:
            raise ValueError(
                f"{args.command} runs in one process; the commands that train on several "
                f"ranks under torchrun are {', '.join(DISTRIBUTED)}"
            )
        if hasattr(args, "device"):
            args.device = resolve(args.device)
        distributed.init_from_env(getattr(args, "device", "cpu"))
        COMMANDS[args.command](args)
    except (ValueError, OSError) as error:  # a damaged file among them (DamagedFileError)
        sys.stderr.write(f"python -m pipeline: error: {error}\n")
        return 2
    finally:
        distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
