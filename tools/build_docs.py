#!/usr/bin/env python
"""Build the documentation site `_docs/`: notebooks executed, processed by nbdev, rendered by Sphinx

1. Execute. The notebooks are committed without outputs. Each one runs in its own process, in a
   scratch copy `_docs_exec/` (never in `nbs/`), through nbdev-test's runner (`nbdev.test.test_nb`,
   save=True) with IN_TEST=1, OMP_NUM_THREADS=1, `--jobs` at a time and a budget per notebook; a
   figure of panels side by side also gets a stacked copy for phones (tools/stack_figures.py). A
   notebook whose source and `bsdual/*.py`, `*.ini`, `pyproject.toml`, tools/stack_figures.py are
   unchanged since its last good run is not run again (`--force` re-runs all; `--no-exec` uses the
   outputs saved in them).
2. Process. nbdev's per-notebook docs step (what `nbdev.serve.proc_nbs` runs: `nbdev.serve_drv.main`
   with `FilterDefaults`) into `_docs_exec/_proc/`: `#| hide`, `#| export` cells go, show_doc comes.
3. Stage (the glue below). Each processed notebook becomes a myst-nb page in `_docs_exec/_site/`:
   Quarto directives -> myst-nb tags (the code of `#| exports` cells shown, not folded), `output:
   asis` markdown -> markdown, nbdev's symbol links -> Sphinx cross-references into one API page
   per module (autodoc), figure captions, a link to the notebook source; `index.ipynb` is the home
   page with the course toctree (file-name order, `9N_*` notebooks as appendices).
4. Render. `sphinx-build` with `docs/conf.py` (myst-nb, sphinx-book-theme, offline MathJax).

With `--quarto` steps 1-2 are the same, then nbdev's `nbdev_docs` renders with Quarto
(`_quarto.yml`) and the MathJax that both paths use is put beside the pages. A failing notebook
fails the build: nothing is rendered or published, the build exits 1 and prints why. With
`--keep-going` the other pages are published and the failed ones left out (exit 0). Logs:
`_docs_exec/.logs/`.
"""
from __future__ import annotations

import argparse, hashlib, importlib, inspect, json, os, re, shutil, signal, subprocess, sys, time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXEC, PROC, SITE = '_docs_exec', '_docs_exec/_proc', '_docs_exec/_site'
_ANSI = re.compile(r'\x1B(?:[@-Z\\-_]|\[[0-?]*[ -/]*[@-~])')
_DIRECTIVE = re.compile(r'^\s*#\|\s*([\w-]+)\s*:\s*(.*?)\s*$')
_WIDGET = 'application/vnd.jupyter.widget-view+json'
STACK_BELOW_PX = 760  # below this viewport width a multi-panel figure shows its stacked copy
EXTRA, FIGURES = '_docs_exec/_extra', '_figures'  # Sphinx's html_extra_path: <picture> images
sys.path.insert(0, str(Path(__file__).resolve().parent))   # tools/stack_figures.py


def _cfg(root: Path):
    from nbdev.config import get_config
    cfg = get_config(root)
    if Path(cfg.config_path).resolve() != root.resolve():
        raise SystemExit(f'build_docs: no [tool.nbdev] in {root}/pyproject.toml')
    return cfg


def _notebooks(cfg):
    "The notebooks nbdev sees (no `_`/`.` names), in file-name order."
    from nbdev.doclinks import nbglob
    nbs = Path(cfg.nbs_path)
    return sorted(Path(f).relative_to(nbs) for f in nbglob(nbs, as_path=True))


# ------------------------------------------------------------------ 1-2: execute + process
def _stack_figures_in(shell_cls):
    "Each shell `shell_cls` makes also renders a stacked copy of multi-panel figures (phones)."
    import stack_figures
    init = shell_cls.__init__

    def __init__(self, *a, **kw):
        init(self, *a, **kw); stack_figures.install(self)
    shell_cls.__init__ = __init__


