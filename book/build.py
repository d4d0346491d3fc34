"""The course as a static web book: ``make book`` builds ``out/book/`` (open ``index.html``).

    .venv/bin/python book/build.py                 # every chapter, fast mode
    BOOK_FULL=1 .venv/bin/python book/build.py     # student mode (about 25 minutes)
    .venv/bin/python book/build.py --only ch01     # one chapter (and the other pages)

What it builds, from the repository's own sources:

- every chapter, executed from its solution file (``solutions/chNN_*.py``) by myst-nb, in fast
  mode unless ``BOOK_FULL=1``. Outputs are cached per mode in ``out/book_cache/``, so an
  unchanged chapter is not run again. Figures are inline;
- a landing page with the README's opening and picture and the chapter map (the students'
  page's chapter table);
- the guide pages, MyST markdown in ``book/pages/`` (``PAGES``, in the order of the toctree),
  which the README links to: the main job, students, instructors, the library file by file,
  your own data, a licensed SMPL, processes and GPUs, training, the world, development, the
  book itself;
- the API reference of ``avatarlib``, one page per module, from its docstrings (autodoc;
  napoleon reads the ``Args:``/``Returns:`` blocks);
- a page of people the main job generates, walking, as animated GLBs (:mod:`pipeline.glb`) in
  an offline 3D viewer.

Nothing is fetched when the pages are viewed. MathJax and ``@google/model-viewer`` (which
bundles three.js) come from the npm registry at build time. Each is pinned with its integrity
hash, downloaded once into the data cache (``$AVATAR_CACHE/npm/``, beside the world's data),
and copied into the site with its licence.
"""

from __future__ import annotations

import argparse
import ast
import base64
import hashlib
import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import time
import urllib.request
from pathlib import Path

from data_synth.cache import default_cache_dir

ROOT = Path(__file__).resolve().parent.parent
CONF = Path(__file__).resolve().parent
OUT = ROOT / "out" / "book"
CACHE = ROOT / "out" / "book_cache"
PAGES = ROOT / "book" / "pages"
IMAGES = ROOT / "book" / "images"
# the guide pages of book/pages/, in the order of the toctree (a page left out here is an error)
GUIDE = (
    "main-job",
    "students",
    "instructors",
    "library",
    "your-data",
    "smpl",
    "processes-and-gpus",
    "training",
    "world",
    "development",
    "the-book",
)
SKIPPED_MODULES = ("__init__", "_checks")
# npm package: version, integrity (sha512 of the tarball), {file or folder in it: under _static}
NPM = {
    "mathjax": (
        "3.2.2",
        "sha512-Bt+SSVU8eBG27zChVewOicYs7Xsdt40qm4+UpHyX7k0/O9NliPc+x77k1/FEsPsjKPZGJvtRZM1vO+geW0OhGw==",
        {
            "package/es5/tex-chtml.js": "mathjax/tex-chtml.js",
            "package/es5/output/chtml/fonts/woff-v2/": "mathjax/output/chtml/fonts/woff-v2/",
            "package/LICENSE": "mathjax/LICENSE",
        },
    ),
    "@google/model-viewer": (
        "4.4.0",
        "sha512-8z1SB5sPlzKoak5mdx/D31brBakPYm3Qi31EfAucHAUrtrHHCbabypkKvSwReYhUpPaxyJ46oT47uWE/hrs1Zw==",
        {
            "package/dist/model-viewer.min.js": "model-viewer/model-viewer.min.js",
            "package/LICENSE": "model-viewer/LICENSE",
        },
    ),
}
CSS = """\
.people { display: grid; grid-template-columns: repeat(auto-fill, minmax(260px, 1fr)); gap: 1em; }
.people model-viewer { width: 100%; height: 420px; background: #f4f4f4; border-radius: 6px; }
"""


