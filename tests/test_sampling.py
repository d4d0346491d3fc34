"""Training points against their definitions (statistics of the offsets and of the box), and
short runs of the avatar trainer for both models, including a resume from a checkpoint."""

import types

import pytest
import torch

from avatarlib.snarf.avatar import PoseOccupancy, Recipe, SnarfAvatar, train_avatar
from avatarlib.snarf.occupancy import OccupancyNetwork
from avatarlib.snarf.sampling import box_points, near_surface_points, sample_scans, training_points
from avatarlib.snarf.skinning_field import SkinningField
from data_synth.skeleton import PARENTS, REST_JOINTS


def test_near_surface_offsets_are_gaussian():
    g = torch.Generator().manual_seed(0)
    surface = torch.tensor([[0.5, -0.2, 1.0]])
    x = near_surface_points(surface, 40000, 0.02, g)
    torch.testing.assert_close(x.mean(0), surface[0], atol=1e-3, rtol=0)
    torch.testing.assert_close(x.std(0), torch.full((3,), 0.02), atol=5e-4, rtol=0)


def test_box_points_fill_the_box():
    bounds = torch.tensor([[-1.0, 0.0, 2.0], [1.0, 0.5, 3.0]])
    x = box_points(bounds, 40000, torch.Generator().manual_seed(1))
    assert ((x >= bounds[0]) & (x <= bounds[1])).all()
    torch.testing.assert_close(x.std(0), (bounds[1] - bounds[0]) / 12**0.5, atol=5e-3, rtol=0)
    assert training_points(torch.zeros(3, 3), bounds, 800).shape == (900, 3)


def test_sample_scans_keeps_points_and_labels_together():
    T, P, Q = 3, 50, 20
    near = torch.randn(T, P, 3)
    box = torch.randn(T, Q, 3)
    label = lambda x: x[..., 0] > 0  # (a label each point carries)
    points, inside = sample_scans(near, label(near), box, label(box), torch.tensor([2, 0]), 16)
    assert points.shape == (2, 18, 3) and inside.shape == (2, 18)
    assert torch.equal(inside, label(points))
    assert all((near[2] == p).all(-1).any() for p in points[0, :16])  # from scan 2's points
    with pytest.raises(ValueError, match="near_inside"):
        sample_scans(near, label(near)[:, :10], box, label(box), torch.tensor([0]), 4)


def _scans(T=3):
    g = torch.Generator().manual_seed(2)
    near, box = 0.3 * torch.randn(T, 64, 3, generator=g), torch.randn(T, 16, 3, generator=g)
    inside = lambda x: x.norm(dim=-1) < 0.3
    return types.SimpleNamespace(
        near=near,
        near_inside=inside(near),
        box=box,
        box_inside=inside(box),
        bones=torch.eye(4).repeat(T, 24, 1, 1),
        poses=torch.zeros(T, 24, 3),
    )


def test_train_avatar_runs_and_resumes(tmp_path):
    def run(steps):
        torch.manual_seed(0)
        model = SnarfAvatar(
            PARENTS,
            OccupancyNetwork(width=16, depth=2, skips=()),
            SkinningField(parents=PARENTS.tolist(), width=16, depth=2),
        )
        recipe = Recipe(steps=steps, batch=2, points=16, warmup=2, bootstrap_steps=1)
        history = train_avatar(
            model,
            _scans(),
            recipe,
            torch.tensor(REST_JOINTS).float(),
            checkpoint=str(tmp_path / f"run{steps}.pt"),
            progress=False,
        )
        return model, history

    model, history = run(3)
    assert [h["step"] for h in history] == list(range(5))
    assert "bce" not in history[0] and "bce" in history[2] and "joint_weights" in history[4]
    again, _ = run(3)  # resumes from the finished checkpoint
    for a, b in zip(model.parameters(), again.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="joints"):
        train_avatar(model, _scans(), Recipe(steps=1), progress=False)


def test_pose_conditioned_baseline_trains_without_bootstrapping():
    torch.manual_seed(0)
    baseline = PoseOccupancy(width=16, depth=2, skips=())
    history = train_avatar(baseline, _scans(), Recipe(steps=3, batch=2, points=16), progress=False)
    assert len(history) == 3 and all(set(h) == {"step", "loss", "bce"} for h in history)
    with pytest.raises(ValueError, match="poses"):
        baseline(torch.zeros(1, 5, 3), torch.zeros(1, 23, 3))
