"""Every shipped checkpoint loads into the library as it is laid out now: the files hold state
dicts, so a module that moves (the library's subpackages) must not strand one."""

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.name for p in (ROOT / "checkpoints").glob("*.pt"))


def _load(name: str):
    from pipeline import ag3d, coarse, detail, feature_net

    path = str(ROOT / "checkpoints" / name)
    if name == "gdna_coarse.pt":
        return coarse.load(path)
    if name.startswith("gdna_detail"):
        return detail.load(path)
    if name.startswith("ag3d"):
        return ag3d.load("no_normal" if "no_normal" in name else "normal", path)
    if name == "feature_net.pt":
        return feature_net.load(path)
    raise AssertionError(f"{name}: a shipped checkpoint no test loads; add its loader here")


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_checkpoint_loads(name):
    model, *rest = _load(name)
    assert model is not None and all(part is not None for part in rest)


def test_the_shipped_checkpoints_are_the_known_ones():
    assert len(SHIPPED) >= 8, SHIPPED  # coarse, four detail, two AG3D, the feature network
