"""Sphinx's configuration of the course's book. ``book/build.py`` stages the sources (chapters,
API pages, the 3D page, the static files) in ``BOOK_STAGE`` and runs Sphinx with this folder as
its configuration folder; see that file."""

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGE = Path(os.environ["BOOK_STAGE"])
sys.path.insert(0, str(ROOT))

project = "Neural avatars from first principles"
author = "the course's authors"
html_title = "Neural avatars from first principles"

extensions = ["myst_nb", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax"]
exclude_patterns = ["_static", "**/.ipynb_checkpoints", "**/out"]

# the chapters are the jupytext percent files of solutions/, executed once and cached
nb_custom_formats = {".py": ["jupytext.reads", {"fmt": "py:percent"}]}
nb_execution_mode = "cache"
nb_execution_cache_path = os.environ["BOOK_EXECUTION_CACHE"]
nb_execution_timeout = 1800  # seconds per cell (student mode trains for minutes)
nb_execution_raise_on_error = True  # a chapter that fails fails the book
nb_merge_streams = True
nb_ipywidgets_js = {}  # no widget scripts from a CDN (progress bars are off in the book)
myst_enable_extensions = ["dollarmath", "amsmath", "html_image"]
myst_heading_anchors = 3

# everything the pages load is in the site: MathJax and model-viewer come from book/build.py
html_theme = "sphinx_book_theme"
html_static_path = [str(STAGE / "_static")]
html_css_files = ["book.css"]
mathjax_path = "mathjax/tex-chtml.js"
html_theme_options = {"show_toc_level": 2, "use_download_button": False}
html_context = {"default_mode": "light"}  # a first visit has no stored mode to read
html_favicon = str(STAGE / "_static" / "favicon.png")  # else browsers ask for /favicon.ico
html_show_sourcelink = False

autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
napoleon_numpy_docstring = False


# The library's docstrings are plain text for the terminal: equations in indented blocks and
# norms written |x|. Read as reStructuredText, the blocks would be quotes and the bars
# substitutions: the blocks become literal blocks, the bars plain bars.
_LITERAL = re.compile(r"(``.*?``)")


def _escape_bars(line: str) -> str:
    parts = _LITERAL.split(line)
    return "".join(p if p.startswith("``") else p.replace("|", r"\|") for p in parts)


def plain_text_docstring(app, what, name, obj, options, lines):
    out, literal = [], False
    for i, line in enumerate(lines):
        indented = line.startswith((" ", "\t")) and line.strip()
        after_blank = i > 0 and not lines[i - 1].strip()
        before = out[-2] if len(out) > 1 else ""
        if indented and after_blank and not literal and not before.rstrip().endswith("::"):
            margin = before[: len(before) - len(before.lstrip())]  # e.g. inside a list item
            out[-1:] = [margin + "::", ""]  # the blank line before the block, made "::" + blank
            literal = True
        elif line.strip() and not line.startswith((" ", "\t")):
            literal = False
        out.append(line if literal else _escape_bars(line))
    lines[:] = out


def setup(app):
    app.connect("autodoc-process-docstring", plain_text_docstring, priority=400)
