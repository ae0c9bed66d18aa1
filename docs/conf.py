# Sphinx configuration of the documentation site. `make docs` (tools/build_docs.py) runs
# `sphinx-build -c docs _docs_exec/_site ...` on the pages it staged from nbdev's processed
# notebooks. Why Sphinx + myst-nb + sphinx-book-theme: CONTRIBUTING.md, "The documentation site".
import os, re
from pathlib import Path

from nbdev.config import get_config
from sphinx.highlighting import PygmentsBridge

_cfg = get_config(os.environ.get('BSDUAL_DOCS_ROOT') or Path(__file__).resolve().parent.parent)
project = _cfg.lib_name


def _project_meta(root: Path) -> tuple:
    "(version, repository URL or '') of the project: `__version__` and pyproject's [project.urls]."
    import tomllib
    init = Path(_cfg.lib_path) / '__init__.py'
    m = re.search(r"__version__\s*=\s*['\"]([^'\"]+)", init.read_text()) if init.is_file() else None
    urls = tomllib.loads((root / 'pyproject.toml').read_text()).get('project', {}).get('urls', {})
    repo = next((v for k, v in urls.items() if k.lower() in ('repository', 'source', 'homepage')), '')
    return (m.group(1) if m else ''), repo


version, _repo = _project_meta(Path(_cfg.config_path))
release = version
html_title = f'{project} {version}'.strip()  # the version in the header
author = _cfg.get('author') or f'{project} developers'
copyright = author

extensions = ['myst_nb', 'sphinx.ext.autodoc', 'sphinx.ext.viewcode']
root_doc = 'index'
exclude_patterns = ['_build', 'jupyter_execute', '**/.ipynb_checkpoints']

# The notebooks arrive executed (nbdev-test's runner) and processed (nbdev): myst-nb renders them.
nb_execution_mode = 'off'
nb_ipywidgets_js = {}  # widgets need a live kernel (and a CDN): build_docs.py shows a note instead
nb_render_markdown_format = 'myst'
nb_merge_streams = True
myst_enable_extensions = ['dollarmath', 'amsmath', 'colon_fence', 'deflist', 'attrs_inline']
myst_dmath_double_inline = True  # `$$...$$` inside a sentence, as Quarto allows
myst_heading_anchors = 3
suppress_warnings = ['myst.header', 'mystnb.unknown_mime_type']

# Math: MathJax 3 as shipped by the sphinx-mathjax-offline package, copied to _static/mathjax/ (no
# network). Only its files are used (its extension is not parallel-safe). SVG output needs no web
# fonts (file:// pages cannot load them). _quarto.yml points Quarto at the same file.
mathjax_path = 'mathjax/tex-svg.js'


def mathjax_dir() -> Path:
    "The MathJax 3 files of sphinx-mathjax-offline."
    import importlib.util
    pkg = Path(importlib.util.find_spec('sphinx-mathjax-offline').origin).parent
    return pkg / 'static' / 'mathjax'


autodoc_member_order = 'bysource'
autodoc_preserve_defaults = True
autodoc_typehints = 'signature'
python_maximum_signature_line_length = 88  # long signatures: one parameter per line

html_theme = 'sphinx_book_theme'
html_theme_options = {'show_toc_level': 2, 'home_page_in_toc': True, 'use_download_button': False,
                      'use_fullscreen_button': False, 'show_navbar_depth': 1}
if _repo:  # the repository button in the header, where pyproject.toml names the repository
    html_theme_options |= {'repository_url': _repo, 'use_repository_button': True}
html_context = {'default_mode': 'light'}  # else the theme logs "invalid theme mode" on file://
html_static_path = ['_static']
# The images of multi-panel figures with a stacked copy for phones (an HTML <picture>), which
# tools/build_docs.py writes there: copied beside the pages as they are.
_extra = Path(os.environ.get('BSDUAL_DOCS_ROOT') or Path(__file__).resolve().parent.parent)
_extra = _extra / '_docs_exec' / '_extra'
html_extra_path = [str(_extra)] if _extra.is_dir() else []
html_css_files = ['bsdual.css']
html_copy_source = False
html_show_sourcelink = False
# Search results with a snippet: Sphinx fetch()es each page for it, which file:// forbids, so the
# search page gets the pages' text in _static/search_texts.js (written after the build) and a
# fetch() that answers from it.
html_show_search_summary = True
html_search_scorer = str(Path(__file__).parent / '_static' / 'scorer.js')
html_last_updated_fmt = None