def npm_tarball(name: str, version: str, integrity: str) -> bytes:
    """The package's tarball from the cache or the npm registry, checked against its hash."""
    # kept with the world's data, not in out/: a clean checkout (CI's) reuses the download
    path = Path(default_cache_dir()) / "npm" / f"{name.replace('/', '__')}-{version}.tgz"
    if not path.exists():
        url = f"https://registry.npmjs.org/{name}/-/{name.split('/')[-1]}-{version}.tgz"
        print(f"downloading {url}")
        with urllib.request.urlopen(url, timeout=120) as response:
            data = response.read()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.with_suffix(".part").write_bytes(data)
        path.with_suffix(".part").replace(path)
    data = path.read_bytes()
    algorithm, expected = integrity.split("-", 1)
    digest = base64.b64encode(hashlib.new(algorithm, data).digest()).decode()
    if digest != expected:
        path.unlink()
        raise RuntimeError(f"{name}@{version}: the tarball's {algorithm} is not the pinned one")
    return data


def copy_npm_assets(static: Path) -> None:
    """MathJax and model-viewer into the site's static folder."""
    for name, (version, integrity, files) in NPM.items():
        with tarfile.open(fileobj=io.BytesIO(npm_tarball(name, version, integrity))) as tar:
            for member in tar.getmembers():
                for source, target in files.items():
                    inside = member.name == source or (
                        source.endswith("/") and member.name.startswith(source)
                    )
                    if member.isfile() and inside:
                        to = (
                            static / target / member.name[len(source) :]
                            if source.endswith("/")
                            else static / target
                        )
                        to.parent.mkdir(parents=True, exist_ok=True)
                        to.write_bytes(tar.extractfile(member).read())


def favicon(path: Path) -> None:
    """A 32 x 32 stick figure: a head and a body."""
    from PIL import Image, ImageDraw

    icon = Image.new("RGBA", (32, 32), (0, 0, 0, 0))
    draw = ImageDraw.Draw(icon)
    draw.ellipse((11, 1, 21, 11), fill=(40, 90, 160, 255))
    limbs = [(16, 11, 16, 22), (16, 14, 7, 19), (16, 14, 25, 19)]  # trunk, arms
    limbs += [(16, 22, 9, 31), (16, 22, 23, 31)]  # legs
    for limb in limbs:
        draw.line(limb, fill=(40, 90, 160, 255), width=3)
    icon.save(path)


def chapter_map() -> list[tuple[str, str, str]]:
    """(number, chapter file stem, what it builds) from the students' page's chapter table."""
    rows = []
    for line in (PAGES / "students.md").read_text(encoding="utf-8").splitlines():
        match = re.match(r"^\| (\d) \| `(ch\d\d_\w+)` ([^|]+) \| ([^|]+) \|", line)
        if match:
            rows.append((match[1], match[2], f"{match[3].strip()}: {match[4].strip()}"))
    return rows


def index_page(chapters: list[str], people: bool) -> str:
    """The landing page: the README's opening (its picture included), the chapter map, the
    toctrees."""
    mode = "student mode" if full_mode() else "fast mode: small runs, too small for the trends"
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    opening = readme.split("\n## ", 1)[0].split("\n", 1)[1].strip()
    opening = opening.replace("](book/", "](")  # the README's links into book/, from the site
    lines = ["# Neural avatars from first principles", "", opening, "", "## The chapters", ""]
    lines += ["| | chapter | what you build and measure |", "|---|---|---|"]
    for number, stem, what in chapter_map():
        if stem in chapters:
            title = chapter_title(ROOT / "solutions" / f"{stem}.py")
            lines.append(f"| {number} | [{title}](chapters/{stem}) | {what} |")
    lines += [
        "",
        f"Each chapter is shown here completed and executed ({mode}).",
        "The exercises to fill in are the notebooks of `chapters/` in the repository.",
        "",
        "## The guide",
        "",
        *[f"- [{page_title(PAGES / f'{name}.md')}](pages/{name}.md)" for name in GUIDE],
        "",
        "```{toctree}",
        ":hidden:",
        ":caption: Chapters",
        "",
        *[f"chapters/{stem}" for stem in chapters],
        "```",
        "",
        "```{toctree}",
        ":hidden:",
        ":caption: Guide",
        "",
        *[f"pages/{name}" for name in GUIDE],
        "```",
        "",
        "```{toctree}",
        ":hidden:",
        ":caption: Reference",
        "",
        "api/index",
        *(["people"] if people else []),
        "```",
        "",
    ]
    return "\n".join(lines)


