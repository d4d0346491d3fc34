"""The main job and its measurements: files written by the job from the shipped checkpoint,
garment measurements against the world's own garment parameters, fitting against known shapes."""

import json
import os
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
import trimesh

from avatarlib.gdna.coarse import fit_scan
from data_synth.scans import subject
from pipeline import coarse, measure
from pipeline.job import run


@pytest.mark.slow
def test_job_writes_pictures_and_meshes_of_human_sized_people(tmp_path):
    report = run(str(tmp_path), avatars=2, frames=2, resolution=32, progress=False)
    paths = report["paths"]
    assert (tmp_path / "gdna_samples.png").stat().st_size > 0
    assert (tmp_path / "gdna_walk.gif").stat().st_size > 0
    assert [os.path.basename(p) for p in paths["meshes"][:3]] == [
        "avatar_0.ply", "avatar_0_posed.glb", "avatar_0_walk.glb"
    ] and len(paths["meshes"]) == 6  # fmt: skip
    canonical = trimesh.load(paths["meshes"][0], process=False)
    assert len(canonical.faces) > 1000 and canonical.visual.vertex_colors.shape[1] == 4
    posed = trimesh.load(paths["meshes"][1], force="mesh", process=False)
    assert len(posed.faces) == len(canonical.faces)
    walking = trimesh.load(paths["meshes"][2], force="mesh", process=False)  # its first frame
    assert len(walking.faces) == len(canonical.faces)
    # the shipped model draws people, not blobs: the world's heights are about 1.4 to 2.0 m
    assert all(1.3 < h < 2.2 for h in report["heights_m"]), report["heights_m"]
    # the detail model's normal maps: 2 avatars x (front, back) x (coarse, detailed), at twice
    # their size, under a row of column labels and right of a column of row labels
    grid = imageio.imread(paths["detail"])
    assert grid.shape == (30 + 2 * 256, 30 + 4 * 256, 3)
    # the grid of meshes: canonical and 2 frames for 2 people, labelled the same way
    samples = imageio.imread(paths["grid"])
    assert samples.shape == (30 + 2 * 440, 30 + 3 * 320, 3)
    saved = json.loads((tmp_path / "gdna_job.json").read_text())
    assert saved["seconds"]["total"] > 0 and saved["checkpoint_steps"] > 0
    assert 0 <= saved["backfacing_share"] < 0.5 and saved["colour"] == "grey"
    assert 0 <= saved["backfacing_share_canonical"] < 0.5
    with pytest.raises(ValueError, match="colour: expected one of"):
        run(str(tmp_path), avatars=1, colour="blue", progress=False)


def test_labelled_grid_lays_out_pictures_under_their_labels():
    from pipeline.pictures import labelled_grid, mesh_colours

    red = np.zeros((20, 30, 3), np.uint8)
    red[..., 0] = 255
    picture = labelled_grid([[red, red, red]] * 2, ["a", "b", "c"], ["one", "two"], header=16)
    assert picture.shape == (16 + 2 * 20, 16 + 3 * 30, 3)
    assert (picture[16:, 16:] == red[0, 0]).all()  # the pictures, untouched
    header = picture[:16, 16:]
    assert (header == 255).mean() > 0.5 and (header < 128).any()  # white, with dark text
    with pytest.raises(ValueError, match="one per column label"):
        labelled_grid([[red, red]], ["a", "b", "c"])
    with pytest.raises(ValueError, match="rows: expected 2 labels"):
        labelled_grid([[red]] * 2, ["a"], ["one"])
    with pytest.raises(ValueError, match="colour"):
        mesh_colours("blue", torch.zeros(3, 3), np.array([[0, 1, 2]]), torch.ones(3, 1))


