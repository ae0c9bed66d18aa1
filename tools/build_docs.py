#!/usr/bin/env python
"""Build the documentation site into `_docs/` without Quarto (or with it, given `--quarto`).

How the pages get their outputs (figures included)
--------------------------------------------------
The notebooks in `nbs/` are committed without outputs, so the builder executes them first:

1. **Stage.** Every file of `nbs/` is copied to `_docs_exec/` (a sibling of `nbs/`, so relative paths
   such as `../settings.ini` still resolve). Symlinks are copied as files.
2. **Execute.** Each staged notebook runs in its own subprocess through `nbdev.test.test_nb(save=True)`:
   the very code path of `nbdev-test` (same `tst_flags`, same `cell_timeout`, `IN_TEST=1` so sizes are the
   small CI ones), with `OMP_NUM_THREADS=1`, `--jobs` notebooks at a time (2) and a wall-clock budget per
   notebook (`--budget`, 180 s; the process group is killed past it). Outputs are saved into the staged
   copy only; `nbs/` is never written. A notebook whose source, `bsdual/*.py`, `settings.ini` and
   `pyproject.toml` are unchanged since its last successful run is not run again (cache key in
   `_docs_exec/.cache.json`; `--force` ignores it; `--no-exec` renders whatever outputs the notebooks
   already hold).
3. **Process.** nbdev's own docs processing, the per-notebook step of `nbdev.serve.proc_nbs`
   (`nbdev.serve_drv.main` with `nbdev.processors.FilterDefaults`, into `_docs_exec/_proc/`), turns each
   executed copy into the notebook Quarto would render: frontmatter from the first `# ` heading and `> `
   line (the rest of that first cell is dropped, as on the nbdev site), `#| hide` / `#| export` cells
   removed, `show_doc` output added after exported definitions, `#| echo: false`, `#| output: ...` and
   `code-fold` kept as Quarto directives and honoured by the renderer. Note that this step runs, in a
   fresh namespace, the exported cells and every cell containing an import statement, as nbdev-docs does.
4. **Render.** Each processed notebook becomes one HTML page (markdown with markdown-it-py; LaTeX math
   converted to MathML by latex2mathml, which Chromium and Firefox display natively, with the TeX source
   shown where conversion fails; code highlighted by Pygments; outputs: text, PNG/JPEG/SVG images written
   under `figures/`, HTML, markdown). The sidebar follows nbdev's own `sidebar.yml` (`nbdev_sidebar`:
   notebook file order, `index` first), titles come from the frontmatter, and the README notebook
   (`readme_nb`, `index.ipynb`) is the home page `_docs/index.html`. Site-absolute links produced by
   nbdev (`/config.html#load_preset`) become relative so the site works from `file://`.

With `--quarto` (used by `make docs` when `quarto` is on PATH) steps 1-2 are the same and then nbdev's
`nbdev_docs` runs on the executed copies, so Quarto renders pages that include the outputs.

A notebook that fails (error or budget) still gets a page, without outputs and with a warning banner;
the build then exits 1 (0 with `--keep-going`). Run `python tools/build_docs.py -h` for the options.
"""
from __future__ import annotations

import argparse, base64, hashlib, html, json, os, re, shutil, signal, subprocess, sys, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXEC_DIR = '_docs_exec'
PROC_DIR = EXEC_DIR + '/_proc'  # the processed notebooks (nbdev-docs keeps its own in _proc/)
_ANSI = re.compile(r'\x1B(?:[@-Z\\-_]|\[[0-?]*[ -/]*[@-~])')


# ----------------------------------------------------------------------------- configuration
def _cfg(root: Path):
    from nbdev.config import get_config
    cfg = get_config(root)
    if cfg.config_path.resolve() != root.resolve():
        raise SystemExit(f'build_docs: no pyproject.toml with [tool.nbdev] in {root}')
    return cfg


