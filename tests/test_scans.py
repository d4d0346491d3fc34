"""Scans: watertight meshes, labels that agree with an independent inside test, exact normals,
determinism, and a cache that survives damage."""

from dataclasses import fields

import numpy as np
import pytest
import torch
import trimesh

from data_synth import cache
from data_synth.figure import Figure
from data_synth.identity import SKIRT_FOLLOW, dress
from data_synth.poses import sample_poses
from data_synth.scans import (
    make_scan,
    posed_body_bounds,
    scan_poses,
    scan_set,
    subject,
    subject_figure,
)
from data_synth.sdf import Primitives
from data_synth.skeleton import JOINT

POSE = sample_poses(np.random.default_rng(1), 1)[0]


@pytest.fixture(scope="module")
def scan():
    return make_scan(subject(0, 3), POSE, n_near=6000, n_box=3000, n_surface=3000, seed=5)


@pytest.fixture(scope="module")
def figure():
    return subject_figure(subject(0, 3), POSE)


def test_mesh_is_watertight(scan):
    mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0.05


@pytest.mark.slow
def test_labels_agree_with_mesh_inside_test(scan, figure):
    """Exact labels against trimesh's ray-based inside test on the marching-cubes mesh.

    The mesh is 1 cm resolution, so points within 7 mm of the surface are left out of the
    comparison. (trimesh's queries are slow without embree: 600 points of each kind.)
    """
    mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
    for name in ("near", "box"):
        points, labels = scan[f"{name}_points"][:600], scan[f"{name}_occupancy"][:600]
        far = (figure.sdf(torch.as_tensor(points)).abs() > 0.007).numpy()
        inside = mesh.contains(points[far])
        assert far.sum() > 0.3 * len(points)
        assert (inside == labels[far]).mean() > 0.995, name
    assert 0.3 < scan["near_occupancy"].mean() < 0.7  # near-surface points straddle the surface
    assert scan["box_occupancy"].mean() < 0.2


def test_near_points_have_the_requested_spread(scan):
    mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
    d = np.abs(trimesh.proximity.signed_distance(mesh, scan["near_points"][:1000]))
    # |N(0, s^2)| distances in 3D projected on the normal: median ~ 0.674 s for s = 0.01
    assert 0.004 < np.median(d) < 0.009


def test_surface_points_and_normals(scan):
    """Surface samples lie on the mesh, normals agree with the mesh's face normals."""
    mesh = trimesh.Trimesh(scan["vertices"], scan["faces"], process=False)
    closest, dist, face = trimesh.proximity.closest_point(mesh, scan["surface_points"])
    assert np.median(dist) < 0.002
    cos = (mesh.face_normals[face] * scan["surface_normals"]).sum(1)
    assert np.median(cos) > 0.97 and (cos > 0).mean() > 0.98
    np.testing.assert_allclose(np.linalg.norm(scan["surface_normals"], axis=1), 1, atol=1e-5)


def test_normals_are_the_distance_gradient(scan, figure):
    """Against central finite differences of the figure's distance."""
    x = torch.as_tensor(scan["surface_points"][:200])
    h = 1e-3
    grad = torch.stack(
        [(figure.sdf(x + h * e) - figure.sdf(x - h * e)) / (2 * h) for e in torch.eye(3)], -1
    )
    cos = (
        torch.nn.functional.normalize(grad, dim=-1) * torch.as_tensor(scan["surface_normals"][:200])
    ).sum(-1)
    assert cos.median() > 0.999


def test_scan_set_is_deterministic_and_cached(tmp_path):
    kwargs = dict(n_near=500, n_box=100, n_surface=100, workers=1)
    a = scan_set(2, seed=7, cache_dir=str(tmp_path / "a"), **kwargs)
    b = scan_set(2, seed=7, cache_dir=str(tmp_path / "b"), **kwargs)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(a[0]["vertices"][:10], a[1]["vertices"][:10])  # two people
    files = sorted((tmp_path / "a" / "scans").iterdir())
    assert len(files) == 2 and not any(f.name.endswith(".tmp.npz") for f in files)


@pytest.mark.float_compare
def test_workers_build_the_scans_the_main_process_builds(tmp_path):
    """Forked workers (one thread each) and the main process (two threads) build bit-identical
    scans. Subject 8 of seed 11 differed before the meshing box was made thread-independent:
    vertices by 1e-5 m, and so its area-sampled surface points by up to 2 cm."""
    kwargs = dict(seed=11, first=8, n_near=2000, n_box=500, n_surface=500)
    forked = scan_set(2, workers=2, cache_dir=str(tmp_path / "forked"), **kwargs)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        main = scan_set(2, workers=1, cache_dir=str(tmp_path / "main"), **kwargs)
    finally:
        torch.set_num_threads(threads)
    for x, y in zip(forked, main):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def _reach_of_skirt(follow, pose, x):
    """How far forward (max z) the skirt of subject 0 reaches in the plane at ``x``, the skirt
    alone (no body, whose swinging leg would reach further)."""
    prims = dress(subject(0, 0))
    skirt = prims.follow > 0
    prims = Primitives(**{f.name: getattr(prims, f.name)[skirt] for f in fields(Primitives)})
    prims.follow[:] = follow
    figure = Figure(prims, np.zeros(10), pose)
    y, z = torch.meshgrid(
        torch.linspace(-0.8, 0.1, 181), torch.linspace(-0.5, 0.7, 241), indexing="ij"
    )
    points = torch.stack([torch.full_like(y, x), y, z], -1).reshape(-1, 3)
    return float(points[figure._distances(points)[0] < 0, 2].max())  # the one primitive


