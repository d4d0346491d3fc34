"""The built book in a real browser: headless Chromium, driven through the DevTools protocol.

    .venv/bin/python book/browser_check.py [out/book]

The site is served on 127.0.0.1 (a GLB cannot be fetched from ``file://``). Then, for every
page:

- it loads with no console error, no uncaught exception, and no request that failed or
  answered 400 or more;
- it makes no request outside the site (nothing is fetched when a page is viewed);
- every image has a non-zero natural size;
- every internal link reaches a file of the site.

Every guide page of ``book/pages/`` is among the pages checked (built, and linked from the
landing page's toctree).

On the API page the main objects are listed (``SnarfSearch``, ``FastSnarf``, ``CoarseModel``,
``AG3D``, ...). On the 3D page every viewer has loaded its model and draws a figure (its
screenshot differs from its background). The figure moves: two screenshots a second apart
differ (on a loaded machine, which draws few frames, up to ten seconds apart). A screenshot
of the first chapter page and of the first guide page goes to ``<book>/screenshots/``.

Prints one line per page and a summary; exits 1 when a check fails. Needs Chromium (Debian's
``chromium``; ``make book-deps`` installs it).
"""

from __future__ import annotations

import base64
import functools
import http.server
import io
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import websocket
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
MAIN_OBJECTS = ("SnarfSearch", "FastSnarf", "CoarseModel", "AG3D", "NormalField", "lbs")
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",  # WebGL on the CPU, for the 3D viewer
    "--window-size=1280,1600",
    "--remote-debugging-port=0",
]


def chromium() -> str:
    """The Chromium executable; SystemExit saying how to install it when there is none."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("no Chromium found: run `make book-deps` (Debian's chromium package)")


class Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # the checks report failures themselves
        pass


def serve(folder: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    """A server of ``folder`` on a free port of 127.0.0.1, in a thread; (server, base URL)."""
    server = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder))
    )
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


class Page:
    """One browser tab over the DevTools protocol: commands, and the events it collected."""

    def __init__(self, port: int):
        request = urllib.request.Request(f"http://127.0.0.1:{port}/json/new", method="PUT")
        with urllib.request.urlopen(request, timeout=30) as response:
            target = json.load(response)
        self.ws = websocket.create_connection(target["webSocketDebuggerUrl"], timeout=60)
        self.next_id, self.events = 0, []
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable")

    def send(self, method: str, **params) -> dict:
        """Send a command and wait for its answer (events met on the way are kept)."""
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def wait_for(self, method: str, seconds: float = 60) -> None:
        """Read events until ``method`` arrives (or ``seconds`` pass)."""
        if any(event.get("method") == method for event in self.events):
            return
        self.ws.settimeout(seconds)
        end = time.time() + seconds
        while time.time() < end:
            message = json.loads(self.ws.recv())
            self.events.append(message)
            if message.get("method") == method:
                return
        raise TimeoutError(f"no {method} within {seconds} s")

    def evaluate(self, expression: str, wait: bool = False):
        """The value of a JavaScript expression in the page (``wait``: await a promise)."""
        result = self.send(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=wait
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:60]}...: {result['exceptionDetails']['text']}")
        return result["result"].get("value")

    def open(self, url: str) -> None:
        self.events = []
        self.send("Page.navigate", url=url)
        self.wait_for("Page.loadEventFired")

    def screenshot(self, clip: dict | None = None) -> np.ndarray:
        """(H, W, 3) uint8 of the viewport, or of ``clip`` (x, y, width, height in CSS px)."""
        params = {"format": "png"}
        if clip:
            params["clip"] = dict(clip, scale=1)
        data = base64.b64decode(self.send("Page.captureScreenshot", **params)["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def problems(self, base: str) -> list[str]:
        """Console errors, exceptions, failed or refused requests, requests outside the site."""
        found, urls = [], {}
        for event in self.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.exceptionThrown":
                found.append(f"exception: {params['exceptionDetails'].get('text')}")
            elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
                found.append(f"console error: {params['args'][0].get('value', '')}"[:200])
            elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                found.append(f"log error: {params['entry']['text']}"[:200])
            elif method == "Network.requestWillBeSent":
                url = params["request"]["url"]
                urls[params["requestId"]] = url
                if not url.startswith((base, "data:", "blob:", "about:")):
                    found.append(f"a request outside the site: {url}")
            elif method == "Network.responseReceived" and params["response"]["status"] >= 400:
                found.append(f"HTTP {params['response']['status']}: {params['response']['url']}")
            elif method == "Network.loadingFailed" and not params.get("canceled"):
                url = urls.get(params["requestId"], "?")
                found.append(f"failed to load {url}: {params.get('errorText')}")
        return found


def internal_links(page: Page, base: str) -> list[str]:
    """The page's links into the site whose files do not exist."""
    hrefs = page.evaluate("Array.from(document.querySelectorAll('a[href]')).map(a => a.href)")
    missing = []
    for href in sorted(set(hrefs)):
        url = href.split("#")[0]
        if url.startswith(base):
            try:
                urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=10)
            except urllib.error.HTTPError as error:
                missing.append(f"{error.code}: {url}")
    return missing


