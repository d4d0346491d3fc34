"""The supervised feature network (avatarlib.supervised_features) and the world's network built
on it (pipeline.feature_net): it learns labels it is given, reads them back in their units, and
the world's labels agree with the pictures they describe."""

from __future__ import annotations

import pytest
import torch

from avatarlib.frechet import frechet_distance
from avatarlib.supervised_features import SupervisedFeatureNet

HEADS = {"shape": ("class", 2), "place": ("value", 2)}


def squares(n: int, seed: int = 0):
    """n 16 x 16 images, each a red or a green 5 x 5 square on black at a random place: the
    class is its colour, the value its centre (pixels)."""
    g = torch.Generator().manual_seed(seed)
    shape = torch.randint(2, (n,), generator=g)
    place = torch.randint(3, 13, (n, 2), generator=g)
    images = torch.full((n, 3, 16, 16), -1.0)
    for i in range(n):
        y, x = place[i].tolist()
        images[i, shape[i], y - 2 : y + 3, x - 2 : x + 3] = 1
    return images, {"shape": shape, "place": place.float()}


def test_the_network_learns_a_class_and_a_place_it_is_shown():
    torch.manual_seed(0)
    images, labels = squares(512)
    net = SupervisedFeatureNet(HEADS, channels=(8, 16, 16, 16), features=16)
    net.standardise(labels)
    optimiser = torch.optim.Adam(net.parameters(), 3e-3)
    for _ in range(200):
        i = torch.randint(512, (32,))
        loss, _ = net.loss(images[i], {k: v[i] for k, v in labels.items()})
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    test, truth = squares(256, seed=1)
    got = net.eval().attributes(test)
    assert (got["shape"] == truth["shape"]).float().mean() > 0.9  # chance: about 0.5
    # in pixels, against 2.9 for always guessing the mean place
    assert (got["place"] - truth["place"]).abs().mean() < 1.0


def test_attributes_are_in_the_labels_units_and_features_feed_the_frechet_distance():
    net = SupervisedFeatureNet(HEADS, channels=(8, 8, 8, 8), features=4).eval()
    labels = {"shape": torch.tensor([0, 1, 1]), "place": torch.tensor([[2.0, 4], [4, 8], [6, 12]])}
    net.standardise(labels)
    for p in net.heads.parameters():
        torch.nn.init.zeros_(p)
    got = net.attributes(torch.rand(5, 3, 16, 16))
    # a head that answers 0 (standardised) answers the training mean in the labels' units
    assert torch.allclose(got["place"], torch.tensor([[4.0, 8.0]]).expand(5, 2))
    assert got["shape"].tolist() == [0] * 5  # equal logits: the first class
    f = net.embed_all(torch.rand(6, 3, 20, 20))
    assert f.shape == (6, 4) and frechet_distance(f, f) == pytest.approx(0, abs=1e-6)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: SupervisedFeatureNet({"a": ("ordinal", 2)}), "heads\\['a'\\]"),
        (lambda: SupervisedFeatureNet({"a": ("class", 0)}), "heads\\['a'\\]"),
        (lambda: SupervisedFeatureNet(HEADS).features(torch.zeros(1, 1, 32, 32)), "images"),
        (lambda: SupervisedFeatureNet(HEADS).features(torch.zeros(1, 3, 8, 8)), "H, W >= 16"),
        (
            lambda: SupervisedFeatureNet(HEADS, channels=(4,) * 5).features(
                torch.zeros(1, 3, 16, 16)
            ),
            "H, W >= 32",
        ),
        (lambda: SupervisedFeatureNet(HEADS).features(torch.zeros(1, 3, 32, 32).double()), "dtype"),
    ],
)
def test_bad_inputs_are_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_attribute_tv_is_zero_for_equal_shares_and_one_for_disjoint_ones():
    from pipeline.feature_net import attribute_tv

    a = {"bottom": [1.0, 0.0, 0.0], "long_hair": [0.5, 0.5]}
    b = {"bottom": [0.0, 0.0, 1.0], "long_hair": [0.5, 0.5]}
    assert attribute_tv(a, a) == 0
    assert attribute_tv(a, b) == pytest.approx(0.5)  # (1 + 0) / 2 attributes
    assert attribute_tv({"x": [0.2, 0.8]}, {"x": [0.6, 0.4]}) == pytest.approx(0.4)


def test_the_worlds_labels_describe_its_pictures():
    """Independent of the network: the projected joints fall on the figure, the azimuth is the
    camera's, the classes are the identity's."""
    from data_synth.identity import BOTTOMS
    from data_synth.scans import subject
    from pipeline.feature_net import collection

    data = collection(4, 0)
    labels = data["labels"]
    masks = (data["images"] < 0.98).any(1)  # (N, 64, 64) figure pixels
    joints = labels["joints"].view(-1, 24, 2)
    pixel = ((joints + 1) / 2 * 64).long().clamp(0, 63)  # x right, y down
    on = masks[torch.arange(len(masks))[:, None], pixel[..., 1], pixel[..., 0]]
    assert on[:, [0, 3, 6, 9, 12, 15]].float().mean() > 0.9  # the spine and head joints
    assert torch.allclose(labels["azimuth"].norm(dim=1), torch.ones(len(masks)))
    for n, i in enumerate(range(0, 16, 4)):
        assert BOTTOMS[labels["bottom"][i]] == subject(0, n).bottom
        assert labels["long_hair"][i] == subject(0, n).long_hair