def _lib_key(cfg) -> str:
    "Hash of everything a notebook's run depends on besides its own source."
    h = hashlib.sha1()
    root = Path(cfg.config_path)
    files = sorted(Path(cfg.lib_path).rglob('*.py')) + sorted(root.glob('*.ini')) + [root / 'pyproject.toml']
    for f in files:
        if f.is_file() and '__pycache__' not in f.parts:
            h.update(str(f.relative_to(root)).encode()); h.update(f.read_bytes())
    h.update(sys.version.encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- stage + execute
def _nb_files(nbs: Path):
    "Notebooks of `nbs` (relative paths), the way nbdev globs them (no `_`/`.` files or folders)."
    from nbdev.doclinks import nbglob
    return sorted(Path(f).relative_to(nbs) for f in nbglob(nbs, as_path=True))


def _stage(nbs: Path, ex: Path, notebooks):
    "Copy the non-notebook files of `nbs` to `ex` (keeping mtimes) and drop stale staged notebooks."
    ex.mkdir(exist_ok=True)
    for f in nbs.rglob('*'):
        rel = f.relative_to(nbs)
        if any(p.startswith('.') for p in rel.parts) or f.is_dir() or f.suffix == '.ipynb': continue
        d = ex / rel
        if d.exists() and d.stat().st_mtime >= f.stat().st_mtime and not d.is_symlink(): continue
        d.parent.mkdir(parents=True, exist_ok=True)
        if d.is_symlink(): d.unlink()
        shutil.copy2(f, d)  # follows symlinks: nbs/_quarto.yml -> ../_quarto.yml arrives as a file
    keep = {str(n) for n in notebooks}
    for f in ex.rglob('*.ipynb'):
        rel = f.relative_to(ex)
        if not any(p.startswith('.') for p in rel.parts) and str(rel) not in keep: f.unlink()


def _worker(root: Path, name: str, execute: bool) -> int:
    "Subprocess body: run one staged notebook like nbdev-test (saving outputs), then nbdev's proc step."
    os.chdir(root)
    cfg = _cfg(root)
    ex = root / EXEC_DIR
    src = ex / name
    ok = True
    if execute:
        from nbdev.test import test_nb
        flags = cfg.tst_flags.split() if isinstance(cfg.tst_flags, str) else list(cfg.tst_flags or [])
        ok, secs = test_nb(src, skip_flags=flags, basepath=cfg.config_path, save=True,
                           cell_timeout=cfg.get('cell_timeout') or None)
        print(f'executed {name}: {"ok" if ok else "FAILED"} in {secs:.1f} s', flush=True)
    dst = root / PROC_DIR / name
    if dst.exists() and dst.stat().st_mtime >= src.stat().st_mtime: return 0 if ok else 3  # processed already
    dst.parent.mkdir(parents=True, exist_ok=True)
    import nbdev.serve_drv
    from nbdev.processors import FilterDefaults, exec_show_docs
    try: nbdev.serve_drv.main((src, dst, FilterDefaults))  # what nbdev.serve.proc_nbs runs for each notebook
    except Exception:
        # Keep a page: nbdev's processors without exec_show_docs (no API docs), then report the failure (exit 4).
        import traceback
        traceback.print_exc()

        class _NoShowDocExec(FilterDefaults):
            def base_procs(self): return [p for p in super().base_procs() if p is not exec_show_docs]
        nbdev.serve_drv.main((src, dst, _NoShowDocExec))
        os.utime(dst, (0, 0))  # stale on purpose: processed again next time
        return 4 if ok else 3
    return 0 if ok else 3


def _run_one(root: Path, name: str, execute: bool, budget: float, log: Path):
    "Run `_worker` in a fresh process group, killed after `budget` seconds. -> (ok, seconds, message)"
    env = dict(os.environ, IN_TEST='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1', MPLBACKEND='agg',
               PYTHONUNBUFFERED='1')
    cmd = [sys.executable, str(Path(__file__).resolve()), '--root', str(root), '--_worker', name]
    if not execute: cmd.append('--no-exec')
    t0 = time.time()
    with open(log, 'w') as fh:
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=root, env=env, start_new_session=True)
        try: rc = p.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL); p.wait()
            return False, time.time() - t0, f'over the time budget of {budget:.0f} s (killed)'
    dt = time.time() - t0
    if rc == 0: return True, dt, ''
    text = _ANSI.sub('', log.read_text(errors='replace'))
    tail = ''.join(text.splitlines(True)[-25:])
    if rc == 3: return False, dt, 'execution failed (as nbdev-test would):\n' + tail
    m = re.search(r'^Exception: (Error in notebook: .*)', text, re.S | re.M)
    if m and rc == 4:  # nbdev's docs step (exec_show_docs) failed: say why, briefly
        return False, dt, ('nbdev\'s docs processing failed (nbdev-docs fails the same way). It runs the exported '
                           'cells, show_doc cells and EVERY cell that contains an import statement, in a fresh '
                           'namespace: put imports in cells of their own (or in an exported cell) so that test/figure '
                           'cells hold none. The page is shown without its API docs (show_doc).\n' + m.group(1).strip())
    return False, dt, f'processing failed (exit {rc}):\n' + tail