def _worker(root: Path, name: str, execute: bool) -> int:
    "Subprocess body: run one staged notebook as nbdev-test does (saving outputs), then process it."
    os.chdir(root)
    cfg, src, dst = _cfg(root), root / EXEC / name, root / PROC / name
    ok = True
    if execute:
        from nbdev.test import test_nb
        from execnb.shell import CaptureShell
        _stack_figures_in(CaptureShell)
        flags = cfg.tst_flags
        flags = flags.split() if isinstance(flags, str) else list(flags or [])
        ok, secs = test_nb(src, skip_flags=flags, basepath=cfg.config_path, save=True,
                           cell_timeout=cfg.get('cell_timeout') or 600)
        print(f'executed {name}: {"ok" if ok else "FAILED"} in {secs:.1f} s', flush=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    import nbdev.serve_drv
    from nbdev.processors import FilterDefaults, exec_show_docs
    try: nbdev.serve_drv.main((src, dst, FilterDefaults))
    except Exception:  # keep a page without API docs, report the failure (exit 4)
        import traceback; traceback.print_exc()

        class NoShowDoc(FilterDefaults):
            def base_procs(self):
                return [p for p in super().base_procs() if p is not exec_show_docs]
        nbdev.serve_drv.main((src, dst, NoShowDoc))
        return 4 if ok else 3
    return 0 if ok else 3


_FAILED = {3: 'execution failed (as nbdev-test would):\n',
           4: "nbdev's docs processing failed (nbdev-docs fails the same way): it re-runs the "
              'exported cells and every cell with an import statement in a fresh namespace; put '
              'imports in cells of their own. The page has no API docs (show_doc).\n'}


def _run_one(root: Path, name: str, execute: bool, budget: float):
    "`_worker` in a fresh process group, killed after `budget` s. -> (ok, seconds, message)"
    env = dict(os.environ, IN_TEST='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1', MPLBACKEND='agg',
               PYTHONUNBUFFERED='1')
    cmd = [sys.executable, __file__, '--root', str(root), '--_worker', name]
    if not execute: cmd.append('--no-exec')
    log, t0 = root / EXEC / '.logs' / (name.replace('/', '__') + '.log'), time.time()
    with open(log, 'w') as fh:
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=root, env=env,
                             start_new_session=True)
        try: rc = p.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL); p.wait()
            return False, time.time() - t0, f'over the time budget of {budget:.0f} s (killed)'
    if rc == 0: return True, time.time() - t0, ''
    tail = ''.join(_ANSI.sub('', log.read_text(errors='replace')).splitlines(True)[-25:])
    return False, time.time() - t0, _FAILED.get(rc, f'processing failed (exit {rc}):\n') + tail


def execute_all(cfg, jobs=2, budget=300.0, force=False, execute=True):
    "Stage, execute (cached) and process every notebook. -> {nb: {ok, seconds, cached, message}}"
    root, nbs, ex = Path(cfg.config_path), Path(cfg.nbs_path), Path(cfg.config_path) / EXEC
    notebooks = _notebooks(cfg)
    for f in nbs.rglob('*'):  # data files beside the notebooks (symlinks arrive as files)
        rel = f.relative_to(nbs)
        if f.is_file() and f.suffix != '.ipynb' and not any(p.startswith('.') for p in rel.parts):
            (ex / rel).parent.mkdir(parents=True, exist_ok=True); shutil.copyfile(f, ex / rel)
    for d in (ex / '.logs', root / PROC): d.mkdir(parents=True, exist_ok=True)
    for f in list(ex.glob('*.ipynb')) + list((root / PROC).glob('*.ipynb')):
        if Path(f.name) not in notebooks: f.unlink()
    cache_f = ex / '.cache.json'
    cache = json.loads(cache_f.read_text()) if cache_f.exists() else {}
    h = hashlib.sha1(sys.version.encode())
    deps = sorted(Path(cfg.lib_path).rglob('*.py')) + sorted(root.glob('*.ini'))
    deps += sorted(Path(cfg.lib_path).glob('*.mplstyle'))          # the lessons' figure style
    for f in deps + [root / 'pyproject.toml']:
        if '__pycache__' in f.parts: continue
        h.update(str(f.relative_to(root)).encode() + f.read_bytes())
    h.update((Path(__file__).parent / 'stack_figures.py').read_bytes())   # the stacked copies
    todo, res, mode = [], {}, 'exec' if execute else 'saved'
    for rel in notebooks:
        key = hashlib.sha1(h.hexdigest().encode() + (nbs / rel).read_bytes()).hexdigest()
        hit = not force and cache.get(str(rel)) == {'key': key, 'mode': mode}
        hit = hit and (root / PROC / rel).exists()
        if not hit: shutil.copyfile(nbs / rel, ex / rel)
        todo.append((str(rel), key, hit))

    def one(item):
        name, key, hit = item
        if hit: return name, key, True, 0.0, '', True
        ok, dt, msg = _run_one(root, name, execute, budget)
        print(f'  {name}: {"ok" if ok else "FAILED"} ({dt:.1f} s)', flush=True)
        return name, key, ok, dt, msg, False

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        for name, key, ok, dt, msg, hit in pool.map(one, todo):
            res[name] = dict(ok=ok, seconds=dt, cached=hit, message=msg)
            if ok: cache[name] = {'key': key, 'mode': mode}
            else: cache.pop(name, None)
    cache_f.write_text(json.dumps(cache, indent=1))
    return res


