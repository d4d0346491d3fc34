"""The measurement helpers of ``python -m pipeline ag3d-measure``, on cases worked by hand."""

from __future__ import annotations

import pytest
import torch

from pipeline.ag3d_measure import _paired_bootstrap, border, goals


def test_border_is_one_for_white_and_counts_a_drawn_frame():
    white = torch.ones(2, 3, 8, 8)
    assert border(white) == pytest.approx(1.0)
    framed = white.clone()
    framed[..., 0, :] = framed[..., -1, :] = framed[..., :, 0] = framed[..., :, -1] = 0
    # the outermost 2 pixels: 64 - 16 = 48 of them, 28 on the black frame
    assert border(framed) == pytest.approx(20 / 48)


def test_front_minus_back_is_zero_for_the_same_sets_and_signed_otherwise():
    g = torch.Generator().manual_seed(0)
    a, ref = torch.randn(40, 3, generator=g), torch.randn(60, 3, generator=g)
    same = _paired_bootstrap((a, ref), (a, ref), draws=20)
    assert same == {"mean": 0.0, "p05": 0.0, "p95": 0.0}
    worse_back = _paired_bootstrap((a, ref), (a + 2, ref), draws=50)
    assert worse_back["p95"] < 0  # the back 2 away in every feature: about -12 every draw
    assert worse_back["mean"] == pytest.approx(-12, abs=2)


def _report(**changes) -> dict:
    """A measurement that meets every goal by a margin, with ``changes`` (row -> value) to
    the entries named ``key__row``."""
    report = {
        "fd": {
            "images": {"untrained": 200.0, "ag3d": 80.0, "ag3d_no_normal": 100.0},
            "normals": {"untrained": 50.0, "ag3d": 30.0, "ag3d_no_normal": 60.0},
        },
        "attributes": {
            "untrained": 0.5,
            "ag3d": 0.2,
            "ag3d_no_normal": 0.25,
            "skirt_share": {"training": 0.3, "ag3d": 0.25},
            "long_hair_share": {"training": 0.4, "ag3d": 0.45},
        },
        "border": {"ag3d": 0.99},
    }
    for key, value in changes.items():
        *path, row = key.split("__")
        table = report
        for part in path:
            table = table[part]
        table[row] = value
    return report


@pytest.mark.parametrize(
    "change, goal",
    [
        ({"fd__images__ag3d": 101.0}, "images: FD at most half"),
        ({"fd__normals__ag3d": 50.0}, "normal maps: FD below"),
        ({"attributes__ag3d": 0.26}, "attributes: TV"),
        ({"attributes__skirt_share__ag3d": 0.0}, "skirts"),
        ({"attributes__long_hair_share__ag3d": 0.55}, "long hair"),
        ({"fd__normals__ag3d_no_normal": 29.0}, "the normal discriminators lower"),
        ({"fd__images__ag3d_no_normal": 72.0}, "... and cost at most 10%"),
        ({"border__ag3d": 0.97}, "no border frame"),
    ],
)
def test_goals_fail_one_at_a_time(change, goal):
    assert all(g["met"] for g in goals(_report()).values())
    judged = goals(_report(**change))
    failed = [name for name, g in judged.items() if not g["met"]]
    assert len(failed) == 1 and failed[0].startswith(goal), failed


@pytest.mark.slow
def test_reconstruct_fits_one_person_and_reads_the_fit():
    """Twenty steps of the direct fit lower its L1 error (measured: by 3.6% in 25 steps,
    and to 0.080 from 0.137 in 400); the reading names a garment per view; a person outside the
    training set is refused."""
    from pipeline.ag3d import SUBJECTS, VIEWS
    from pipeline.ag3d_reconstruct import reconstruct

    fit = reconstruct(0, steps=20, log=None)
    assert fit["loss"][-1] < 0.98 * fit["loss"][0], fit["loss"]
    assert fit["rgb"].shape == fit["real"].shape == (VIEWS, 3, 64, 64)
    assert len(fit["bottom"]["fit"]) == len(fit["bottom"]["real"]) == VIEWS
    with pytest.raises(ValueError, match="training person"):
        reconstruct(SUBJECTS, steps=1)


def test_alignment_reads_a_one_pixel_shift_and_nothing_on_the_same_maps():
    from avatarlib.normals import BACKGROUND
    from pipeline.ag3d_arms import alignment

    maps = torch.full((4, 3, 16, 16), BACKGROUND)
    maps[:, :, 3:13, 6:10] = 0.0  # a figure 10 px tall, 4 px wide
    same = alignment(maps, maps)
    assert same == {"mean_mask_iou": 1.0, "centroid_px": [0.0, 0.0], "height_px": 0.0}
    shifted = alignment(torch.roll(maps, 1, -1), maps)  # one pixel to the right
    assert shifted["centroid_px"] == [1.0, 0.0] and shifted["height_px"] == 0.0
    assert shifted["mean_mask_iou"] == pytest.approx(3 / 5)  # 30 of 50 pixels shared


def test_first_views_keeps_each_persons_first_pictures():
    from avatarlib.ag3d.training import ImageData
    from pipeline.ag3d_arms import first_views

    n = torch.arange(6.0)  # 2 people x 3 views, subject-major
    data = ImageData(*(n.clone() for _ in ImageData._fields))
    assert first_views(data, 2, 3).rgb.tolist() == [0.0, 1.0, 3.0, 4.0]