def execute_all(cfg, jobs=2, budget=180.0, force=False, execute=True, quiet=False):
    "Stage, execute (cached) and process every notebook. -> {notebook: dict(ok, seconds, cached, message)}"
    root, nbs = Path(cfg.config_path), Path(cfg.nbs_path)
    ex = root / EXEC_DIR
    notebooks = _nb_files(nbs)
    _stage(nbs, ex, notebooks)
    (ex / '.logs').mkdir(exist_ok=True)
    cache_f = ex / '.cache.json'
    cache = json.loads(cache_f.read_text()) if cache_f.exists() else {}
    libk = _lib_key(cfg)
    todo, res = [], {}
    for rel in notebooks:
        key = hashlib.sha1(libk.encode() + (nbs / rel).read_bytes()).hexdigest()
        mode = 'exec' if execute else 'saved'
        if not force and cache.get(str(rel)) == {'key': key, 'mode': mode} and (ex / rel).exists():
            res[str(rel)] = dict(ok=True, seconds=0.0, cached=True, message='')
        else:
            (ex / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(nbs / rel, ex / rel)  # fresh mtime: nbdev's proc step redoes this page
            cache.pop(str(rel), None)
        todo.append((rel, key, mode))
    proc = root / PROC_DIR
    proc.mkdir(parents=True, exist_ok=True)
    for f in proc.rglob('*.ipynb'):
        if not (ex / f.relative_to(proc)).exists(): f.unlink()

    def one(item):
        rel, key, mode = item
        run_it = execute and not res.get(str(rel), {}).get('cached')
        log = ex / '.logs' / (str(rel).replace('/', '__') + '.log')
        ok, dt, msg = _run_one(root, str(rel), run_it, budget, log)
        if not quiet: print(f'  {rel}: {"cached" if not run_it and execute else ("ok" if ok else "FAILED")} ({dt:.1f} s)', flush=True)
        return rel, key, mode, ok, dt, msg

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        for rel, key, mode, ok, dt, msg in pool.map(one, todo):
            prev = res.get(str(rel), {})
            res[str(rel)] = dict(ok=ok, seconds=dt, cached=prev.get('cached', False) and ok, message=msg)
            if ok: cache[str(rel)] = {'key': key, 'mode': mode}
            else: cache.pop(str(rel), None)
    cache_f.write_text(json.dumps(cache, indent=1))
    return res


# ----------------------------------------------------------------------------- markdown + math
def _math_html(tex: str, display: bool) -> str:
    try:
        from latex2mathml.converter import convert
        mml = convert(tex.strip(), display='block' if display else 'inline')
        return mml.replace('<math ', f'<math alttext="{html.escape(tex.strip())}" ', 1)
    except Exception:  # unsupported macro: show the TeX source, styled
        d = '$$' if display else '$'
        return f'<code class="math-src">{html.escape(d + tex + d)}</code>'


def _slug(text: str) -> str:
    "Heading ids the way Quarto/pandoc make them (so nbdev's `page.html#name` links resolve)."
    s = re.sub(r'<[^>]+>', '', text).strip().lower()
    s = re.sub(r'[^\w\s.-]', '', s)
    return re.sub(r'\s+', '-', s) or 'section'


_MD = None


def _md():
    global _MD
    if _MD is None:
        from markdown_it import MarkdownIt
        from mdit_py_plugins.anchors import anchors_plugin
        from mdit_py_plugins.attrs import attrs_plugin
        from mdit_py_plugins.deflist import deflist_plugin
        from mdit_py_plugins.dollarmath import dollarmath_plugin
        from mdit_py_plugins.footnote import footnote_plugin
        md = MarkdownIt('commonmark', {'html': True}).enable(['table', 'strikethrough'])
        md.use(dollarmath_plugin, allow_space=True, allow_digits=False, double_inline=True,
               renderer=lambda content, opts: _math_html(content, bool(opts.get('display_mode'))))
        md.use(attrs_plugin).use(footnote_plugin).use(deflist_plugin)
        md.use(anchors_plugin, min_level=1, max_level=6, slug_func=_slug, permalink=False)
        _MD = md
    return _MD


_FENCE_OPEN = re.compile(r'^:::+\s*\{([^}]*)\}\s*$')
_FENCE_CLOSE = re.compile(r'^:::+\s*$')


def _fenced_divs(src: str) -> str:
    "Quarto `::: {.callout-note}` fenced divs -> HTML divs with markdown inside."
    out = []
    for line in src.split('\n'):
        m = _FENCE_OPEN.match(line)
        if m:
            classes = ' '.join(c[1:] for c in m.group(1).split() if c.startswith('.'))
            extra = ' callout' if 'callout' in classes else ''
            out += [f'<div class="{html.escape(classes)}{extra}">', '']
        elif _FENCE_CLOSE.match(line): out += ['', '</div>']
        else: out.append(line)
    return '\n'.join(out)


def render_md(src: str) -> str:
    return _md().render(_fenced_divs(src))


def render_md_inline(src: str) -> str:
    return _md().renderInline(src)


# ----------------------------------------------------------------------------- notebook -> html
def _src(x): return ''.join(x) if isinstance(x, list) else (x or '')


_DIRECTIVE = re.compile(r'^\s*#\|\s*([\w-]+)\s*:?\s*(.*?)\s*$')


def _directives(source: str):
    "Split leading `#| key: value` lines off a code cell. -> (dict, code)"
    lines, d = source.split('\n'), {}
    i = 0
    while i < len(lines) and (lines[i].strip() == '' or _DIRECTIVE.match(lines[i])):
        m = _DIRECTIVE.match(lines[i])
        if m: d[m.group(1).lower()] = m.group(2).strip().strip('"\'')
        i += 1
    return d, '\n'.join(lines[i:]).strip('\n')


def _false(v): return str(v).lower() in ('false', 'no', '0')


def _highlight(code: str, lang: str = 'python') -> str:
    from pygments import highlight
    from pygments.formatters import HtmlFormatter
    from pygments.lexers import get_lexer_by_name, TextLexer
    try: lexer = get_lexer_by_name(lang or 'python')
    except Exception: lexer = TextLexer()
    return highlight(code, lexer, HtmlFormatter(cssclass='highlight sourceCode'))


class Page:
    "One rendered page: collects figure files it writes."
    def __init__(self, out: Path, stem: str):
        self.out, self.stem, self.n_fig = out, stem, 0

    def save_fig(self, data: str, ext: str, binary=True) -> str:
        self.n_fig += 1
        rel = f'figures/{self.stem}-{self.n_fig}.{ext}'
        p = self.out / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if binary: p.write_bytes(base64.b64decode(data))
        else: p.write_text(data)
        return rel

    def output(self, o, d) -> str:
        ot = o.get('output_type')
        if ot == 'stream':
            cls = 'stderr' if o.get('name') == 'stderr' else 'stdout'
            return f'<pre class="cell-output cell-output-{cls}"><code>{html.escape(_ANSI.sub("", _src(o.get("text"))))}</code></pre>'
        if ot == 'error':
            tb = _ANSI.sub('', '\n'.join(o.get('traceback') or [f'{o.get("ename")}: {o.get("evalue")}']))
            return f'<pre class="cell-output cell-output-error"><code>{html.escape(tb)}</code></pre>'
        data, meta = o.get('data', {}), o.get('metadata', {})
        if d.get('output') == 'asis' and 'text/markdown' in data:
            return f'<div class="cell-output-display cell-output-markdown">{render_md(_src(data["text/markdown"]))}</div>'
        widget = 'application/vnd.jupyter.widget-view+json' in data
        cap = d.get('fig-cap', '')
        for mime in ('text/html', 'image/svg+xml', 'image/png', 'image/jpeg', 'image/gif', 'text/markdown', 'text/latex', 'text/plain'):
            if mime not in data: continue
            v = data[mime]
            if widget and mime == 'text/plain':
                return ('<div class="cell-output-display widget-note">Interactive widget: run this notebook in '
                        f'JupyterLab (<code>make lab</code>) to use it.<pre><code>{html.escape(_src(v))}</code></pre></div>')
            if mime.startswith('image/'):
                ext = {'image/svg+xml': 'svg', 'image/png': 'png', 'image/jpeg': 'jpg', 'image/gif': 'gif'}[mime]
                rel = self.save_fig(_src(v), ext, binary=ext != 'svg')
                m = meta.get(mime, {}) if isinstance(meta.get(mime), dict) else {}
                size = ''.join(f' {k}="{int(m[k])}"' for k in ('width', 'height') if k in m)
                alt = html.escape(cap or _src(data.get('text/plain', 'figure'))[:120])
                figcap = f'<figcaption>{render_md_inline(cap)}</figcaption>' if cap else ''
                return (f'<div class="cell-output-display"><figure class="figure"><img class="figure-img" src="{rel}"'
                        f' alt="{alt}"{size}>{figcap}</figure></div>')
            if mime == 'text/html': return f'<div class="cell-output-display cell-output-html">{_src(v)}</div>'
            if mime == 'text/markdown': return f'<div class="cell-output-display cell-output-markdown">{render_md(_src(v))}</div>'
            if mime == 'text/latex':
                t = _src(v).strip().strip('$')
                return f'<div class="cell-output-display"><div class="math block">{_math_html(t, True)}</div></div>'
            return f'<pre class="cell-output cell-output-stdout"><code>{html.escape(_src(v))}</code></pre>'
        return ''

    def code_cell(self, cell) -> str:
        d, code = _directives(_src(cell.get('source')))
        if _false(d.get('include', 'true')): return ''
        lang = (cell.get('metadata') or {}).get('language', 'python')
        parts = []
        if code.strip() and not _false(d.get('echo', 'true')):
            block = f'<div class="sourceCode cell-code">{_highlight(code, lang)}</div>'
            fold = d.get('code-fold')
            if fold and not _false(fold):
                summary = html.escape(d.get('code-summary') or 'Code')
                block = f'<details class="code-fold"{" open" if fold == "show" else ""}><summary>{summary}</summary>{block}</details>'
            parts.append(block)
        if not _false(d.get('output', 'true')):
            parts += [self.output(o, d) for o in cell.get('outputs', [])]
        parts = [p for p in parts if p]
        return f'<div class="cell">{"".join(parts)}</div>' if parts else ''


def _frontmatter(nb):
    "nbdev's processed notebooks start with a raw `---` YAML cell. -> (dict, remaining cells)"
    import yaml
    cells = nb.get('cells', [])
    if cells and cells[0].get('cell_type') == 'raw':
        s = _src(cells[0].get('source')).strip()
        if s.startswith('---'):
            try: fm = yaml.safe_load(s.strip('-').strip()) or {}
            except Exception: fm = {}
            return fm, cells[1:]
    return {}, cells


def _first_heading(cells):
    for c in cells:
        if c.get('cell_type') == 'markdown':
            m = re.search(r'^#\s+(.+)$', _src(c.get('source')), re.M)
            if m: return m.group(1).strip()
    return None


def render_cells(page: Page, cells) -> str:
    out = []
    for c in cells:
        t = c.get('cell_type')
        if t == 'markdown': out.append(f'<div class="cell-markdown">{render_md(_src(c.get("source")))}</div>')
        elif t == 'code': out.append(page.code_cell(c))
        elif t == 'raw':
            fmt = (c.get('metadata') or {}).get('format', '') or (c.get('metadata') or {}).get('raw_mimetype', '')
            if 'html' in fmt: out.append(_src(c.get('source')))
    return '\n'.join(o for o in out if o)


# ----------------------------------------------------------------------------- site
_CSS = """
:root { --sb: 17rem; --fg: #212529; --muted: #6c757d; --accent: #2780e3; --bd: #dee2e6; --code: #f8f9fa; }
* { box-sizing: border-box; }
body { margin: 0; font: 16px/1.55 system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; color: var(--fg); }
#quarto-sidebar { position: fixed; top: 0; bottom: 0; left: 0; width: var(--sb); overflow-y: auto; padding: 1.2rem 1rem;
  background: #f7f8fa; border-right: 1px solid var(--bd); }
#quarto-sidebar .site-title { display: block; font-weight: 700; font-size: 1.25rem; color: var(--fg); text-decoration: none; margin-bottom: .2rem; }
#quarto-sidebar .site-description { font-size: .8rem; color: var(--muted); margin-bottom: 1rem; }
#quarto-sidebar ol { list-style: none; padding: 0; margin: 0; }
#quarto-sidebar li { margin: .1rem 0; }
#quarto-sidebar .sidebar-section { font-size: .8rem; text-transform: uppercase; color: var(--muted); margin-top: .8rem; }
a.sidebar-link { display: block; padding: .25rem .5rem; border-radius: .3rem; color: #343a40; text-decoration: none; font-size: .93rem; }
a.sidebar-link:hover { background: #e9ecef; }
a.sidebar-link.active { background: var(--accent); color: white; }
main.content { margin-left: var(--sb); padding: 2rem 3rem 4rem; max-width: calc(var(--sb) + 62rem); }
header#title-block-header h1.title { margin: 0 0 .3rem; font-size: 2.2rem; }
header#title-block-header .description { color: var(--muted); font-size: 1.1rem; margin: 0 0 1.5rem; }
a { color: var(--accent); }
h2 { border-bottom: 1px solid var(--bd); padding-bottom: .2rem; margin-top: 2rem; }
table { border-collapse: collapse; margin: 1rem 0; }
th, td { border: 1px solid var(--bd); padding: .3rem .6rem; }
blockquote { margin: 1rem 0; padding: .3rem 1rem; border-left: 4px solid var(--bd); color: #495057; }
code { font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, monospace; font-size: .88em; }
:not(pre) > code { background: var(--code); padding: .1em .3em; border-radius: .2rem; }
.cell { margin: 1rem 0; }
.cell-markdown pre { background: var(--code); padding: .6rem .8rem; overflow-x: auto; }
.cell-code .highlight, pre.cell-output { margin: 0; }
.cell-code .highlight pre { background: var(--code); border-left: 3px solid var(--accent); padding: .6rem .8rem; overflow-x: auto; margin: 0; }
pre.cell-output { padding: .5rem .8rem; overflow-x: auto; border-left: 3px solid var(--bd); white-space: pre-wrap; }
pre.cell-output-stderr { background: #fff8e6; }
pre.cell-output-error { background: #fdecec; }
.cell-output-display { margin: .5rem 0; overflow-x: auto; }
figure.figure { margin: .5rem 0; }
figure.figure img { max-width: 100%; height: auto; }
figcaption { color: var(--muted); font-size: .9rem; }
details.code-fold > summary { cursor: pointer; color: var(--muted); font-size: .9rem; }
div.math.block { overflow-x: auto; margin: .6rem 0; }
math { font-size: 1.1em; }
code.math-src { background: #fff8e6; }
div.math.block code.math-src { display: block; padding: .4rem .6rem; }
.callout { border-left: 4px solid var(--accent); background: #f3f8fe; padding: .2rem 1rem; margin: 1rem 0; }
.callout-warning, .callout-caution, .build-warning { border-left-color: #ff9800; background: #fff8e6; }
.build-warning { border-left: 4px solid #d9534f; padding: .5rem 1rem; margin: 1rem 0; }
.build-warning pre { white-space: pre-wrap; font-size: .8rem; }
.widget-note { background: #f3f8fe; padding: .4rem .8rem; border-left: 3px solid var(--accent); }
footer.page-footer { margin-left: var(--sb); padding: 1rem 3rem; color: var(--muted); font-size: .8rem; border-top: 1px solid var(--bd); }
@media (max-width: 800px) { #quarto-sidebar { position: static; width: auto; } main.content, footer.page-footer { margin-left: 0; padding: 1rem; } }
"""

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="bsdual tools/build_docs.py (offline; nbdev proc_nbs)">
<title>{title} – {site}</title>
<meta name="description" content="{desc_attr}">
<link rel="stylesheet" href="{up}site.css">{extra_css}
</head>
<body>
<nav id="quarto-sidebar" class="sidebar" aria-label="Course">
<a class="site-title" href="{up}index.html">{site}</a>
<div class="site-description">{site_desc}</div>
<ol class="sidebar-menu">
{nav}
</ol>
</nav>
<main class="content" id="quarto-document-content">
<header id="title-block-header"><h1 class="title">{title_html}</h1>{desc}</header>
{warning}
{body}
</main>
<footer class="page-footer">Built by <code>tools/build_docs.py</code> from <code>{source}</code>: executed with IN_TEST=1 (the small CI sizes), processed by nbdev.</footer>
</body>
</html>
"""


def _sidebar_entries(cfg):
    "nbdev's sidebar.yml (written by `nbdev_sidebar`, as nbdev-docs does) -> [(section or None, source path)]."
    import yaml
    from nbdev.quarto import nbdev_sidebar, refresh_quarto_yml
    nbs = Path(cfg.nbs_path)
    cwd = os.getcwd()
    try:
        os.chdir(cfg.config_path)
        refresh_quarto_yml()  # nbs/nbdev.yml (generated; .gitignore'd), as nbdev-docs does
        nbdev_sidebar.__wrapped__(path=str(nbs))
    finally: os.chdir(cwd)
    y = yaml.safe_load((nbs / 'sidebar.yml').read_text()) or {}
    contents = (((y.get('website') or {}).get('sidebar') or {}).get('contents')) or []
    res = []

    def walk(items, section):
        for it in items:
            if isinstance(it, str): res.append((section, it))
            elif isinstance(it, dict):
                if 'href' in it and 'contents' not in it: res.append((section, it['href']))
                elif 'contents' in it:
                    if it.get('href'): res.append((it.get('section'), it['href']))
                    walk(it['contents'], it.get('section') or section)
    walk(contents, None)
    return res


def _site_meta(cfg):
    import yaml
    nbs = Path(cfg.nbs_path)
    title, desc = cfg.get('title') or cfg.lib_name, cfg.get('description', '')
    for f in (nbs / 'nbdev.yml', Path(cfg.config_path) / '_quarto.yml'):
        if f.exists():
            w = (yaml.safe_load(f.read_text()) or {}).get('website') or {}
            title, desc = w.get('title', title), w.get('description', desc)
    return title, desc


_ATTR = re.compile(r'(<(?:a|img|link|script|source)\b[^>]*?\s(?:href|src)=")([^"]*)(")', re.I)
_A_SOURCE = re.compile(r'<a\b[^>]*href="(/blob/[^"]*)"[^>]*>(.*?)</a>', re.I | re.S)


def _fix_links(body: str, page_of: dict, baseurl: str, git_url: str, warn) -> str:
    "Make nbdev's site-absolute links relative, map `x.ipynb` links to their pages."
    if not git_url: body = _A_SOURCE.sub('', body)  # nbdev's [source] links need `git_url`; there is none

    def fix(m):
        url = html.unescape(m.group(2))
        if re.match(r'^(?:[a-z][a-z0-9+.-]*:|//|#)', url, re.I) or not url: return m.group(0)
        path, sep, frag = url.partition('#')
        if baseurl and baseurl != '' and path.startswith(baseurl): path = path[len(baseurl):]
        path = path.lstrip('/')
        stem = re.sub(r'\.(ipynb|qmd|md)$', '', path)
        for k in (path, stem + '.ipynb', stem + '.qmd', stem + '.md'):
            if k in page_of: path = page_of[k]; break
        new = path + (sep + frag if sep else '')
        return m.group(1) + html.escape(new, quote=True) + m.group(3)
    return _ATTR.sub(fix, body)


def build_site(cfg, out: Path, status=None) -> dict:
    "Render the processed notebooks in `_proc/` into `out`. -> summary"
    from fastcore.nbio import read_nb  # noqa: F401  (nbdev dependency; JSON is enough here)
    root = Path(cfg.config_path)
    proc = root / PROC_DIR
    status = status or {}
    site, site_desc = _site_meta(cfg)
    entries = _sidebar_entries(cfg)
    readme = cfg.get('readme_nb', 'index.ipynb')
    tmp = out.with_name(out.name + '.tmp')
    shutil.rmtree(tmp, ignore_errors=True); tmp.mkdir(parents=True)

    pages = []  # (section, src, html name, title, desc, cells)
    for section, src in entries:
        p = proc / src
        if not p.exists(): p = proc / Path(src).with_suffix('')  # qmd scripts
        if not p.exists():
            print(f'build_docs: warning: {src} has no processed page in {proc}', file=sys.stderr); continue
        if p.suffix == '.ipynb':
            nb = json.loads(p.read_text(encoding='utf-8'))
            fm, cells = _frontmatter(nb)
        else:
            text = p.read_text(encoding='utf-8')
            fm, cells = {}, [{'cell_type': 'markdown', 'source': text}]
            m = re.match(r'^---\n(.*?)\n---\n', text, re.S)
            if m:
                import yaml
                fm = yaml.safe_load(m.group(1)) or {}
                cells = [{'cell_type': 'markdown', 'source': text[m.end():]}]
        name = fm.get('output-file') or (Path(src).stem + '.html')
        if src == readme or Path(src).name == readme: name = 'index.html'
        title = fm.get('title') or _first_heading(cells) or Path(src).stem
        pages.append((section, src, name, str(title), str(fm.get('description') or ''), cells))
    if not any(n == 'index.html' for _, _, n, *_ in pages):
        print('build_docs: warning: no README notebook; writing a plain index.html', file=sys.stderr)
        lst = '\n'.join(f'- [{t}]({n})' for _, _, n, t, _, _ in pages)
        pages.insert(0, (None, '(generated)', 'index.html', site, site_desc,
                         [{'cell_type': 'markdown', 'source': f'## Lessons\n\n{lst}'}]))

    page_of = {}
    for _, src, name, *_ in pages:
        page_of[src] = name; page_of[Path(src).name] = name; page_of[name] = name
    (tmp / 'site.css').write_text(_CSS + _pygments_css())
    extra_css = ''
    if (Path(cfg.nbs_path) / 'styles.css').exists():
        shutil.copyfile(Path(cfg.nbs_path) / 'styles.css', tmp / 'styles.css')
        extra_css = '\n<link rel="stylesheet" href="{up}styles.css">'
    baseurl, git_url = cfg.get('doc_baseurl', '/') or '/', cfg.get('git_url', '') or ''
    summary = {'pages': [], 'figures': 0}
    for section, src, name, title, desc, cells in pages:
        up = '../' * (len(Path(name).parts) - 1)
        nav, last = [], None
        for s2, src2, name2, title2, *_ in pages:
            if s2 and s2 != last: nav.append(f'<li class="sidebar-section">{html.escape(str(s2))}</li>')
            last = s2
            href = os.path.relpath(name2, Path(name).parent) if up else name2
            act = ' active' if name2 == name else ''
            nav.append(f'<li class="sidebar-item"><a class="sidebar-link{act}" href="{html.escape(href)}">'
                       f'{render_md_inline(title2)}</a></li>')
        pg = Page(tmp, Path(name).with_suffix('').as_posix().replace('/', '__'))
        body = render_cells(pg, cells) if src != '(generated)' else render_md(cells[0]['source'])
        body = _fix_links(body, page_of, baseurl, git_url, None)
        st = status.get(src) or status.get(str(Path(src)))
        warning = ''
        if st and not st.get('ok'):
            warning = (f'<div class="build-warning"><strong>This page was built without its outputs:</strong> '
                       f'<code>{html.escape(src)}</code> did not run. <pre>{html.escape(st.get("message", ""))}</pre></div>')
        doc = _PAGE.format(title=html.escape(re.sub(r'[`*_]', '', title)), site=html.escape(site),
                           title_html=render_md_inline(title), up=up, extra_css=extra_css.format(up=up),
                           desc=f'<p class="description">{render_md_inline(desc)}</p>' if desc else '',
                           desc_attr=html.escape(desc), site_desc=html.escape(site_desc), nav='\n'.join(nav),
                           warning=warning, body=body, source=html.escape(f'{Path(cfg.nbs_path).name}/{src}'))
        (tmp / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp / name).write_text(doc, encoding='utf-8')
        summary['pages'].append({'src': src, 'page': name, 'title': title, 'figures': pg.n_fig})
        summary['figures'] += pg.n_fig
    _copy_assets(tmp, Path(cfg.nbs_path))
    (tmp / '.nojekyll').write_text('')
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return summary


def _copy_assets(site: Path, nbs: Path):
    "Copy local files that pages refer to (images in markdown, ...) from nbs/ into the site."
    for f in site.rglob('*.html'):
        for m in re.finditer(r'\s(?:src|href)="([^"#?]+)', f.read_text(encoding='utf-8')):
            u = html.unescape(m.group(1))
            if re.match(r'^(?:[a-z][a-z0-9+.-]*:|//)', u, re.I): continue
            tgt = (f.parent / u).resolve()
            if tgt.exists(): continue
            try: rel = tgt.relative_to(site.resolve())
            except ValueError: continue
            s = nbs / rel
            if s.is_file() and s.suffix not in ('.ipynb', '.py', '.yml'):
                tgt.parent.mkdir(parents=True, exist_ok=True); shutil.copy2(s, tgt)


def _pygments_css():
    from pygments.formatters import HtmlFormatter
    return HtmlFormatter(style='friendly').get_style_defs('.highlight')


# ----------------------------------------------------------------------------- quarto path
def build_quarto(cfg):
    "nbdev's own `nbdev_docs` on the executed copies: Quarto renders pages with their outputs."
    from nbdev.quarto import nbdev_docs, refresh_quarto_yml
    root = Path(cfg.config_path)
    os.chdir(root)
    refresh_quarto_yml()  # nbs/nbdev.yml; nbdev_docs needs it beside the notebooks it is given
    shutil.copy2(Path(cfg.nbs_path) / 'nbdev.yml', root / EXEC_DIR / 'nbdev.yml')
    nbdev_docs.__wrapped__(path=str(root / EXEC_DIR))


# ----------------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                 epilog='See the module docstring (and CONTRIBUTING.md) for how outputs reach the pages.')
    ap.add_argument('--root', type=Path, default=REPO, help='project root (holds pyproject.toml) [repo]')
    ap.add_argument('--out', type=Path, default=None, help="output folder [pyproject's doc_path: _docs]")
    ap.add_argument('--jobs', type=int, default=int(os.environ.get('BSDUAL_DOCS_JOBS', 2)),
                    help='notebooks executed at once [2]')
    ap.add_argument('--budget', type=float, default=float(os.environ.get('BSDUAL_DOCS_BUDGET', 180)),
                    help='wall-clock seconds allowed per notebook (execution + processing) [180]')
    ap.add_argument('--no-exec', action='store_true', help="don't execute: render the outputs saved in the notebooks")
    ap.add_argument('--force', action='store_true', help='re-execute every notebook (ignore the cache)')
    ap.add_argument('--keep-going', action='store_true', help='exit 0 even when a notebook failed')
    ap.add_argument('--quarto', action='store_true', help="render with quarto (nbdev's nbdev_docs) after executing")
    ap.add_argument('--_worker', metavar='NB', help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    root = a.root.resolve()
    if a._worker: return _worker(root, a._worker, not a.no_exec)

    t0 = time.time()
    cfg = _cfg(root)
    out = (a.out or Path(cfg.doc_path)).resolve()
    print(f'build_docs: executing notebooks of {Path(cfg.nbs_path).relative_to(root)}/ '
          f'({"no-exec" if a.no_exec else f"{a.jobs} at a time, {a.budget:.0f} s budget each"})', flush=True)
    status = execute_all(cfg, jobs=a.jobs, budget=a.budget, force=a.force, execute=not a.no_exec)
    t1 = time.time()
    if a.quarto:
        build_quarto(cfg)
        summary = {'pages': list((Path(cfg.doc_path)).rglob('*.html')), 'figures': 'quarto'}
    else:
        summary = build_site(cfg, out, status)
    failed = [k for k, v in status.items() if not v['ok']]
    ran = [v['seconds'] for v in status.values() if not v.get('cached')]
    print(f'build_docs: {len(status)} notebooks ({len(status) - len(ran)} cached), execution {t1 - t0:.1f} s'
          f'{f" (slowest {max(ran):.1f} s)" if ran else ""}, rendering {time.time() - t1:.1f} s; '
          f'{len(summary["pages"])} pages, {summary["figures"]} figures -> {out}/index.html')
    for k in failed:
        print(f'build_docs: FAILED {k}: {status[k]["message"]}', file=sys.stderr)
    if failed and not a.keep_going:
        print(f'build_docs: {len(failed)} notebook(s) failed; their pages carry a warning banner '
              f'(logs in {EXEC_DIR}/.logs/)', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
