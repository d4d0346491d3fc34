"""The image collection against independent references: the camera geometry by hand, the
frontal bias against scipy's von Mises distribution, the silhouettes against trimesh's ray
caster and the colours against the subject's palette."""

import json
import math

import numpy as np
import pytest
import scipy.stats
import torch
import trimesh

from avatarlib.normals import BACKGROUND
from avatarlib.rasterize import pixel_rays
from data_synth import images
from data_synth.scans import scan_set, subject, subject_figure


def test_the_camera_looks_at_the_target_from_its_azimuth_and_elevation():
    azimuth, elevation = math.radians(60), math.radians(10)
    T = images.world_to_camera(azimuth, elevation)
    R, t = T[:3, :3], T[:3, 3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)
    centre = -R.T @ t  # the camera in the world
    target = torch.tensor([0.0, images.TARGET_Y, 0.0])
    want = target + images.DISTANCE * torch.tensor(
        [
            math.sin(azimuth) * math.cos(elevation),
            math.sin(elevation),
            math.cos(azimuth) * math.cos(elevation),
        ]
    )
    assert torch.allclose(centre, want, atol=1e-5)
    assert torch.allclose(R @ target + t, torch.tensor([0.0, 0.0, -images.DISTANCE]), atol=1e-5)
    # the camera's up is the world's up, tilted by the elevation only
    assert (R.T @ torch.tensor([0.0, 1.0, 0.0]))[1] == pytest.approx(math.cos(elevation), abs=1e-6)


def test_cameras_are_biased_to_the_front_as_specified():
    angles = images.sample_cameras(np.random.default_rng(0), 40_000)
    front = np.abs(angles[:, 0]) < math.radians(45)
    p_vm = scipy.stats.vonmises.cdf(math.radians(45), images.KAPPA) - scipy.stats.vonmises.cdf(
        -math.radians(45), images.KAPPA
    )
    want = images.FRONTAL * p_vm + (1 - images.FRONTAL) * 0.25
    assert front.mean() == pytest.approx(want, abs=0.01)
    assert (np.abs(angles[:, 0]) > math.radians(135)).mean() < 0.08  # backs are rare
    assert np.std(angles[:, 1]) == pytest.approx(images.ELEVATION_SD, rel=0.05)


@pytest.mark.slow
def test_a_picture_matches_trimesh_rays_and_the_palette():
    scan = scan_set(1, 0, "random", 1, 20_000, 2_500, 0)[0]
    figure = subject_figure(subject(0, 0), scan["pose"])
    palette = torch.tensor(json.loads(str(scan["identity"]))["colours"], dtype=torch.float32)
    v, f = torch.as_tensor(scan["vertices"]), torch.as_tensor(scan["faces"]).long()
    res = 48
    camera = images.world_to_camera(math.radians(30), math.radians(-4))
    rgb, mask, normals = images.render_image(figure, palette, v, f, camera, res)
    assert (rgb[~mask] == 1).all() and (normals[~mask] == BACKGROUND).all()
    R, t = camera[:3, :3], camera[:3, 3]
    focal = images.FOCAL * res / images.RESOLUTION
    directions = (pixel_rays(res, focal).reshape(-1, 3) @ R).numpy()
    origins = np.repeat((-R.T @ t).numpy()[None], len(directions), 0)
    hit = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False).ray.intersects_any(
        origins, directions
    )
    assert (hit == mask.flatten().numpy()).mean() > 0.995
    n = normals[mask]
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-4)
    # each colour is a palette colour times a shade in [0.35, 1]
    shade = 0.35 + 0.65 * n[:, 2].clamp_min(0)
    albedo = rgb[mask] / shade[:, None]
    nearest = torch.cdist(albedo, palette).amin(1)
    assert (nearest < 2e-3).float().mean() > 0.999  # float32 rounding of shade x colour


@pytest.mark.slow
def test_the_collection_is_labelled_subject_major(tmp_path):
    data = images.image_set(2, views=3, resolution=16, cache_dir=str(tmp_path))
    assert data["rgb"].shape == (6, 16, 16, 3) and data["masks"].dtype == torch.bool
    assert data["subject"].tolist() == [0, 0, 0, 1, 1, 1]
    scans = scan_set(2, 0, "random", 1, 20_000, 2_500, 0, cache_dir=str(tmp_path))
    assert torch.equal(data["poses"][3], torch.as_tensor(scans[1]["pose"]))
    for k in range(6):
        a, e = data["angles"][k].tolist()
        assert torch.allclose(data["cameras"][k], images.world_to_camera(a, e), atol=1e-5)
    assert data["masks"].any((1, 2)).all()  # every picture shows its subject
    with pytest.raises(ValueError, match="views"):
        images.image_set(1, views=0)
