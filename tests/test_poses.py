import numpy as np
import pytest

from data_synth.poses import MOTIONS, joint_limits, motion, sample_poses


def test_samples_within_joint_limits(rng):
    poses = sample_poses(rng, 500, spread=1.0)
    lim = joint_limits()
    assert poses.shape == (500, 24, 3)
    assert (poses[:, 1:] >= lim[1:, :, 0] - 1e-12).all()
    assert (poses[:, 1:] <= lim[1:, :, 1] + 1e-12).all()
    assert np.all(poses[:, 0] == 0)
    assert sample_poses(rng, 3, spread=0.0).any() == False  # noqa: E712  zero spread: rest pose


def test_mirrored_limits():
    lim = joint_limits()
    from data_synth.skeleton import JOINT

    left, right = lim[JOINT["left_elbow"]], lim[JOINT["right_elbow"]]
    np.testing.assert_array_equal(right[1], -left[1][::-1])


@pytest.mark.parametrize("name", sorted(MOTIONS))
def test_motions_loop(name):
    poses = motion(name, 16)
    assert poses.shape == (16, 24, 3) and np.abs(poses).max() > 0.2
    np.testing.assert_allclose(MOTIONS[name](1.0), MOTIONS[name](0.0), atol=1e-9)


def test_unknown_motion():
    with pytest.raises(ValueError, match="expected one of"):
        motion("moonwalk", 4)
