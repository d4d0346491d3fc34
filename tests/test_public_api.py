"""The library's public names: ``avatarlib.__all__`` and the module map of the book's library
page (``book/pages/library.md``, which the README links to)."""

import pathlib
import pkgutil
import re

import avatarlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODULES = {m.name for m in pkgutil.iter_modules(avatarlib.__path__)}


def test_every_exported_name_exists_and_is_unique():
    assert len(set(avatarlib.__all__)) == len(avatarlib.__all__)
    missing = [name for name in avatarlib.__all__ if not hasattr(avatarlib, name)]
    assert not missing, missing


def test_no_export_hides_a_module():
    # ``from avatarlib import broyden`` must give the module whose functions the tests and
    # notebooks call as ``broyden.broyden``; ``lbs`` has always been the function
    hidden = [name for name in vars(avatarlib) if name in MODULES - {"lbs"}]
    hidden = [name for name in hidden if not hasattr(getattr(avatarlib, name), "__file__")]
    assert not hidden, f"names that hide the module of the same name: {hidden}"


def test_the_library_page_maps_every_module():
    text = (ROOT / "book" / "pages" / "library.md").read_text()
    section = text.split("\n## The module map\n", 1)[1].split("\n## ", 1)[0]
    mapped = set(re.findall(r"`([a-z_0-9]+)\.py`", section))
    assert mapped == MODULES - {"__init__"}, (MODULES - mapped, mapped - MODULES)
