"""Normal-map rendering against independent references: scikit-image's polygon fill and analytic
planes and spheres for the rasteriser, the analytic ray-sphere intersection for the ray marcher,
trimesh's ray caster and the figure's own distance for the ground-truth normal maps."""

import math

import numpy as np
import pytest
import torch
import trimesh
from skimage.draw import polygon

from avatarlib.gdna.raymarch import near_points_only, raymarch
from avatarlib.normals import BACKGROUND
from avatarlib.rasterize import (
    pixel_centres,
    pixel_rays,
    rasterize,
    rasterize_perspective,
    view_rotation,
)


def _pixels(points, resolution, extent):
    """Pixel (row, column) coordinates of camera-plane points, centres at k + 0.5 -> k."""
    step = extent / resolution
    return (extent / 2 - points[:, 1]) / step - 0.5, (points[:, 0] + extent / 2) / step - 0.5


def test_a_triangle_covers_the_pixels_that_scikit_image_fills_with_the_plane_depth():
    resolution, extent = 64, 2.0
    tri = torch.tensor([[-0.7, -0.6, 0.1], [0.8, -0.2, 0.3], [-0.1, 0.75, -0.2]])
    frags = rasterize(tri, torch.tensor([[0, 1, 2]]), resolution, extent)
    r, c = _pixels(tri.numpy(), resolution, extent)
    want = np.zeros((resolution, resolution), bool)
    want[polygon(r, c, (resolution, resolution))] = True
    differ = frags.mask.numpy() != want
    # the two rules may only disagree on pixel centres within a hair of an edge
    assert differ.sum() <= 3, differ.sum()
    assert frags.mask.sum() > 500
    # depth: the plane through the three corners, at the pixel centres
    xy = pixel_centres(resolution, extent)[frags.mask].numpy()
    normal = np.cross((tri[1] - tri[0]).numpy(), (tri[2] - tri[0]).numpy())
    z = tri[0, 2].item() - ((xy - tri[0, :2].numpy()) @ normal[:2]) / normal[2]
    np.testing.assert_allclose(frags.depth[frags.mask].numpy(), z, atol=1e-5)
    # barycentric coordinates reproduce the pixel centre
    back = frags.interpolate(tri, torch.tensor([[0, 1, 2]]))
    np.testing.assert_allclose(back[:, :2].numpy(), xy, atol=1e-5)


def test_the_nearest_face_wins_and_the_background_is_empty():
    near = torch.tensor([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [0.0, 1.0, 0.5]])
    far = near * torch.tensor([1.0, 1.0, -1.0])
    vertices = torch.cat([far, near])
    for faces in ([[0, 1, 2], [3, 4, 5]], [[3, 4, 5], [0, 2, 1]]):  # either order and winding
        frags = rasterize(vertices, torch.tensor(faces), 32, 2.5)
        seen = frags.face[frags.mask]
        assert (seen == faces.index([3, 4, 5])).all()
        assert torch.allclose(frags.depth[frags.mask], torch.tensor(0.5), atol=1e-6)
        assert (frags.depth[~frags.mask] == -math.inf).all() and (~frags.mask).any()


def test_a_sphere_mesh_rasterises_to_the_analytic_depth_and_disc():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.6)
    v = torch.tensor(sphere.vertices, dtype=torch.float32)
    frags = rasterize(v, torch.tensor(sphere.faces), 96, 1.6)
    xy = pixel_centres(96, 1.6)[frags.mask]
    want = (0.36 - xy.square().sum(1)).sqrt()
    # the inscribed polyhedron lies at most ~1 mm inside the sphere at this subdivision
    assert (frags.depth[frags.mask] - want).abs().max() < 3e-3
    area = frags.mask.sum().item() * (1.6 / 96) ** 2
    assert area == pytest.approx(math.pi * 0.36, rel=0.02)


def test_a_pinhole_triangle_interpolates_perspective_correctly():
    # a slanted triangle in front of the camera: each pixel's interpolated point must be the
    # analytic intersection of its ray with the triangle's plane
    res, focal = 48, 60.0
    tri = torch.tensor([[-0.5, -0.4, -2.0], [0.6, -0.3, -3.5], [0.0, 0.6, -2.5]])
    frags = rasterize_perspective(tri, torch.tensor([[0, 1, 2]]), res, focal)
    corners = tri[:, :2] / -tri[:, 2:] * focal  # pixel offsets
    want = np.zeros((res, res), bool)
    want[
        polygon(
            res / 2 - 0.5 - corners[:, 1].numpy(), corners[:, 0].numpy() + res / 2 - 0.5, (res, res)
        )
    ] = True
    assert (frags.mask.numpy() != want).sum() <= 3 and frags.mask.sum() > 200
    rays = pixel_rays(res, focal)[frags.mask]  # (M, 3)
    normal = torch.linalg.cross(tri[1] - tri[0], tri[2] - tri[0])
    t = (tri[0] @ normal) / (rays @ normal)
    points = frags.interpolate(tri, torch.tensor([[0, 1, 2]]))
    assert torch.allclose(points, t[:, None] * rays, atol=1e-5)
    assert torch.allclose(frags.depth[frags.mask], points[:, 2], atol=1e-5)
    # behind the camera: nothing is drawn
    assert not rasterize_perspective(
        tri * torch.tensor([1.0, 1.0, -1.0]), torch.tensor([[0, 1, 2]]), res, focal
    ).mask.any()


