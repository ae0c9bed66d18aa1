"""Browser check of the documentation site (Sphinx, from `make docs`), in headless Chromium.

One crawl from `_docs/index.html` over every internal link visits every page; the tests then check
what it saw: no console error on any page, every internal link (and its #fragment) resolves, the
same sidebar (the whole course) on every page, no raw TeX left after MathJax, the search finds the
UG lesson, previous/next walk the whole course in notebook order, lessons have an in-page table of
contents, a notebook-source link, captioned figures, no code wider than the page (long lines wrap)
and no equation cut off (wide ones scroll); every name a lesson documents shown with its code;
figures numbered, with captions unique on their page; and at a phone's width (400 px) no page wider
than the screen, and each figure of panels side by side shown stacked, fitting and legible.
Every paper lesson shows objectives, equations, code beside its names, a figure, a summary and
exercises. Screenshots for a person: `_docs_shots/lesson.png` (the UG lesson),
`_docs_shots/figure.png`, and every paper lesson whole at 1400 and 400 px
(`_docs_shots/lessonNN-1400.png`, `lessonNN-400.png`).

Chromium is the Debian package (`apt-get install -y chromium chromium-driver`), driven by playwright
(never `playwright install`); `CHROMIUM=/path` names another. Without it the tests skip with that
message, except under CI (`CI=true`), where they fail. The site is built first (tools/build_docs.py,
cached executions) unless `BSDUAL_DOCS_BUILT=1` says that `make docs` just built it.
"""
import io, os, re, shutil, subprocess, sys, tempfile
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

ROOT = Path(__file__).resolve().parent.parent
SITE = ROOT / '_docs'
SHOTS = ROOT / '_docs_shots'
CI = os.environ.get('CI', '').lower() in ('1', 'true', 'yes')
ARGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
        '--disable-background-networking', '--disable-component-update', '--disable-sync']
LESSON = re.compile(r'(\d+) · ')  # a lesson's or appendix's <h1>: "07 · Unimodal generation (UG)"
RAW_TEX = re.compile(r'\$[^$\s][^$]*\$|\\\(|\\\[|'
                     r'\\(?:frac|hat|sum|mathrm|text|left|right|begin|cdot|tilde)\b')
# What the checks need from one page, read after MathJax has typeset it.
READ_PAGE = '''() => {
  const all = s => [...document.querySelectorAll(s)];
  const art = document.querySelector('article') || document.body;
  const prose = art.cloneNode(true);  // visible text without code, rendered math and scripts
  prose.querySelectorAll('pre, code, script, style, mjx-container, .highlight')
       .forEach(e => e.remove());
  const img = f => f.querySelector('img');
  return {
    title: document.title, h1: (document.querySelector('article h1') || {}).innerText || '',
    links: all('a[href]').map(a => a.href), ids: all('[id]').map(e => e.id),
    prev: (document.querySelector('a.left-prev') || {}).href || null,
    next: (document.querySelector('a.right-next') || {}).href || null,
    toc: all('.bd-toc-nav a, nav.page-toc a').length,
    nav: all('nav.bd-docs-nav a.reference').map(a => a.href),
    source: all('article a').filter(a => /Notebook source/.test(a.innerText)).length,
    math: all('article mjx-container').length,
    mathErrors: all('mjx-merror, [data-mjx-error]').length,
    overflow: all('article div.highlight pre')      // code wraps; printed output scrolls in its box
              .filter(p => !p.closest('.cell_output') && p.scrollWidth > p.clientWidth + 1)
              .map(p => p.innerText.slice(0, 80)),
    wideMath: all('article mjx-container[display="true"]').filter(m =>
                m.getBoundingClientRect().right > art.getBoundingClientRect().right + 1
                || (m.scrollWidth > m.clientWidth + 1
                    && !/auto|scroll/.test(getComputedStyle(m).overflowX)))
              .map(m => m.textContent.slice(0, 60)),
    figures: all('article figure').map(f => ({
      caption: (f.querySelector('figcaption') || {}).innerText || '', alt: (img(f) || {}).alt || '',
      ok: !!img(f) && img(f).complete && img(f).naturalWidth > 0})),
    prose: prose.innerText,
    pictures: all('article picture.bsdual-stacked img').map(i =>   // the wide image shown here
      i.complete && i.naturalWidth > 0 && i.currentSrc.endsWith(i.getAttribute('src'))),
    warnings: all('article div.admonition.warning, article div.warning').length,
    brand: (document.querySelector('.navbar-brand') || {}).innerText || '',
    tableLinks: all('article table a[href]').map(a => a.href),
    apiEntries: all('article section > h3').filter(h => {   // show_doc: <h3>, then the signature
        const n = h.nextElementSibling;
        return n && /highlight/.test(n.className) && !n.closest('.cell'); })
      .map(h => {
        const name = h.firstChild.textContent.trim(), last = name.split('.').pop();
        const inputs = all('article .cell_input pre');   // its cell: the code just before, or in it
        const before = inputs.filter(p => p.compareDocumentPosition(h) & 4).slice(-1);
        const code = [...before, ...h.parentElement.querySelectorAll('.cell_input pre')]
                     .map(p => p.innerText).join(' ; ');
        const esc = last.replace(/[^A-Za-z0-9_]/g, '');
        return {name, shown: new RegExp('(def|class) +' + esc + '(?![A-Za-z0-9_])').test(code)}; }),
  };
}'''
MATHJAX = '() => window.MathJax && MathJax.startup ? MathJax.startup.promise.then(() => 1) : 0'


