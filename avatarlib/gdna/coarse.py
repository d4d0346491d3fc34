"""gDNA's coarse stage (Chen et al. 2022): one model for many clothed people, one pose each.

Each scan has a shape code z (auto-decoded, :mod:`avatarlib.gdna.latent_codes`), the body shape beta
and the bone transforms of its pose. The occupancy of a posed point x_d (gDNA supp. Sec. 1.2):

1. its canonical correspondences x_c: the roots of forward skinning with a skinning field
   conditioned on z, w(x_c, z) (the SNARF search, :mod:`avatarlib.snarf.search`);
2. each moved to the shape-neutral space, x_n = x_c + d(x_c, beta / 10)
   (:mod:`avatarlib.gdna.warp`);
3. its occupancy f(gamma(x_n), F_z(x_n)), F_z = G(z) the generator's feature volume read by
   trilinear interpolation (:mod:`avatarlib.gdna.generator`);
4. the largest over the candidates (gDNA takes the hard max in training as well).

Legend: ``B`` batch, ``N`` posed points, ``K`` candidates, ``J`` bones, ``Z`` code size,
``C`` feature channels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from .._checks import check_number, check_same, check_tensor
from ..body.lbs import lbs
from ..distributed import ONE, Ranks, current
from ..meshing import Mesh, extract_mesh
from ..runtime import draw_device
from ..snarf.aggregation import hard_max
from ..snarf.avatar import (
    EMPTY_LOGIT,
    PosedOccupancy,
    Recipe,
    bone_points,
    bootstrap_terms,
    bootstrap_weight,
)
from ..snarf.occupancy import OccupancyNetwork, occupancy_loss
from ..snarf.sampling import sample_scans
from ..snarf.search import SNARF_SEED_BONES, SnarfSearch
from ..snarf.skinning_field import SkinningField
from ..training import cosine_schedule, descend, fit_recipe
from .generator import ShapeGenerator, sample_volume
from .latent_codes import LatentCodes
from .warp import WarpField, warp_loss


class CoarseModel(nn.Module):
    """Generator, occupancy, code-conditioned skinning and warp, posed by the SNARF search.

    The default networks are gDNA's sizes; pass smaller ones to train on a CPU.
    """

    def __init__(
        self,
        parents,
        bounds: torch.Tensor,
        code_dim: int = 64,
        generator: ShapeGenerator | None = None,
        occupancy: OccupancyNetwork | None = None,
        skinning: SkinningField | None = None,
        warp: WarpField | None = None,
        seed_bones=SNARF_SEED_BONES,
        max_steps: int = 50,
        deformer=None,
    ):
        """Build the model; the networks not given get gDNA's sizes.

        Args:
            parents: (J,) kinematic tree.
            bounds: (2, 3) the box of the shape-neutral canonical body that the feature volume
                spans.
            code_dim: Z, the shape code's size (gDNA: 64).
            generator: G, the feature volume from a code (default: ``ShapeGenerator(code_dim)``).
            occupancy: the occupancy network (default: width 256, depth 4, conditioned on the
                generator's channels); its ``cond_features`` must be the generator's channels.
            skinning: the skinning field (default: conditioned on the code); its
                ``cond_features`` must be ``code_dim``.
            warp: the shape-neutral warp (default: ``WarpField()``).
            seed_bones: the search's starting bones (the SNARF search's, if no ``deformer``).
            max_steps: the search's Broyden steps (if no ``deformer``).
            deformer: the correspondence search (default: SNARF's
                :class:`~avatarlib.snarf.search.SnarfSearch`), e.g.
                :class:`~avatarlib.fast_snarf.search.FastSnarf` with ``per_subject=True``
                (the skinning field depends on each scan's code).
        """
        super().__init__()
        check_tensor("bounds", bounds, (2, 3))
        self.register_buffer("parents", torch.as_tensor(parents, dtype=torch.long))
        self.register_buffer("bounds", bounds.float())
        self.code_dim = code_dim
        self.generator = generator if generator is not None else ShapeGenerator(code_dim)
        C = self.generator.out_features
        self.occupancy = (
            occupancy
            if occupancy is not None
            else OccupancyNetwork(width=256, depth=4, skips=(), cond_features=C)
        )
        self.skinning = (
            skinning
            if skinning is not None
            else SkinningField(len(self.parents), cond_features=code_dim)
        )
        self.warp = warp if warp is not None else WarpField()
        if self.occupancy.cond_features != C or self.skinning.cond_features != code_dim:
            raise ValueError(
                f"occupancy, skinning: expected cond_features {C} (the generator's "
                f"channels) and {code_dim} (the code size), got "
                f"{self.occupancy.cond_features} and {self.skinning.cond_features}"
            )
        self.deformer = deformer if deformer is not None else SnarfSearch(seed_bones, max_steps)

    def canonical(
        self,
        x: torch.Tensor,
        z: torch.Tensor,
        betas: torch.Tensor,
        volume: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Occupancy logits (B, N) of canonical points x (B, N, 3) of bodies of shape betas
        (B, K) and codes z (B, Z); volume: G(z) if already computed."""
        dims = {}
        check_tensor("x", x, ("B", "N", 3), dims)
        check_tensor("z", z, ("B", self.code_dim), dims)
        volume = self.generator(z) if volume is None else volume
        neutral = self.warp(x, betas)
        features = sample_volume(volume, neutral, self.bounds)  # (B, N, C)
        B, N = x.shape[:2]
        return self.occupancy(neutral.reshape(-1, 3), features.reshape(B * N, -1)).view(B, N)

    def weights(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Skinning weights (M, J) of canonical points x (M, 3) with codes z (M, Z)."""
        return self.skinning(x, z)

    def forward(
        self,
        posed: torch.Tensor,
        bones: torch.Tensor,
        z: torch.Tensor,
        betas: torch.Tensor,
        volume: torch.Tensor | None = None,
    ) -> PosedOccupancy:
        """Occupancy of posed points of scans, the hard max over candidates.

        With gradients enabled the candidates carry the implicit gradient into the skinning
        field and the codes.

        Args:
            posed: (B, N, 3) posed points.
            bones: (B, J, 4, 4) the scans' bones, relative to the canonical pose.
            z: (B, Z) the scans' codes.
            betas: (B, K) their body shapes.
            volume: G(z) if already computed (None: computed here).

        Returns:
            :class:`~avatarlib.snarf.avatar.PosedOccupancy`: logits (B, N), candidates
            (B, N, K) (``EMPTY_LOGIT`` where invalid) and the search's correspondences.
        """
        dims = {}
        check_tensor("posed", posed, ("B", "N", 3), dims)
        check_tensor("bones", bones, ("B", len(self.parents), 4, 4), dims)
        check_tensor("z", z, ("B", self.code_dim), dims)
        check_tensor("betas", betas, ("B", self.warp.num_betas), dims)
        for name, t in (("bones", bones), ("z", z), ("betas", betas)):
            check_same(name, t, posed, "posed")
        weights_fn = lambda x, batch: self.weights(x, z[batch])
        corr, points = self.deformer(posed, bones, weights_fn)
        # the valid candidates of each scan first, padded to the largest count
        B, N, K, _ = points.shape
        valid = corr.valid.reshape(B, N * K)
        counts = valid.sum(1)
        order = valid.to(torch.uint8).argsort(dim=1, descending=True, stable=True)
        order = order[:, : counts.max()]
        rows = points.reshape(B, N * K, 3).gather(1, order[..., None].expand(-1, -1, 3))
        padding = torch.arange(order.shape[1], device=z.device) >= counts[:, None]
        values = self.canonical(rows, z, betas, volume).masked_fill(padding, EMPTY_LOGIT)
        logits = posed.new_full((B, N * K), EMPTY_LOGIT).scatter(1, order, values).view(B, N, K)
        return PosedOccupancy(hard_max(logits, corr.valid, empty=EMPTY_LOGIT), logits, corr)

    def mesh(
        self, z: torch.Tensor, betas: torch.Tensor, bounds: torch.Tensor, resolution: int = 128
    ) -> Mesh:
        """The canonical mesh (MISE) of one avatar, code z (1, Z) and shape betas (1, K), in
        bounds (2, 3) of its canonical space."""
        check_tensor("z", z, (1, self.code_dim))
        with torch.no_grad():
            volume = self.generator(z)
            return extract_mesh(
                lambda x: self.canonical(x[None], z, betas, volume)[0], bounds, resolution
            )

    def repose(self, vertices: torch.Tensor, z: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
        """Canonical vertices (V, 3) of the avatar with code z (1, Z), posed by LBS with their
        predicted weights under bones (B, J, 4, 4): (B, V, 3). No search is needed (gDNA's
        reposing of a mesh)."""
        check_tensor("vertices", vertices, ("V", 3))
        check_tensor("z", z, (1, self.code_dim))
        with torch.no_grad():
            weights = self.weights(vertices, z.expand(len(vertices), -1))
            return lbs(vertices[None].expand(len(bones), -1, -1), weights, bones)


@dataclass
class CoarseRecipe(Recipe):
    """How to train the coarse stage (gDNA's values in brackets; see :class:`Recipe`)."""

    steps: int = 1000
    batch: int = 8  # scans per step [16]
    points: int = 500  # near-surface points per scan, plus points // 8 box [2000]
    lr: float = 1e-3  # Adam, cosine decay to 5 % [constant 1e-3]
    warp_steps: int = 3000  # the warp fitted alone first (fit_warp) [none]
    freeze_warp: bool = True  # kept as fit_warp left it, out of the joint training [trained]
    code_reg: float = 1e-3  # weight of the codes' mean square [1e-3]
    warp_weight: float = 10.0  # weight of the warp loss [10]


def fit_warp(
    warp: WarpField,
    body,
    canonical_pose: torch.Tensor,
    betas: torch.Tensor,
    steps: int = 3000,
    batch: int = 8,
    lr: float = 3e-3,
    every: int = 10,
) -> float:
    """Fit the warp alone to the body model first: it depends on nothing else, and in joint
    training (gradients clipped together) its small loss is learned slowly. Joint training
    afterwards pulls it away again (the BCE uses the warp as well: moving canonical points is
    one more way to fit a scan), so :class:`CoarseRecipe` freezes it after this fit by default.

    The loss is :func:`avatarlib.gdna.warp.warp_loss`; Adam with a cosine decay.

    Args:
        warp: the warp field, trained in place.
        body: the body model, called as ``body(betas, pose)``.
        canonical_pose: (J, 3) the canonical pose (axis-angle).
        betas: (T, K) the training scans' shapes; batches are drawn from their per-dimension
            Gaussian.
        steps: Adam steps.
        batch: body shapes per step.
        lr: Adam's initial learning rate.
        every: the loss uses every ``every``-th vertex of the bodies.

    Returns:
        float: the last step's loss.
    """
    check_tensor("betas", betas, ("T", warp.num_betas))
    pose = torch.as_tensor(canonical_pose).to(betas)[None]
    neutral = body(betas.new_zeros(1, betas.shape[1]), pose).vertices[0, ::every]
    mean, std = betas.mean(0), betas.std(0) if len(betas) > 1 else torch.ones_like(betas[0])
    optimiser = torch.optim.Adam(warp.parameters(), lr=lr)
    schedule = cosine_schedule(optimiser, steps)
    loss = betas.new_zeros(())
    for _ in range(steps):
        b = mean + std * torch.randn(batch, len(mean), dtype=betas.dtype, device=betas.device)
        loss = warp_loss(warp, body(b, pose.expand(batch, -1, -1)).vertices[:, ::every], neutral, b)
        descend(optimiser, loss)
        schedule.step()
    return loss.item()


def coarse_bootstrap(
    model: CoarseModel,
    joints: torch.Tensor,
    z: torch.Tensor,
    betas: torch.Tensor,
    volume: torch.Tensor | None = None,
    inside: torch.Tensor | None = None,
) -> dict:
    """SNARF's bootstrapping losses (:func:`avatarlib.snarf.avatar.bootstrap_terms`) for each
    scan of a batch, in its own canonical space, averaged over the batch.

    Args:
        model: the coarse model.
        joints: (B, J, 3) the scans' canonical joints.
        z: (B, Z) their codes.
        betas: (B, K) their body shapes.
        volume: G(z) if already computed (None: computed here).
        inside: (B, P, 3) the bone points if already drawn (:func:`bone_points_of`; None:
            drawn here).

    Returns:
        dict of scalar tensors, keyed as :func:`~avatarlib.snarf.avatar.bootstrap_terms`'s.
    """
    volume = model.generator(z) if volume is None else volume
    inside = bone_points_of(joints, model.parents) if inside is None else inside
    terms = [
        bootstrap_terms(
            lambda x: model.canonical(x[None], z[i : i + 1], betas[i : i + 1], volume[i : i + 1])[
                0
            ],
            lambda x: model.weights(x, z[i].expand(len(x), -1)),
            joints[i],
            model.parents,
            inside=inside[i],
        )
        for i in range(len(z))
    ]
    return {key: torch.stack([t[key] for t in terms]).mean() for key in terms[0]}


def bone_points_of(joints: torch.Tensor, parents) -> torch.Tensor:
    """(B, P, 3) bootstrapping's random bone points (:func:`~avatarlib.snarf.avatar.bone_points`,
    5 a bone, jittered 1 cm) of each of B canonical skeletons (B, J, 3), drawn in turn."""
    return torch.stack([bone_points(j, parents, per_bone=5, jitter=0.01) for j in joints])


def coarse_loss(
    model: CoarseModel,
    codes: LatentCodes,
    scans,
    body,
    canonical_pose: torch.Tensor,
    recipe: CoarseRecipe,
    ranks: Ranks = ONE,
):
    """The loss of a step of :func:`train_coarse`, as a function ``step -> (loss, logs)``.

    The step's random draws (its scans, their points, their bone points) are made for the whole
    batch of ``recipe.batch`` scans on every rank, in one order; the loss is computed on this
    rank's share of them (:meth:`~avatarlib.distributed.Ranks.shard`), a mean over it, so that
    the ranks' averaged gradient is the whole batch's.
    """
    K = scans.betas.shape[1]
    da = torch.as_tensor(canonical_pose).to(scans.betas)[None]
    neutral = body(scans.betas.new_zeros(1, K), da).vertices[0, ::10]
    mine = ranks.shard(recipe.batch)

    def loss_fn(step):
        frames = torch.randint(len(scans.near), (recipe.batch,), device=scans.near.device)
        search = step >= recipe.warmup
        weight = bootstrap_weight(recipe, step)
        if search:
            points, inside = sample_scans(
                scans.near, scans.near_inside, scans.box, scans.box_inside, frames, recipe.points
            )
            points, inside = points[mine], inside[mine]
        if weight > 0:
            on_bones = bone_points_of(scans.joints[frames], model.parents)[mine]
        frames = frames[mine]
        z, betas = codes(frames), scans.betas[frames]
        vertices = body(betas, da.expand(len(frames), -1, -1)).vertices[:, ::10]
        with torch.set_grad_enabled(not recipe.freeze_warp):
            warp = warp_loss(model.warp, vertices, neutral, betas)
        loss, logs = recipe.warp_weight * warp, {"warp": warp.item()}
        volume = model.generator(z)  # once per step, for both losses
        if search:
            logits = model(points, scans.bones[frames], z, betas, volume).logits
            bce = occupancy_loss(logits.clamp_min(-50), inside)  # no root: large, finite
            loss = loss + bce + recipe.code_reg * codes.regulariser(frames)
            logs["bce"] = bce.item()
        if weight > 0:
            b = coarse_bootstrap(model, scans.joints[frames], z, betas, volume, on_bones)
            loss = loss + weight * (b["bone_occupancy"] + 10 * b["joint_weights"])
            logs.update({k: v.item() for k, v in b.items()})
        return loss, logs

    return loss_fn


def train_coarse(
    model: CoarseModel,
    codes: LatentCodes,
    scans,
    body,
    canonical_pose: torch.Tensor,
    recipe: CoarseRecipe = CoarseRecipe(),
    checkpoint: str | None = None,
    progress: bool = True,
    every: int = 50,
) -> list[dict]:
    """Train gDNA's coarse stage: the networks and one shape code per scan, jointly.

    Each step (:func:`coarse_loss`): posed BCE (hard max) + code_reg x the codes' mean square +
    warp_weight x the warp loss on the batch's bodies, plus the bootstrapping losses (bone
    occupancy x 1, joint weights x 10) as in :func:`avatarlib.snarf.avatar.train_avatar`; the
    warm-up trains the bootstrapping and the warp alone, after the warp was fitted alone
    (:func:`fit_warp`) for ``recipe.warp_steps``. With ``recipe.freeze_warp`` the warp keeps
    that fit: its loss is logged, not trained, and nothing else moves it (gDNA trains it
    jointly). Under torchrun each rank computes its share of every batch
    (:mod:`avatarlib.distributed`).

    Args:
        model: the coarse model, trained in place.
        codes: the latent codes, one per scan, trained in place.
        scans: an object with ``near``, ``near_inside``, ``box``, ``box_inside``, ``bones``
            (T, J, 4, 4), ``betas`` (T, K) and ``joints`` (T, J, 3), such as
            :class:`data_synth.subject.PopulationScans`.
        body: the body model, for the warp loss.
        canonical_pose: (J, 3) its canonical pose (the Da-pose).
        recipe: steps, batch and weights (:class:`CoarseRecipe`, gDNA's values in brackets).
        checkpoint: a file to resume from and save to (with it present, :func:`fit_warp` is
            skipped).
        progress: show a progress bar.
        every: steps between checkpoints.

    Returns:
        list[dict]: the history (see :func:`avatarlib.training.fit`).
    """
    if len(codes.codes) != len(scans.near):
        raise ValueError(
            f"codes: expected one per scan ({len(scans.near)}), got {len(codes.codes)}"
        )
    if recipe.freeze_warp and not recipe.warp_steps:
        raise ValueError(
            "recipe: freeze_warp keeps the warp that fit_warp fitted, but warp_steps is 0 "
            "(the warp would stay the identity); set warp_steps > 0 or freeze_warp=False"
        )
    both = nn.ModuleDict({"model": model, "codes": codes})
    if recipe.warp_steps and not (checkpoint and os.path.exists(checkpoint)):
        fit_warp(model.warp, body, canonical_pose, scans.betas, recipe.warp_steps)
    model.warp.requires_grad_(not recipe.freeze_warp)
    loss_fn = coarse_loss(model, codes, scans, body, canonical_pose, recipe, current())
    try:
        return fit_recipe(
            both,
            loss_fn,
            recipe,
            checkpoint,
            progress,
            desc="gDNA coarse",
            every=every,
            config={"model": "CoarseModel", **vars(recipe)},
        )
    finally:
        model.warp.requires_grad_(True)


class ScanFit(NamedTuple):
    z: torch.Tensor  # (I, Z) the fitted code of each start
    betas: torch.Tensor  # (I, K) the fitted body shape of each start
    bce: torch.Tensor  # (I,) the last step's occupancy loss of each start


def fit_scan(
    model: CoarseModel,
    z0: torch.Tensor,
    points: torch.Tensor,
    inside: torch.Tensor,
    bones_fn,
    steps: int = 500,
    lr: float = 1e-2,
    code_reg: float = 1.0,
    batch_points: int = 250,
    rng: torch.Generator | None = None,
    progress: bool = False,
) -> ScanFit:
    """Fit a shape code and a body shape to one posed scan, from I starts at once (gDNA supp.
    Sec. 1.5): Adam on (z, beta) against BCE(occupancy, labels) + code_reg |z|^2; the networks
    stay fixed. gDNA's code_reg is 50, on a BCE whose scale its text does not give; with this
    BCE (the mean over points) 50 pulls the code to the mean person, so the default is 1
    (the Chamfer distances of both on a held-out scan: the course's gDNA chapter).

    Pick the best start by comparing meshes (gDNA: the lowest Chamfer distance to the scan).

    Args:
        model: the trained coarse model (kept fixed).
        z0: (I, Z) starting codes (gDNA: 8 random).
        points: (N, 3) the scan's labelled posed points, N >= 1.
        inside: (N,) bool, their labels.
        bones_fn: betas (I, K) -> (I, J, 4, 4) the scan pose's bones for those body shapes
            (differentiable: beta moves the joints).
        steps: Adam steps, >= 1.
        lr: Adam's learning rate.
        code_reg: weight of |z|^2 (gDNA: 50; see above).
        batch_points: points drawn per step, shared by the starts, >= 1.
        rng: the random stream of the point batches (None: torch's global one).
        progress: show a progress bar.

    Returns:
        :class:`ScanFit`: z (I, Z), betas (I, K) and the last step's bce (I,) of each start.
    """
    dims = {}
    check_tensor("z0", z0, ("I", model.code_dim), dims)
    check_tensor("points", points, ("N", 3), dims)
    check_tensor("inside", inside, ("N",), dims, floating=False)
    if dims["N"] == 0:
        raise ValueError("points: expected at least one labelled point, got none")
    check_number("steps", steps, 1, integer=True)  # the result holds the last step's BCE
    check_number("batch_points", batch_points, 1, integer=True)
    z = z0.detach().clone().requires_grad_()
    betas = z0.new_zeros(len(z0), model.warp.num_betas, requires_grad=True)
    optimiser = torch.optim.Adam([z, betas], lr=lr)
    for p in model.parameters():
        p.requires_grad_(False)
    from tqdm.auto import tqdm

    drawn = draw_device(rng, points)

    try:
        for _ in tqdm(range(steps), desc="fitting", disable=not progress, mininterval=1.0):
            pick = torch.randint(len(points), (batch_points,), generator=rng, device=drawn)
            pick = pick.to(points.device)
            posed = points[pick][None].expand(len(z), -1, -1)
            logits = model(posed, bones_fn(betas), z, betas).logits.clamp_min(-50)
            labels = inside[pick].float()[None].expand_as(logits)
            bce = nn.functional.binary_cross_entropy_with_logits(
                logits, labels, reduction="none"
            ).mean(1)  # (I,)
            loss = (bce + code_reg * z.square().sum(1)).sum()  # the starts are independent
            descend(optimiser, loss)
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return ScanFit(z.detach(), betas.detach(), bce.detach())
