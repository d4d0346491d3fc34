"""Benchmarks, each reported as a ratio against a baseline measured in the same run.

    python -m benchmarks [--only lbs,scans] [--subjects 64]

- lbs:   the stick-figure body posed by avatarlib, batch 64, against smplx's own ``lbs`` on the
         same arrays (goal: ratio <= 1).
- scans: generating a fresh scan set, 64 subjects with 100k labelled points each, on all cores
         (goal: under 60 s and 2 GB peak memory on 2 cores).
- snarf: SNARF's correspondence search (batched Broyden) against a naive batched Newton method
         that recomputes the exact Jacobian by autograd at every step, on the same problem and
         to the same threshold; then posed points per second for 10k points, 9 and 24 seeds.
- meshing: an occupancy network (chapter 3's size, fitted to a canonical subject) meshed by MISE
         against dense marching cubes at 128^3 and 256^3: network evaluations (goal: at least
         10 times fewer at 256^3), time, and the farthest MISE vertex from the dense mesh in
         voxels (goal: under 1).
- avatar: one training step of the SNARF avatar, split into correspondence search, networks
         (implicit gradient, occupancy, blend) and backward, for SNARF's batch (8 scans x
         (2000 + 250) points) and chapter 3's (4 x (500 + 62)).
- gdna:  gDNA's coarse stage: a training step of the course's CPU-size model (4 scans x (500 +
         62) points) against gDNA's network sizes at the same batch; sampling and meshing one
         new person (MISE) at 128^3 and 256^3; reposing its 128^3 mesh, per frame. The shipped
         checkpoint is used, so the search meets a trained skinning field.
- detail: gDNA's detail stage, one training step (8 cached 128^2 images) split into painting
         the maps from the cache, the normal field (forward and backward), the discriminator
         (its step on real and fake, and the generator's pass through it) and R1 (one lazy
         evaluation and its share per step); the whole step with and without the adversarial
         loss; and what the cache saves: building it for one person (18 views) against ray
         marching one 64^2 view through the deformer.
- fast_snarf: Fast-SNARF's voxel search against chapter 2's MLP search, same 10k posed points
         and 9 seeds (goal: 50 x faster); agreement with chapter 2 on the same (grid) field;
         the grid's price against the MLP at three resolutions; Broyden's implicit gradient
         against the exact one; a training step of chapter 3's avatar and AG3D's generator
         step with each search.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

import numpy as np
import torch

torch.set_flush_denormal(True)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def bench_lbs(batch: int = 64, repeats: int = 30) -> list[dict]:
    """Two cases: the stick figure as it is (no pose correctives, which avatarlib skips and
    smplx computes anyway as zeros), and with random pose correctives given to both."""
    from smplx.lbs import lbs as smplx_lbs

    from avatarlib import BodyModel
    from data_synth.body import stick_figure_body

    plain = stick_figure_body()
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(batch, 10, generator=g)
    pose = 0.5 * torch.randn(batch, 24, 3, generator=g)
    rows = []
    for name, posedirs in (
        ("no pose correctives", torch.zeros(207, 3 * len(plain.v_template))),
        ("pose correctives", 1e-3 * torch.randn(207, 3 * len(plain.v_template), generator=g)),
    ):
        body = BodyModel(
            plain.v_template,
            plain.shapedirs,
            plain.J_regressor,
            plain.weights,
            plain.parents,
            plain.faces,
            posedirs.numpy(),
        )
        ours = lambda: body(betas, pose)
        theirs = lambda: smplx_lbs(
            betas,
            pose.reshape(batch, -1),
            body.v_template,
            body.shapedirs,
            posedirs,
            body.J_regressor,
            body.parents,
            body.weights,
        )
        with torch.no_grad():
            err = (ours().vertices - theirs()[0]).abs().max().item()
            t_ours, t_theirs = 0.0, 0.0
            for _ in range(3):  # interleaved rounds, so that machine noise hits both
                t_ours += _median_time(ours, repeats // 3)
                t_theirs += _median_time(theirs, repeats // 3)
        rows.append(
            {
                "case": name,
                "batch": batch,
                "avatarlib_ms": 1e3 * t_ours / 3,
                "smplx_ms": 1e3 * t_theirs / 3,
                "ratio": t_ours / t_theirs,
                "max_vertex_difference": err,
            }
        )
    return rows


def bench_scans(subjects: int = 64) -> dict:
    from data_synth.scans import scan_set

    with tempfile.TemporaryDirectory() as cache:
        start = time.perf_counter()
        scans = scan_set(subjects, n_near=80_000, n_box=20_000, cache_dir=cache)
        seconds = time.perf_counter() - start
    points = len(scans[0]["near_points"]) + len(scans[0]["box_points"])
    kib = lambda who: resource.getrusage(who).ru_maxrss  # (KiB on Linux)
    workers = min(os.cpu_count() or 1, subjects)
    return {
        "subjects": subjects,
        "points_per_scan": points,
        "seconds": seconds,
        "seconds_per_subject": seconds / subjects,
        "workers": workers,
        "peak_parent_mb": kib(resource.RUSAGE_SELF) / 1024,
        "peak_worker_mb": kib(resource.RUSAGE_CHILDREN) / 1024,
        "peak_total_mb_upper_bound": (
            kib(resource.RUSAGE_SELF) + workers * kib(resource.RUSAGE_CHILDREN)
        )
        / 1024,
    }


def _fit_skinning_field(vertices, faces, weights, steps: int):
    """A SkinningField of SNARF's size (128 x 4) fitted to the body's weights."""
    from avatarlib.skinning_field import SkinningField, fit_to_body

    torch.manual_seed(0)
    field = SkinningField()
    return field, fit_to_body(field, vertices, faces, weights, steps)


def _newton_correspondences(
    posed,
    bones,
    weights_fn,
    seed_bones,
    max_steps: int = 50,
    cvg_thresh: float = 1e-5,
    dvg_thresh: float = 1.0,
):
    """The baseline: batched Newton from the same seeds, the exact Jacobian recomputed by autograd
    (``skinning_jacobian``) and solved at every step, active rows only, the same stopping rules
    and best-iterate bookkeeping as :func:`avatarlib.broyden.broyden`."""
    from avatarlib.snarf import seed_points, skin_rows, skinning_jacobian

    B, N, K = posed.shape[0], posed.shape[1], len(seed_bones)
    with torch.no_grad():
        x = seed_points(posed, bones, seed_bones).reshape(-1, 3).clone()
        target = posed[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
        batch = torch.arange(B).repeat_interleave(N * K)
        gx = skin_rows(x, weights_fn, bones, batch) - target
        norm = gx.norm(dim=-1)
        finite = torch.isfinite(norm)
        best = torch.where(finite, norm, torch.full_like(norm, float("inf")))
        best_x = x.clone()
        active = finite & (norm >= cvg_thresh) & (norm < dvg_thresh)
        for _ in range(max_steps):
            idx = active.nonzero()[:, 0]
            if len(idx) == 0:
                break
            J = skinning_jacobian(x[idx], weights_fn, bones, batch[idx])
            dx, info = torch.linalg.solve_ex(J, gx[idx])
            x_new = x[idx] - dx
            g_new = skin_rows(x_new, weights_fn, bones, batch[idx]) - target[idx]
            n = g_new.norm(dim=-1)
            ok = torch.isfinite(n) & torch.isfinite(x_new).all(-1) & (info == 0)
            x[idx], gx[idx] = x_new, g_new
            better = ok & (n < best[idx])
            best_x[idx[better]], best[idx[better]] = x_new[better], n[better]
            active[idx] = ok & (best[idx] >= cvg_thresh) & (n < dvg_thresh)
    return best_x.view(B, N, K, 3), (best < cvg_thresh).view(B, N, K)


def bench_snarf(
    points: int = 2000, throughput_points: int = 10_000, fit_steps: int = 300, repeats: int = 3
) -> dict:
    """Broyden (``correspondences``) against batched Newton, and search throughput.

    Two canonical fields: a SkinningField of SNARF's size (width 128, depth 4) fitted for
    ``fit_steps`` steps to the stick figure's weights, and the body's own weights as
    ``VertexWeights`` with k = 4 (a k-d tree lookup per query: slower per point, so it gets a
    fifth of the points, and the throughput runs use the fitted field).
    Posed points: canonical surface samples skinned forward with the field under a random pose
    (spread 0.5), so each has a known true correspondence; "recovered" means a valid candidate
    within 1e-4 of it. Both solvers stop at |g| < 1e-5, diverge at |g| >= 1, 50 steps at most.
    """
    import numpy as np
    import trimesh

    from avatarlib.snarf import SNARF_SEED_BONES, correspondences, skin_rows
    from avatarlib.weight_grid import VertexWeights
    from data_synth.body import stick_figure_body
    from data_synth.poses import sample_poses
    from data_synth.skeleton import DA_POSE

    body = stick_figure_body()
    zeros = torch.zeros(1, 10)
    canon = body(zeros, torch.tensor(DA_POSE, dtype=torch.float32)[None])
    vertices = canon.vertices[0]
    mesh = trimesh.Trimesh(vertices.numpy(), body.faces.numpy(), process=False)
    start = time.perf_counter()
    field, fit_error = _fit_skinning_field(vertices, body.faces, body.weights, fit_steps)
    out = {
        "fit_steps": fit_steps,
        "fit_seconds": time.perf_counter() - start,
        "fit_l1": fit_error,
        "comparisons": [],
        "throughput": [],
    }
    pose = torch.tensor(sample_poses(np.random.default_rng(0), 1, spread=0.5), dtype=torch.float32)
    bones = body(zeros, pose).bones @ torch.linalg.inv(canon.bones)
    rows = [0]

    def counted(fn):
        def weights_fn(x, batch):
            rows[0] += len(x)
            return fn(x)

        return weights_fn

    def problem(fn, n, seed):
        samples, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        canonical = torch.tensor(samples, dtype=torch.float32)
        with torch.no_grad():
            posed = skin_rows(canonical, fn, bones, torch.zeros(n, dtype=torch.long))[None]
        return canonical, posed

    def recovered(candidates, valid, canonical):
        near = (candidates[0] - canonical[:, None]).norm(dim=-1) < 1e-4
        return (near & valid[0]).any(-1).double().mean().item()

    seeds = SNARF_SEED_BONES
    fields = (
        ("SkinningField 128x4 fitted", counted(field), points),
        ("VertexWeights k=4", counted(VertexWeights(vertices, body.weights, k=4)), points // 5),
    )
    for name, fn, n in fields:
        canonical, posed = problem(fn, n, 1)
        broyden_run = lambda: correspondences(posed, bones, fn, seeds)
        newton_run = lambda: _newton_correspondences(posed, bones, fn, seeds)
        times, evaluated = {"broyden": [], "newton": []}, {}
        for _ in range(repeats):  # interleaved, so that machine noise hits both
            for method, run in (("broyden", broyden_run), ("newton", newton_run)):
                rows[0] = 0
                times[method].append(_median_time(run, 1))
                evaluated[method] = rows[0]
        corr = broyden_run()
        newton_points, newton_valid = newton_run()
        t_broyden = sorted(times["broyden"])[repeats // 2]
        t_newton = sorted(times["newton"])[repeats // 2]
        out["comparisons"].append(
            {
                "field": name,
                "points": n,
                "seeds": len(seeds),
                "broyden_s": t_broyden,
                "newton_s": t_newton,
                "ratio": t_broyden / t_newton,
                "broyden_recovered": recovered(corr.points, corr.valid, canonical),
                "newton_recovered": recovered(newton_points, newton_valid, canonical),
                "broyden_rows": evaluated["broyden"],
                "newton_rows": evaluated["newton"],
            }
        )
    canonical, posed = problem(lambda x, batch: field(x), throughput_points, 2)
    for seeds in (SNARF_SEED_BONES, tuple(range(24))):
        start = time.perf_counter()
        corr = correspondences(posed, bones, lambda x, batch: field(x), seeds)
        seconds = time.perf_counter() - start
        out["throughput"].append(
            {
                "field": fields[0][0],
                "seeds": len(seeds),
                "points": throughput_points,
                "seconds": seconds,
                "points_per_s": throughput_points / seconds,
                "recovered": recovered(corr.points, corr.valid, canonical),
                "valid_per_point": corr.valid.sum(-1).double().mean().item(),
            }
        )
    return out


def _canonical_occupancy(steps: int = 300):
    """Chapter 3's occupancy network fitted to the canonical subject, and the box around it."""
    from avatarlib.occupancy import OccupancyNetwork, occupancy_loss
    from avatarlib.sampling import training_points
    from data_synth.subject import load_subject

    subject = load_subject()
    figure = subject.canonical_figure()
    v = subject.canonical_vertices
    bounds = torch.stack([v.min(0).values - 0.1, v.max(0).values + 0.1])
    torch.manual_seed(0)
    net = OccupancyNetwork(width=128, depth=5, skips=(2,))
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        x = training_points(v, bounds, 2000, 0.03)
        loss = occupancy_loss(net(x), figure.sdf(x) < 0)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net.eval(), bounds