# ------------------------------------------------------------------ 3: stage for Sphinx
def _src(x): return ''.join(x) if isinstance(x, list) else (x or '')
def _md(source, **kw): return {'cell_type': 'markdown', 'metadata': {}, 'source': source, **kw}


def _nb(cells):
    meta = {'kernelspec': {'name': 'python3', 'display_name': 'Python 3', 'language': 'python'},
            'language_info': {'name': 'python'}}
    return {'cells': cells, 'metadata': meta, 'nbformat': 4, 'nbformat_minor': 5}


def _pages(cfg):
    "[(notebook, docname, kind, title, description)] in file-name order; home, lesson, appendix."
    import yaml
    readme, out, seen = cfg.get('readme_nb', 'index.ipynb'), [], set()
    for rel in _notebooks(cfg):
        nb = json.loads((Path(cfg.config_path) / PROC / rel).read_text())
        c0 = nb['cells'][0] if nb['cells'] else {}
        raw = _src(c0.get('source')).strip().strip('-') if c0.get('cell_type') == 'raw' else ''
        fm = yaml.safe_load(raw) or {} if raw else {}
        num = (re.match(r'(\d+)_', rel.name) or [None, ''])[1]
        kind = 'appendix' if re.fullmatch(r'9\d', num) else 'lesson'
        kind = 'home' if rel.name == readme else kind
        doc = 'index' if kind == 'home' else Path(fm.get('output-file') or rel.stem).stem
        if doc in seen: doc = rel.stem
        seen.add(doc)
        title = str(fm.get('title') or rel.stem)
        title = f'{num} · {title}' if num and kind != 'home' else title
        out.append((rel, doc, kind, title, str(fm.get('description') or '')))
    return out


def _api(cfg):
    "nbdev's index -> {module: [(name, autodoc directive, members)]}, {page.html#anchor: symbol}."
    lib = Path(cfg.lib_path)
    d = (lib / '_modidx.py').exists() and importlib.import_module(f'{lib.name}._modidx').d['syms']
    mods, anchors = {}, {}
    for mod, syms in (d or {}).items():
        try: m = importlib.import_module(mod)
        except Exception as e:
            print(f'build_docs: warning: no API page for {mod}: {e}', file=sys.stderr); continue
        top = {}
        for full, (url, _) in syms.items():
            parts, obj = full[len(mod) + 1:].split('.'), m
            try:
                for p in parts: obj = getattr(obj, p)
            except AttributeError: continue
            if len(parts) > 2 or len(parts) == 2 and not inspect.isclass(getattr(m, parts[0])):
                continue  # documented: functions, classes and their members
            if any(p.startswith('_') for p in parts): continue  # the API is the public names
            top.setdefault(parts[0], []).extend(parts[1:])
            anchors[url] = full

        for n, o in ((n, getattr(m, n)) for n in top):  # methods a lesson attaches after the class
            if inspect.isclass(o):
                top[n] += [k for k, v in vars(o).items() if inspect.isfunction(v)
                           and not k.startswith('_') and v.__module__ == mod]

        def line(n):
            try: return inspect.getsourcelines(getattr(m, n))[1]
            except (TypeError, OSError): return 10 ** 9

        def kind(o):
            if inspect.isclass(o): return 'autoclass'
            return 'autofunction' if callable(o) else 'autodata'
        mods[mod] = [(n, kind(getattr(m, n)), top[n]) for n in sorted(top, key=line)]
    return mods, anchors


