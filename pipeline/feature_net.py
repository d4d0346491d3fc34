"""The world's feature network: labels the world knows, learned from its pictures.

    python -m pipeline feature-net         # trains all three, writes checkpoints/feature_net.pt
    python -m pipeline feature-net-sanity  # the metric on cases whose order is known

Three :class:`~avatarlib.supervised_features.SupervisedFeatureNet` learn what the world knows
of the people in its pictures: the kind of the bottom garment (trousers, shorts, skirt; everyone
wears a top), the sleeves (none, short, long), long hair or not, the colours of skin, top,
bottom and hair (pictures only: a normal map has no colour), the body shape beta, where the 24
joints fall in the picture (the pose as the camera sees it), and the camera's azimuth:

- ``images``: the image collection's 64 x 64 pictures, and ``normals``: its 32 x 32 normal maps
  (AG3D's), from 1024 people (subjects 320 to 1343, 4 views each). They never see AG3D's training
  people (0 to 255) or the held-out people of its measurements (256 to 319), which give their
  accuracy table.
- ``scan_normals``: gDNA's 128 x 128 normal maps of the scans (:mod:`data_synth.normal_maps`,
  18 views each), from 512 people (subjects 320 to 831). It never sees gDNA's training people
  (0 to 63) or the held-out people of its measurements (64 to 95), which give its accuracy
  table. It sees garments, bodies and poses, **not the clothes' wrinkles**, which are what
  gDNA's detail stage adds: the same maps without their wrinkles score as the real ones
  (``python -m pipeline ablation``). Three tries to make it see them failed: a head for the
  wrinkles' slope (no better than guessing the mean: the slope varies between people by a
  fifth of its mean, and the wrinkles raise a map's roughness, its mean distance to its 3 x 3
  local mean inside the figure, by 0.04, as much as the roughness varies between people),
  the same with 256 of the people drawn again without wrinkles (slope 0), and a network asked
  only to tell 32 people's maps with and without wrinkles apart (chance after 300 steps). The
  detail stage's Frechet distance therefore stays on chapter 5's fixed random high-pass
  ``FeatureNet``, with this network beside it.

Their penultimate features are the Frechet distance of chapters 5 and 6, ``ag3d-measure`` and
``ablation`` (:func:`frechet`); the image network's heads read the attributes of generated
people (:func:`attribute_tv`).

Legend: ``N`` pictures, ``J`` joints.
"""

from __future__ import annotations

import functools
import os

import torch
from torch.nn import functional as F

from avatarlib.checkpoint import applying, load_checkpoint, save_atomic
from avatarlib.frechet import frechet_distance
from avatarlib.rasterize import view_rotation
from avatarlib.supervised_features import SupervisedFeatureNet
from avatarlib.training import cosine_schedule, fit
from data_synth import images, normal_maps
from data_synth.identity import BOTTOMS, PARTS
from data_synth.scans import subject
from data_synth.subject import load_population

from . import CHECKPOINTS_DIR, ag3d
from .remedies import shipped_remedy

CHECKPOINT = os.path.join(CHECKPOINTS_DIR, "feature_net.pt")
COMMAND = "python -m pipeline feature-net"
TRAIN = (1024, 320)  # how many people the networks learn from, and the first of them
SCAN_TRAIN = (512, 320)  # ... the scans' network (18 views each)
SCAN_HELD_OUT = (32, 64)  # the scans' held-out people: gDNA's first 32 after its 64
VIEWS = 4
SLEEVES = ("sleeveless", "short", "long")
COLOURED = ("skin", "top", "bottom", "hair")  # the parts whose colour varies between people
KINDS = ("images", "normals", "scan_normals")
CHANNELS = {"images": (16, 32, 64, 64), "normals": (16, 32, 64, 64)}
CHANNELS["scan_normals"] = (8, 16, 32, 64, 64)  # one more block for 128 x 128
HALF_SIDE = {"images": 32, "normals": 32, "scan_normals": 64}  # joints' unit, in pixels
J = 24
HEADS = {
    "images": {
        "bottom": ("class", len(BOTTOMS)),
        "sleeve": ("class", len(SLEEVES)),
        "long_hair": ("class", 2),
        "colours": ("value", 3 * len(COLOURED)),
        "betas": ("value", 10),
        "joints": ("value", 2 * J),
        "azimuth": ("value", 2),
    },
}
HEADS["normals"] = {k: v for k, v in HEADS["images"].items() if k != "colours"}
HEADS["scan_normals"] = HEADS["normals"]
STEPS, BATCH, LR = 2000, 32, 2e-3


