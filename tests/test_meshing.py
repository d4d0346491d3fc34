"""Meshing and shape metrics against analytic shapes and independent references: spheres of known
volume and normals, a brute-force loop for active cells, dense marching cubes for MISE, scipy's
k-d tree for nearest points, and the Chamfer distance of concentric spheres."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from avatarlib.meshing import (
    active_cells,
    dense_grid,
    extract_mesh,
    field_normals,
    grid_points,
    largest_component,
    marching_cubes,
    mise,
)
from avatarlib.shape_metrics import (
    backfacing_share,
    iou,
    mesh_distances,
    nearest,
    surface_distances,
)

BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def ball(radius=0.5, centre=(0.0, 0.0, 0.0)):
    c = torch.tensor(centre)
    return lambda x: radius - (x - c).norm(dim=-1)  # positive inside, like a logit


def stick_man(x):
    """A union of capsules as thin as 3 cm, the kind of shape MISE can lose at 32^3."""
    segments = torch.tensor(
        [
            [[0, -0.6, 0], [0, 0.5, 0]],
            [[-0.8, 0.3, 0], [0.8, 0.3, 0]],
            [[0, -0.6, 0], [0.3, -0.95, 0.1]],
            [[0, -0.6, 0], [-0.3, -0.95, 0]],
        ]
    )
    radius = torch.tensor([0.12, 0.03, 0.05, 0.05])
    a, b = segments[:, 0], segments[:, 1]
    t = (((x[:, None] - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1)).clamp(0, 1)
    d = (x[:, None] - (a + t[..., None] * (b - a))).norm(dim=-1) - radius
    return -d.amin(-1)


def test_grid_points_span_the_box():
    p = grid_points(BOX, 4)
    assert p.shape == (125, 3)
    np.testing.assert_allclose(p.min(0).values, [-1, -1, -1])
    np.testing.assert_allclose(p.max(0).values, [1, 1, 1])
    np.testing.assert_allclose(p[1] - p[0], [0, 0, 0.5])  # the last axis is the fastest


def test_active_cells_match_a_loop(rng):
    values = torch.tensor(rng.normal(size=(6, 6, 6)))
    got = active_cells(values, level=0.3).numpy()
    inside = values.numpy() > 0.3
    want = np.zeros((5, 5, 5), bool)
    for i, j, k in np.ndindex(5, 5, 5):
        corners = inside[i : i + 2, j : j + 2, k : k + 2]
        want[i, j, k] = corners.any() and not corners.all()
    np.testing.assert_array_equal(got, want)


def test_marching_cubes_ball_volume_and_outward_faces():
    grid = dense_grid(ball(0.5), BOX, 64)
    v, f = marching_cubes(grid.values, BOX)
    mesh = trimesh.Trimesh(v, f, process=False)
    outward = (mesh.face_normals * mesh.triangles_center).sum(-1) > 0
    assert outward.all()
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 0.125, rel=0.01)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 0.5, atol=2e-3)


def test_marching_cubes_of_an_empty_field_is_empty():
    v, f = marching_cubes(torch.full((9, 9, 9), -1.0), BOX)
    assert v.shape == (0, 3) and f.shape == (0, 3)


@pytest.mark.slow
def test_mise_equals_dense_with_far_fewer_evaluations():
    dense = extract_mesh(stick_man, BOX, 256, "dense", largest=False)
    refined = extract_mesh(stick_man, BOX, 256, "mise", largest=False)
    voxel = 2.0 / 256
    d, _ = cKDTree(dense.vertices).query(refined.vertices)
    assert d.max() < voxel
    d, _ = cKDTree(refined.vertices).query(dense.vertices)
    assert d.max() < voxel  # nothing of the dense mesh is lost
    assert dense.evaluations == 257**3
    assert refined.evaluations * 10 < dense.evaluations


def test_mise_evaluates_only_near_the_surface():
    calls = []

    def counted(x):
        calls.append(x)
        return stick_man(x)

    grid = mise(counted, BOX, 64, initial=16)
    x = torch.cat(calls)
    assert grid.evaluations == len(x) == int(grid.evaluated.sum())
    assert len(grid.active) == 2 and grid.active[0].shape == (16, 16, 16)
    # refined nodes lie in active cells or within two cells (margin=2) of one: under 6 cells away
    assert (stick_man(x).abs()[len(grid_points(BOX, 16)) :] < 6 * 2 / 16).all()


def test_mise_rejects_resolutions_that_are_not_powers_of_two():
    with pytest.raises(ValueError, match="power of two"):
        mise(ball(), BOX, 100, initial=32)


def test_largest_component_keeps_the_bigger_ball():
    field = lambda x: torch.maximum(ball(0.3, (-0.5, 0, 0))(x), ball(0.15, (0.5, 0, 0))(x))
    mesh = extract_mesh(field, BOX, 64, "dense", largest=False)
    v, f = largest_component(mesh.vertices, mesh.faces)
    assert len(f) < len(mesh.faces)
    assert trimesh.Trimesh(v, f).volume == pytest.approx(4 / 3 * np.pi * 0.3**3, rel=0.02)
    assert (v[:, 0] < 0).all()


def test_field_normals_of_a_ball_point_outwards(rng):
    x = torch.tensor(rng.normal(size=(50, 3)), dtype=torch.float32)
    x = 0.5 * x / x.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(field_normals(ball(0.5), x), x / 0.5, atol=1e-5)


def test_iou_by_hand():
    a = torch.tensor([True, True, False, False])
    b = torch.tensor([True, False, True, False])
    assert iou(a, b) == pytest.approx(1 / 3)
    assert iou(a, a) == 1.0
    with pytest.raises(ValueError, match="shape"):
        iou(a, b[:3])


def test_nearest_matches_scipy(rng):
    a = torch.tensor(rng.normal(size=(500, 3)), dtype=torch.float32)
    b = torch.tensor(rng.normal(size=(300, 3)), dtype=torch.float32)
    d, i = nearest(a, b, chunk=128)
    want_d, want_i = cKDTree(b.numpy()).query(a.numpy())
    np.testing.assert_array_equal(i.numpy(), want_i)
    np.testing.assert_allclose(d.numpy(), want_d, atol=1e-6)


@pytest.mark.slow
def test_chamfer_of_concentric_spheres():
    inner, outer = trimesh.creation.icosphere(5, 0.5), trimesh.creation.icosphere(5, 0.55)
    out = mesh_distances(inner, outer, samples=20000)
    assert out.chamfer == pytest.approx(0.05, abs=1e-3)
    assert out.normal_consistency == pytest.approx(1.0, abs=1e-3)
    assert out.f_score == 0.0  # 5 cm apart, the threshold is 1 cm
    p = torch.tensor(inner.vertices, dtype=torch.float32)
    n = torch.tensor(inner.vertex_normals, dtype=torch.float32)
    assert surface_distances(p, n, p, n) == (0.0, 1.0, 1.0)


def test_normal_consistency_of_flipped_and_crossed_normals():
    p = torch.zeros(4, 3)
    n = torch.tensor([[0.0, 0, 1]]).expand(4, 3)
    assert surface_distances(p, n, p, -n).normal_consistency == 1.0  # orientation-free
    side = torch.tensor([[1.0, 0, 0]]).expand(4, 3)
    assert surface_distances(p, n, p, side).normal_consistency == 0.0


def test_backfacing_share_of_a_sphere_closed_flipped_and_torn():
    """trimesh's icosphere, wound outward: no pixel sees its inside; flipped, every pixel does;
    its front half (z > 0) torn away, the front camera sees the back half's inside and the back
    camera its outside."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    f = torch.as_tensor(sphere.faces, dtype=torch.long)
    back, seen = backfacing_share(v, f, [0.0, 1.0, 2.5], resolution=64, extent=1.2)
    assert back == 0 and seen > 0.5 * 3 * (64 * 0.5 / 1.2) ** 2 * np.pi
    back, seen = backfacing_share(v, f.flip(1), [0.0, 1.0, 2.5], resolution=64, extent=1.2)
    assert back == seen > 0
    kept = f[(v[f][:, :, 2] < 0).all(1)]
    back_front, seen_front = backfacing_share(v, kept, [0.0], resolution=64, extent=1.2)
    back_back, seen_back = backfacing_share(v, kept, [np.pi], resolution=64, extent=1.2)
    assert back_front == seen_front > 0 and back_back == 0 and seen_back > 0
    with pytest.raises(ValueError, match="faces"):
        backfacing_share(v, f + len(v), [0.0])