def page_title(path: Path) -> str:
    """A guide page's ``# `` heading."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    return path.stem


def guide_pages(stage: Path) -> None:
    """The guide pages of ``book/pages/`` and the README's images, into the staged sources."""
    found = sorted(path.stem for path in PAGES.glob("*.md"))
    if found != sorted(GUIDE):
        raise SystemExit(
            f"book/pages/ holds {found}, build.py's GUIDE lists {sorted(GUIDE)}: "
            "add the page to GUIDE (or remove it)"
        )
    shutil.copytree(PAGES, stage / "pages")
    shutil.copytree(IMAGES, stage / "images")


def chapter_title(path: Path) -> str:
    """The first ``# `` heading of a solution file's markdown (without "Chapter N:")."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("# # "):
            return re.sub(r"^Chapter \d+:\s*", "", line[4:].strip())
    return path.stem


def api_pages(folder: Path) -> list[str]:
    """One page per avatarlib module (subpackages' modules as ``snarf.search``) and an index
    with each module's summary, grouped as the package is; the modules' dotted names."""
    library = ROOT / "avatarlib"
    files = sorted(
        path
        for path in library.rglob("*.py")
        if path.stem not in SKIPPED_MODULES or (path.stem == "__init__" and path.parent != library)
    )
    # a subpackage's page is its __init__'s (the list of its modules)
    parts = [path.relative_to(library).with_suffix("").parts for path in files]
    modules = [".".join(p[:-1] if p[-1] == "__init__" else p) for p in parts]
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# The library: `avatarlib`", "", *main_objects(), "", "## Its modules", ""]
    lines += ["| module | what it holds |", "|---|---|"]
    for module, path in zip(modules, files):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        summary = (ast.get_docstring(tree) or "").strip().split("\n\n")[0].replace("\n", " ")
        lines.append(f"| [`avatarlib.{module}`]({module}.md) | {summary.replace('|', '/')} |")
        (folder / f"{module}.md").write_text(
            f"# `avatarlib.{module}`\n\n```{{eval-rst}}\n.. automodule:: avatarlib.{module}\n"
            "   :members:\n```\n",
            encoding="utf-8",
        )
    lines += ["", "```{toctree}", ":hidden:", "", *modules, "```", ""]
    (folder / "index.md").write_text("\n".join(lines), encoding="utf-8")
    return modules


def main_objects() -> list[str]:
    """A table of the main objects by system, as ``avatarlib``'s docstring lists them, each
    linked to its entry in the reference."""
    import avatarlib

    systems = {}  # system: its names, from lines "    system:  A, B," and their continuations
    for line in avatarlib.__doc__.splitlines():
        match = re.match(r"^ {4}([\w-]+):\s+(.+)$", line)
        if match:
            system, text = match[1], match[2]
            systems[system] = text
        elif systems and line.startswith(" " * 8) and line.strip():
            systems[system] += " " + line.strip()
    lines = ["## The main objects", "", "| system | objects |", "|---|---|"]
    for system, text in systems.items():
        names = [name.strip() for name in text.split(",") if name.strip()]
        links = [f"{{py:obj}}`{n} <{getattr(avatarlib, n).__module__}.{n}>`" for n in names]
        lines.append(f"| {system} | {', '.join(links)} |")
    return lines


def people_page(stage: Path) -> None:
    """The main job's people, walking, as animated GLBs in model-viewer (the job run once per
    checkpoint, code and mode, cached)."""
    from pipeline import coarse, glb, job

    avatars, frames, resolution = (4, 16, 128) if full_mode() else (2, 8, 64)
    # a new checkpoint, job or mesh writer runs the job again
    inputs = (coarse.CHECKPOINT, job.__file__, glb.__file__)
    stamp = "-".join(f"{os.path.getmtime(p):.0f}" for p in inputs)
    stamp += f"-{avatars}-{frames}-{resolution}"
    folder = CACHE / f"job_{stamp}"
    if not (folder / "gdna_job.json").exists():
        job.run(str(folder), avatars=avatars, frames=frames, resolution=resolution, progress=False)
    target = stage / "_static" / "people"
    target.mkdir(parents=True, exist_ok=True)
    viewers = []
    for i in range(avatars):
        shutil.copy(folder / "meshes" / f"avatar_{i}_walk.glb", target)
        viewers.append(
            f'<model-viewer src="_static/people/avatar_{i}_walk.glb" autoplay camera-controls '
            f'camera-orbit="30deg 80deg auto" shadow-intensity="1" interaction-prompt="none" '
            f'alt="new person {i + 1}, walking"></model-viewer>'
        )
    text = f"""# People the main job generates

