"""The single-subject SNARF avatar, its bootstrapping targets and the training loop, checked
against analytic cases: a rigid field (one bone owns everything, so the posed occupancy is the
canonical one moved back by that bone), hand-built targets on a three-joint chain, constant
networks whose losses have closed forms, and an interrupted-and-resumed run against an
uninterrupted one."""

import numpy as np
import pytest
import torch
from torch import nn

from avatarlib import axis_angle_to_matrix
from avatarlib.snarf.avatar import (
    EMPTY_LOGIT,
    SnarfAvatar,
    bone_points,
    bootstrap_losses,
    joint_weight_targets,
)
from avatarlib.snarf.occupancy import OccupancyNetwork, occupancy_loss
from avatarlib.snarf.skinning_field import SkinningField
from avatarlib.training import cosine_schedule, fit
from data_synth.skeleton import PARENTS

CHAIN = [-1, 0, 1]


class OneBone(nn.Module):
    """Weights one-hot on ``bone`` everywhere (plus a parameter, so it is a module to train)."""

    def __init__(self, bone, J=24):
        super().__init__()
        self.bone, self.J = bone, J
        self.bias = nn.Parameter(torch.zeros(()))

    def forward(self, x):
        return nn.functional.one_hot(torch.full((len(x),), self.bone), self.J).to(x) + 0 * self.bias


def rigid_bones(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(4).repeat(B, 24, 1, 1)
    A[..., :3, :3] = axis_angle_to_matrix(0.5 * torch.randn(B, 24, 3, generator=g))
    A[..., :3, 3] = 0.2 * torch.randn(B, 24, 3, generator=g)
    return A


def test_rigid_field_moves_occupancy_back_by_its_bone():
    torch.manual_seed(0)
    occupancy = OccupancyNetwork(frequencies=2, width=32, depth=3, skips=())
    model = SnarfAvatar(PARENTS, occupancy, OneBone(4))
    bones = rigid_bones()
    posed = torch.randn(2, 50, 3)
    with torch.no_grad():
        out = model(posed, bones, aggregate="hard")
        back = (
            torch.einsum("bij,bnj->bni", torch.linalg.inv(bones[:, 4])[:, :3, :3], posed)
            + torch.linalg.inv(bones[:, 4])[:, None, :3, 3]
        )
        want = occupancy(back.reshape(-1, 3)).view(2, 50)
    assert out.correspondences.valid.any(-1).all()  # seeds far from the root may diverge
    np.testing.assert_allclose(out.logits, want, atol=1e-4)
    # every valid candidate carries its own logit, the invalid ones none
    assert (out.candidates[out.correspondences.valid] > EMPTY_LOGIT).all()


def test_pose_conditioned_occupancy_sees_each_scans_pose():
    torch.manual_seed(5)
    occupancy = OccupancyNetwork(
        frequencies=2, width=32, depth=3, skips=(), cond_features=4, geometric_init=False
    )
    model = SnarfAvatar(PARENTS, occupancy, OneBone(4))
    bones, posed = rigid_bones(), torch.randn(2, 40, 3)
    poses = torch.randn(2, 24, 3)
    with torch.no_grad():
        out = model(posed, bones, "hard", poses=poses)
        inv = torch.linalg.inv(bones[:, 4])
        back = torch.einsum("bij,bnj->bni", inv[:, :3, :3], posed) + inv[:, None, :3, 3]
        # the code is a linear map of theta[1:] / pi, the global orientation left out
        code = model.pose_embedding(poses[:, 1:].reshape(2, -1) / np.pi)
        want = torch.stack([occupancy(back[b], code[b].expand(40, -1)) for b in range(2)])
        swapped = model(posed, bones, "hard", poses=poses.flip(0)).logits
    np.testing.assert_allclose(out.logits, want, atol=1e-4)
    assert (swapped - out.logits).abs().max() > 1e-3  # each scan has its own pose
    np.testing.assert_allclose(model.canonical(back[0], poses[:1]).detach(), want[0], atol=1e-4)
    out = model(posed, bones, poses=poses)
    occupancy_loss(out.logits, posed[..., 0] > 0).backward()
    assert model.pose_embedding.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="pose-conditioned; pass the poses"):
        model(posed, bones)


def test_soft_blend_of_identical_candidates_is_the_candidate():
    torch.manual_seed(1)
    occupancy = OccupancyNetwork(frequencies=0, width=16, depth=2, skips=())
    model = SnarfAvatar(PARENTS, occupancy, OneBone(0))
    bones, posed = rigid_bones(1, 3), torch.randn(1, 20, 3)
    with torch.no_grad():
        hard, soft = model(posed, bones, "hard").logits, model(posed, bones, "soft").logits
    np.testing.assert_allclose(soft, hard, atol=1e-4)