def _chromium():
    for c in (os.environ.get('CHROMIUM'), '/usr/bin/chromium', shutil.which('chromium'),
              shutil.which('chromium-browser')):
        if c and Path(c).exists(): return c


def _need(what, how='`apt-get install -y chromium chromium-driver`, or set CHROMIUM=path'):
    msg = f'{what}: install it ({how})'
    if CI: pytest.fail(f'{msg}. CI must run the browser check.')
    pytest.skip(msg)


def _local(url):
    "file:// URL -> (Path, fragment), None for other schemes."
    u = urlparse(url)
    return (Path(unquote(u.path)).resolve(), unquote(u.fragment)) if u.scheme == 'file' else None


def _lesson_numbers():
    "Numbers of the lesson/appendix notebooks in file-name order, e.g. ['00', ..., '16', '90']."
    names = sorted(f.name for f in (ROOT / 'nbs').glob('*.ipynb'))
    return [m.group(1) for n in names if (m := re.match(r'(\d+)_', n))]


@pytest.fixture(scope='module')
def browser():
    exe = _chromium()
    if not exe: _need('Chromium not found (/usr/bin/chromium)')
    try: from playwright.sync_api import sync_playwright
    except ImportError: _need('playwright not importable', '`make dev`: it is in the dev extra')
    if os.environ.get('BSDUAL_DOCS_BUILT') != '1' or not (SITE / 'index.html').exists():
        r = subprocess.run([sys.executable, str(ROOT / 'tools' / 'build_docs.py')], cwd=ROOT,
                           capture_output=True, text=True)
        assert r.returncode == 0, f'build_docs.py failed:\n{r.stdout[-4000:]}\n{r.stderr[-6000:]}'
    assert (SITE / 'index.html').exists(), 'no _docs/index.html: run `make docs`'
    udd = tempfile.mkdtemp(prefix='bsdual-chromium-')
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            udd, executable_path=exe, headless=True, args=ARGS,
            viewport={'width': 1280, 'height': 900})
        try: yield ctx
        finally:
            ctx.close(); shutil.rmtree(udd, ignore_errors=True)