def _md_links(s, docs, anchors):
    "nbdev's links (`/page.html#sym`, `NN_x.ipynb`) -> Sphinx cross-references and page links."
    def fix(m):
        text, url = m.group(1), m.group(2)
        path, _, frag = url.lstrip('/').partition('#')
        full = anchors.get(f'{path}#{frag}')
        if full: return f'{{py:obj}}`{text.strip("`")} <{full}>`'
        stem = re.sub(r'\.(html|ipynb)$', '', path)
        return f'[{text}]({docs[stem]}.ipynb)' if stem in docs else m.group(0)
    s = re.sub(r'(?<!!)\[([^\]]*)\]\(([^)\s]+)\)', fix, s)
    return re.sub(r'^(:::+)\s*\{\.callout-(\w+)[^}]*\}\s*$', r'\1{\2}', s, flags=re.M)  # callouts


def _caption(head, given=''):
    "`#| fig-cap`, else the heading of the figure's section (never the prose above it). -> (md, alt)"
    cap = given or re.sub(r':$', '', head)
    return cap, re.sub(r'[`*_$\\{}]', '', re.sub(r'\[([^\]]*)\]\([^)]*\)', r'\1', cap))


def _picture(out, images: dict, alt=''):
    "An output with a stacked copy (tools/stack_figures.py) -> one HTML <picture> of both."
    import base64, html
    from stack_figures import MIME
    d = out.get('data', {})
    if MIME not in d or 'image/png' not in d: return out
    meta = out.get('metadata', {})

    def image(mime):   # -> ' src-ish path', ' width=.. height=..'; the file into `images`
        png = base64.b64decode(_src(d[mime]))
        name = f'{FIGURES}/{hashlib.sha1(png).hexdigest()[:16]}.png'
        images[name] = png
        m = meta.get(mime, {})
        return name, ''.join(f' {k}="{m[k]}"' for k in ('width', 'height') if k in m)
    (narrow, n_size), (wide, w_size) = image(MIME), image('image/png')
    tag = (f'<picture class="bsdual-stacked"><source media="(max-width: {STACK_BELOW_PX}px)" '
           f'srcset="{narrow}"{n_size}><img src="{wide}" alt="{html.escape(alt)}"{w_size}>'
           '</picture>')
    return {**out, 'data': {'text/html': tag}, 'metadata': {}}


def _as_class(md, classes):
    "fastcore prints a class's signature as `def Name(...)`: `class Name(...)` for the classes."
    return re.sub(r'^(```python\n)def (\w+)\(', lambda m: m.group(1) + ('class ' if m.group(2) in
                  classes else 'def ') + m.group(2) + '(', md, flags=re.M)


