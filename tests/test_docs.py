"""The documentation site: built in strict mode, then loaded in headless Chromium from a local server.

``test_site_builds_and_renders`` runs ``mkdocs build --strict`` into ``site/`` (or checks the site named by
``JAXSPECTRAL_DOCS_SITE``, already built by ``make docs``) and :func:`check_site` asserts, in a real browser, that
the quickstart, the ``eigsh`` API entry (signature and parameters) and a rendered notebook (its images and its
interactive plotly view) appear, that no page has a broken internal link or a failed request or script, and saves
screenshots into ``site/_screenshots/``. The notebook it renders is executed by the test itself, with its headline
assertions (tests/test_notebooks.py leaves it out): one execution serves both checks.
``test_check_fails_on_a_broken_site`` shows the check is not blind: on a small fixture site with one thing broken
per page it reports each, and passes once they are mended.
"""

from __future__ import annotations

import contextlib
import functools
import html.parser
import http.server
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import unquote, urljoin, urlsplit

import pytest

from .conftest import in_ci

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-dev-shm-usage", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]
#: (page, what it must show) of the key pages
QUICKSTART, EIGSH_PAGE, NOTEBOOK = "quickstart/", "api/eigensolvers/", "notebooks/functional_maps/"


def _chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        msg = "Chromium is not installed (Debian package chromium; .ci/run installs it)"
        if in_ci():
            pytest.fail(f"{msg}: in CI the browser check must run", pytrace=False)
        pytest.skip(msg)
    return path


# -- static link check -----------------------------------------------------------------------------------------------


class _Links(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str]] = []  # (tag, url)
        self.ids: set[str] = set()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        for key in ("id", "name"):
            if a.get(key):
                self.ids.add(a[key])
        url = a.get("href") if tag in ("a", "link") else a.get("src") if tag in ("img", "script") else None
        if url:
            self.refs.append((tag, url))


def _target_file(site: Path, path: str) -> Path:
    p = site / unquote(path).lstrip("/")
    return p / "index.html" if path.endswith("/") or p.is_dir() else p


def broken_links(site: Path) -> list[str]:
    """Internal links, images, scripts and stylesheets of every page that point at no file, and ``#anchors``
    that name no element of their page."""
    pages = {p.relative_to(site).as_posix(): p for p in site.rglob("*.html") if p.name != "404.html"}
    parsed: dict[str, _Links] = {}
    for rel, p in pages.items():
        parser = _Links()
        parser.feed(p.read_text(encoding="utf-8", errors="replace"))
        parsed[rel] = parser
    problems = []
    for rel, parser in parsed.items():
        base = "/" + rel
        for tag, url in parser.refs:
            parts = urlsplit(url)
            if parts.scheme or url.startswith("//") or url.startswith(("data:", "mailto:", "javascript:")):
                continue
            absolute = urljoin(base, url)
            target_path = urlsplit(absolute).path
            target = _target_file(site, target_path)
            if not target.is_file():
                problems.append(f"{rel}: broken link {url!r} ({tag}): no {target.relative_to(site)}")
                continue
            frag = unquote(parts.fragment)
            if frag and tag == "a" and target.suffix == ".html":
                key = target.relative_to(site).as_posix()
                if key in parsed and frag not in parsed[key].ids:
                    problems.append(f"{rel}: broken anchor {url!r}: no id {frag!r} in {key}")
    return problems