def _visit(page, url):
    "Open `url`, wait for MathJax, read the page; console errors and failed requests included."
    errors = []
    listeners = {'console': lambda m: m.type == 'error' and errors.append(f'console: {m.text}'),
                 'pageerror': lambda e: errors.append(f'page error: {e}'),
                 'requestfailed': lambda r: errors.append(f'request failed: {r.url}')}
    for k, f in listeners.items(): page.on(k, f)
    try:
        resp = page.goto(url)
        page.evaluate(MATHJAX)
        info = page.evaluate(READ_PAGE)
        info['ok'] = resp is None or resp.ok
    finally:
        for k, f in listeners.items(): page.remove_listener(k, f)
    info['errors'] = errors
    return info


@pytest.fixture(scope='module')
def crawl(browser):
    "Every page reachable from index.html through internal links. -> {Path: what _visit read}"
    page = browser.new_page()
    seen, todo = {}, [(SITE / 'index.html').resolve()]
    while todo:
        p = todo.pop(0)
        if p in seen or p.suffix != '.html' or not p.exists(): continue
        seen[p] = _visit(page, p.as_uri())
        todo += [t[0] for t in map(_local, seen[p]['links']) if t and t[0] not in seen]
    page.close()
    return seen


def _rel(p): return p.relative_to(SITE.resolve())


# At a phone's width: the page's width and the first few elements that stick out of the window
# (code, maths and tables scroll inside their own box and are not counted).
NARROW = '''() => ({width: document.documentElement.scrollWidth, view: window.innerWidth,
  wide: [...document.querySelectorAll('article *')].filter(e => {
      const r = e.getBoundingClientRect();
      return r.width > 0 && r.right > window.innerWidth + 1
        && !e.closest('.highlight, mjx-container, .table-wrapper, .cell_output, pre, table');
    }).slice(0, 3).map(e => e.tagName + ': ' + (e.innerText || '').slice(0, 50)),
  stacked: [...document.querySelectorAll('article picture.bsdual-stacked')].map(p => {
      const img = p.querySelector('img'), src = p.querySelector('source');
      const box = p.closest('figure') || p.parentElement, r = img.getBoundingClientRect();
      return {chosen: img.currentSrc.endsWith(src.getAttribute('srcset')),
              loaded: img.complete && img.naturalWidth > 0, shown: r.width,
              css: +src.getAttribute('width'), src: src.getAttribute('srcset'),
              fits: r.right <= box.getBoundingClientRect().right + 1
                    && box.scrollWidth <= box.clientWidth + 1}; })})'''


@pytest.fixture(scope='module')
def narrow(crawl, browser):
    "Every crawled page at a phone's width (400 px): -> {Path: page and element widths}."
    page = browser.new_page()
    page.set_viewport_size({'width': 400, 'height': 800})
    seen = {}
    for p in crawl:
        page.goto(p.as_uri())
        page.evaluate(MATHJAX)
        seen[p] = page.evaluate(NARROW)
    page.close()
    return seen


def test_every_page_loads_without_console_errors(crawl):
    assert len(crawl) > len(_lesson_numbers()), f'only {len(crawl)} pages reachable from index.html'
    problems = [f'{_rel(p)}: {e}' for p, i in crawl.items() for e in i['errors']]
    problems += [f'{_rel(p)}: did not load' for p, i in crawl.items() if not i['ok']]
    problems += [f'{_rel(p)}: empty <title>' for p, i in crawl.items() if not i['title'].strip()]
    assert not problems, '\n'.join(problems)


def test_every_internal_link_resolves(crawl):
    problems = set()
    for p, info in crawl.items():
        for target, frag in filter(None, map(_local, info['links'])):
            if not target.exists(): problems.add(f'{_rel(p)}: missing {_rel(target)}')
            elif frag and target in crawl and frag not in crawl[target]['ids']:
                problems.add(f'{_rel(p)}: no #{frag} in {_rel(target)}')
    assert not problems, '\n'.join(sorted(problems))


