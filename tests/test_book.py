"""The book: one chapter, the API reference and the 3D page built in fast mode, then checked
in headless Chromium (``book/browser_check.py``: no console errors, figures with a size, no
broken internal link, no request outside the site, the main objects listed, a 3D viewer that
draws and moves).

Without Chromium the browser test is skipped, unless ``BOOK_BROWSER_REQUIRED=1`` (CI sets it,
after ``make book-deps`` installed it)."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def book(tmp_path_factory):
    out = tmp_path_factory.mktemp("book") / "site"
    done = subprocess.run(
        [sys.executable, str(ROOT / "book" / "build.py"), "--only", "ch01", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=1800,
        env=dict(os.environ, BOOK_FULL="0"),
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return out, done.stdout


@pytest.mark.slow
def test_the_book_has_the_chapter_its_figures_the_api_and_the_people(book):
    out, stdout = book
    assert re.search(r"built .*: \d+ pages, 1 chapters \(fast mode\)", stdout), stdout
    chapter = (out / "chapters" / "ch01_lbs.html").read_text(encoding="utf-8")
    figures = re.findall(r'<img [^>]*src="\.\./_images/[^"]+\.(png|gif)"', chapter)
    assert figures.count("png") >= 4 and "gif" in figures  # its 4 figures and the walk, inline
    assert "Rodrigues" in chapter and "Traceback" not in chapter
    api = (out / "api" / "index.html").read_text(encoding="utf-8")
    for name in ("SnarfSearch", "FastSnarf", "CoarseModel", "AG3D"):
        assert name in api, name
    assert "py class" in (out / "api" / "snarf.search.html").read_text(encoding="utf-8")
    people = (out / "people.html").read_text(encoding="utf-8")
    assert (
        people.count("<model-viewer") >= 2 and (out / "_static/people/avatar_0_walk.glb").exists()
    )
    assert (out / "_static/model-viewer/model-viewer.min.js").stat().st_size > 100_000
    assert (out / "_static/mathjax/tex-chtml.js").exists()
    pages = [p.read_text(encoding="utf-8") for p in out.rglob("*.html")]
    loads = [
        m for p in pages for m in re.findall(r'(?:src|href)="(https?://[^"]+\.(?:js|css))"', p)
    ]
    assert loads == []  # no script or style from outside the site


@pytest.mark.slow
def test_the_book_in_a_browser(book):
    out, _ = book
    if not shutil.which("chromium") and os.environ.get("BOOK_BROWSER_REQUIRED") != "1":
        pytest.skip("no Chromium (make book-deps installs it)")
    done = subprocess.run(
        [sys.executable, str(ROOT / "book" / "browser_check.py"), str(out)],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "3D viewer: figure covers" in done.stdout
    assert (out / "screenshots" / "ch01_lbs.png").stat().st_size > 10_000