def test_view_rotation_turns_the_front_to_the_side():
    R = view_rotation(math.pi / 2)
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)
    # a point in front of the subject (+z) is seen on the camera's +x side after a quarter turn
    assert torch.allclose(
        R @ torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]), atol=1e-6
    )


def test_raymarching_finds_the_sphere_at_the_analytic_depth():
    radius, centre = 0.5, torch.tensor([0.1, -0.05, 0.0])
    occupancy = lambda x: radius - (x - centre).norm(dim=-1)  # positive inside
    xy = pixel_centres(32, 1.4).reshape(-1, 2)
    origins = torch.cat([xy, torch.full((len(xy), 1), 1.0)], 1)
    directions = torch.tensor([[0.0, 0.0, -1.0]]).expand_as(origins)
    hits = raymarch(occupancy, origins, directions, 0.0, 2.0, steps=64, secant=8)
    r2 = (xy - centre[:2]).square().sum(1)
    want_hit = r2 < radius**2
    assert (hits.hit == want_hit).all()
    want = 1.0 - (radius**2 - r2[want_hit]).sqrt()
    assert (hits.depth[want_hit] - want).abs().max() < 1e-5
    assert (hits.depth[~want_hit] == 2.0).all()
    # only the points near the anchors are evaluated, the rest are empty
    calls = []
    counted = lambda x: (calls.append(len(x)), occupancy(x))[1]
    masked = near_points_only(counted, centre[None], radius=0.6)
    again = raymarch(masked, origins, directions, 0.0, 2.0, steps=64, secant=8)
    assert (again.hit == hits.hit).all()
    assert torch.allclose(again.depth[want_hit], hits.depth[want_hit], atol=1e-6)
    assert sum(calls) < 0.3 * len(origins) * (64 + 8)
    with pytest.raises(ValueError, match="steps"):
        raymarch(occupancy, origins, directions, 1.0, 0.5)


@pytest.mark.slow
def test_true_normal_maps_lie_on_the_figure_and_match_trimesh_rays():
    from data_synth import normal_maps
    from data_synth.scans import scan_set, subject, subject_figure

    scan = scan_set(1, 0, "random", 1, 20_000, 2_500, 0)[0]
    figure = subject_figure(subject(0, 0), scan["pose"])
    v, f = torch.as_tensor(scan["vertices"]), torch.as_tensor(scan["faces"]).long()
    azimuth, resolution = 2 * math.pi * 5 / 18, 48
    normals, mask = normal_maps.render_normal_map(figure, v, f, azimuth, resolution)
    assert (normals[~mask] == BACKGROUND).all()
    # the silhouette against trimesh's ray caster on the same mesh
    R = view_rotation(azimuth)
    xy = pixel_centres(resolution, normal_maps.EXTENT, normal_maps.CENTRE).reshape(-1, 2)
    origins = (torch.cat([xy, torch.full((len(xy), 1), 2.0)], 1) @ R).numpy()
    directions = np.repeat((torch.tensor([[0.0, 0.0, -1.0]]) @ R).numpy(), len(xy), 0)
    mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
    hit = mesh.ray.intersects_any(origins, directions)
    assert (hit == mask.flatten().numpy()).mean() > 0.995
    # unit normals facing the camera, whose surface points have distance ~ 0
    n = normals[mask]
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-4)
    assert (n[:, 2] > 0).float().mean() > 0.95  # all but grazing silhouette pixels
    # the same pixels by another route: trimesh's first hit, pulled onto the figure by
    # Newton steps along the distance gradient, and the normal there
    located, rays, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    _, want = figure.project(torch.as_tensor(located, dtype=torch.float32))
    order = torch.argsort(torch.as_tensor(rays))
    pixels = torch.as_tensor(rays)[order]
    seen = mask.flatten()[pixels]
    rendered = normals.reshape(-1, 3)[pixels[seen]]
    cos = (rendered * (want[order][seen] @ R.T)).sum(1)
    assert seen.float().mean() > 0.99
    # a few grazing pixels on the folds of a wrinkle (4 of 360 here) land on either side of it
    # by the two routes: the median and the share that agree, not the mean, which they drag
    assert cos.median() > 0.999 and (cos > 0.95).float().mean() > 0.97, cos.quantile(0.03)