New people sampled from the shipped gDNA coarse model (`checkpoints/gdna_coarse.pt`), each
meshed in canonical space by MISE ({resolution} cells a side) and walked for {frames} frames by
linear blend skinning with the skinning weights the model predicts: what `make run` writes to
`out/meshes/` (`avatar_<i>_walk.glb`). Drag to turn them, scroll to zoom.

```{{raw}} html
<script type="module" src="_static/model-viewer/model-viewer.min.js"></script>
<div class="people">
{chr(10).join(viewers)}
</div>
```

The viewer is Google's `model-viewer` {NPM["@google/model-viewer"][0]} (three.js inside),
bundled into the site (`_static/model-viewer/`, Apache-2.0). Each GLB holds the base mesh and
one morph target per frame (`pipeline/glb.py`).
"""
    (stage / "people.md").write_text(text, encoding="utf-8")


def full_mode() -> bool:
    """``BOOK_FULL=1``: the chapters in student mode."""
    return os.environ.get("BOOK_FULL", "0") not in ("", "0")


def stage_sources(only: list[str] | None, people: bool) -> tuple[Path, list[str]]:
    """The book's sources, in a fresh folder; the chapters included."""
    stage = CACHE / "src"
    shutil.rmtree(stage, ignore_errors=True)
    (stage / "chapters").mkdir(parents=True)
    chapters = []
    for path in sorted((ROOT / "solutions").glob("ch[0-9][0-9]_*.py")):
        if only and not any(path.stem.startswith(wanted) for wanted in only):
            continue
        shutil.copy(path, stage / "chapters" / path.name)
        chapters.append(path.stem)
    if only and not chapters:
        raise SystemExit(f"no chapter matches {only}")
    static = stage / "_static"
    copy_npm_assets(static)
    (static / "book.css").write_text(CSS, encoding="utf-8")
    favicon(static / "favicon.png")
    api_pages(stage / "api")
    guide_pages(stage)
    if people:
        people_page(stage)
    (stage / "index.md").write_text(index_page(chapters, people), encoding="utf-8")
    return stage, chapters


def build(only: list[str] | None = None, out: Path = OUT, people: bool = True) -> dict:
    """Stage the sources and run Sphinx; the build's summary (seconds, pages, warnings)."""
    start = time.perf_counter()
    stage, chapters = stage_sources(only, people)
    mode = "full" if full_mode() else "fast"
    env = dict(
        os.environ,
        BOOK_STAGE=str(stage),
        BOOK_EXECUTION_CACHE=str(CACHE / f"execution_{mode}"),
        AVATAR_FAST="0" if full_mode() else "1",
        TQDM_DISABLE="1",  # progress bars would be widgets, whose scripts come from a CDN
    )
    env.pop("MPLBACKEND", None)  # the kernels' inline backend draws the figures
    shutil.rmtree(out, ignore_errors=True)
    log = CACHE / "sphinx.log"
    command = [sys.executable, "-m", "sphinx", "-b", "html", "-q", "-c", str(CONF)]
    command += ["-w", str(log), str(stage), str(out)]
    done = subprocess.run(command, env=env, cwd=ROOT)
    if done.returncode:
        raise SystemExit(f"sphinx failed ({done.returncode}); its warnings are in {log}")
    pages = sorted(out.rglob("*.html"))
    warnings = [line for line in log.read_text().splitlines() if "WARNING" in line]
    summary = {
        "seconds": round(time.perf_counter() - start, 1),
        "pages": len(pages),
        "chapters": chapters,
        "warnings": len(warnings),
        "mode": mode,
    }
    print(
        f"built {out / 'index.html'}: {len(pages)} pages, {len(chapters)} chapters ({mode} "
        f"mode), {len(warnings)} warnings (in {log}), {summary['seconds']:.0f} s"
    )
    return summary


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", metavar="CHAPTER", help="e.g. ch01 ch03")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--no-people", action="store_true", help="leave out the 3D page")
    args = parser.parse_args(argv)
    build(args.only, args.out, not args.no_people)


if __name__ == "__main__":
    main()