def _stage_nb(nb, page, docs, anchors, src_rel, classes=frozenset(), images=None):
    "One processed notebook -> the myst-nb notebook Sphinx renders (<picture> files into `images`)"
    images = {} if images is None else images
    rel, doc, kind, title, desc = page
    link = f'{{download}}`Notebook source: {Path(src_rel).parent.name}/{rel} <{src_rel}>`'
    head = f'# {title}\n\n' + (f'> {desc}\n\n' if desc else '') + link
    cells, last_head, n_fig = [_md(head)], '', 0
    body = nb['cells'][1:] if nb['cells'] and nb['cells'][0]['cell_type'] == 'raw' else nb['cells']
    for c in body:
        src = _src(c.get('source'))
        if c['cell_type'] == 'markdown' and 'THIS FILE WAS AUTOGENERATED' not in src:
            cells.append(_md(_md_links(src, docs, anchors)))
            heads = re.findall(r'^#+\s+(.+?)\s*$', src, flags=re.M)
            last_head = heads[-1] if heads else last_head
        if c['cell_type'] != 'code': continue
        lines, d = src.split('\n'), {}
        while lines and _DIRECTIVE.match(lines[0]):
            k, v = _DIRECTIVE.match(lines.pop(0)).groups(); d[k.lower()] = v.strip('"\'')
        off = lambda k: d.get(k, '').lower() in ('false', 'no', '0')
        if off('include'): continue
        outs = c.get('outputs', [])
        if d.get('output') == 'asis':  # show_doc: its markdown is part of the page, as in Quarto
            for o in outs:
                if 'text/markdown' not in o.get('data', {}): continue
                s = _src(o['data']['text/markdown'])  # without nbdev's rule and [source] link:
                s = re.sub(r'^\s*---\s*\n|\[source\]\([^)]*\)(\{[^}]*\})?', '', s)
                s = _as_class(s, classes)
                cells.append(_md(_md_links(s, docs, anchors)))
            if off('echo') or not lines: continue
            outs = []
        tags = ['remove-input'] * off('echo') + ['remove-output'] * off('output')
        # `code-fold: show` is nbdev's mark on `#| exports` cells (Quarto: a fold that starts open);
        # myst-nb's only fold, `hide-input`, starts closed, so such code is shown, unfolded
        fold = d.get('code-fold', 'false').lower()
        tags += ['hide-input'] * (fold not in ('false', 'no', 'show'))
        meta = {'tags': tags}
        if any(k.startswith('image/') for o in outs for k in o.get('data', {})):
            cap, alt = _caption(last_head, d.get('fig-cap', ''))
            n_fig += 1                                          # numbered on each page
            meta['mystnb'] = {'figure': {'caption': f'Figure {n_fig}. ' + _md_links(cap, docs,
                                         anchors)}, 'image': {'alt': alt}}
        alt = meta.get('mystnb', {}).get('image', {}).get('alt', '')
        keep = [_picture(o, images, alt) for o in outs if _WIDGET not in o.get('data', {})]
        cells.append({**c, 'source': '\n'.join(lines), 'outputs': keep, 'metadata': meta})
        if len(keep) < len(outs):  # a widget needs a live kernel
            cells.append(_md('*Interactive widget: run this notebook in JupyterLab (`make lab`).*'))
    for i, c in enumerate(cells): c['id'] = f'c{i}'  # stable: unchanged pages are not rebuilt
    return _nb(cells)


def _api_page(mod, members, lesson, src_rel):
    "The MyST page of one module: a link to its lesson, autodoc of nbdev's symbols."
    body = [f'# `{mod}`\n']
    if lesson: body.append(f'The API of lesson {{doc}}`../{lesson}` (source: {{download}}`'
                           f'{Path(src_rel).parent.name}/{Path(src_rel).name} <{src_rel}>`).\n')
    body.append(f'```{{eval-rst}}\n.. automodule:: {mod}\n   :no-members:\n```\n')
    for name, directive, attrs in members:
        opts = f'   :members: {", ".join(dict.fromkeys(attrs))}\n   :undoc-members:\n'
        opts = opts if attrs else ''
        body.append(f'```{{eval-rst}}\n.. {directive}:: {mod}.{name}\n{opts}```\n')
    return '\n'.join(body)


def _toctree(caption, entries):
    return f'```{{toctree}}\n:caption: {caption}\n:hidden:\n\n' + '\n'.join(entries) + '\n```'