def bench_meshing(resolutions=(128, 256)) -> list[dict]:
    from scipy.spatial import cKDTree

    from avatarlib.meshing import extract_mesh

    net, bounds = _canonical_occupancy()
    out = []
    for r in resolutions:
        times, meshes = {}, {}
        for method in ("dense", "mise"):
            start = time.perf_counter()
            meshes[method] = extract_mesh(net, bounds, r, method, largest=False)
            times[method] = time.perf_counter() - start
        voxel = float((bounds[1] - bounds[0]).max()) / r
        gap = cKDTree(meshes["dense"].vertices).query(meshes["mise"].vertices)[0].max() / voxel
        back = cKDTree(meshes["mise"].vertices).query(meshes["dense"].vertices)[0].max() / voxel
        out.append(
            {
                "resolution": r,
                "dense_evaluations": meshes["dense"].evaluations,
                "mise_evaluations": meshes["mise"].evaluations,
                "dense_s": times["dense"],
                "mise_s": times["mise"],
                "max_gap_voxels": float(gap),
                "max_gap_back_voxels": float(back),
                "vertices": len(meshes["mise"].vertices),
            }
        )
    return out


def _warm_avatar():
    """Chapter 3's SNARF avatar and its 40 scans, after the bootstrapping warm-up (the state
    the search meets in training)."""
    from avatarlib.occupancy import OccupancyNetwork
    from avatarlib.skinning_field import SkinningField
    from avatarlib.snarf_avatar import Recipe, SnarfAvatar, train_avatar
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


