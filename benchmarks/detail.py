"""detail: gDNA's detail stage, one training step (8 cached 128^2 images) split into painting
the maps from the cache, the normal field (forward and backward), the discriminator (its step
on real and fake, and the generator's pass through it) and R1 (one lazy evaluation and its
share per step); the whole step with and without the adversarial loss; and what the cache
saves: building it for one person (18 views) against ray marching one 64^2 view through the
deformer."""

from __future__ import annotations

import time

import torch

from benchmarks import median_time


def _step_parts(model, codes, repeats: int) -> dict:
    """Seconds of the parts of a detail step and of whole steps with and without the GAN."""
    from avatarlib import adversarial as gan
    from avatarlib.gdna.detail import DetailRecipe, cosine_loss, render_normal_maps, train_detail
    from avatarlib.gdna.latent_codes import LatentCodes
    from pipeline import detail as stage

    cache, real = stage.population_cache(model, codes, 4), stage.real_maps(4)
    field, D = stage.build()
    detail_codes = LatentCodes(4, stage.DETAIL_DIM)
    batch = torch.arange(8) * 9 % len(real)
    out = {"pixels_per_image": float(cache.rows(batch)[0].numel() / len(batch))}
    out["paint_s"] = median_time(lambda: render_normal_maps(None, cache, batch), repeats)

    def field_pass():
        fake = render_normal_maps(field, cache, batch, detail_codes.codes)
        cosine_loss(fake, real[batch]).backward()

    out["field_s"] = median_time(field_pass, repeats) - out["paint_s"]
    fake = render_normal_maps(None, cache, batch)

    def discriminator_pass():
        gan.discriminator_loss(D(real[batch]), D(fake)).backward()  # D's step
        gan.generator_loss(D(fake.requires_grad_())).backward()  # G's pass through D

    out["discriminator_s"] = median_time(discriminator_pass, repeats)
    out["r1_s"] = median_time(lambda: gan.r1_penalty(D, real[batch]).backward(), repeats)
    out["r1_per_step_s"] = out["r1_s"] / gan.R1_EVERY
    for name, weight in (("step_adversarial_s", DetailRecipe.adversarial), ("step_cosine_s", 0.0)):
        steps = 2 * gan.R1_EVERY
        recipe = DetailRecipe(steps=steps, adversarial=weight, warmup=0)  # Eq. 6 from step 0
        start = time.perf_counter()
        train_detail(field, detail_codes, D, cache, real, recipe, progress=False)
        out[name] = (time.perf_counter() - start) / steps
    return out


def _cache_against_raymarch(model, codes) -> dict:
    """Seconds to build one person's cache (18 views) and to ray march one 64^2 view."""
    from avatarlib.gdna.detail import surface_cache
    from avatarlib.gdna.raymarch import near_points_only, raymarch
    from avatarlib.rasterize import pixel_centres
    from data_synth import normal_maps
    from data_synth.body import stick_figure_body
    from data_synth.subject import load_population
    from pipeline import coarse

    scans, body = load_population(1), stick_figure_body()
    z, betas, bones = codes.codes[:1].detach(), scans.betas[:1], scans.bones[:1]
    start = time.perf_counter()
    surface_cache(
        model,
        z,
        betas,
        bones,
        normal_maps.azimuths(),
        coarse.body_bounds(body, betas),
        normal_maps.RESOLUTION,
        normal_maps.EXTENT,
        normal_maps.CENTRE,
    )
    out = {"cache_person_s": time.perf_counter() - start}
    xy = pixel_centres(64, normal_maps.EXTENT, normal_maps.CENTRE).reshape(-1, 2)
    origins = torch.cat([xy, torch.full((len(xy), 1), 1.2)], 1)
    occupancy = near_points_only(
        lambda x: model(x[None], bones, z, betas).logits[0],
        body(betas, scans.poses[:1]).vertices[0, ::10],
    )
    start = time.perf_counter()
    raymarch(occupancy, origins, torch.tensor([[0.0, 0.0, -1.0]]).expand_as(origins), 0.0, 2.4)
    out["raymarch_view64_s"] = time.perf_counter() - start
    return out


def run(repeats: int = 5) -> dict:
    from pipeline import coarse

    model, codes, _ = coarse.load()
    return {**_step_parts(model, codes, repeats), **_cache_against_raymarch(model, codes)}


def report(r: dict) -> None:
    print(
        f"detail step, 8 images of 128^2 ({r['pixels_per_image']:.0f} figure pixels each): "
        f"painting {1e3 * r['paint_s']:.1f} ms, normal field {1e3 * r['field_s']:.1f} ms, "
        f"discriminator {1e3 * r['discriminator_s']:.1f} ms, R1 {1e3 * r['r1_s']:.1f} ms "
        f"({1e3 * r['r1_per_step_s']:.1f} ms a step, lazy); whole step "
        f"{r['step_adversarial_s']:.3f} s adversarial, {r['step_cosine_s']:.3f} s cosine "
        f"only ({r['step_adversarial_s'] / r['step_cosine_s']:.1f} x)"
    )
    print(
        f"detail cache for one person, 18 views: {r['cache_person_s']:.1f} s; ray "
        f"marching one 64^2 view through the deformer: {r['raymarch_view64_s']:.1f} s "
        f"(x 4 x 18 = {72 * r['raymarch_view64_s']:.0f} s for 18 views at 128^2)"
    )