def test_garments_follow_the_worlds_garment_parameters():
    # the first 12 subjects of world 0 hold every kind: skirts, trousers, shorts, long and
    # no sleeves, long hair or not (their parameters are the reference)
    for index in range(12):
        identity = subject(0, index)
        g = measure.true_garments(identity)
        if identity.bottom == "skirt":
            assert g["skirt"] > 0.9, (index, g)
        else:
            assert g["skirt"] < 0.5, (index, g)
        assert abs(g["sleeve"] - identity.sleeve) < 0.12, (index, identity.sleeve, g)
        assert (g["long_hair"] > 0.5) == identity.long_hair, (index, g)


@pytest.mark.slow
def test_fit_scan_moves_only_the_code_and_shape_and_lowers_the_loss():
    # labels made by the shipped model itself at a training code (a fit that reaches that code
    # scores zero loss); the untrained model's occupancy ignores its features (geometric init)
    model, codes, _ = coarse.load()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    target = codes.codes[:1].detach()
    bones = torch.eye(4).expand(1, 24, 4, 4)
    g = torch.Generator().manual_seed(0)
    points = model.bounds[0] + torch.rand(3000, 3, generator=g) * (
        model.bounds[1] - model.bounds[0]
    )
    with torch.no_grad():
        inside = model(points[None], bones, target, torch.zeros(1, 10)).logits[0] > 0
    assert 0.05 < inside.float().mean() < 0.95
    z0 = codes.sample(2, generator=g)
    fit = lambda steps: fit_scan(
        model,
        z0,
        points,
        inside,
        lambda b: bones.expand(len(b), -1, -1, -1),
        steps=steps,
        lr=0.02,
        code_reg=0.0,
        batch_points=3000,
    )
    short, long = fit(1), fit(40)
    assert (long.bce < 0.8 * short.bce).all(), (short.bce, long.bce)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())
    with pytest.raises(ValueError, match="z0"):
        fit_scan(model, torch.zeros(2, 5), points, inside, lambda b: bones)


@pytest.mark.slow
def test_naked_body_fit_brings_a_naked_body_close_to_a_naked_scan(body):
    # nearest-point matching lets height trade against leg and torso length, so the shape is
    # not recovered exactly; the surface nearly is (measured: 20 mm from the mean body, 4.6 mm
    # after the fit)
    from avatarlib.shape_metrics import mesh_distances

    true = torch.zeros(1, 10)
    true[0, :3] = torch.tensor([1.5, -1.0, 0.8])
    pose = torch.zeros(1, 24, 3)
    pose[0, 16, 2] = -0.6
    with torch.no_grad():
        vertices = body(true, pose).vertices[0].numpy()
        mean = body(torch.zeros(1, 10), pose).vertices[0].numpy()
    faces = body.faces.numpy()
    scan = {"vertices": vertices, "faces": faces, "pose": pose[0].numpy()}
    start = mesh_distances(trimesh.Trimesh(mean, faces), trimesh.Trimesh(vertices, faces))
    fit = measure.fit_naked_body(scan, steps=150, points=3000)
    assert fit["distances"].chamfer < 0.3 * start.chamfer, (start, fit["distances"])
    assert fit["distances"].normal_consistency > 0.97


