"""A few steps of gDNA's coarse stage on 4 world scans, for tests/test_distributed.py to run
with and without torchrun. Rank 0 writes what it computed to ``--out`` (torch.save):

    grad    the gradient of one step's loss (step ``--at``), a dict name -> tensor
    train   the weights after ``--steps`` steps of train_coarse, resuming from and saving to
            ``--checkpoint`` every 5 steps; ``--die-at S`` ends rank ``--die-rank`` abruptly
            (os._exit) when step S begins, as a killed process would; ``--diverge`` makes the
            last rank draw one random number the others do not
"""

from __future__ import annotations

import argparse
import os

import torch

import avatarlib.gdna_coarse as gdna_coarse
from avatarlib import distributed
from avatarlib.gdna_coarse import CoarseRecipe, coarse_loss
from avatarlib.latent_codes import LatentCodes
from data_synth.body import stick_figure_body
from data_synth.skeleton import DA_POSE
from data_synth.subject import load_population
from pipeline import coarse

RECIPE = CoarseRecipe(
    steps=17, warmup=3, bootstrap_steps=5, batch=4, points=64, warp_steps=20, lr=3e-3
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=["grad", "train"])
    parser.add_argument("--out", required=True)
    parser.add_argument("--at", type=int, default=RECIPE.warmup)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--die-at", type=int, default=None)
    parser.add_argument("--die-rank", type=int, default=1)
    parser.add_argument("--diverge", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ranks = distributed.init_from_env()
    with ranks.main_first():
        scans = load_population(4, n_near=256, n_box=64)
    body = stick_figure_body()
    if args.mode == "grad":
        result = gradient(scans, body, args.at, ranks)
    else:
        result = train(scans, body, args, ranks)
    if ranks.main:
        torch.save(result, args.out)
    distributed.shutdown()


def gradient(scans, body, at: int, ranks) -> dict:
    """The gradient of step ``at``'s loss (after ``at`` steps' draws), averaged over the ranks."""
    model, codes = coarse.build(body), LatentCodes(len(scans), coarse.CODE_DIM)
    both = torch.nn.ModuleDict({"model": model, "codes": codes})
    loss_fn = coarse_loss(model, codes, scans, body, torch.as_tensor(DA_POSE), RECIPE, ranks)
    for step in range(at):  # the draws of the steps before it
        loss_fn(step)
    step_loss = ranks.loss_runner(both, loss_fn)  # kept: DDP's backward hooks need it alive
    loss, _ = step_loss(at)
    loss.backward()
    return {k: p.grad.clone() for k, p in both.named_parameters() if p.grad is not None}


def train(scans, body, args, ranks) -> dict:
    """The weights after RECIPE's steps of :func:`pipeline.coarse.train`."""
    plain = gdna_coarse.coarse_loss

    def faulty_loss(*a, **kw):
        loss_fn = plain(*a, **kw)

        def step_loss(step):
            if step == args.die_at and ranks.rank == args.die_rank:
                os._exit(1)
            if args.diverge and step == 0 and ranks.rank == ranks.world - 1:
                torch.rand(1)
            return loss_fn(step)

        return step_loss

    gdna_coarse.coarse_loss = faulty_loss
    model, codes, history = coarse.train(
        scans, RECIPE, args.checkpoint, progress=False, body=body, every=5
    )
    return {"model": model.state_dict(), "codes": codes.state_dict(), "history": history}


if __name__ == "__main__":
    main()
