"""Chapter 6's capstone check: its own renderer (the hints' reference) agrees with the
library's ``render_rays``, and the check passes it and fails its typical mistakes."""

import pytest
import torch

from course.checks import ch06
from course.exercises import CheckFailed


def _as_student(**switch):
    def render(*args):  # the student's signature: the reference's arguments, then parts
        return ch06._capstone_reference(*args[:-1], parts=args[-1], **switch)

    return render


def test_reference_passes():
    assert "two-pass" in ch06.check_capstone(_as_student())


@pytest.mark.parametrize(
    "switch, word",
    [({"blur": False}, "blurs"), ({"reorder": False}, "gather"), ({"white": False}, "white")],
)
def test_mistakes_are_named(switch, word):
    with pytest.raises(CheckFailed, match=word):
        ch06.check_capstone(_as_student(**switch))


def test_misses_are_empty_and_white():
    problem = ch06._capstone_problem()
    colour, opacity, depth = ch06._capstone_reference(*problem, torch.Generator().manual_seed(0))
    near, far, hit = ch06._library_ray_bounds(*problem[3:7])
    assert (~hit).sum() >= 1 and hit.sum() >= 10
    assert torch.allclose(opacity[~hit], torch.zeros(1, dtype=opacity.dtype))
    assert torch.allclose(colour[~hit], torch.ones(1, dtype=colour.dtype))
    assert (opacity[hit] > 0.1).all()
