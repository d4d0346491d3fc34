"""Chapter 7's capstone check: its reference gradient is the true one, and the chain rule of
``drop_duplicates`` is the library's."""

import torch

from avatarlib.snarf.search import Correspondences, unique_candidates
from course.checks import ch07


def test_reference_gradient_matches_finite_differences():
    posed, bones, weights, lo, hi, seeds, loss_fn = ch07.capstone_problem()
    loss, (d_bones, d_weights), kept, _ = ch07._capstone_reference(
        posed, bones, weights, lo, hi, seeds, loss_fn
    )
    assert kept > loss  # the problem has duplicates that the loss must not count twice

    def value(b, w):
        return float(ch07._capstone_reference(posed, b, w, lo, hi, seeds, loss_fn)[0])

    eps = 1e-6
    for index in [(0, 0, 0, 0), (0, 1, 0, 3), (0, 2, 1, 2)]:
        step = torch.zeros_like(bones)
        step[index] = eps
        fd = (value(bones + step, weights) - value(bones - step, weights)) / (2 * eps)
        assert abs(fd - float(d_bones[index])) < 1e-6 * max(1.0, abs(fd))
    for index in [(0, 1, 2, 3), (1, 2, 3, 3)]:
        step = torch.zeros_like(weights)
        step[index] = eps
        fd = (value(bones, weights + step) - value(bones, weights - step)) / (2 * eps)
        assert abs(fd - float(d_weights[index])) < 1e-6 * max(1.0, abs(fd))


def test_chain_of_duplicates_follows_the_library():
    points = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    points[0, 0, 1, 0], points[0, 0, 2, 0] = 0.7e-4, 1.4e-4  # A ~ B ~ C, A far from C
    valid = torch.ones(1, 1, 3, dtype=torch.bool)
    kept = unique_candidates(Correspondences(points, valid, torch.zeros(1, 1, 3)), 1e-4).valid
    assert kept.tolist() == [[[True, False, False]]]