def stage(cfg, status):
    "Write the Sphinx source folder `_docs_exec/_site/` (pages, API pages). -> the toctree"
    root, nbs = Path(cfg.config_path), Path(cfg.nbs_path)
    site = root / SITE
    pages = [p for p in _pages(cfg) if status.get(str(p[0]), {}).get('ok', True)]  # failed: out
    docs = {p[0].stem: p[1] for p in pages} | {p[1]: p[1] for p in pages}
    mods, anchors = _api(cfg)
    classes = {n for members in mods.values() for n, d, _ in members if d == 'autoclass'}
    files, exp, images = {}, {}, {}  # exp: module -> (notebook, page) that exports it
    for page in pages:
        rel, doc = page[0], page[1]
        code = '\n'.join(_src(c['source']) for c in json.loads((nbs / rel).read_text())['cells'])
        m = re.search(r'^#\|\s*default_exp\s+(\S+)', code, re.M)
        if m: exp.setdefault(f'{Path(cfg.lib_path).name}.{m.group(1)}', (rel, doc))
        nb = json.loads((root / PROC / rel).read_text())
        src_rel = os.path.relpath(nbs / rel, site)
        staged = _stage_nb(nb, page, docs, anchors, src_rel, classes, images)
        files[f'{doc}.ipynb'] = json.dumps(staged, indent=1)
    order = [m for p in pages for m, (_, d) in exp.items() if d == p[1] and m in mods]
    order += sorted(set(mods) - set(order))
    for mod in order:
        rel, doc = exp.get(mod, (None, None))
        src_rel = os.path.relpath(nbs / rel, site / 'api') if rel else ''
        files[f'api/{mod.split(".", 1)[-1]}.md'] = _api_page(mod, mods[mod], doc, src_rel)
    tree = [_toctree(cap, [f'{t} <{d}>' for _, d, k, t, _ in pages if k == kind])
            for kind, cap in (('lesson', 'Lessons'), ('appendix', 'Appendices'))
            if any(p[2] == kind for p in pages)]
    if order: tree.append(_toctree('API reference', [f'api/{m.split(".", 1)[-1]}' for m in order]))
    home = _nb([_md(f'# {cfg.lib_name}')])  # when there is no README notebook
    home = json.loads(files['index.ipynb']) if 'index.ipynb' in files else home
    home['cells'].append(_md('\n\n'.join(tree), id='toctree'))
    files['index.ipynb'] = json.dumps(home, indent=1)
    for f in [p for p in site.rglob('*') if p.is_file()] if site.exists() else []:
        if f.relative_to(site).as_posix() not in files: f.unlink()
    for name, text in files.items():  # unchanged files keep their mtime: Sphinx skips them
        f = site / name
        if f.exists() and f.read_text() == text: continue
        f.parent.mkdir(parents=True, exist_ok=True); f.write_text(text)
    extra = root / EXTRA                       # the <picture> images, copied beside the pages
    shutil.rmtree(extra, ignore_errors=True)
    for name, png in images.items():
        (extra / name).parent.mkdir(parents=True, exist_ok=True); (extra / name).write_bytes(png)
    return home['cells'][-1]['source']


# ------------------------------------------------------------------ 4: render
def _confdir(root: Path) -> Path:
    return root / 'docs' if (root / 'docs' / 'conf.py').exists() else REPO / 'docs'


def build_sphinx(cfg, out: Path, nav: str, jobs=2) -> int:
    "sphinx-build into `_docs_exec/_html/` (incremental; myst-nb writes beside it), copied to out."
    root = Path(cfg.config_path)
    nav_f = root / EXEC / '.nav'  # the toctree of the last build: if it changed, every page is
    rewrite = not nav_f.exists() or nav_f.read_text() != nav  # rewritten (-a), for its sidebar
    pypath = os.pathsep.join([str(root), os.environ.get('PYTHONPATH', '')])
    env = dict(os.environ, BSDUAL_DOCS_ROOT=str(root), PYTHONPATH=pypath)
    html, warn = root / EXEC / '_html', root / EXEC / 'sphinx-warnings.log'
    cmd = [sys.executable, '-m', 'sphinx', '-b', 'html', '-q', '-j', str(jobs), '-w', str(warn),
           '-c', str(_confdir(root)), '-d', str(root / EXEC / '_doctrees'), str(root / SITE),
           str(html)] + ['-a'] * rewrite
    rc = subprocess.run(cmd, cwd=root, env=env).returncode
    if rc == 0: nav_f.write_text(nav)
    text = warn.read_text() if warn.exists() else ''
    if text.strip(): print(f'build_docs: Sphinx warnings ({warn}):\n{text}', file=sys.stderr)
    if rc == 0:
        tmp = out.with_name(out.name + '.tmp')
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(html, tmp, ignore=shutil.ignore_patterns('.buildinfo*'))
        (tmp / '.nojekyll').write_text('')
        shutil.rmtree(out, ignore_errors=True); tmp.rename(out)
    return rc