@pytest.mark.slow
def test_cli_help_and_bad_arguments():
    out = subprocess.run(
        [sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "train" in out.stdout and "run" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "pipeline", "run", "--avatars", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


def _train_into(tmp_path, command: str, subjects: int, *extra: str) -> None:
    """Run a training command for 2 steps with its work files and checkpoints in tmp_path."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            command,
            "--steps",
            "2",
            "--subjects",
            str(subjects),
            "--work",
            str(tmp_path),
            "--out",
            str(tmp_path),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]


@pytest.mark.slow
def test_the_detail_command_trains_both_variants_into_the_given_folder(tmp_path):
    from pipeline import detail

    _train_into(tmp_path, "detail", 2, "--device", "cpu")  # --device's path, on this machine
    for name in ("gdna_detail.pt", "gdna_detail_cosine.pt"):
        field, codes, history = detail.load(str(tmp_path / name))
        assert len(history) == 2 and codes.codes.shape == (2, detail.DETAIL_DIM)
        assert ("d" in history[0]) == (name == "gdna_detail.pt")  # the cosine run has no D
    assert not list(tmp_path.glob("*_train.pt"))  # the work files are gone


@pytest.mark.slow
def test_the_ag3d_command_trains_both_variants_into_the_given_folder(tmp_path):
    from pipeline import ag3d

    _train_into(tmp_path, "ag3d", 1)
    for variant, name in (("normal", "ag3d.pt"), ("no_normal", "ag3d_no_normal.pt")):
        model, history = ag3d.load(path=str(tmp_path / name))
        assert len(history["loss_d"]) == 2
        assert torch.load(tmp_path / name, weights_only=False)["variant"] == variant
    assert not list(tmp_path.glob("*_train.pt"))  # the work files are gone


@pytest.mark.slow
def test_the_ag3d_command_trains_with_fast_snarf(tmp_path):
    from pipeline import ag3d

    _train_into(tmp_path, "ag3d", 1, "--variant", "fast", "--device", "cpu")
    model, history = ag3d.load(path=str(tmp_path / "ag3d_fast.pt"))
    assert len(history["loss_d"]) == 2 and model.deformer.search == "fast"
    assert ag3d.load("normal")[0].deformer.search == "snarf"  # its own deformer, not shared


@pytest.mark.slow
def test_both_trained_models_bring_the_normal_maps_closer_to_real_ones_than_the_body():
    # on the world's feature network, the normal maps of 16 held-out people x 4 against the
    # 256 training people's (measured on 64 people, `python -m pipeline ag3d-measure`: 141 with
    # the normal discriminators, 132 without, 220 the untrained body). AG3D supp. Fig. 9's
    # trend, the normal discriminators below the model without them, is not reproduced on 64
    # people, so it is not asserted
    from pipeline import ag3d, feature_net

    held = ag3d.held_out_data(16, ag3d.VIEWS)
    real = ag3d.image_data(ag3d.SUBJECTS).normals
    models = {"untrained": ag3d.build()[0].eval()}
    models.update({v: ag3d.load(v)[0] for v in ("normal", "no_normal")})
    fd = {
        name: feature_net.frechet("normals", ag3d.generate(model, held)[1], real)
        for name, model in models.items()
    }
    assert max(fd["normal"], fd["no_normal"]) < 0.75 * fd["untrained"], fd


@pytest.mark.slow
def test_the_shipped_ag3d_model_paints_its_people():
    # the untrained field is the grey body; the trained one has learned colours: the figure
    # pixels' spread of colours across people and parts is far from grey's zero
    from pipeline import ag3d

    data = ag3d.image_data(2)
    model, history = ag3d.load("normal")
    recipe = torch.load(ag3d.CHECKPOINTS["normal"], weights_only=False)["recipe"]
    assert len(history["loss_d"]) == recipe["steps"]  # trained to the end of its recipe
    rgb, normals = ag3d.generate(model, data)
    untrained, _ = ag3d.build()
    grey, _ = ag3d.generate(untrained.eval(), data)
    figure = (rgb < 0.9).any(1)
    assert figure.float().mean() > 0.05  # people, not blank images
    saturation = lambda im: (im.amax(1) - im.amin(1))[(im < 0.9).any(1)].mean()
    assert saturation(rgb) > 0.1 and saturation(grey) < 0.02, (saturation(rgb), saturation(grey))
    assert torch.isfinite(normals).all() and normals.abs().max() <= 1 + 1e-4


@pytest.mark.slow
def test_the_shipped_detail_models_keep_gdnas_order_on_training_people():
    """On 4 training people x 18 views against their exact normal maps: the cosine model is the
    most consistent (measured 0.978 against the coarse shape's 0.949); on the detail metric the
    adversarial model is the closest and the cosine one the farthest, gDNA supp. Fig. 9's order
    (measured 0.16 and 1.44 against the coarse shape's 0.42, both seeds alike). The adversarial
    model trades consistency for its texture (0.948) but keeps the shape (> 0.9)."""
    from avatarlib.gdna.detail import normal_consistency
    from pipeline import detail
    from pipeline.detail_metrics import detail_distance

    model, codes, _ = coarse.load()
    cache, real = detail.population_cache(model, codes, 4), detail.real_maps(4)
    maps = {"coarse": detail.all_maps(None, cache)}
    for name, path in detail.CHECKPOINTS.items():
        field, detail_codes, history = detail.load(path)
        assert len(history) == detail.RECIPE.steps
        maps[name] = detail.all_maps(field, cache, detail_codes.codes[:4].detach())
    nc = {k: normal_consistency(m, real) for k, m in maps.items()}
    metric = {k: detail_distance(m, real) for k, m in maps.items()}
    assert nc["cosine"] > nc["coarse"] + 0.01 and nc["adversarial"] > 0.9, nc
    assert metric["adversarial"] < 0.6 * metric["coarse"] < 0.6 * metric["cosine"], metric


@pytest.mark.slow
def test_the_surface_cache_sees_what_ray_marching_through_the_deformer_sees(body):
    # the cache's route (canonical mesh posed by LBS, rasterised) against gDNA's (ray marching
    # the posed occupancy through the deformer), on subject 1 (trousers), two views at 32 x 32;
    # the posed normal by autograd through the search is the reference for the cached normals
    from avatarlib.gdna.detail import camera_normals, surface_cache
    from avatarlib.gdna.raymarch import near_points_only, raymarch
    from avatarlib.rasterize import pixel_centres, view_rotation
    from data_synth import normal_maps
    from data_synth.subject import load_population

    model, codes, _ = coarse.load()
    scans = load_population(2)
    z, betas, bones = codes.codes[1:2].detach(), scans.betas[1:2], scans.bones[1:2]
    views, res = torch.tensor([0.0, 2.0]), 32
    cache = surface_cache(
        model,
        z,
        betas,
        bones,
        views,
        coarse.body_bounds(body, betas),
        res,
        normal_maps.EXTENT,
        normal_maps.CENTRE,
    )
    xy = pixel_centres(res, normal_maps.EXTENT, normal_maps.CENTRE).reshape(-1, 2)
    posed_logits = lambda x: model(x[None], bones, z, betas).logits[0]
    occupancy = near_points_only(posed_logits, body(betas, scans.poses[1:2]).vertices[0, ::10])
    for v, azimuth in enumerate(views.tolist()):
        R = view_rotation(azimuth)
        origins = torch.cat([xy, torch.full((len(xy), 1), 1.2)], 1) @ R
        hits = raymarch(
            occupancy, origins, torch.tensor([[0.0, 0.0, -1.0]]).expand_as(origins) @ R, 0.0, 2.4
        )
        rows = torch.arange(int(cache.offsets[v]), int(cache.offsets[v + 1]))
        seen = torch.zeros(res * res, dtype=torch.bool)
        seen[cache.pixel[rows]] = True
        assert (seen == hits.hit).float().mean() > 0.99
        both = seen[cache.pixel[rows]] & hits.hit[cache.pixel[rows]]
        x = hits.points[cache.pixel[rows]][both].requires_grad_(True)
        (grad,) = torch.autograd.grad(posed_logits(x).sum(), x)
        want = torch.nn.functional.normalize(-grad, dim=-1) @ R.T  # outward, camera axes
        got = camera_normals(cache, rows[both], cache.coarse[rows[both]])
        cos = (got * want).sum(-1)
        assert cos.median() > 0.998 and (cos > 0.9).float().mean() > 0.98, cos.quantile(0.1)