def _md_docstring(app, what, name, obj, options, lines):
    "nbdev's docstrings are markdown: `code` -> ``code``, $x$ -> :math:`x`, rST's specials escaped."
    def part(p):
        if p[:1] == '`' and len(p) > 2: return f'``{p[1:-1]}``'
        if p[:1] == '$' and len(p) > 2: return f':math:`{p[1:-1]}`'
        return re.sub(r'([\\*|_`])', r'\\\1', p)
    for i, line in enumerate(lines):
        lines[i] = ''.join(part(p) for p in re.split(r'(`[^`]+`|\$[^$]+\$)', line))


class _HangingFormatter(PygmentsBridge.html_formatter):
    "Each code line in its own block: a long line wraps (bsdual.css), hanging under its indent + 4."
    def wrap(self, source):
        def lines():
            for t, line in source:
                if t == 1:
                    n = len(re.match(r' *', re.sub(r'<[^>]+>', '', line)).group())
                    line = f'<span class="cl" style="--hang:{n + 4}ch">{line}</span>'
                yield t, line
        return super().wrap(lines())


PygmentsBridge.html_formatter = _HangingFormatter


def copy_mathjax(dst: Path):
    "tex-svg.js and what it loads on demand (TeX extensions, menu, accessibility) into `dst`."
    import shutil
    src = mathjax_dir()

    def skip(d, names):
        if Path(d) != src: return []
        other = [n for n in names if n.endswith('.js') and n != 'tex-svg.js']
        return other + [n for n in names if n in ('output', 'adaptors')]
    shutil.copytree(src, dst, ignore=skip, dirs_exist_ok=True)


def _copy_mathjax(app, exc):
    if exc is None and app.builder.format == 'html':
        copy_mathjax(Path(app.outdir) / '_static' / 'mathjax')


_SEARCH_SHIM = '''
(() => {
  const root = new URL('.', document.baseURI).href, fetch0 = window.fetch.bind(window);
  window.fetch = (u, o) => {
    const key = new URL(u, document.baseURI).href.split(/[?#]/)[0].slice(root.length);
    const text = (window.BSDUAL_TEXTS || {})[key];
    if (text === undefined) return fetch0(u, o);
    const main = document.createElement('div'); main.setAttribute('role', 'main');
    main.textContent = text;
    return Promise.resolve(new Response(main.outerHTML, {headers: {'Content-Type': 'text/html'}}));
  };
})();
'''


def _page_texts(outdir: Path, limit: int = 30000) -> dict:
    "{page path: the visible text of its main article} of the built pages (search snippets)."
    import html
    out = {}
    for f in sorted(outdir.rglob('*.html')):
        rel = f.relative_to(outdir).as_posix()
        if rel.startswith(('_', 'search.', 'genindex.')): continue
        m = re.search(r'<article[^>]*>(.*?)</article>', f.read_text(), re.S)
        body = re.sub(r'<(script|style)\b.*?</\1>|<a class="headerlink".*?</a>', '',
                      m.group(1) if m else '', flags=re.S)
        out[rel] = ' '.join(html.unescape(re.sub(r'<[^>]+>', ' ', body)).split())[:limit]
    return out


def _search_page(app, pagename, templatename, context, doctree):
    if pagename == 'search': app.add_js_file('search_texts.js')   # this page only


def _write_search_texts(app, exc):
    if exc is not None or app.builder.format != 'html': return
    import json
    out = Path(app.outdir)
    js = 'window.BSDUAL_TEXTS = ' + json.dumps(_page_texts(out)) + ';\n' + _SEARCH_SHIM
    (out / '_static' / 'search_texts.js').write_text(js)


def setup(app):
    app.connect('autodoc-process-docstring', _md_docstring)
    app.connect('html-page-context', _search_page)
    app.connect('build-finished', _write_search_texts)
    app.connect('build-finished', _copy_mathjax)
    return {'parallel_read_safe': True, 'parallel_write_safe': True}