def test_the_worlds_labels_describe_its_scans_normal_maps():
    """gDNA's maps: the projected joints fall on the figure (with rows running up instead,
    fewer than half did), the azimuths go round the 18 views, the garments are the identity's."""
    from data_synth.identity import BOTTOMS
    from data_synth.scans import subject
    from pipeline.feature_net import scan_collection

    data = scan_collection(2, 0)
    labels, maps = data["labels"], data["scan_normals"]
    masks = (maps != 1).any(1)  # (36, 128, 128)
    joints = labels["joints"].view(-1, 24, 2)
    pixel = ((joints + 1) / 2 * 128).long().clamp(0, 127)
    on = masks[torch.arange(len(masks))[:, None], pixel[..., 1], pixel[..., 0]]
    assert on.float().mean() > 0.95
    turn = torch.atan2(labels["azimuth"][:18, 1], labels["azimuth"][:18, 0])
    assert torch.allclose(turn.diff().remainder(2 * torch.pi), torch.full((17,), torch.pi / 9))
    assert [BOTTOMS[k] for k in labels["bottom"][::18]] == [subject(0, i).bottom for i in (0, 1)]


def test_the_shipped_network_reads_held_out_people():
    """The shipped checkpoint on 8 people it never saw: the bottom garment and the camera
    (the table the training wrote says the same for 64 people)."""
    from pipeline import ag3d, feature_net

    nets, table = feature_net.load()
    held = feature_net.collection(8, ag3d.HELD_OUT[0])
    got = nets["images"].attributes(feature_net.network_input("images", held["images"]))
    truth = held["labels"]
    assert (got["bottom"] == truth["bottom"]).float().mean() >= 0.75
    cos = (got["azimuth"] * truth["azimuth"]).sum(1) / got["azimuth"].norm(dim=1)
    assert cos.median() > 0.9  # within about 25 degrees
    assert table["images"]["bottom"]["accuracy"] > table["images"]["bottom"]["chance"]


def test_the_shipped_scans_network_reads_held_out_people():
    """gDNA's maps of 2 people it never saw (36 maps): their bottom garment and the view."""
    from pipeline import feature_net

    nets, table = feature_net.load()
    held = feature_net.scan_collection(2, feature_net.SCAN_HELD_OUT[1])
    got = nets["scan_normals"].attributes(held["scan_normals"])
    truth = held["labels"]
    assert (got["bottom"] == truth["bottom"]).float().mean() >= 0.75
    cos = (got["azimuth"] * truth["azimuth"]).sum(1) / got["azimuth"].norm(dim=1)
    assert cos.median() > 0.9
    assert table["scan_normals"]["bottom"]["accuracy"] > table["scan_normals"]["bottom"]["chance"]


def test_the_sanity_rows_change_what_they_say():
    """The colours go round the four varying parts, the re-dressed person wears trousers and
    nothing else changes, a silhouette is one colour inside and the background outside."""
    from data_synth.identity import PARTS
    from data_synth.scans import subject
    from pipeline.metric_sanity import _restyle, silhouettes

    person = subject(0, 3)
    turned = _restyle(person, "colours_permuted")
    colour = lambda p, k: p.colours[PARTS.index(k)]
    assert colour(turned, "skin") == colour(person, "top")
    assert colour(turned, "top") == colour(person, "bottom")
    assert colour(turned, "bottom") == colour(person, "hair")
    assert colour(turned, "hair") == colour(person, "skin")
    assert colour(turned, "eyes") == colour(person, "eyes")
    dressed = _restyle(person, "all_trousers")
    assert dressed.bottom == "trousers" and dressed.colours == person.colours
    assert dressed.sleeve == person.sleeve and dressed.betas == person.betas
    pictures = torch.ones(2, 3, 16, 16)
    pictures[:, :, 4:12, 6:10] = torch.rand(2, 3, 8, 4)
    flat = silhouettes(pictures, "images")
    inside = flat[:, :, 4:12, 6:10]
    assert torch.allclose(inside, inside[:1, :, :1, :1].expand_as(inside))
    assert torch.equal(flat[:, :, :4], pictures[:, :, :4])


@pytest.mark.slow
def test_the_worlds_metric_puts_changed_pictures_above_real_ones():
    """16 held-out people (16 pictures each) against 64 training people (4 each), as they are
    and blurred or reduced to silhouettes: the changed pictures score well above the real ones
    (measured: 35, 78 and 87). With 64 held-out people against 256, the sanity table
    (``python -m pipeline feature-net-sanity``) has the numbers for every row."""
    import kornia

    from pipeline import ag3d, feature_net
    from pipeline.metric_sanity import silhouettes

    held = feature_net.collection(16, ag3d.HELD_OUT[0], views=16)["images"]
    others = feature_net.collection(64, 0)["images"]
    fd = lambda x: feature_net.frechet("images", x, others)
    floor = fd(held)
    assert fd(kornia.filters.gaussian_blur2d(held, (5, 5), (1.0, 1.0))) > 1.6 * floor
    assert fd(silhouettes(held, "images")) > 1.6 * floor


def test_training_some_networks_refuses_to_keep_others_whose_heads_changed(tmp_path, monkeypatch):
    from pipeline import feature_net

    changed = dict(feature_net.HEADS)
    changed["images"] = {**changed["images"], "new_head": ("class", 3)}
    monkeypatch.setattr(feature_net, "HEADS", changed)
    with pytest.raises(ValueError, match=r"the heads of \['images'\] are not HEADS'"):
        feature_net.train(work=str(tmp_path), kinds=("normals",))
