"""ag3d: AG3D's generator step (4 images of 32^2, rendered at 64^2) split into generation,
deformation (the root finding), rendering, discriminators and backward; and rendering with and
without empty-space skipping."""

from __future__ import annotations

import time

import torch

from .problems import median


class TimedDeformer:
    """A deformer that sums the seconds its :meth:`canonical` search takes; the rest of its
    attributes are the wrapped deformer's."""

    def __init__(self, deformer):
        self.deformer, self.seconds = deformer, 0.0

    def __getattr__(self, name):
        return getattr(self.deformer, name)

    def canonical(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.deformer.canonical(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        return out


def _step(model, disc, data, z) -> dict:
    """Seconds of the parts of one generator step; model.deformer is a :class:`TimedDeformer`."""
    from avatarlib.ag3d.discriminator import discriminator_inputs
    from avatarlib.ag3d.triplane import eikonal_loss

    B = len(z)
    model.deformer.seconds = 0.0
    t0 = time.perf_counter()
    planes, w = model.generator(z)
    t1 = time.perf_counter()
    out = model.render(
        planes, w, data.bones[:B], data.cameras[:B], generator=torch.Generator().manual_seed(1)
    )
    t2 = time.perf_counter()
    logits = disc(
        discriminator_inputs(out.rgb, out.raw, out.normals, data.faces[:B]), data.condition[:B]
    )
    loss = torch.nn.functional.softplus(-logits).mean() + 0.1 * eikonal_loss(out.gradients)
    t3 = time.perf_counter()
    loss.backward()
    t4 = time.perf_counter()
    search = model.deformer.seconds
    return {
        "generation": t1 - t0,
        "deformation": search,
        "rendering": t2 - t1 - search,
        "discriminators": t3 - t2,
        "backward": t4 - t3,
        "step": t4 - t0,
    }


def step_parts(model, disc, data, repeats: int) -> dict:
    """Median times of the parts of one generator step of AG3D (4 images)."""
    z = torch.randn(4, model.config.latent_dim, generator=torch.Generator().manual_seed(0))
    deformer = model.deformer
    model.deformer = TimedDeformer(deformer)
    try:
        steps = [_step(model, disc, data, z) for _ in range(repeats)]
    finally:
        model.deformer = deformer
    return {k: median([s[k] for s in steps]) for k in steps[0]}


def run(repeats: int = 3) -> dict:
    from pipeline import ag3d, ag3d_measure

    model, _ = ag3d.load("normal")
    _, disc = ag3d.build()
    data = ag3d.image_data(4)
    out = step_parts(model.requires_grad_(True), disc, data, repeats)
    out["skipping"] = ag3d_measure.skipping(model.requires_grad_(False), data, count=4)
    return out


def report(r: dict) -> None:
    parts = ", ".join(
        f"{k} {r[k]:.2f} s"
        for k in ("generation", "deformation", "rendering", "discriminators", "backward")
    )
    print(
        f"ag3d   generator step, 4 images of 32^2 (-> 64^2): {parts}; step {r['step']:.2f} s "
        f"(forward parts: generation and discriminators, deformation = the root finding, "
        f"rendering = the rest of the renderer)"
    )
    plain = r["skipping"]["plain"]
    for name, row in r["skipping"].items():
        print(
            f"ag3d   rendering, {name}: {row['evaluations']:.0f} evaluations per image "
            f"({plain['evaluations'] / row['evaluations']:.1f} x fewer than plain), "
            f"{row['rays_per_second']:.0f} rays/s "
            f"({row['rays_per_second'] / plain['rays_per_second']:.1f} x), PSNR against "
            f"plain {row['psnr']:.1f} dB (goal: >= 3 x fewer at >= 40 dB)"
        )