def test_no_raw_tex_is_visible(crawl):
    problems = []
    for p, i in crawl.items():
        m = RAW_TEX.search(i['prose'])
        if m: problems.append(f'{_rel(p)}: {i["prose"][max(0, m.start() - 40):m.end() + 40]!r}')
        if i['mathErrors']: problems.append(f'{_rel(p)}: {i["mathErrors"]} MathJax errors')
    assert not problems, '\n'.join(problems)
    assert sum(i['math'] for i in crawl.values()) >= 100, 'MathJax rendered (almost) no math'


def test_every_page_has_the_whole_course_in_its_sidebar(crawl):
    "The same navigation on every page (an incremental build must not leave an old sidebar)."
    def nav(p): return [_local(h)[0] for h in crawl[p]['nav']]
    home = nav((SITE / 'index.html').resolve())
    pages = [p for p, i in crawl.items() if LESSON.match(i['h1']) or p.parent.name == 'api']
    assert len(home) >= len(pages) + 1 and set(pages) <= set(home)
    stale = [f'{_rel(p)}: {len(nav(p))} entries' for p in pages if nav(p) != home]
    assert not stale, f"sidebar unlike the home page's ({len(home)} entries):\n" + '\n'.join(stale)


def _chain(crawl, start, key):
    chain, p = [], start
    while p is not None and p not in chain:
        chain.append(p)
        p = _local(crawl[p][key])[0] if crawl.get(p, {}).get(key) else None
    return chain


def test_previous_next_walk_the_whole_course(crawl):
    chain = _chain(crawl, (SITE / 'index.html').resolve(), 'next')
    numbers = [m.group(1) for p in chain if (m := LESSON.match(crawl[p]['h1']))]
    assert numbers == _lesson_numbers(), f'next visits {numbers}, nbs/ has {_lesson_numbers()}'
    course = {p for p, i in crawl.items() if LESSON.match(i['h1']) or p.parent.name == 'api'}
    assert not course - set(chain), f'pages outside the next-chain: {sorted(course - set(chain))}'
    assert _chain(crawl, chain[-1], 'prev') == chain[::-1]  # and previous leads back


def _ug(crawl): return next(p for p in crawl if crawl[p]['h1'].startswith('07 · '))


def test_search_finds_the_ug_lesson(crawl, browser):
    page = browser.new_page()
    page.goto((SITE / 'search.html').as_uri() + '?q=unimodal')
    page.wait_for_selector('#search-results ul.search li a', timeout=30_000)
    hits = page.eval_on_selector_all('#search-results ul.search li a', 'es => es.map(e => e.href)')
    page.wait_for_selector('#search-results ul.search li p.context', timeout=30_000)
    snippets = page.eval_on_selector_all('#search-results ul.search li p.context',
                                         'es => es.map(e => e.innerText)')
    page.close()
    assert hits and _local(hits[0])[0] == _ug(crawl), f'first results {hits[:3]}'
    assert snippets and 'unimodal' in snippets[0].lower(), f'snippets {snippets[:2]}'


def test_lessons_have_toc_source_link_captions_and_fitting_code(crawl):
    lessons = [p for p, i in crawl.items() if LESSON.match(i['h1'])]
    assert len(lessons) == len(_lesson_numbers())
    problems = [f'{p.name}: no in-page table of contents' for p in lessons if crawl[p]['toc'] < 1]
    problems += [f'{p.name}: no notebook-source link' for p in lessons if crawl[p]['source'] != 1]
    problems += [f'{p.name}: code wider than the page: {o!r}' for p in lessons
                 for o in crawl[p]['overflow']]
    problems += [f'{p.name}: equation cut off: {o!r}' for p in lessons
                 for o in crawl[p]['wideMath']]
    figs = [(p, f) for p in lessons for f in crawl[p]['figures']]
    assert len(figs) >= 10, f'only {len(figs)} figures on the lessons: were the notebooks executed?'
    problems += [f'{p.name}: figure without caption' for p, f in figs if len(f['caption']) < 10]
    problems += [f'{p.name}: alt {f["alt"]!r}' for p, f in figs if f['alt'].startswith('<Fig')]
    problems += [f'{p.name}: figure image did not load' for p, f in figs if not f['ok']]
    assert not problems, '\n'.join(problems)