def bench_avatar(repeats: int = 3) -> list[dict]:
    from avatarlib.occupancy import occupancy_loss
    from avatarlib.sampling import sample_scans
    from avatarlib.snarf import correspondences, unique_candidates

    model, scans = _warm_avatar()
    out = []
    for batch, points in ((8, 2000), (4, 500)):
        rows = []
        for _ in range(repeats):
            frames = torch.randint(len(scans), (batch,))
            x, inside = sample_scans(
                scans.near, scans.near_inside, scans.box, scans.box_inside, frames, points
            )
            bones = scans.bones[frames]
            start = time.perf_counter()
            with torch.no_grad():
                corr = unique_candidates(correspondences(x, bones, model.weights))
            search = time.perf_counter() - start
            start = time.perf_counter()
            logits = model(x, bones).logits  # the search again, then the networks
            forward = time.perf_counter() - start
            start = time.perf_counter()
            occupancy_loss(logits.clamp_min(-50), inside).backward()
            backward = time.perf_counter() - start
            rows.append(
                (search, forward - search, backward, corr.valid.sum(-1).double().mean().item())
            )
        s, n, b, valid = (sorted(c)[len(c) // 2] for c in zip(*rows))
        out.append(
            {
                "batch": batch,
                "points": points + points // 8,
                "search_s": s,
                "networks_s": n,
                "backward_s": b,
                "step_s": s + n + b,
                "candidates_per_point": valid,
            }
        )
    return out


def bench_gdna(repeats: int = 3) -> dict:
    from avatarlib.gdna_coarse import CoarseModel, CoarseRecipe, train_coarse
    from avatarlib.latent_codes import LatentCodes
    from data_synth.body import stick_figure_body
    from data_synth.identity import sample_betas
    from data_synth.skeleton import DA_POSE, PARENTS
    from data_synth.subject import canonical_bones, load_population
    from pipeline import coarse

    scans = load_population(16)
    body = stick_figure_body()
    trained, codes, _ = coarse.load()
    out = {"step_s": {}}

    def seconds(model, dim, steps):
        recipe = CoarseRecipe(
            steps=steps, warmup=0, bootstrap_steps=0, batch=4, points=500, warp_steps=0
        )
        start = time.perf_counter()
        train_coarse(
            model,
            LatentCodes(len(scans), dim),
            scans,
            body,
            torch.as_tensor(DA_POSE),
            recipe,
            progress=False,
        )
        return time.perf_counter() - start

    for name, model, dim in (
        ("course, trained", trained, coarse.CODE_DIM),
        ("course, fresh", coarse.build(body), coarse.CODE_DIM),
        ("gDNA sizes, fresh", CoarseModel(PARENTS, trained.bounds), 64),
    ):
        # the difference of two runs leaves out the setup (and the first, slower step)
        out["step_s"][name] = (seconds(model, dim, 2 + 2 * repeats) - seconds(model, dim, 2)) / (
            2 * repeats
        )
    trained, codes, _ = coarse.load()  # training moved its weights
    rng = np.random.default_rng(0)
    z = codes.sample(repeats, generator=torch.Generator().manual_seed(0))
    for resolution in (128, 256):
        times, vertices = [], []
        for i in range(repeats):
            betas = torch.as_tensor(sample_betas(rng), dtype=torch.float32)[None]
            start = time.perf_counter()
            mesh = trained.mesh(z[i : i + 1], betas, coarse.body_bounds(body, betas), resolution)
            times.append(time.perf_counter() - start)
            vertices.append(len(mesh.vertices))
        out[f"mesh_{resolution}_s"] = sorted(times)[len(times) // 2]
        out[f"vertices_{resolution}"] = int(np.median(vertices))
        if resolution == 128:
            poses = torch.as_tensor(np.stack([DA_POSE] * 8), dtype=torch.float32)
            poses[:, 16, 2] = torch.linspace(-1, 0, 8)
            bones = canonical_bones(body, betas.expand(8, -1), poses)[0]
            v = torch.as_tensor(mesh.vertices)
            out["repose_frame_s"] = _median_time(
                lambda: trained.repose(v, z[i : i + 1], bones), repeats
            ) / len(bones)
    return out


def bench_detail(repeats: int = 5) -> dict:
    from avatarlib import adversarial as gan
    from avatarlib.gdna_detail import (
        DetailRecipe,
        cosine_loss,
        render_normal_maps,
        surface_cache,
        train_detail,
    )
    from avatarlib.latent_codes import LatentCodes
    from avatarlib.rasterize import pixel_centres
    from avatarlib.raymarch import near_points_only, raymarch
    from data_synth import normal_maps
    from data_synth.body import stick_figure_body
    from data_synth.subject import load_population
    from pipeline import coarse
    from pipeline import detail as stage

    model, codes, _ = coarse.load()
    cache, real = stage.population_cache(model, codes, 4), stage.real_maps(4)
    field, D = stage.build()
    detail_codes = LatentCodes(4, stage.DETAIL_DIM)
    batch = torch.arange(8) * 9 % len(real)
    out = {"pixels_per_image": float(cache.rows(batch)[0].numel() / len(batch))}
    out["paint_s"] = _median_time(lambda: render_normal_maps(None, cache, batch), repeats)

    def field_pass():
        fake = render_normal_maps(field, cache, batch, detail_codes.codes)
        cosine_loss(fake, real[batch]).backward()

    out["field_s"] = _median_time(field_pass, repeats) - out["paint_s"]
    fake = render_normal_maps(None, cache, batch)

    def discriminator_pass():
        gan.discriminator_loss(D(real[batch]), D(fake)).backward()  # D's step
        gan.generator_loss(D(fake.requires_grad_())).backward()  # G's pass through D

    out["discriminator_s"] = _median_time(discriminator_pass, repeats)
    out["r1_s"] = _median_time(lambda: gan.r1_penalty(D, real[batch]).backward(), repeats)
    out["r1_per_step_s"] = out["r1_s"] / gan.R1_EVERY
    for name, weight in (("step_adversarial_s", 1.0), ("step_cosine_s", 0.0)):
        steps = 2 * gan.R1_EVERY
        start = time.perf_counter()
        train_detail(
            field,
            detail_codes,
            D,
            cache,
            real,
            DetailRecipe(steps=steps, adversarial=weight),
            progress=False,
        )
        out[name] = (time.perf_counter() - start) / steps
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
    out["cache_person_s"] = time.perf_counter() - start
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


def _ag3d_step_parts(model, disc, data, repeats: int) -> dict:
    """Median times of the parts of one generator step of AG3D (4 images)."""
    from avatarlib.ag3d import discriminator_inputs
    from avatarlib.triplane import eikonal_loss

    B = 4
    z = torch.randn(B, model.config.latent_dim, generator=torch.Generator().manual_seed(0))
    search = {"s": 0.0}
    canonical = model.deformer.canonical

    def timed(*args, **kwargs):
        start = time.perf_counter()
        out = canonical(*args, **kwargs)
        search["s"] += time.perf_counter() - start
        return out

    model.deformer.canonical = timed
    parts = {
        k: []
        for k in ("generation", "deformation", "rendering", "discriminators", "backward", "step")
    }
    for _ in range(repeats):
        search["s"] = 0.0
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
        for k, v in (
            ("generation", t1 - t0),
            ("deformation", search["s"]),
            ("rendering", t2 - t1 - search["s"]),
            ("discriminators", t3 - t2),
            ("backward", t4 - t3),
            ("step", t4 - t0),
        ):
            parts[k].append(v)
    del model.deformer.canonical
    return {k: sorted(v)[len(v) // 2] for k, v in parts.items()}


def bench_ag3d(repeats: int = 3) -> dict:
    from pipeline import ag3d

    model, _ = ag3d.load("normal")
    _, disc = ag3d.build()
    data = ag3d.image_data(4)
    out = _ag3d_step_parts(model.requires_grad_(True), disc, data, repeats)
    out["skipping"] = ag3d.skipping(model.requires_grad_(False), data, count=4)
    return out


def bench_fast_snarf(points: int = 10_000, fit_steps: int = 300, repeats: int = 5) -> dict:
    """Fast-SNARF's search against chapter 2's, on the same posed points and the same 9 seeds.

    The MLP: a SkinningField of SNARF's size fitted to the body's weights; the grid: that MLP
    at the nodes of a 16 x 64 x 64 grid over the body's box (x 1.2). Posed points: canonical
    surface samples skinned forward with the MLP under a random pose, then moved by N(0, 1 cm),
    so some leave the surface.
    Timed, interleaved: chapter 2 with the MLP (the baseline), chapter 2 with the grid's weights,
    the fast search uncompiled and compiled (precomputing the transforms included, seeds not).
    Agreement: chapter 2 on the grid's weights (roots inside the box) against the fast search,
    distinct roots within 1e-4 of each other. The grid's price: the fast search on grids of three
    resolutions against chapter 2 on the MLP, roots within 1 mm. The implicit gradient with
    Broyden's inverse Jacobian against the exact one (on the bones, float64). Then a training
    step of chapter 3's avatar (the MLP at the grid's nodes every step) and AG3D's generator
    step with each search.
    """
    import copy

    import trimesh

    from avatarlib import fast_snarf
    from avatarlib.snarf import (
        SNARF_SEED_BONES,
        Correspondences,
        correspondences,
        seed_points,
        skin_rows,
        unique_candidates,
    )
    from avatarlib.weight_grid import WeightGrid
    from data_synth.body import stick_figure_body
    from data_synth.poses import sample_poses
    from data_synth.skeleton import DA_POSE
    from pipeline import ag3d

    body = stick_figure_body()
    zeros = torch.zeros(1, 10)
    canon = body(zeros, torch.tensor(DA_POSE, dtype=torch.float32)[None])
    vertices = canon.vertices[0]
    field, fit_error = _fit_skinning_field(vertices, body.faces, body.weights, fit_steps)
    mlp = lambda x, batch: field(x)
    pose = torch.tensor(sample_poses(np.random.default_rng(0), 1, spread=0.5), dtype=torch.float32)
    bones = body(zeros, pose).bones @ torch.linalg.inv(canon.bones)
    mesh = trimesh.Trimesh(vertices.numpy(), body.faces.numpy(), process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, points, seed=3)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        posed = skin_rows(
            torch.tensor(samples, dtype=torch.float32),
            mlp,
            bones,
            torch.zeros(points, dtype=torch.long),
        )[None]
        posed = posed + 0.01 * torch.randn(posed.shape, generator=g)
    seeds = seed_points(posed, bones, SNARF_SEED_BONES)
    lo, hi = WeightGrid.box(vertices)
    out = {"points": points, "seeds": len(SNARF_SEED_BONES), "fit_l1": fit_error}
    with torch.no_grad():
        start = time.perf_counter()
        grid = WeightGrid.from_field(mlp, lo, hi)
        out["grid_fill_s"] = time.perf_counter() - start
        start = time.perf_counter()
        fast_snarf.search(posed, fast_snarf.transform_grid(grid, bones), seeds)
        out["first_compiled_call_s"] = time.perf_counter() - start

        def fast(compile):
            return fast_snarf.search(
                posed, fast_snarf.transform_grid(grid, bones), seeds, compile=compile
            )

        runs = {
            "chapter 2, MLP": lambda: correspondences(posed, bones, mlp),
            "chapter 2, grid weights": lambda: correspondences(posed, bones, grid),
            "fast, plain PyTorch": lambda: fast(False),
            "fast, compiled": lambda: fast(True),
        }
        times = {k: [] for k in runs}
        for _ in range(repeats):  # interleaved, so that machine noise hits all
            for name, run in runs.items():
                times[name].append(_median_time(run, 1))
        out["times"] = {k: sorted(v)[repeats // 2] for k, v in times.items()}

        def distinct(c):
            return unique_candidates(Correspondences(*c[:3]), 1e-4)

        def found(a, b, tol):
            d = (a.points[..., :, None, :] - b.points[..., None, :, :]).norm(dim=-1)
            d = d.masked_fill(~b.valid[..., None, :], float("inf")).amin(-1)[a.valid]
            return (d < tol).double().mean().item(), d

        ref = correspondences(posed, bones, grid)
        inside = ((ref.points >= lo) & (ref.points <= hi)).all(-1)
        ref = distinct(ref._replace(valid=ref.valid & inside))
        result = distinct(fast(True))
        out["agreement"] = {
            "fast_in_chapter2": found(result, ref, 1e-4)[0],
            "chapter2_in_fast": found(ref, result, 1e-4)[0],
            "fast_roots": int(result.valid.sum()),
            "chapter2_roots": int(ref.valid.sum()),
        }
        truth = distinct(correspondences(posed, bones, mlp))
        in_box = ((truth.points >= lo) & (truth.points <= hi)).all(-1)
        out["mlp_roots_outside_box"] = int((truth.valid & ~in_box).sum())
        truth_in_box = truth._replace(valid=truth.valid & in_box)
        out["grid_price"] = []
        for resolution in ((8, 32, 32), (16, 64, 64), (32, 128, 128)):
            on_grid = WeightGrid.from_field(mlp, lo, hi, resolution)
            r = distinct(fast_snarf.search(posed, fast_snarf.transform_grid(on_grid, bones), seeds))
            share, d = found(r, truth, 1e-3)
            d = d.clamp_max(1.0) * 1e3  # mm; 1 m where the MLP has no root at all
            out["grid_price"].append(
                {
                    "resolution": resolution,
                    "within_1mm": share,
                    "within_1cm": (d < 10).double().mean().item(),
                    "median_mm": d.median().item(),
                    "p99_mm": d.quantile(0.99).item(),
                    "mlp_roots_found": found(truth_in_box, r, 1e-3)[0],
                }
            )
    # the implicit gradient on the bones: Broyden's J_inv against the exact one (float64)
    grid64 = WeightGrid(grid.grid.double(), lo.double(), hi.double())
    bones64 = bones.double().requires_grad_(True)
    few = posed[:, :500].double()
    corr = fast_snarf.search(
        few, fast_snarf.transform_grid(grid64, bones64), seeds[:, :500].double(), compile=False
    )
    direction = torch.randn(corr.points.shape, generator=g, dtype=torch.float64)
    grads = {}
    for jacobian in ("exact", "broyden"):
        T = fast_snarf.transform_grid(grid64, bones64)
        x = fast_snarf.implicit_points(corr, few, T, jacobian)
        (grads[jacobian],) = torch.autograd.grad((x * direction).sum(), bones64)
    out["gradient_relative_error"] = (
        (grads["broyden"] - grads["exact"]).norm() / grads["exact"].norm()
    ).item()
    # chapter 3's avatar, one training step (4 scans x 562 points) with each deformer
    from avatarlib.occupancy import occupancy_loss
    from avatarlib.sampling import sample_scans
    from avatarlib.snarf import SnarfSearch

    avatar, scans = _warm_avatar()
    deformers = {
        "snarf": SnarfSearch(),
        "fast": fast_snarf.FastSnarf(WeightGrid.box(vertices, 1.3)),
    }
    avatar_steps = {name: [] for name in deformers}
    for _ in range(repeats):
        frames = torch.randint(len(scans), (4,), generator=g)
        x, inside = sample_scans(
            scans.near, scans.near_inside, scans.box, scans.box_inside, frames, 500
        )
        for name, deformer in deformers.items():
            avatar.deformer = deformer
            start = time.perf_counter()
            occupancy_loss(avatar(x, scans.bones[frames]).logits.clamp_min(-50), inside).backward()
            avatar_steps[name].append(time.perf_counter() - start)
    out["avatar_step_s"] = {k: sorted(v)[repeats // 2] for k, v in avatar_steps.items()}
    # AG3D's generator step with each deformer, interleaved
    model, _ = ag3d.load("normal")
    model.requires_grad_(True)
    _, disc = ag3d.build()
    data = ag3d.image_data(4)
    snarf_deformer = model.deformer
    fast_deformer = copy.copy(snarf_deformer)
    fast_deformer.search = "fast"
    steps = {"snarf": [], "fast": []}
    for _ in range(repeats):
        for name, deformer in (("snarf", snarf_deformer), ("fast", fast_deformer)):
            model.deformer = deformer
            steps[name].append(_ag3d_step_parts(model, disc, data, 1))
    out["ag3d"] = {
        name: {k: sorted(p[k] for p in parts)[repeats // 2] for k in parts[0]}
        for name, parts in steps.items()
    }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("--only", default="lbs,scans")
    parser.add_argument("--subjects", type=int, default=64)
    args = parser.parse_args(argv)
    only = set(args.only.split(","))
    unknown = only - {
        "lbs",
        "scans",
        "snarf",
        "meshing",
        "avatar",
        "gdna",
        "detail",
        "fast_snarf",
        "ag3d",
    }
    if unknown:
        parser.error(f"--only: unknown benchmarks {sorted(unknown)}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")
    if "lbs" in only:
        for r in bench_lbs():
            print(
                f"lbs    batch {r['batch']}, {r['case']}: avatarlib {r['avatarlib_ms']:.2f} ms,"
                f" smplx {r['smplx_ms']:.2f} ms, ratio {r['ratio']:.2f} (goal <= 1); "
                f"max vertex difference {r['max_vertex_difference']:.1e} m"
            )
    if "scans" in only:
        r = bench_scans(args.subjects)
        print(
            f"scans  {r['subjects']} subjects x {r['points_per_scan']} labelled points: "
            f"{r['seconds']:.1f} s ({r['seconds_per_subject']:.2f} s each, {r['workers']} "
            f"workers; goal 60 s for 64), peak memory {r['peak_parent_mb']:.0f} MB + "
            f"{r['workers']} x {r['peak_worker_mb']:.0f} MB "
            f"(<= {r['peak_total_mb_upper_bound']:.0f} MB; goal 2048)"
        )
    if "snarf" in only:
        r = bench_snarf()
        print(
            f"snarf  field: SkinningField 128x4 fitted {r['fit_steps']} steps to the body "
            f"weights ({r['fit_seconds']:.1f} s, mean L1 weight error {r['fit_l1']:.3f})"
        )
        for c in r["comparisons"]:
            print(
                f"snarf  {c['field']}, {c['points']} points x {c['seeds']} seeds, |g| < 1e-5: "
                f"Broyden {1e3 * c['broyden_s']:.0f} ms, Newton (exact Jacobian by autograd "
                f"each step) {1e3 * c['newton_s']:.0f} ms, ratio {c['ratio']:.2f} (goal <= 1); "
                f"recovered {100 * c['broyden_recovered']:.2f}% vs "
                f"{100 * c['newton_recovered']:.2f}%; field rows evaluated "
                f"{c['broyden_rows']} vs {c['newton_rows']}"
            )
        for t in r["throughput"]:
            print(
                f"snarf  {t['field']}, {t['points']} points x {t['seeds']} seeds: "
                f"{t['seconds']:.2f} s, {t['points_per_s']:.0f} points/s; recovered "
                f"{100 * t['recovered']:.2f}%, {t['valid_per_point']:.1f} valid candidates "
                f"per point"
            )
    if "meshing" in only:
        for r in bench_meshing():
            print(
                f"meshing {r['resolution']}^3: dense {r['dense_evaluations']:,} evaluations "
                f"{r['dense_s']:.1f} s, MISE {r['mise_evaluations']:,} {r['mise_s']:.1f} s: "
                f"{r['dense_evaluations'] / r['mise_evaluations']:.1f} times fewer evaluations "
                f"(goal >= 10 at 256), time ratio {r['mise_s'] / r['dense_s']:.2f}; farthest "
                f"MISE vertex from the dense mesh {r['max_gap_voxels']:.2f} voxels, dense from "
                f"MISE {r['max_gap_back_voxels']:.2f} (goal < 1); {r['vertices']} vertices"
            )
    if "avatar" in only:
        for r in bench_avatar():
            print(
                f"avatar step, {r['batch']} scans x {r['points']} points: search "
                f"{r['search_s']:.2f} s, networks {r['networks_s']:.2f} s, backward "
                f"{r['backward_s']:.2f} s, step {r['step_s']:.2f} s; "
                f"{r['candidates_per_point']:.2f} distinct candidates per point"
            )
    if "gdna" in only:
        r = bench_gdna()
        steps = ", ".join(f"{k} {v:.2f} s" for k, v in r["step_s"].items())
        print(
            f"gdna   training step, 4 scans x 562 points: {steps}; gDNA sizes / course (both "
            f"fresh) {r['step_s']['gDNA sizes, fresh'] / r['step_s']['course, fresh']:.1f}"
        )
        print(
            f"gdna   sample + mesh one person: {r['mesh_128_s']:.2f} s at 128^3 "
            f"({r['vertices_128']} vertices), {r['mesh_256_s']:.2f} s at 256^3 "
            f"({r['vertices_256']}); repose the 128^3 mesh {1e3 * r['repose_frame_s']:.1f} ms "
            f"per frame"
        )
    if "detail" in only:
        r = bench_detail()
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
    if "fast_snarf" in only:
        r = bench_fast_snarf()
        base = r["times"]["chapter 2, MLP"]
        print(
            f"fast   {r['points']} posed points x {r['seeds']} seeds; the MLP fitted to the "
            f"body (mean L1 weight error {r['fit_l1']:.3f}); its 16x64x64 grid filled in "
            f"{1e3 * r['grid_fill_s']:.0f} ms; first compiled call "
            f"{r['first_compiled_call_s']:.1f} s"
        )
        for name, t in r["times"].items():
            print(
                f"fast   search, {name}: {1e3 * t:.1f} ms ({base / t:.1f} x faster than chapter "
                f"2 with the MLP; goal for the compiled search: >= 50 x)"
            )
        a = r["agreement"]
        print(
            f"fast   agreement with chapter 2 on the grid's weights: "
            f"{100 * a['fast_in_chapter2']:.2f}% of the fast search's {a['fast_roots']} roots "
            f"within 1e-4 of chapter 2's, "
            f"{100 * a['chapter2_in_fast']:.2f}% of chapter 2's {a['chapter2_roots']} within "
            f"1e-4 of the fast search's (goal: >= 99% both ways)"
        )
        for p in r["grid_price"]:
            print(
                f"fast   grid {'x'.join(map(str, p['resolution']))} against the MLP: "
                f"{100 * p['within_1mm']:.1f}% of roots within 1 mm of the MLP's, "
                f"{100 * p['within_1cm']:.1f}% within 1 cm, median {p['median_mm']:.2f} mm, 99% "
                f"within {p['p99_mm']:.1f} mm; {100 * p['mlp_roots_found']:.1f}% of the "
                f"MLP's roots in the box found within 1 mm"
            )
        print(
            f"fast   (the MLP search also found {r['mlp_roots_outside_box']} roots outside the "
            f"grid's box, where the MLP extrapolates; the grid search rejects them)"
        )
        print(
            f"fast   implicit gradient (bones, 500 points): Broyden's inverse Jacobian against "
            f"the exact one, relative error {r['gradient_relative_error']:.2e}"
        )
        for name, t in r["avatar_step_s"].items():
            print(
                f"fast   chapter 3's avatar, one training step (4 scans x 562 points) with the "
                f"{name} search: {t:.2f} s"
            )
        for name, parts in r["ag3d"].items():
            print(
                f"fast   AG3D generator step with the {name} search: step {parts['step']:.2f} s, "
                f"of which the search {parts['deformation']:.2f} s"
            )
    if "ag3d" in only:
        r = bench_ag3d()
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


if __name__ == "__main__":
    main()
