"""Browser check of the documentation site: open `_docs/index.html` in headless Chromium, follow every sidebar
link (each page loads, has a title, no broken local link or image) and check that a figure renders (its
screenshot is not blank).

Chromium is the Debian package (`/usr/bin/chromium`), driven by playwright (`playwright install` is never
needed). Without Chromium the test skips with a message, except under CI (`CI=true`), where it fails.
The site is built first (`tools/build_docs.py`, cached executions) unless `BSDUAL_DOCS_BUILT=1` says that
`make docs` just built it. The figure screenshot is saved to `_docs_shots/figure.png` for a human look.
"""
import io, os, shutil, subprocess, sys, tempfile
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

ROOT = Path(__file__).resolve().parent.parent
SITE = ROOT / '_docs'
CI = os.environ.get('CI', '').lower() in ('1', 'true', 'yes')
ARGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
        '--disable-background-networking', '--disable-component-update', '--disable-sync']


def _chromium():
    for c in (os.environ.get('CHROMIUM'), '/usr/bin/chromium', shutil.which('chromium'), shutil.which('chromium-browser')):
        if c and Path(c).exists(): return c


def _need(what):
    msg = f'{what}: install it (`apt-get install -y chromium chromium-driver`; playwright is in the dev extra)'
    if CI: pytest.fail(f'{msg}. CI must run the browser check.')
    pytest.skip(msg)


@pytest.fixture(scope='module')
def site():
    if os.environ.get('BSDUAL_DOCS_BUILT') != '1' or not (SITE / 'index.html').exists():
        r = subprocess.run([sys.executable, str(ROOT / 'tools' / 'build_docs.py')], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 0, f'tools/build_docs.py failed:\n{r.stdout[-4000:]}\n{r.stderr[-6000:]}'
    assert (SITE / 'index.html').exists(), 'no _docs/index.html: run `make docs`'
    return SITE


@pytest.fixture(scope='module')
def browser():
    exe = _chromium()
    if not exe: _need('Chromium not found (/usr/bin/chromium)')
    try: from playwright.sync_api import sync_playwright
    except ImportError: _need('playwright not importable')
    udd = tempfile.mkdtemp(prefix='bsdual-chromium-')
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(udd, executable_path=exe, headless=True, args=ARGS,
                                                   viewport={'width': 1280, 'height': 900})
        try: yield ctx
        finally:
            ctx.close(); shutil.rmtree(udd, ignore_errors=True)


def _local(url):
    "file:// URL -> Path (None for other schemes)."
    u = urlparse(url)
    return Path(unquote(u.path)) if u.scheme == 'file' else None


def _png_std(png: bytes) -> float:
    import numpy as np
    from PIL import Image
    a = np.asarray(Image.open(io.BytesIO(png)).convert('L'), dtype=np.float64)
    return float(a.std())


def test_sidebar_pages_load(site, browser):
    page = browser.new_page()
    failed = []
    page.on('requestfailed', lambda r: failed.append(r.url))
    page.goto((site / 'index.html').as_uri())
    assert page.title().strip(), 'index.html has no <title>'
    links = page.eval_on_selector_all('#quarto-sidebar a.sidebar-link', 'els => els.map(e => e.href)')
    assert len(links) >= 1, 'the sidebar has no links'
    assert any(_local(l) == (site / 'index.html') for l in links), 'the sidebar does not link the home page'
    problems = []
    for url in links:
        p = _local(url)
        assert p is not None and p.exists(), f'sidebar link to a missing page: {url}'
        resp = page.goto(url)
        assert resp is None or resp.ok, f'{url} did not load'
        if not page.title().strip(): problems.append(f'{p.name}: empty <title>')
        if not page.locator('main h1').count(): problems.append(f'{p.name}: no <h1>')
        for href in page.eval_on_selector_all('a[href]', 'els => els.map(e => e.href)'):
            t = _local(href.split('#')[0])
            if t is not None and not t.exists(): problems.append(f'{p.name}: broken link {href}')
        broken = page.eval_on_selector_all(
            'img', 'els => els.filter(e => !(e.complete && e.naturalWidth > 0)).map(e => e.getAttribute("src"))')
        problems += [f'{p.name}: broken image {s}' for s in broken]
    problems += [f'request failed: {u}' for u in failed if u.startswith('file:')]
    assert not problems, '\n'.join(problems)


def test_a_figure_renders(site, browser):
    page = browser.new_page()
    page.goto((site / 'index.html').as_uri())
    links = page.eval_on_selector_all('#quarto-sidebar a.sidebar-link', 'els => els.map(e => e.href)')
    for url in links:
        page.goto(url)
        figs = page.locator('.cell-output-display img')
        if figs.count(): break
    else:
        pytest.fail('no page of the site shows a figure (an <img> in a cell output): were the notebooks executed?')
    fig = figs.first
    fig.scroll_into_view_if_needed()
    assert fig.evaluate('e => e.naturalWidth') > 0, f'figure on {url} did not load'
    png = fig.screenshot()
    shots = ROOT / '_docs_shots'
    shots.mkdir(exist_ok=True)
    (shots / 'figure.png').write_bytes(png)
    page.screenshot(path=str(shots / 'page.png'))
    std = _png_std(png)
    assert std > 1.0, f'the figure on {url} renders blank (pixel std {std:.2f})'