def test_no_page_carries_a_warning_and_the_header_names_the_version(crawl):
    import bsdual
    warned = [str(_rel(p)) for p, i in crawl.items() if i['warnings']]
    assert not warned, f'pages with a warning box (a failed notebook is never published): {warned}'
    unversioned = [str(_rel(p)) for p, i in crawl.items() if bsdual.__version__ not in i['brand']]
    assert not unversioned, f'header without the version {bsdual.__version__}: {unversioned[:5]}'


def test_the_course_table_of_the_home_page_links_every_lesson(crawl):
    home = crawl[(SITE / 'index.html').resolve()]
    linked = {t[0] for t in map(_local, home['tableLinks']) if t}
    lessons = {p for p, i in crawl.items() if LESSON.match(i['h1'])}
    missing = sorted(crawl[p]['h1'] for p in lessons - linked)
    assert not missing, f'the course table does not link: {missing}'


def test_lessons_link_symbols_to_the_api_pages(crawl):
    api = {p for p in crawl if p.parent.name == 'api'}
    assert len(api) >= 5, f'only {len(api)} API pages'
    xrefs = [t for p, i in crawl.items() if p.parent.name != 'api'
             for t in filter(None, map(_local, i['links'])) if t[0] in api and t[1]]
    assert len(xrefs) >= 50, f'only {len(xrefs)} cross-links from lessons to API entries'
    assert all(frag in crawl[target]['ids'] for target, frag in xrefs)


def test_screenshots_of_a_lesson_and_a_figure(crawl, browser):
    import numpy as np
    from PIL import Image
    page = browser.new_page()
    page.goto(_ug(crawl).as_uri())
    page.evaluate(MATHJAX)
    SHOTS.mkdir(exist_ok=True)
    page.screenshot(path=str(SHOTS / 'lesson.png'))
    fig = page.locator('article figure').first
    fig.scroll_into_view_if_needed()
    png = fig.screenshot()
    (SHOTS / 'figure.png').write_bytes(png)
    page.close()
    a = np.asarray(Image.open(io.BytesIO(png)).convert('L'), dtype=np.float64)
    assert a.shape[0] > 100 and a.shape[1] > 300, f'figure screenshot of {a.shape}'
    assert a.std() > 1.0, f'the figure renders blank (pixel std {a.std():.2f})'


def test_every_exported_name_is_shown_with_its_code(crawl):
    "On each lesson page, the code of each documented function or class is on the page beside it."
    lessons = [p for p, i in crawl.items() if LESSON.match(i['h1'])]
    entries = [(p, e) for p in lessons for e in crawl[p]['apiEntries']]
    assert len(entries) >= 100, f'only {len(entries)} documented names on the lessons'
    hidden = [f'{p.name}: {e["name"]}' for p, e in entries if not e['shown']]
    assert not hidden, f'{len(hidden)} names documented without their code:\n' + '\n'.join(hidden)


def test_figure_captions_are_unique_on_each_page(crawl):
    "Figures are numbered, and no two on a page carry the same words after their number."
    problems = [f'{_rel(p)}: figure without its number: {f["caption"][:60]!r}'
                for p, i in crawl.items() for f in i['figures']
                if not re.match(r'Figure \d+', f['caption'].strip())]
    for p, i in crawl.items():
        caps = [re.sub(r'^Figure \d+\W*', '', f['caption'].strip()) for f in i['figures']]
        problems += [f'{_rel(p)}: {caps.count(c)} figures captioned {c[:70]!r}'
                     for c in sorted(set(caps)) if caps.count(c) > 1]
    assert not problems, '\n'.join(problems)