# -- the browser check -----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def serve(site: Path) -> Iterator[str]:
    """Serve ``site`` on an ephemeral localhost port; yields the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's name
        pass


def check_site(site: Path, screenshots: Path | None = None, chromium: str | None = None) -> list[str]:
    """Load the built site in headless Chromium and return what is wrong (empty when all is well).

    Parameters
    ----------
    site : Path
        The built site (``mkdocs build`` output).
    screenshots : Path, optional
        Where to save screenshots of the quickstart, the ``eigsh`` entry and the notebook page.
    chromium : str, optional
        Browser executable; default the system Chromium.

    Returns
    -------
    list of str
        One line per problem.
    """
    from playwright.sync_api import sync_playwright

    problems = broken_links(site)
    pages = sorted(p.relative_to(site).parent.as_posix() + "/" for p in site.rglob("index.html"))
    pages = ["" if p == "./" else p for p in pages]
    if screenshots is not None:
        screenshots.mkdir(parents=True, exist_ok=True)
    with serve(site) as base, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium or _chromium(), headless=True, args=CHROMIUM_ARGS)
        context = browser.new_context(viewport={"width": 1280, "height": 900})
        page = context.new_page()
        failed: list[str] = []
        errors: list[str] = []
        page.on("requestfailed", lambda r: failed.append(f"{r.url} ({r.failure})"))
        page.on("response", lambda r: failed.append(f"{r.url} (HTTP {r.status})") if r.status >= 400 else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        for rel in pages:  # every page loads, with no failed request and no script error
            failed.clear()
            errors.clear()
            response = page.goto(base + rel, wait_until="load")
            if response is None or response.status != 200:
                problems.append(f"{rel or '/'}: HTTP {None if response is None else response.status}")
            # net::ERR_ABORTED: a request the next navigation cancelled (the search index loading in the background)
            problems += [f"{rel or '/'}: failed request {f}" for f in failed
                         if f.startswith(base) and "ERR_ABORTED" not in f]
            problems += [f"{rel or '/'}: script error {e}" for e in errors]
            if rel == QUICKSTART:
                problems += _check_quickstart(page, screenshots)
            elif rel == EIGSH_PAGE:
                problems += _check_eigsh(page, screenshots)
            elif rel == NOTEBOOK:
                problems += _check_notebook(page, screenshots)
        for rel in (QUICKSTART, EIGSH_PAGE, NOTEBOOK):
            if rel not in pages:
                problems.append(f"{rel}: page missing")
        browser.close()
    return problems


def _check_quickstart(page, screenshots: Path | None) -> list[str]:
    out = []
    h1 = page.locator("article h1").first
    if not h1.count() or "Quickstart" not in h1.inner_text():
        out.append(f"{QUICKSTART}: no 'Quickstart' heading")
    code = " ".join(page.locator("article pre code").all_inner_texts())
    for needle in ("js.laplacian(", "js.eigsh(", "jax.grad("):
        if needle not in code:
            out.append(f"{QUICKSTART}: code blocks lack {needle!r}")
    if screenshots is not None:
        page.screenshot(path=str(screenshots / "quickstart.png"), full_page=True)
    return out


def _check_eigsh(page, screenshots: Path | None) -> list[str]:
    out = []
    heading = page.locator('[id="jaxspectral.eigsh"]')
    if not heading.count() or not heading.first.is_visible():
        return [f"{EIGSH_PAGE}: no visible 'jaxspectral.eigsh' entry"]
    entry = heading.first.locator("xpath=..")  # the object's <div class="doc doc-object">
    signature = entry.locator(".doc-signature")
    sig = signature.first.inner_text() if signature.count() else ""
    if "eigsh(" not in sig:
        out.append(f"{EIGSH_PAGE}: the eigsh entry shows no signature")
    for name in ("stiffness", "mass", "k", "method", "vjp"):
        if name not in sig:
            out.append(f"{EIGSH_PAGE}: the eigsh signature lacks {name!r}")
    rows = entry.locator(".doc-contents").first.locator("tr.doc-section-item").all_inner_texts()
    documented = {r.split()[0] for r in rows if r.split()}
    for name in ("stiffness", "k", "method"):
        if name not in documented:
            out.append(f"{EIGSH_PAGE}: the eigsh parameters table lacks {name!r}")
    if screenshots is not None:
        heading.first.scroll_into_view_if_needed()
        entry.screenshot(path=str(screenshots / "api_eigsh.png"))
    return out


def _check_notebook(page, screenshots: Path | None) -> list[str]:
    out = []
    images = page.evaluate("""() => Array.from(document.querySelectorAll('article img, .jupyter-wrapper img'))
        .filter(i => i.src.startsWith('data:image'))
        .map(i => ({ok: i.complete && i.naturalWidth > 0, w: i.naturalWidth}))""")
    if len(images) < 5:
        out.append(f"{NOTEBOOK}: {len(images)} output images, expected the notebook's figures (>= 5)")
    bad = sum(not i["ok"] for i in images)
    if bad:
        out.append(f"{NOTEBOOK}: {bad} output images do not render")
    plots = page.locator(".js-plotly-plot")
    if not plots.count():
        out.append(f"{NOTEBOOK}: no interactive (plotly) view")
    else:
        plot = plots.first
        plot.scroll_into_view_if_needed()
        deadline = time.monotonic() + 20
        while plot.locator("canvas").count() == 0 and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        if plot.locator("canvas").count() == 0:
            out.append(f"{NOTEBOOK}: the plotly view drew no WebGL canvas")
        n_traces = page.evaluate("() => document.querySelector('.js-plotly-plot').data?.length ?? 0")
        if n_traces != 2:
            out.append(f"{NOTEBOOK}: the colour-transfer view has {n_traces} surfaces, expected 2")
        if screenshots is not None:
            page.wait_for_timeout(500)
            plot.screenshot(path=str(screenshots / "notebook_functional_maps_view.png"))
    if screenshots is not None:
        page.evaluate("() => window.scrollTo(0, 0)")
        page.screenshot(path=str(screenshots / "notebook_functional_maps.png"))
    return out


# -- tests -----------------------------------------------------------------------------------------------------------


def _build(site: Path, executed: Path) -> float:
    env = {**os.environ, "JAXSPECTRAL_NB_QUICK": os.environ.get("JAXSPECTRAL_NB_QUICK", "1"),
           "OPENBLAS_NUM_THREADS": "1", "NO_MKDOCS_2_WARNING": "1",
           # the notebook whose rendering is checked was executed by the test (executed/ holds it): it renders as it
           # is; the others render without outputs (tests/test_notebooks.py executes them)
           "JAXSPECTRAL_DOCS_EXECUTE": NOTEBOOK.split("/")[1], "JAXSPECTRAL_DOCS_EXECUTED": str(executed)}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-8000:]
    return time.perf_counter() - t0


def test_site_builds_and_renders(oracle, monkeypatch, tmp_path):
    """The notebook page checked here is also the execution test of its notebook (``RUN_BY_THE_DOCS_TEST`` of
    tests/test_notebooks.py): it runs in quick mode with its headline assertions first (wherever nbclient is
    installed), then the site is built around that executed notebook, so it is executed once, not twice."""
    from .test_notebooks import NOTEBOOK_DIR, RUN_BY_THE_DOCS_TEST, run_notebook

    name = NOTEBOOK.split("/")[1] + ".ipynb"
    assert name in RUN_BY_THE_DOCS_TEST
    nb = run_notebook(NOTEBOOK_DIR / name, monkeypatch, oracle, mpl_backend="module://matplotlib_inline.backend_inline")
    oracle("mkdocs")
    oracle("playwright")
    chromium = _chromium()
    given = os.environ.get("JAXSPECTRAL_DOCS_SITE")
    site = Path(given) if given else ROOT / "site"
    if not given:
        executed = tmp_path / "notebooks"
        executed.mkdir()
        oracle("nbformat").write(nb, executed / name)
        _build(site, executed)
    assert (site / "index.html").is_file(), f"no built site at {site}"
    shots = site / "_screenshots"
    problems = check_site(site, shots, chromium)
    assert not problems, "\n".join(problems)
    for name in ("quickstart.png", "api_eigsh.png", "notebook_functional_maps.png"):
        assert (shots / name).stat().st_size > 10_000, name


_PAGE = """<!doctype html><html><head><title>{title}</title></head><body><article>{body}</article></body></html>"""
_PNG = ("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8DwHwAFBQIAX8jx0gAAAABJRU5ErkJggg==")


def _fixture_site(root: Path, broken: bool) -> Path:
    """A small site with the key pages; ``broken``: one fault per page (a dead link, a missing signature, a
    notebook whose images do not decode)."""
    pages = {
        "index.html": '<h1>Home</h1><a href="quickstart/">Quickstart</a> <a href="api/eigensolvers/#jaxspectral.eigsh">'
                      "eigsh</a>" + (' <a href="guides/missing/">a page that is not there</a>' if broken else ""),
        "quickstart/index.html": "<h1>Quickstart</h1><pre><code>C, M = js.laplacian(mesh)\nevals, evecs = js.eigsh(C, "
                                 "M, k=10)\ng = jax.grad(loss)(v)</code></pre>",
        "api/eigensolvers/index.html": '<div class="doc doc-object"><h2 id="jaxspectral.eigsh">eigsh</h2>'
                                       + ("" if broken else '<div class="doc-signature"><pre><code>eigsh(stiffness, '
                                          'mass, k, method="auto", *, vjp="exact")</code></pre></div>')
                                       + '<div class="doc-contents"><table><tr class="doc-section-item"><td>stiffness'
                                         '</td></tr><tr class="doc-section-item"><td>k</td></tr>'
                                         '<tr class="doc-section-item"><td>method</td></tr></table></div></div>',
        "notebooks/functional_maps/index.html": "".join(
            f'<img src="data:image/png;base64,{"AAAA" if broken else _PNG}">' for _ in range(6)),
    }
    site = root / ("broken" if broken else "mended")
    for rel, body in pages.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_text(_PAGE.format(title=rel, body=body), encoding="utf-8")
    return site


def test_check_fails_on_a_broken_site(tmp_path, oracle):
    oracle("playwright")
    chromium = _chromium()
    problems = check_site(_fixture_site(tmp_path, broken=True), chromium=chromium)
    text = "\n".join(problems)
    assert "broken link 'guides/missing/'" in text, text
    assert "the eigsh entry shows no signature" in text, text
    assert "output images do not render" in text, text
    # the fixture has no plotly view; everything else of the mended site passes
    mended = check_site(_fixture_site(tmp_path, broken=False), chromium=chromium)
    assert mended == [f"{NOTEBOOK}: no interactive (plotly) view"], mended