def build_quarto(cfg):
    "nbdev's `nbdev_docs` on the executed copies (Quarto renders), the offline MathJax beside them."
    from nbdev.quarto import nbdev_docs, refresh_quarto_yml
    root = Path(cfg.config_path)
    os.chdir(root)
    refresh_quarto_yml()
    shutil.copy2(Path(cfg.nbs_path) / 'nbdev.yml', root / EXEC / 'nbdev.yml')
    nbdev_docs.__wrapped__(path=str(root / EXEC))
    sys.path.insert(0, str(_confdir(root)))
    from conf import copy_mathjax  # docs/conf.py: the offline MathJax 3 that both paths use
    copy_mathjax(Path(cfg.doc_path) / '_static' / 'mathjax')


def main(argv=None):
    env = os.environ.get
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--root', type=Path, default=REPO, help='project root (pyproject.toml) [repo]')
    ap.add_argument('--out', type=Path, default=None, help="output folder [doc_path: _docs]")
    ap.add_argument('--jobs', type=int, default=int(env('BSDUAL_DOCS_JOBS', 2)), help='at once [2]')
    ap.add_argument('--budget', type=float, default=float(env('BSDUAL_DOCS_BUDGET', 300)),
                    help='seconds allowed per notebook (execution + processing) [300]')
    ap.add_argument('--no-exec', action='store_true', help="use the outputs saved in the notebooks")
    ap.add_argument('--force', action='store_true', help='re-execute every notebook (no cache)')
    ap.add_argument('--keep-going', action='store_true', help='exit 0 even when a notebook failed')
    ap.add_argument('--quarto', action='store_true', help="render with Quarto (nbdev's nbdev_docs)")
    ap.add_argument('--_worker', metavar='NB', help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    root = a.root.resolve()
    if a._worker: return _worker(root, a._worker, not a.no_exec)
    t0 = time.time()
    cfg = _cfg(root)
    out = (a.out or Path(cfg.doc_path)).resolve()
    how = 'no-exec' if a.no_exec else f'{a.jobs} at a time, {a.budget:.0f} s budget each'
    print(f'build_docs: executing the notebooks of {Path(cfg.nbs_path).name}/ ({how})', flush=True)
    status = execute_all(cfg, jobs=a.jobs, budget=a.budget, force=a.force, execute=not a.no_exec)
    t1 = time.time()
    failed = [k for k, v in status.items() if not v['ok']]
    for k in failed: print(f'build_docs: FAILED {k}: {status[k]["message"]}', file=sys.stderr)
    if failed and not a.keep_going:                  # a failed notebook is never published
        print(f'build_docs: {len(failed)} notebook(s) failed: nothing rendered, {out} unchanged '
              f'(logs in {EXEC}/.logs/; --keep-going publishes the others)', file=sys.stderr)
        return 1
    if a.quarto: build_quarto(cfg); rc = 0
    else:
        sys.path.insert(0, str(root))  # the API pages import the library
        rc = build_sphinx(cfg, out, stage(cfg, status), a.jobs)
    ran = [v['seconds'] for v in status.values() if not v['cached']]
    slowest = f' (slowest {max(ran):.1f} s)' if ran else ''
    print(f'build_docs: {len(status)} notebooks ({len(status) - len(ran)} cached), '
          f'execution+processing {t1 - t0:.1f} s{slowest}, rendering {time.time() - t1:.1f} s '
          f'({"quarto" if a.quarto else "sphinx"}) -> {out}/index.html', flush=True)
    if rc:
        print(f'build_docs: sphinx-build failed (exit {rc})', file=sys.stderr); return 2
    if failed: print(f'build_docs: published without {", ".join(failed)} (--keep-going)',
                     file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
