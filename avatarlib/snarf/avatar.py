"""An animatable avatar of one subject learned from posed scans (SNARF, Chen et al. 2021).

Two canonical networks: an occupancy network f(x_c [, p]) and a skinning field w(x_c). The
occupancy of a posed point x_d is the occupancy of its canonical correspondences, the roots of
sum_j w_j(x_c) A_j x_c = x_d (SNARF Eq. 5, :mod:`avatarlib.snarf.search`):

    o(x_d) = max_{x_c in roots(x_d)} f(x_c, p)      (hard max at test, soft blend in training)

Optionally f also sees the pose, p = E theta[1:] / pi with E a learned linear embedding (SNARF's
DFaust setting embeds the 69 pose numbers to 8): skinning cannot make the pose-dependent
bulges at the joints, and the pose code lets the canonical shape make them.

Both networks learn together from posed occupancy labels alone: the loss reaches w through the
implicit gradient of the roots. Early in training the field knows nothing, so SNARF bootstraps
it for the first epoch (snarf_model.py, "pretrain"): points on the bones are inside (bone
occupancy, weight 1), and each joint's weights are one-hot on its own bone, each child joint's
on its parent's bone (joint weights, weight 10).

Legend: ``B`` batch, ``N`` posed points, ``K`` seeds, ``J`` bones, ``P`` bone points.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import torch
from torch import nn

from .._checks import check_same, check_tensor
from ..runtime import draw_device
from ..training import fit_recipe
from .aggregation import hard_max, soft_blend
from .occupancy import OccupancyNetwork, occupancy_loss
from .sampling import sample_scans
from .search import SNARF_SEED_BONES, Correspondences, SnarfSearch
from .skinning_field import SkinningField

EMPTY_LOGIT = -1e4  # the logit of a posed point without any canonical correspondence


class PosedOccupancy(NamedTuple):
    logits: torch.Tensor  # (B, N) occupancy logits of the posed points
    candidates: torch.Tensor  # (B, N, K) logits of every candidate (EMPTY_LOGIT if invalid)
    correspondences: Correspondences


class SnarfAvatar(nn.Module):
    """Canonical occupancy + canonical skinning, posed by the SNARF search.

    An occupancy network with ``cond_features`` C > 0 is conditioned on the pose through a
    learned embedding of theta[1:] / pi to C numbers; the avatar then needs the poses wherever it
    is evaluated.
    """

    def __init__(
        self,
        parents,
        occupancy: nn.Module | None = None,
        skinning: nn.Module | None = None,
        seed_bones=SNARF_SEED_BONES,
        max_steps: int = 50,
        deformer=None,
    ):
        """Build the avatar; the networks not given get SNARF's sizes.

        Args:
            parents: (J,) kinematic tree (switches on the default skinning field's hierarchical
                softmax).
            occupancy: the occupancy network (default: :class:`OccupancyNetwork`).
            skinning: the skinning field (default: SNARF's 4 x 128 field).
            seed_bones: the search's starting bones (SNARF: 9 seeds), if no ``deformer``.
            max_steps: the search's Broyden steps (SNARF: 50), if no ``deformer``.
            deformer: instead of that search, any deformer with
                :class:`~avatarlib.snarf.search.SnarfSearch`'s call, such as
                :class:`~avatarlib.fast_snarf.search.FastSnarf`.
        """
        super().__init__()
        self.register_buffer("parents", torch.as_tensor(parents, dtype=torch.long))
        self.occupancy = occupancy if occupancy is not None else OccupancyNetwork()
        self.skinning = (
            skinning
            if skinning is not None
            else SkinningField(len(self.parents), parents=self.parents.tolist())
        )
        self.deformer = deformer if deformer is not None else SnarfSearch(seed_bones, max_steps)
        C = getattr(self.occupancy, "cond_features", 0)
        self.pose_embedding = nn.Linear(3 * (len(self.parents) - 1), C) if C else None

    def pose_code(self, poses: torch.Tensor | None) -> torch.Tensor | None:
        """(B, C) the occupancy's pose code of poses (B, J, 3) axis-angle; None if unconditioned."""
        if self.pose_embedding is None:
            return None
        if poses is None:
            raise ValueError(
                "poses: this avatar's occupancy is pose-conditioned; pass the poses "
                "(B, J, 3) axis-angle of the scans"
            )
        check_tensor("poses", poses, ("B", len(self.parents), 3))
        return self.pose_embedding(pose_features(poses))

    def canonical(self, x: torch.Tensor, poses: torch.Tensor | None = None) -> torch.Tensor:
        """Canonical occupancy logits (M,) of points x (M, 3), in one pose (1, J, 3) if the
        occupancy is pose-conditioned (the shape to mesh or to bootstrap)."""
        if poses is not None:
            check_tensor("poses", poses, (1, len(self.parents), 3))
        code = self.pose_code(poses)
        return self.occupancy(x) if code is None else self.occupancy(x, code.expand(len(x), -1))

    def weights(self, x: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        """Canonical skinning weights (M, J) of canonical points x (M, 3); one subject."""
        return self.skinning(x)

    def forward(
        self,
        posed: torch.Tensor,
        bones: torch.Tensor,
        aggregate: str = "soft",
        poses: torch.Tensor | None = None,
    ) -> PosedOccupancy:
        """Occupancy of posed points (B, N, 3) under bones (B, J, 4, 4) (relative to canonical).

        aggregate: ``"soft"`` (SNARF's training blend) or ``"hard"`` (max, for evaluation); poses:
        (B, J, 3) axis-angle, needed (only) by a pose-conditioned occupancy. Candidates that repeat
        a root are dropped (:func:`avatarlib.snarf.search.unique_candidates`); with gradients
        enabled the others carry the implicit gradient into the field.
        """
        dims = {}
        check_tensor("posed", posed, ("B", "N", 3), dims)
        check_tensor("bones", bones, ("B", len(self.parents), 4, 4), dims)
        check_same("bones", bones, posed, "posed")
        if aggregate not in ("soft", "hard"):
            raise ValueError(f"aggregate: expected 'soft' or 'hard', got {aggregate!r}")
        corr, points = self.deformer(posed, bones, self.weights)
        code = self.pose_code(poses)
        x = points[corr.valid]
        values = (
            self.occupancy(x)
            if code is None
            else self.occupancy(x, code[corr.valid.nonzero()[:, 0]])
        )
        logits = points.new_full(corr.valid.shape, EMPTY_LOGIT).masked_scatter(corr.valid, values)
        blend = soft_blend if aggregate == "soft" else hard_max
        return PosedOccupancy(blend(logits, corr.valid, empty=EMPTY_LOGIT), logits, corr)


def bone_points(
    joints: torch.Tensor,
    parents,
    per_bone: int = 5,
    jitter: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Random points on the segments from each joint to each of its children.

    Args:
        joints: (J, 3) canonical joints.
        parents: (J,) kinematic tree (-1 for the root).
        per_bone: points per segment, uniform along it.
        jitter: the points are moved by N(0, jitter^2) if > 0 (SNARF jitters them and takes
            them as inside).
        generator: the random stream (None: torch's global one).

    Returns:
        (P, 3) points, P = per_bone (J-1).
    """
    check_tensor("joints", joints, ("J", 3))
    parents = torch.as_tensor(parents, dtype=torch.long, device=joints.device)
    child = (parents >= 0).nonzero()[:, 0]
    drawn = dict(generator=generator, dtype=joints.dtype, device=draw_device(generator, joints))
    t = torch.rand(len(child), per_bone, 1, **drawn).to(joints.device)
    start, end = joints[parents[child]][:, None], joints[child][:, None]
    points = (start + t * (end - start)).reshape(-1, 3)
    if jitter > 0:
        points = points + jitter * torch.randn(points.shape, **drawn).to(joints.device)
    return points


def joint_weight_targets(joints: torch.Tensor, parents) -> tuple[torch.Tensor, torch.Tensor]:
    """SNARF's bootstrap targets: points (2J-1, 3) and one-hot weights (2J-1, J).

    Every joint is one-hot on its own bone; every joint with a parent is, once more, one-hot on
    its parent's bone (the two targets meet halfway, as the blend at a joint should).
    """
    check_tensor("joints", joints, ("J", 3))
    parents = torch.as_tensor(parents, dtype=torch.long, device=joints.device)
    J = len(joints)
    child = (parents >= 0).nonzero()[:, 0]
    points = torch.cat([joints, joints[child]])
    bones = torch.cat([torch.arange(J, device=joints.device), parents[child]])
    return points, nn.functional.one_hot(bones, J).to(joints.dtype)


def bootstrap_terms(
    occupancy_fn,
    weights_fn,
    joints: torch.Tensor,
    parents,
    per_bone: int = 5,
    jitter: float = 0.01,
    inside: torch.Tensor | None = None,
) -> dict:
    """The two first-epoch losses of SNARF for canonical fields given as functions, unweighted.

    Args:
        occupancy_fn: points (P, 3) -> logits (P,).
        weights_fn: points (P, 3) -> weights (P, J).
        joints: (J, 3) canonical joints.
        parents: (J,) kinematic tree.
        per_bone: bone points per segment (:func:`bone_points`).
        jitter: their N(0, jitter^2) offset.
        inside: (P, 3) the bone points when already drawn (None: drawn here, with per_bone and
            jitter).

    Returns:
        dict of scalar tensors: ``bone_occupancy``, the BCE pulling points on the bones inside,
        and ``joint_weights``, the squared error of the weights against
        :func:`joint_weight_targets` (SNARF weights the two 1 and 10).
    """
    inside = bone_points(joints, parents, per_bone, jitter) if inside is None else inside
    points, targets = joint_weight_targets(joints, parents)
    bone = occupancy_loss(occupancy_fn(inside), inside.new_ones(len(inside), dtype=torch.bool))
    weights = (weights_fn(points) - targets).square().sum(-1).mean()
    return {"bone_occupancy": bone, "joint_weights": weights}


def bootstrap_losses(
    model: SnarfAvatar, joints: torch.Tensor, per_bone: int = 5, jitter: float = 0.01
) -> dict:
    """:func:`bootstrap_terms` of an avatar; a pose-conditioned occupancy is bootstrapped in the
    rest pose (theta = 0)."""
    rest = joints.new_zeros(1, len(joints), 3)
    return bootstrap_terms(
        lambda x: model.canonical(x, rest), model.skinning, joints, model.parents, per_bone, jitter
    )


def pose_features(poses: torch.Tensor) -> torch.Tensor:
    """(B, 3 (J - 1)) the pose as SNARF feeds it to a network: theta[1:] / pi, the global
    orientation left out.  poses: (B, J, 3) axis-angle."""
    return poses[:, 1:].flatten(1) / torch.pi


class PoseOccupancy(nn.Module):
    """The baseline of SNARF and gDNA ("Pose ONet"): occupancy of posed points (B, N, 3) from
    the point and the pose theta[1:] / pi (B, 3 (J-1)), with no deformation model at all."""

    def __init__(self, num_bones: int = 24, **network):
        super().__init__()
        self.occupancy = OccupancyNetwork(cond_features=3 * (num_bones - 1), **network)

    def forward(self, posed: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """(B, N) logits; poses: (B, J, 3) axis-angle."""
        dims = {}
        check_tensor("posed", posed, ("B", "N", 3), dims)
        check_tensor("poses", poses, ("B", self.occupancy.cond_features // 3 + 1, 3), dims)
        cond = pose_features(poses)[:, None].expand(-1, posed.shape[1], -1)
        return self.occupancy(posed.reshape(-1, 3), cond.reshape(-1, cond.shape[-1])).view(
            posed.shape[:2]
        )


@dataclass
class Recipe:
    """How to train an avatar on one subject's scans (SNARF's values in brackets)."""

    steps: int = 800
    batch: int = 4  # scans per step [8]
    points: int = 500  # near-surface points per scan, plus points // 8 box [2000]
    lr: float = 3e-3  # Adam, cosine decay to 5 % [constant 1e-3]
    clip: float = 0.1  # gradient norm [0.1]
    warmup: int = 300  # steps of bootstrapping alone, before any search [none]
    bootstrap_steps: int = 200  # steps with the full bootstrapping losses [one epoch]
    bootstrap_after: float = 0.1  # their weight afterwards [0]


def bootstrap_weight(recipe: Recipe, step: int) -> float:
    """The weight of the bootstrapping losses at ``step``: full through the warm-up and
    ``bootstrap_steps`` more, ``bootstrap_after`` afterwards."""
    return 1.0 if step < recipe.warmup + recipe.bootstrap_steps else recipe.bootstrap_after


def train_avatar(
    model: nn.Module,
    scans,
    recipe: Recipe = Recipe(),
    joints: torch.Tensor | None = None,
    checkpoint: str | None = None,
    progress: bool = True,
) -> list[dict]:
    """Train a :class:`SnarfAvatar` (or the :class:`PoseOccupancy` baseline) on posed scans.

    Each step: posed BCE on a batch of scans, plus (for the avatar) bone occupancy x 1 and joint
    weights x 10, at full weight for ``bootstrap_steps`` and at ``bootstrap_after`` of it
    afterwards.

    Args:
        model: the avatar or the baseline, trained in place.
        scans: an object with ``near (T, P, 3)``, ``near_inside (T, P)``, ``box (T, Q, 3)``,
            ``box_inside (T, Q)``, ``bones (T, J, 4, 4)`` and ``poses (T, J, 3)``, such as
            :class:`data_synth.subject.SubjectScans`.
        recipe: steps, batch and weights (:class:`Recipe`, SNARF's values in brackets).
        joints: (J, 3) canonical joints, needed by the avatar's bootstrapping.
        checkpoint: a file to resume from and save to.
        progress: show a progress bar.

    Returns:
        list[dict]: the history (see :func:`avatarlib.training.fit`).
    """
    snarf = isinstance(model, SnarfAvatar)
    if snarf and joints is None:
        raise ValueError("joints: the avatar's bootstrapping losses need the canonical joints")
    recipe = recipe if snarf else replace(recipe, warmup=0)  # the baseline has no bootstrapping

    def bootstrap():
        b = bootstrap_losses(model, joints)
        return b["bone_occupancy"] + 10 * b["joint_weights"], {k: v.item() for k, v in b.items()}

    def loss_fn(step):
        if step < recipe.warmup:
            return bootstrap()
        frames = torch.randint(len(scans.near), (recipe.batch,), device=scans.near.device)
        points, inside = sample_scans(
            scans.near, scans.near_inside, scans.box, scans.box_inside, frames, recipe.points
        )
        bones, poses = scans.bones[frames], scans.poses[frames]
        logits = model(points, bones, poses=poses).logits if snarf else model(points, poses)
        loss = occupancy_loss(logits.clamp_min(-50), inside)  # no root: a large, finite logit
        logs = {"bce": loss.item()}
        weight = bootstrap_weight(recipe, step)
        if snarf and weight > 0:
            extra, more = bootstrap()
            loss, logs = loss + weight * extra, {**logs, **more}
        return loss, logs

    return fit_recipe(
        model,
        loss_fn,
        recipe,
        checkpoint,
        progress,
        desc="SNARF avatar" if snarf else "pose-conditioned baseline",
        config={"model": type(model).__name__, **vars(recipe)},
    )