def test_no_page_is_wider_than_a_phone(narrow):
    "At 400 px nothing but code, maths and tables (each scrolls in its own box) sticks out."
    problems = [f'{_rel(p)}: page {n["width"]} px wide at {n["view"]} px; e.g. {n["wide"]}'
                for p, n in narrow.items() if n['width'] > n['view'] + 1 or n['wide']]
    assert not problems, f'{len(problems)} pages overflow at 400 px:\n' + '\n'.join(problems)


# The course's smallest figure text is 11 pt at 100 px per inch (bsdual/course.mplstyle); shown
# at `scale` times its size it reads 11 * 100 / 96 * scale pt: >= 9 pt needs scale >= 0.79.
MIN_SCALE = 9 / (11 * 100 / 96)


def test_multi_panel_figures_stack_on_a_phone(crawl, narrow):
    "Panels side by side show one under another at 400 px, fit the column, and stay legible."
    wide = [ok for i in crawl.values() for ok in i['pictures']]
    assert len(wide) >= 20, f'only {len(wide)} multi-panel figures with a stacked copy'
    assert all(wide), f'{wide.count(False)} pictures do not show their wide image on a desktop'
    problems = [f'{_rel(p)}: {f["src"]}: ' + ', '.join(
                    k for k, bad in (('not chosen', not f['chosen']),
                                     ('not loaded', not f['loaded']),
                                     ('does not fit', not f['fits']),
                                     (f'shown at {f["shown"] / f["css"]:.2f} of its size',
                                      f['shown'] < MIN_SCALE * f['css'])) if bad)
                for p, n in narrow.items() for f in n['stacked']
                if not (f['chosen'] and f['loaded'] and f['fits']
                        and f['shown'] >= MIN_SCALE * f['css'])]
    assert not problems, f'{len(problems)} stacked figures at 400 px:\n' + '\n'.join(problems)


PAPER_LESSONS = ('01', '03', '04', '05', '06', '07', '08', '09', '10', '11', '15')


def _paper_lessons(crawl) -> dict:
    "The paper lessons' pages by number, as the crawl saw them."
    return {m.group(1): p for p, i in crawl.items()
            if (m := LESSON.match(i['h1'])) and m.group(1) in PAPER_LESSONS}


def test_every_paper_lesson_has_every_part(crawl):
    "Objectives, the paper's equations, code beside each name, a figure, a summary and exercises."
    pages = _paper_lessons(crawl)
    assert sorted(pages) == sorted(PAPER_LESSONS), f'paper lessons found: {sorted(pages)}'
    missing = []
    for n, p in sorted(pages.items()):
        i = crawl[p]
        parts = {'objectives': 'In this lesson' in i['prose'], 'equations': i['math'] > 0,
                 'code': any(e['shown'] for e in i['apiEntries']),
                 'figure': any(f['ok'] for f in i['figures']),
                 'summary': 'Summary' in i['prose'], 'exercises': 'xercise' in i['prose']}
        missing += [f'{n}: no {k}' for k, ok in parts.items() if not ok]
    assert not missing, '\n'.join(missing)


def test_screenshots_at_both_widths(crawl, browser):
    "Every paper lesson at 1400 and 400 px, the whole page, for a person to look at."
    SHOTS.mkdir(exist_ok=True)
    for n, lesson in sorted(_paper_lessons(crawl).items()):
        for w in (1400, 400):
            page = browser.new_page()
            page.set_viewport_size({'width': w, 'height': 900})
            page.goto(lesson.as_uri())
            page.evaluate(MATHJAX)
            shot = SHOTS / f'lesson{n}-{w}.png'
            page.screenshot(path=str(shot), full_page=True, timeout=180_000)   # long pages
            page.close()
            assert shot.stat().st_size > 10_000, f'{shot.name}: {shot.stat().st_size} bytes'
