"""Chapter 3's capstone check: the reference passes, typical mistakes fail with a useful message,
and the search built from chapter-2 functions agrees with the library's."""

import pytest
import torch

from course.checks import ch02
from course.checks.ch03 import (
    _capstone_problem,
    _library_loss,
    _library_search,
    check_posed_occupancy_loss,
)
from course.exercises import CheckFailed

bce = torch.nn.functional.binary_cross_entropy_with_logits


def loss(occupancy, weights, bones, posed, labels, search, largest, detach=False, empty=-50.0):
    candidates, valid = search(posed, bones, weights)
    candidates = candidates.detach() if detach else candidates
    values = occupancy(candidates.reshape(-1, 3)).view(valid.shape)
    logits = largest(values, valid, empty)
    return bce(logits, labels.to(logits.dtype))


def test_reference_passes():
    assert "match" in check_posed_occupancy_loss(loss)


@pytest.mark.parametrize(
    "wrong, words",
    [
        (lambda *a: loss(*a, detach=True), "implicit gradient"),
        (lambda *a: loss(*a, empty=-1e4), "-50"),
        (lambda *a: loss(*a[:6], lambda v, valid, e: v.amax(-1)), "valid candidates only"),
        (lambda *a: 2 * loss(*a), "expected"),
    ],
)
def test_mistakes_fail(wrong, words):
    with pytest.raises(CheckFailed, match=words):
        check_posed_occupancy_loss(wrong)


def test_search_from_chapter_2_matches_the_library():
    from avatarlib.snarf.search import (
        SNARF_SEED_BONES,
        blended_rows,
        inverse3,
        skin_rows,
        skinning_jacobian,
    )

    parts = ch02.REFERENCE

    def search(posed, bones, weights):  # the chapter's make_search, on the references
        B, N, _ = posed.shape
        K = len(SNARF_SEED_BONES)
        fn = lambda x, batch: weights(x)
        batch = torch.arange(B).repeat_interleave(N * K)
        target = posed[:, :, None].expand(-1, -1, K, -1).reshape(-1, 3)
        with torch.no_grad():
            x0 = parts["seeds"](posed, bones, SNARF_SEED_BONES).reshape(-1, 3)
            J0 = inverse3(blended_rows(weights(x0), bones, batch)[..., :3])
            g = lambda x, rows: skin_rows(x, fn, bones, batch[rows]) - target[rows]
            roots, valid = parts["solve_broyden"](g, x0, J0, 50, 1e-5)
        rows = valid.nonzero()[:, 0]
        x = roots[rows]
        J_inv = inverse3(skinning_jacobian(x, fn, bones, batch[rows]))
        attached = parts["implicit_root"](x, J_inv, skin_rows(x, fn, bones, batch[rows]))
        return roots.index_put((rows,), attached).view(B, N, K, 3), valid.view(B, N, K)

    occ, field, bones, posed, labels = _capstone_problem(0)
    got = loss(occ, field, bones, posed, labels, search, parts["max_over_candidates"])
    want = _library_loss(occ, field, bones, posed, labels, _library_search)
    assert abs(float(got) - float(want)) < 1e-5  # repeated roots differ within cvg_thresh
    params = list(field.parameters())
    for a, b in zip(torch.autograd.grad(got, params), torch.autograd.grad(want, params)):
        assert torch.allclose(a, b, atol=1e-5)