def sleeve_class(sleeve: float) -> int:
    """0 sleeveless, 1 short (the world draws 0.15 to 0.45 of the arm), 2 long (0.8 to 1)."""
    return 0 if sleeve == 0 else 1 if sleeve < 0.6 else 2


def _identity_labels(who: list) -> dict:
    """The labels of each picture's person (a :class:`data_synth.identity.Identity` each):
    bottom, sleeve, long_hair (N,) long; colours (N, 12) (skin, top, bottom and hair RGB)."""
    colours = torch.tensor([[p.colours[PARTS.index(k)] for k in COLOURED] for p in who])
    return {
        "bottom": torch.tensor([BOTTOMS.index(p.bottom) for p in who]),
        "sleeve": torch.tensor([sleeve_class(p.sleeve) for p in who]),
        "long_hair": torch.tensor([int(p.long_hair) for p in who]),
        "colours": colours.flatten(1).float(),
    }


def labels(shots: dict) -> dict:
    """What the world knows of each picture of :func:`data_synth.images.image_set`'s ``shots``:
    :func:`_identity_labels`, betas (N, K), joints (N, 2 J) in grid_sample coordinates (x
    right, y down, -1 to 1 across the picture), azimuth (N, 2) its cosine and sine."""
    people = {int(i): subject(0, int(i)) for i in shots["subject"].unique()}
    body, _ = ag3d.canonical_body()
    joints = body(shots["betas"], shots["poses"]).joints  # (N, J, 3)
    cameras = shots["cameras"].repeat_interleave(J, 0)
    pixels = ag3d.project(joints.reshape(-1, 3), cameras, ag3d.CONFIG.focal, ag3d.CONFIG.resolution)
    azimuth = shots["angles"][:, 0]
    return {
        **_identity_labels([people[int(i)] for i in shots["subject"]]),
        "betas": shots["betas"],
        "joints": pixels.reshape(len(azimuth), 2 * J),
        "azimuth": torch.stack([azimuth.cos(), azimuth.sin()], 1),
    }


def scan_labels(subjects: int, first: int) -> dict:
    """:func:`labels` of gDNA's normal maps of subjects first.. (18 views each, subject-major):
    the joints projected as :func:`data_synth.normal_maps.render_normal_map` draws (the view
    turns the body, an orthographic camera looks down -z at ``EXTENT`` metres round
    ``CENTRE``)."""
    scans = load_population(subjects, first=first)
    body, _ = ag3d.canonical_body()
    joints = body(scans.betas, scans.poses).joints  # (S, J, 3)
    azimuth = normal_maps.azimuths()
    turns = torch.stack([view_rotation(float(a)) for a in azimuth])  # (V, 3, 3)
    seen = torch.einsum("vij,skj->svki", turns, joints)[..., :2]  # (S, V, J, 2) x, y up
    grid = (seen - torch.tensor(normal_maps.CENTRE)) / (normal_maps.EXTENT / 2)
    grid = grid * torch.tensor([1.0, -1.0])  # rows run down
    V = len(azimuth)
    repeat = lambda t: t.repeat_interleave(V, 0)
    who = [subject(0, first + s) for s in range(subjects) for _ in range(V)]
    return {
        **_identity_labels(who),
        "betas": repeat(scans.betas),
        "joints": grid.reshape(subjects * V, 2 * J),
        "azimuth": torch.stack([azimuth.cos(), azimuth.sin()], 1).repeat(subjects, 1),
    }


