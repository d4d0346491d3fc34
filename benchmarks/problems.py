"""What several benchmarks measure on: the stick figure under a random pose, a skinning MLP
fitted to it, chapter 3's avatar after its warm-up."""

from __future__ import annotations

import numpy as np
import torch

from avatarlib.body.lbs import relative_bones


def posed_stick_figure():
    """The stick figure, its canonical (Da-pose) vertices (V, 3), and the bones (1, 24, 4, 4)
    relative to the canonical pose of a random pose (spread 0.5)."""
    from data_synth.body import stick_figure_body
    from data_synth.poses import sample_poses
    from data_synth.skeleton import DA_POSE

    body = stick_figure_body()
    zeros = torch.zeros(1, 10)
    canon = body(zeros, torch.tensor(DA_POSE, dtype=torch.float32)[None])
    pose = torch.tensor(sample_poses(np.random.default_rng(0), 1, spread=0.5), dtype=torch.float32)
    return body, canon.vertices[0], relative_bones(body(zeros, pose).bones, canon.bones)


def fit_skinning_field(vertices, faces, weights, steps: int):
    """A SkinningField of SNARF's size (128 x 4) fitted to the body's weights, and its mean L1
    weight error."""
    from avatarlib.snarf.skinning_field import SkinningField, fit_to_body

    torch.manual_seed(0)
    field = SkinningField()
    return field, fit_to_body(field, vertices, faces, weights, steps)


def warm_avatar():
    """Chapter 3's SNARF avatar and its 40 scans, after the bootstrapping warm-up (the state
    the search meets in training)."""
    from avatarlib.snarf.avatar import Recipe, SnarfAvatar, train_avatar
    from avatarlib.snarf.occupancy import OccupancyNetwork
    from avatarlib.snarf.skinning_field import SkinningField
    from data_synth.skeleton import PARENTS
    from data_synth.subject import load_subject

    subject = load_subject()
    scans = subject.scans("random", 48).subset(slice(0, 40))
    torch.manual_seed(0)
    model = SnarfAvatar(
        PARENTS,
        OccupancyNetwork(width=128, depth=5, skips=(2,)),
        SkinningField(parents=PARENTS.tolist(), width=64),
    )
    train_avatar(
        model, scans, Recipe(steps=0, warmup=300), subject.canonical_joints, progress=False
    )
    return model, scans


def median(values) -> float:
    """The median of a list (the upper one of an even count, as the benchmarks always did)."""
    return sorted(values)[len(values) // 2]