def check_viewers(page: Page) -> list[str]:
    """Every model-viewer loaded, draws a figure, and moves."""
    loaded = page.evaluate(
        """Promise.all(Array.from(document.querySelectorAll('model-viewer')).map(v =>
            v.loaded ? true : new Promise(done => {
                v.addEventListener('load', () => done(true));
                v.addEventListener('error', () => done(false));
                setTimeout(() => done(false), 60000);
            })))""",
        wait=True,
    )
    if not loaded:
        return ["no model-viewer on the page"]
    problems = [f"viewer {i} did not load its model" for i, ok in enumerate(loaded) if not ok]
    page.evaluate("document.querySelector('model-viewer').scrollIntoView()")
    box = page.evaluate(
        "(r => ({x: r.x, y: r.y, width: r.width, height: r.height}))"
        "(document.querySelector('model-viewer').getBoundingClientRect())"
    )
    time.sleep(1.0)
    first = page.screenshot(box)
    clock = "document.querySelector('model-viewer').currentTime"
    start = page.evaluate(clock)
    background = np.median(first[:4].reshape(-1, 3), 0)
    figure = (np.abs(first.astype(int) - background).sum(-1) > 30).mean()
    # a second apart; on a loaded machine the browser may draw few frames, so up to 10 tries
    begun = time.perf_counter()
    for _ in range(10):
        time.sleep(1.0)
        later = page.screenshot(box)
        moved = (np.abs(first.astype(int) - later.astype(int)).sum(-1) > 30).mean()
        if moved >= 0.001:
            break
    seconds, played = time.perf_counter() - begun, page.evaluate(clock) - start
    print(
        f"  3D viewer: figure covers {figure:.1%} of it, {moved:.2%} changed after {seconds:.0f} s "
        f"(its animation played {played:.1f} s)"
    )
    if figure < 0.01:
        problems.append(f"the viewer draws nothing: {figure:.2%} of it differs from its background")
    if moved < 0.001:
        problems.append(
            f"the viewer does not move: {moved:.3%} changed in {seconds:.0f} s, its animation "
            f"played {played:.1f} s"
        )
    return problems


def check_book(book: Path) -> dict:
    """Every page of ``book`` checked (see the module's docstring); the findings."""
    pages = sorted(path.relative_to(book).as_posix() for path in book.rglob("*.html"))
    pages = [p for p in pages if not p.startswith(("_static/", "_sources/", "screenshots/"))]
    server, base = serve(book)
    profile = tempfile.mkdtemp(prefix="book-chromium-")
    browser = subprocess.Popen(
        [chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
        stderr=subprocess.PIPE,
        text=True,
    )
    report = {"pages": {}, "failed": []}
    guide = sorted(f"pages/{path.stem}.html" for path in (ROOT / "book" / "pages").glob("*.md"))
    report["failed"] += [
        f"{name}: the guide page was not built" for name in guide if name not in pages
    ]
    try:
        port = None
        for line in browser.stderr:  # "DevTools listening on ws://127.0.0.1:PORT/devtools/..."
            if "DevTools listening on" in line:
                port = int(urllib.parse.urlparse(line.split()[-1]).port)
                break
        if port is None:
            raise SystemExit("Chromium started without its DevTools port")
        threading.Thread(target=browser.stderr.read, daemon=True).start()  # drain it
        page = Page(port)
        for name in pages:
            page.open(base + name)
            if name == "people.html":
                time.sleep(1.0)
            problems = page.problems(base)
            images = page.evaluate(
                "Array.from(document.images).map(i => [i.getAttribute('src'), i.naturalWidth])"
            )
            problems += [f"image {src} has no size" for src, width in images if not width]
            problems += [f"broken link {link}" for link in internal_links(page, base)]
            if name == "api/index.html":
                text = page.evaluate("document.body.innerText")
                problems += [f"{o} not listed" for o in MAIN_OBJECTS if o not in text]
            if name == "people.html":
                problems += check_viewers(page)
                (book / "screenshots").mkdir(exist_ok=True)
                Image.fromarray(page.screenshot()).save(book / "screenshots" / "people.png")
            if name.startswith("chapters/") and "screenshot" not in report:
                (book / "screenshots").mkdir(exist_ok=True)
                shot = book / "screenshots" / f"{Path(name).stem}.png"
                Image.fromarray(page.screenshot()).save(shot)
                report["screenshot"] = str(shot)
            if name.startswith("pages/") and "guide_screenshot" not in report:
                (book / "screenshots").mkdir(exist_ok=True)
                shot = book / "screenshots" / f"{Path(name).stem}.png"
                Image.fromarray(page.screenshot()).save(shot)
                report["guide_screenshot"] = str(shot)
            report["pages"][name] = {"images": len(images), "problems": problems}
            status = "ok" if not problems else f"{len(problems)} problems"
            print(f"{name}: {len(images)} images, {status}")
            for problem in problems:
                print(f"  {problem}")
                report["failed"].append(f"{name}: {problem}")
    finally:
        browser.terminate()
        browser.wait(timeout=30)
        server.shutdown()
        shutil.rmtree(profile, ignore_errors=True)
    return report


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    book = Path(argv[0]) if argv else ROOT / "out" / "book"
    if not (book / "index.html").exists():
        raise SystemExit(f"no book at {book}: run `make book` first")
    start = time.perf_counter()
    report = check_book(book)
    (book / "browser_check.json").write_text(json.dumps(report, indent=1) + "\n")
    seconds = time.perf_counter() - start
    print(
        f"{len(report['pages'])} pages checked in {seconds:.0f} s: "
        f"{len(report['failed'])} problems; screenshots {report.get('screenshot')}, "
        f"{report.get('guide_screenshot')}"
    )
    return 1 if report["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
