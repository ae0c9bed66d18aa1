"""The style of the course's lessons: the code of every exported function is shown on the page
beside the prose that explains it, and cells and lines stay short enough to read.

For the lessons in CHECKED (to be extended to every lesson):

* every code cell that exports uses `#| exports` (code shown), not `#| export` or `#| exporti`
  (code hidden);
* no shown cell (every cell but `#| hide` code cells) has more than MAX_LINES lines;
* no line of any cell has more than MAX_COLS characters. The one exception is the description
  line (`> ...`) of a lesson's title cell: nbdev reads the page description and the module
  docstring from it, and only from a single line (a second `>` line is cut off the description).

And the site shows that code: nbdev marks `#| exports` cells `code-fold: show` (folded open), which
tools/build_docs.py must not turn into a collapsed `hide-input` cell.
"""
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHECKED = sorted(p.stem for p in (ROOT / 'nbs').glob('[0-9][0-9]_*.ipynb'))   # every lesson
MAX_LINES, MAX_COLS = 40, 100
_DIRECTIVE = re.compile(r'^\s*#\|\s*([\w-]+)')
_HIDDEN_EXPORT = ('export', 'exporti')


def _cells(name):
    "[(index, cell type, source lines, directive names)] of nbs/`name`.ipynb."
    nb = json.loads((ROOT / 'nbs' / f'{name}.ipynb').read_text())
    out = []
    for i, c in enumerate(nb['cells']):
        src = c['source'] if isinstance(c['source'], str) else ''.join(c['source'])
        lines = src.splitlines()
        dirs = []
        for line in lines if c['cell_type'] == 'code' else []:
            m = _DIRECTIVE.match(line)
            if not m: break
            dirs.append(m.group(1).lower())
        out.append((i, c['cell_type'], lines, dirs))
    return out


def _report(name, problems):
    return f'{name}.ipynb: {len(problems)} problem(s)\n' + '\n'.join(problems)


@pytest.mark.parametrize('name', CHECKED)
def test_exported_code_is_shown(name):
    problems = [f'  cell {i}: `#| {d}` hides the exported code; use `#| exports`'
                for i, kind, _, dirs in _cells(name) for d in dirs if d in _HIDDEN_EXPORT]
    assert not problems, _report(name, problems)


@pytest.mark.parametrize('name', CHECKED)
def test_shown_cells_are_short(name):
    problems = [f'  cell {i} ({kind}): {len(lines)} lines (at most {MAX_LINES}); first line: '
                f'{lines[0][:60]!r}'
                for i, kind, lines, dirs in _cells(name)
                if 'hide' not in dirs and len(lines) > MAX_LINES]
    assert not problems, _report(name, problems)


@pytest.mark.parametrize('name', CHECKED)
def test_lines_are_short(name):
    problems = []
    for i, kind, lines, _ in _cells(name):
        for j, line in enumerate(lines, 1):
            if len(line) <= MAX_COLS: continue
            if i == 0 and kind == 'markdown' and line.startswith('> '): continue  # description
            problems.append(f'  cell {i} ({kind}) line {j}: {len(line)} characters (at most '
                            f'{MAX_COLS}): {line[:60]!r}...')
    assert not problems, _report(name, problems)


def test_checked_lessons_exist():
    assert all((ROOT / 'nbs' / f'{n}.ipynb').is_file() for n in CHECKED)


def _build_docs():
    spec = importlib.util.spec_from_file_location('build_docs', ROOT / 'tools' / 'build_docs.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_site_shows_exported_code_expanded():
    "nbdev's processed `#| exports` cell is staged without `hide-input`; `code-fold: true` folds."
    bd = _build_docs()

    def code(src):
        return {'cell_type': 'code', 'metadata': {}, 'source': src, 'outputs': [],
                'execution_count': None}
    shown = code('#| code-fold: show\n#| code-summary: "Exported source"\n#| exports: true\n'
                 'def f(x):\n    return x')
    folded = code('#| code-fold: true\nprint(1)')
    page = (Path('01_x.ipynb'), '01_x', 'lesson', '01 · X', '')
    nb = bd._stage_nb({'cells': [shown, folded]}, page, {}, {}, '../nbs/01_x.ipynb')
    staged = [c for c in nb['cells'] if c['cell_type'] == 'code']
    assert staged[0]['source'] == 'def f(x):\n    return x'
    assert 'hide-input' not in staged[0]['metadata']['tags']
    assert 'hide-input' in staged[1]['metadata']['tags']


# Figures legible on the site. The page's column is about 750 px wide (Chromium at 1400 px), so a
# figure w inches wide (100 dpi, bsdual/course.mplstyle) is shown at min(1, 7.5 / w) of its size and a
# font of f pt appears at f * min(1.04, 7.8 / w) pt. Every figure size and font size written in a
# cell must come out at >= 9 pt; text at matplotlib's sizes counts at the style's smallest (11 pt,
# tick labels) where the notebook uses the course style, else at matplotlib's default (10 pt).
# Sizes computed at run time cannot be read here and are not checked.
MIN_PT, COLUMN_IN, DPI_SCALE = 9.0, 7.8, 1.04
_FIGSIZE = re.compile(r'figsize\s*=\s*\(\s*([0-9.]+)\s*,')
_FONTSIZE = re.compile(r'(?<![A-Za-z_])(?:fontsize|labelsize|size)\s*=\s*([0-9.]+)')
FIGURE_NOTEBOOKS = sorted(p.stem for p in (ROOT / 'nbs').glob('*.ipynb'))


def rendered_pt(size_pt: float, width_in: float) -> float:
    "The size on the site of `size_pt` text in a figure `width_in` inches wide."
    return size_pt * min(DPI_SCALE, COLUMN_IN / width_in)


def test_rendered_pt_by_hand():
    assert rendered_pt(10, 5) == 10 * 1.04           # narrower than the column: shown at 100 dpi
    assert rendered_pt(11, 15.6) == 11 * 0.5         # twice the column: half size


@pytest.mark.parametrize('name', FIGURE_NOTEBOOKS)
def test_figures_are_legible(name):
    cells = _cells(name)
    styled = any('bsdual.course' in line for _, _, lines, _ in cells for line in lines)
    base = 11.0 if styled else 10.0
    problems = []
    for i, kind, lines, _ in cells:
        if kind != 'code': continue
        src = '\n'.join(lines)
        widths = [float(w) for w in _FIGSIZE.findall(src)]
        w = max(widths, default=6.4)                     # matplotlib's default figure width
        if widths and rendered_pt(base, w) < MIN_PT:
            problems.append(f'  cell {i}: a figure {w:g} in wide shows {base:g} pt text at '
                            f'{rendered_pt(base, w):.1f} pt')
        problems += [f'  cell {i}: size={f} in a figure {w:g} in wide: '
                     f'{rendered_pt(float(f), w):.1f} pt' for f in _FONTSIZE.findall(src)
                     if rendered_pt(float(f), w) < MIN_PT]
    assert not problems, _report(name, problems + [f'  (under {MIN_PT:g} pt on the site)'])
