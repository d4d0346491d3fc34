"""The library's public names: ``avatarlib.__all__`` and the module map of the book's library
page (``book/pages/library.md``, which the README links to)."""

import importlib
import pathlib
import pkgutil
import re

import pytest

import avatarlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ["avatarlib"] + [
    m.name for m in pkgutil.walk_packages(avatarlib.__path__, "avatarlib.") if m.ispkg
]
# every module file, as its path under avatarlib/ ("snarf/search.py")
FILES = {
    m.name.removeprefix("avatarlib.").replace(".", "/") + ".py"
    for m in pkgutil.walk_packages(avatarlib.__path__, "avatarlib.")
    if not m.ispkg
}


def test_every_exported_name_exists_and_is_unique():
    assert len(set(avatarlib.__all__)) == len(avatarlib.__all__)
    missing = [name for name in avatarlib.__all__ if not hasattr(avatarlib, name)]
    assert not missing, missing


def test_the_systems_are_subpackages():
    assert {"avatarlib.body", "avatarlib.snarf", "avatarlib.fast_snarf", "avatarlib.gdna"} < set(
        PACKAGES
    )
    assert "avatarlib.ag3d" in PACKAGES


@pytest.mark.parametrize("package", PACKAGES)
def test_no_name_of_a_package_hides_one_of_its_modules(package):
    # ``from avatarlib.snarf import broyden`` must give the module whose functions the tests
    # and notebooks call as ``broyden.broyden``, never the function
    package = importlib.import_module(package)
    modules = {m.name for m in pkgutil.iter_modules(package.__path__)}
    hidden = [
        name
        for name in modules & set(vars(package))
        if not hasattr(getattr(package, name), "__file__")
    ]
    assert not hidden, f"{package.__name__}: names that hide its module of the name: {hidden}"


def test_a_subpackage_reexports_nothing():
    for name in PACKAGES[1:]:
        package = importlib.import_module(name)
        public = [k for k, v in vars(package).items() if not k.startswith("_")]
        modules = [k for k in public if getattr(vars(package)[k], "__file__", None)]
        assert sorted(public) == sorted(modules), f"{name} re-exports {set(public) - set(modules)}"


def test_the_library_page_maps_every_module():
    text = (ROOT / "book" / "pages" / "library.md").read_text()
    section = text.split("\n## The module map\n", 1)[1].split("\n## ", 1)[0]
    mapped = set(re.findall(r"`([a-z_0-9/]+\.py)`", section)) - {"tests/test_public_api.py"}
    assert mapped == FILES - {"__init__.py"}, (FILES - mapped, mapped - FILES)