def network_input(kind: str, pictures: torch.Tensor) -> torch.Tensor:
    """Pictures as the network of ``kind`` takes them: images (N, 3, 64, 64) in [0, 1] scaled to
    [-1, 1]; normal maps (N, 3, 32, 32), and the scans' (N, 3, 128, 128), as they are (unit
    normals, background 1)."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    return pictures * 2 - 1 if kind == "images" else pictures


def collection(subjects: int, first: int, views: int = VIEWS, progress: bool = False) -> dict:
    """Pictures of subjects first.. (``views`` each, the collection's cameras) and their labels:
    ``{"images": (N, 3, 64, 64), "normals": (N, 3, 32, 32), "labels": {...}}``."""
    r = ag3d.CONFIG.resolution
    shots = images.image_set(subjects, views, first=first, resolution=2 * r, progress=progress)
    return {
        "images": shots["rgb"].permute(0, 3, 1, 2).contiguous(),
        "normals": F.avg_pool2d(shots["normals"].permute(0, 3, 1, 2), 2),
        "labels": labels(shots),
    }


def scan_collection(subjects: int, first: int, progress: bool = False) -> dict:
    """gDNA's normal maps of subjects first.. (18 views each, subject-major) and their labels:
    ``{"scan_normals": (N, 3, 128, 128), "labels": {...}}``."""
    maps = normal_maps.normal_map_set(subjects, first=first, progress=progress)["normals"]
    return {
        "scan_normals": maps.flatten(0, 1).permute(0, 3, 1, 2).contiguous(),
        "labels": scan_labels(subjects, first),
    }


def _collections(kind: str) -> tuple[dict, dict]:
    """The training and the held-out pictures of the network of ``kind``."""
    if kind == "scan_normals":
        return scan_collection(*SCAN_TRAIN, progress=True), scan_collection(*SCAN_HELD_OUT)
    return collection(*TRAIN, progress=True), collection(ag3d.HELD_OUT[1], ag3d.HELD_OUT[0])


def train_network(
    kind: str, data: dict, steps: int = STEPS, work: str | None = None, progress: bool = True
) -> SupervisedFeatureNet:
    """One network on ``data`` (:func:`collection`): Adam, cosine decay, batches of ``BATCH``;
    resumable from ``work``."""
    torch.manual_seed(0)
    net = SupervisedFeatureNet(HEADS[kind], channels=CHANNELS[kind])
    net.standardise(data["labels"])
    x = network_input(kind, data[kind])
    N = len(x)

    def loss_fn(step):
        i = torch.randint(N, (BATCH,))
        loss, terms = net.loss(x[i], {k: v[i] for k, v in data["labels"].items()})
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    optimiser = torch.optim.Adam(net.parameters(), LR)
    fit(
        net,
        optimiser,
        loss_fn,
        steps,
        cosine_schedule(optimiser, steps, warmup=100),
        clip=None,
        checkpoint=work,
        progress=progress,
        desc=f"feature net ({kind})",
        config={"kind": kind, "train": SCAN_TRAIN if kind == "scan_normals" else TRAIN}
        | {"steps": steps, "batch": BATCH, "lr": LR},
    )
    return net.eval()


def accuracy(net: SupervisedFeatureNet, kind: str, data: dict) -> dict:
    """The held-out table: class heads' accuracy (with the most common class's share, the
    score of always guessing it), colours' and betas' mean absolute error (with the betas'
    standard deviation, about the error of always guessing their mean), the joints' mean
    error in pixels of the picture (64 x 64; the scans' 128 x 128), the azimuth's median error
    in degrees."""
    got = net.attributes(network_input(kind, data[kind]))
    want = data["labels"]
    table = {}
    for k, (head, _) in net.spec.items():
        if head == "class":
            table[k] = {
                "accuracy": float((got[k] == want[k]).float().mean()),
                "chance": float(want[k].bincount().max() / len(want[k])),
            }
    if "colours" in got:
        table["colours_mae"] = float((got["colours"] - want["colours"]).abs().mean())
    table["betas_mae"] = float((got["betas"] - want["betas"]).abs().mean())
    table["betas_sd"] = float(want["betas"].std(0).mean())
    error = (got["joints"] - want["joints"]).view(-1, J, 2).norm(dim=-1)
    table["joints_px"] = float(error.mean()) * HALF_SIDE[kind]  # a unit: half the side
    a, b = got["azimuth"], want["azimuth"]
    angle = torch.atan2(a[:, 1] * b[:, 0] - a[:, 0] * b[:, 1], (a * b).sum(1)).abs()
    table["azimuth_median_deg"] = float(angle.median().rad2deg())
    return table


def train(
    out: str = CHECKPOINT, work: str = "out", steps: int = STEPS, kinds: tuple = KINDS
) -> dict:
    """Train the networks of ``kinds`` (resumable, states in ``work``; the others are kept as
    ``out`` holds them), measure them on their held-out people, save all in ``out``; returns
    the accuracy table."""
    unknown = set(kinds) - set(KINDS)
    if unknown or not kinds:
        raise ValueError(f"kinds: expected some of {KINDS}, got {kinds}")
    kept = {}
    if set(kinds) != set(KINDS):
        fix = remedy(out) + f" (all of {KINDS}: it has no network to keep)"
        kept = load_checkpoint(out, fix, keys=tuple(k for k in KINDS if k not in kinds))
        changed = [k for k in KINDS if k not in kinds and kept["heads"].get(k) != HEADS[k]]
        if changed:
            raise ValueError(
                f"{out}: the heads of {changed} are not HEADS' any more; train them too "
                f"(kinds={KINDS})"
            )
    state = {"heads": HEADS, "channels": CHANNELS, "train": TRAIN, "scan_train": SCAN_TRAIN}
    state["steps"] = steps
    table = dict(kept.get("held_out_accuracy", {}))
    os.makedirs(work, exist_ok=True)
    sets = {}
    for kind in KINDS:
        if kind not in kinds:
            state[kind] = kept[kind]
            continue
        source = "scans" if kind == "scan_normals" else "collection"
        if source not in sets:
            sets = {source: _collections(kind)}  # one pair in memory at a time
        data, held = sets[source]
        resume = os.path.join(work, f"feature_net_{kind}_train.pt")
        net = train_network(kind, data, steps, resume)
        state[kind] = net.state_dict()
        table[kind] = accuracy(net, kind, held)
    state["held_out_accuracy"] = table
    save_atomic(out, state)
    for kind in kinds:
        os.remove(os.path.join(work, f"feature_net_{kind}_train.pt"))
    load.cache_clear()
    return table


def remedy(path: str = CHECKPOINT) -> str:
    """What to do when the feature network's checkpoint at ``path`` is missing or damaged."""
    command = COMMAND
    if os.path.abspath(path) != os.path.abspath(CHECKPOINT):
        command += f" --out {path}"
    return shipped_remedy(path, CHECKPOINT, command)


@functools.lru_cache(maxsize=2)
def load(path: str = CHECKPOINT) -> tuple[dict, dict]:
    """The trained networks ``{kind: net}`` (:data:`KINDS`) and their held-out accuracy
    table, read once per process."""
    fix = remedy(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no feature network at {path}: {fix}")
    state = load_checkpoint(path, fix, keys=(*KINDS, "heads", "channels", "held_out_accuracy"))
    nets = {}
    with applying(path, fix):
        for kind in KINDS:
            nets[kind] = SupervisedFeatureNet(
                state["heads"][kind], channels=state["channels"][kind]
            )
            nets[kind].load_state_dict(state[kind])
            nets[kind].eval().requires_grad_(False)
    return nets, state["held_out_accuracy"]


def features(kind: str, pictures: torch.Tensor) -> torch.Tensor:
    """The penultimate features (N, 64) of pictures of ``kind``: images (N, 3, 64, 64) in
    [0, 1], AG3D's normal maps (N, 3, 32, 32) or gDNA's (N, 3, 128, 128)."""
    return load()[0][kind].embed_all(network_input(kind, pictures))


def frechet(kind: str, a: torch.Tensor, b: torch.Tensor) -> float:
    """The Frechet distance between two sets of pictures of ``kind`` on the network's
    features."""
    return frechet_distance(features(kind, a), features(kind, b))


def attribute_shares(pictures: torch.Tensor) -> dict:
    """What the image network reads in images (N, 3, 64, 64): the share of each bottom, sleeve
    and hair class, and of each colour cell (each part's RGB cut at 0.5 per channel: 8 cells)."""
    got = load()[0]["images"].attributes(network_input("images", pictures))
    share = lambda v, n: (torch.bincount(v, minlength=n).float() / len(v)).tolist()
    out = {
        "bottom": share(got["bottom"], len(BOTTOMS)),
        "sleeve": share(got["sleeve"], len(SLEEVES)),
        "long_hair": share(got["long_hair"], 2),
    }
    cells = (got["colours"].view(-1, len(COLOURED), 3) > 0.5).long()
    cells = (cells * torch.tensor([4, 2, 1])).sum(-1)  # (N, parts) in 0..7
    for p, part in enumerate(COLOURED):
        out[f"{part}_colour"] = share(cells[:, p], 8)
    return out


def attribute_tv(shares: dict, reference: dict) -> float:
    """The mean over attributes of the total-variation distance (half the L1 distance of two
    distributions, in [0, 1]) between :func:`attribute_shares` of two sets."""
    tv = [
        0.5 * sum(abs(a - b) for a, b in zip(shares[k], reference[k], strict=True))
        for k in reference
    ]
    return sum(tv) / len(tv)