def test_skirt_hem_follows_the_thighs_in_part():
    """At rest the following skirt is the rigid one; with the left thigh swung forward, its left
    side reaches forward by about SKIRT_FOLLOW of what a skirt skinned to the thigh at its hem
    reaches, and its right side (the still thigh) hardly moves."""
    rest, stride = np.zeros((24, 3)), np.zeros((24, 3))
    stride[JOINT["left_hip"], 0] = -0.6  # the left thigh forward
    assert _reach_of_skirt(SKIRT_FOLLOW, rest, 0.12) == _reach_of_skirt(0.0, rest, 0.12)
    moved = {
        f: _reach_of_skirt(f, stride, 0.12) - _reach_of_skirt(f, rest, 0.12)
        for f in (0.0, SKIRT_FOLLOW, 1.0)
    }
    assert moved[0.0] == 0.0 and moved[1.0] > 0.05, moved
    assert 0.3 < moved[SKIRT_FOLLOW] / moved[1.0] < 0.7, moved
    still = _reach_of_skirt(SKIRT_FOLLOW, stride, -0.12) - _reach_of_skirt(
        SKIRT_FOLLOW, rest, -0.12
    )
    assert abs(still) < 0.15 * moved[1.0], (still, moved)


def test_damaged_cache_entry_is_rebuilt(tmp_path):
    kwargs = dict(n_near=500, n_box=100, n_surface=100, workers=1, cache_dir=str(tmp_path))
    (first,) = scan_set(1, **kwargs)
    (path,) = (tmp_path / "scans").iterdir()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a write cut short
    assert cache.load(str(path)) is None
    (again,) = scan_set(1, **kwargs)
    np.testing.assert_array_equal(first["near_occupancy"], again["near_occupancy"])
    assert cache.load(str(path)) is not None


def test_checksum_catches_changed_values(tmp_path):
    path = str(tmp_path / "x.npz")
    cache.save(path, {"a": np.arange(5)})
    with np.load(path) as d:
        arrays = dict(d)
    arrays["a"] = arrays["a"] + 1  # same shape and size, different content
    np.savez(path, **arrays)
    assert cache.load(path) is None


def test_the_widest_skirts_are_meshed_whole():
    """Subjects 0 and 9 wear the world's widest skirts (39 cm beyond the naked body in depth):
    their scans stay clear of the meshing box, which would cut them with flat walls, and the
    mesh reaches the exact surface's extent (probed on a grid 2 cm apart)."""
    for index in (0, 9):
        who = subject(0, index)
        assert who.bottom == "skirt"
        pose = scan_poses(0, index, "random", 1)[0]
        scan = make_scan(who, pose, n_near=0, n_box=0, n_surface=0)
        lo, hi = posed_body_bounds(who.betas, pose)
        v = scan["vertices"]
        assert np.minimum(v - lo, hi - v).min() > 0.1, index
        figure = subject_figure(who, pose)
        axes = [torch.arange(a, b, 0.02) for a, b in zip(v.min(0) - 0.05, v.max(0) + 0.05)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float()
        inside = grid[figure.sdf(grid) < 0].numpy()
        assert np.abs(inside.min(0) - v.min(0)).max() < 0.025, index
        assert np.abs(inside.max(0) - v.max(0)).max() < 0.025, index


def test_world_fingerprint_sees_code_not_its_documentation():
    import inspect

    source = inspect.getsource(cache)  # a real module of the world
    documented = source.replace('"""A hash of the world', '"""Another hash of the world', 1)
    reformatted = source.replace(
        "    h = hashlib.sha256()\n", "    h = (hashlib.sha256())  # x\n", 1
    )
    changed = source.replace("return h.hexdigest()[:16]", "return h.hexdigest()[:12]", 1)
    assert len({documented, reformatted, changed, source}) == 4  # each edit applied
    assert cache._code_only(documented) == cache._code_only(source)
    assert cache._code_only(reformatted) == cache._code_only(source)
    assert cache._code_only(changed) != cache._code_only(source)
    assert "render.py" in cache.PICTURES_ONLY and "scans.py" not in cache.PICTURES_ONLY


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_subjects"):
        scan_set(0)
    with pytest.raises(ValueError, match="motion"):
        scan_set(1, poses="moonwalk")