def test_training_loss_reaches_the_skinning_field():
    torch.manual_seed(2)
    model = SnarfAvatar(
        PARENTS,
        OccupancyNetwork(frequencies=0, width=16, depth=2, skips=()),
        SkinningField(parents=PARENTS.tolist(), width=16, depth=2),
    )
    posed = 0.3 * torch.randn(1, 30, 3)
    out = model(posed, rigid_bones(1, 4))
    occupancy_loss(out.logits, posed[..., 0] > 0).backward()
    grads = [p.grad for p in model.skinning.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0
    with torch.no_grad():
        assert not model(posed, rigid_bones(1, 4)).logits.requires_grad


def test_avatar_checks_its_inputs():
    model = SnarfAvatar(PARENTS, OccupancyNetwork(width=16, depth=2, skips=()))
    with pytest.raises(ValueError, match=r"bones: expected shape \(B=1, 24, 4, 4\)"):
        model(torch.zeros(1, 5, 3), torch.eye(4).repeat(1, 23, 1, 1))
    with pytest.raises(ValueError, match="aggregate"):
        model(torch.zeros(1, 5, 3), torch.eye(4).repeat(1, 24, 1, 1), aggregate="mean")


def test_joint_weight_targets_on_a_chain():
    joints = torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]])
    points, targets = joint_weight_targets(joints, CHAIN)
    np.testing.assert_array_equal(points, torch.cat([joints, joints[1:]]))
    np.testing.assert_array_equal(targets, [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0]])
    points, targets = joint_weight_targets(torch.randn(24, 3), PARENTS)
    assert points.shape == (47, 3) and (targets.sum(-1) == 1).all()


def test_bone_points_lie_on_the_bones():
    joints = torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 1, 2]])
    p = bone_points(joints, CHAIN, per_bone=100, generator=torch.Generator().manual_seed(0))
    assert p.shape == (200, 3)
    first, second = p[:100], p[100:]
    assert (first[:, [0, 2]] == 0).all() and (first[:, 1] >= 0).all() and (first[:, 1] <= 1).all()
    assert (second[:, 0] == 0).all() and (second[:, 1] == 1).all()
    assert first[:, 1].std() > 0.2  # spread along the bone, not clumped


def test_bootstrap_losses_of_constant_networks():
    class Constant(nn.Module):
        def __init__(self, value):
            super().__init__()
            self.value = value

        def forward(self, x):
            return torch.full((len(x),), self.value)

    class Uniform(nn.Module):
        def forward(self, x):
            return torch.full((len(x), 3), 1 / 3)

    model = SnarfAvatar(CHAIN, Constant(0.7), Uniform())
    joints = torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]])
    losses = bootstrap_losses(model, joints)
    assert losses["bone_occupancy"].item() == pytest.approx(np.log1p(np.exp(-0.7)), rel=1e-6)
    # |one-hot - 1/3|^2 = (2/3)^2 + 2 (1/3)^2 = 2/3 at every target point
    assert losses["joint_weights"].item() == pytest.approx(2 / 3, rel=1e-6)


def _tiny_run(steps, checkpoint, stop=None):
    torch.manual_seed(0)
    net = nn.Linear(3, 1)
    opt = torch.optim.Adam(net.parameters(), 1e-2)
    sched = cosine_schedule(opt, 20, warmup=3)

    def loss_fn(step):
        x = torch.randn(16, 3)
        return ((net(x)[:, 0] - x.sum(-1)) ** 2).mean(), {"lr": sched.get_last_lr()[0]}

    history = fit(
        net, opt, loss_fn, stop or steps, sched, checkpoint=checkpoint, every=4, progress=False
    )
    return net, history


def test_fit_resumes_exactly(tmp_path):
    straight, h1 = _tiny_run(20, None)
    _tiny_run(20, str(tmp_path / "run.pt"), stop=9)  # interrupted after 9 steps (saved at 8)
    resumed, h2 = _tiny_run(20, str(tmp_path / "run.pt"))
    assert len(h2) == 20 and [h["step"] for h in h2] == list(range(20))
    for a, b in zip(straight.parameters(), resumed.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert h1[-1]["loss"] == h2[-1]["loss"]


def test_fit_stops_on_a_non_finite_loss():
    net = nn.Linear(1, 1)
    opt = torch.optim.SGD(net.parameters(), 0.1)
    with pytest.raises(FloatingPointError, match="step 0"):
        fit(
            net,
            opt,
            lambda step: (torch.tensor(float("nan"), requires_grad=True), {}),
            3,
            progress=False,
        )


def test_cosine_schedule_warms_up_and_decays():
    opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = cosine_schedule(opt, 10, warmup=2, final=0.1)
    rates = []
    for _ in range(10):
        rates.append(sched.get_last_lr()[0])
        opt.step()
        sched.step()
    assert rates[0] == pytest.approx(0.5) and rates[1] == pytest.approx(1.0)
    assert rates == sorted(rates[:2]) + sorted(rates[2:], reverse=True)
    assert rates[-1] > 0.1 and rates[-1] < 0.2


def test_fit_refuses_a_checkpoint_of_another_run(tmp_path):
    net = nn.Linear(1, 1)
    opt = torch.optim.SGD(net.parameters(), 0.1)
    loss_fn = lambda step: (net(torch.ones(1)).sum(), {})
    fit(net, opt, loss_fn, 2, checkpoint=str(tmp_path / "a.pt"), progress=False, config={"lr": 1})
    with pytest.raises(ValueError, match="another run"):
        fit(
            net,
            opt,
            loss_fn,
            2,
            checkpoint=str(tmp_path / "a.pt"),
            progress=False,
            config={"lr": 2},
        )
