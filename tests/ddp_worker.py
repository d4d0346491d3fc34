"""A few training steps, for tests/test_distributed.py to run with and without torchrun. Rank 0
writes what it computed to ``--out`` (torch.save):

    grad    gDNA's coarse stage on 4 world scans: the gradient of one step's loss (step
            ``--at``), a dict name -> tensor
    coarse  the coarse stage's weights after ``--steps`` steps of pipeline.coarse.train
    detail  the detail stage's weights after 20 steps of train_detail on a toy cache, at batch
            8 with the discriminator (its minibatch groups of 4 span a rank's shard)
    ag3d    a small AG3D's weights (and its EMA's) after 20 steps of train_ag3d on 6 random
            pictures, at batch 8 with the four discriminators, R1 every 4 steps

``coarse``, ``detail`` and ``ag3d`` resume from and save to ``--checkpoint`` every 5 steps;
``--die-at S`` ends rank ``--die-rank`` abruptly (os._exit) when step S begins, as a killed
process would; ``--diverge`` makes the last rank draw one random number the others do not.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import numpy as np
import torch
from test_ag3d import SMALL
from test_detail_stage import toy_cache

from avatarlib import distributed
from avatarlib.ag3d.discriminator import AG3DDiscriminator
from avatarlib.ag3d.model import AG3D
from avatarlib.ag3d.training import AG3DRecipe, ImageData, train_ag3d
from avatarlib.checkpoint import Checkpointed
from avatarlib.discriminator import Discriminator
from avatarlib.gdna.coarse import CoarseRecipe, coarse_loss
from avatarlib.gdna.detail import DetailRecipe, NormalField, train_detail
from avatarlib.gdna.latent_codes import LatentCodes
from data_synth.body import stick_figure_body
from data_synth.images import world_to_camera
from data_synth.poses import sample_poses
from data_synth.skeleton import DA_POSE
from data_synth.subject import canonical_bones, load_population
from pipeline import coarse

RECIPE = CoarseRecipe(
    steps=17, warmup=3, bootstrap_steps=5, batch=4, points=64, warp_steps=20, lr=3e-3
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=list(MODES))
    parser.add_argument("--out", required=True)
    parser.add_argument("--at", type=int, default=RECIPE.warmup)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--die-at", type=int, default=None)
    parser.add_argument("--die-rank", type=int, default=1)
    parser.add_argument("--diverge", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ranks = distributed.init_from_env()
    inject_faults(args, ranks)
    result = MODES[args.mode](args, ranks)
    if ranks.main:
        torch.save(result, args.out)
    distributed.shutdown()


def inject_faults(args, ranks) -> None:
    """Every training loop's steps (Checkpointed._steps) with ``args``' faults."""
    plain = Checkpointed._steps

    def steps(self, total):
        for step in plain(self, total):
            if step == args.die_at and ranks.rank == args.die_rank:
                os._exit(1)
            if args.diverge and step == 0 and ranks.rank == ranks.world - 1:
                torch.rand(1, generator=self.generator)
            yield step

    Checkpointed._steps = steps


def world_scans(ranks):
    with ranks.main_first():  # rank 0 builds a missing cache
        return load_population(4, n_near=256, n_box=64)


def gradient(args, ranks) -> dict:
    """The gradient of step ``at``'s loss (after ``at`` steps' draws), averaged over the ranks."""
    scans, body = world_scans(ranks), stick_figure_body()
    model, codes = coarse.build(body), LatentCodes(len(scans), coarse.CODE_DIM)
    both = torch.nn.ModuleDict({"model": model, "codes": codes})
    loss_fn = coarse_loss(model, codes, scans, body, torch.as_tensor(DA_POSE), RECIPE, ranks)
    for step in range(args.at):  # the draws of the steps before it
        loss_fn(step)
    loss, _ = loss_fn(args.at)
    loss.backward()
    ranks.average_gradients(both.parameters())
    return {k: p.grad.clone() for k, p in both.named_parameters() if p.grad is not None}


def train_coarse(args, ranks) -> dict:
    """The weights after RECIPE's steps of :func:`pipeline.coarse.train`."""
    scans, body = world_scans(ranks), stick_figure_body()
    model, codes, history = coarse.train(
        scans, RECIPE, args.checkpoint, progress=False, body=body, every=5
    )
    return {"model": model.state_dict(), "codes": codes.state_dict(), "history": history}


def detail(args, ranks) -> dict:
    """The weights after 20 steps of :func:`train_detail` at batch 8, R1 every 4 steps, the
    adversarial loss from step 4."""
    cache, real = toy_cache(images=12, pixels=(30, 60, 100, 45))  # pixels weigh unequally
    # in float64, as the GAN's chaos turns a last-bit difference into 1e-2 in 20 float32 steps
    cache = type(cache)(*(doubled(part) for part in cache))
    torch.manual_seed(0)
    field = NormalField(code_dim=2, feature_dim=4, width=16, depth=3).double()
    codes, disc = LatentCodes(3, 2).double(), Discriminator(16, channels=(4, 8)).double()
    real = real.double()
    recipe = DetailRecipe(steps=20, batch=8, lr=1e-2, r1_every=4, warmup=4, every=5)
    history = train_detail(field, codes, disc, cache, real, recipe, args.checkpoint, False)
    parts = {"field": field, "codes": codes, "discriminator": disc}
    return {**{k: p.state_dict() for k, p in parts.items()}, "history": history}


def doubled(part):
    """A float tensor in float64; any other part as it is."""
    return part.double() if torch.is_tensor(part) and part.is_floating_point() else part


def ag3d(args, ranks) -> dict:
    """The weights after 20 steps of :func:`train_ag3d` at batch 8, R1 every 4 steps."""
    body = stick_figure_body()
    da_pose = torch.as_tensor(DA_POSE[None], dtype=torch.float32)
    rest = body(torch.zeros(1, body.num_betas), da_pose).vertices[0]
    g = torch.Generator().manual_seed(4)
    poses = torch.as_tensor(sample_poses(np.random.default_rng(0), 6), dtype=torch.float32)
    bones, _ = canonical_bones(body, torch.zeros(6, body.num_betas), poses)
    cameras = torch.stack([world_to_camera(a, 0.05) for a in torch.linspace(0, 6, 6).tolist()])
    r = SMALL.resolution
    data = ImageData(
        torch.rand(6, 3, 2 * r, 2 * r, generator=g),
        torch.rand(6, 3, r, r, generator=g),
        bones,
        cameras,
        torch.randn(6, 5, generator=g),
        torch.rand(6, 2, generator=g) - 0.5,
    )
    data = ImageData(*map(doubled, data))  # float32's sums in another order, chaotic
    torch.manual_seed(0)
    model = AG3D(rest, body.faces, body.weights, dataclasses.replace(SMALL, coarse=8, fine=8))
    model, disc = model.double(), AG3DDiscriminator(r, 5, 16, channels=(8, 8, 8)).double()
    recipe = AG3DRecipe(steps=20, batch=8, r1_every=4, every=5)
    ema, history = train_ag3d(model, disc, data, recipe, args.checkpoint)
    parts = {"model": model, "ema": ema, "disc": disc}
    return {**{k: p.state_dict() for k, p in parts.items()}, "history": history}


MODES = {"grad": gradient, "coarse": train_coarse, "detail": detail, "ag3d": ag3d}

if __name__ == "__main__":
    main()
