"""Generate README.md from nbs/index.ipynb without quarto.

nbdev's own `nbdev-readme` renders through quarto, which is not installable on our machines. This
script renders the same notebook to GitHub markdown: markdown cells as they are, code cells that
are not hidden (`#| hide`) as fenced Python with their text outputs. `--check` exits 1 when
README.md is out of date (used by tools/check_drift.sh).
"""
import json, re, sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_DIRECTIVE = re.compile(r'^\s*#\s*\|\s*(.*)$')

def _directives(src):
    "The nbdev directives (`#| ...`) of a cell's source, and the source without them."
    dirs, keep = [], []
    for line in src.splitlines():
        m = _DIRECTIVE.match(line)
        (dirs.append(m.group(1).strip()) if m else keep.append(line))
    return dirs, '\n'.join(keep).strip('\n')

CLAIM_MARK = '<!-- claim-summary -->'
GENERAL_MARK = '<!-- general-summary -->'

def claim_summary() -> str:
    "The claim's decided result, one line per regime, as `python -m bsdual.claim collect` wrote it."
    f = ROOT / 'experiments' / 'claim' / 'summary.md'
    return f.read_text().strip() if f.is_file() else '(no result file: experiments/claim/summary.md)'

def general_summary() -> str:
    "What to expect from the bundled model, from experiments/general/eval.json (lesson 19)."
    f = ROOT / 'experiments' / 'general' / 'eval.json'
    if not f.is_file(): return '(no result file: experiments/general/eval.json)'
    sys.path.insert(0, str(ROOT))
    from bsdual.unseen import eval_summary
    return eval_summary(json.loads(f.read_text()))

def render(nb_path=ROOT / 'nbs' / 'index.ipynb') -> str:
    "Markdown text of the notebook at `nb_path` (the result markers replaced by their summaries)."
    nb = json.loads(Path(nb_path).read_text())
    parts = []
    for c in nb['cells']:
        src = ''.join(c['source'])
        if c['cell_type'] == 'markdown':
            src = re.sub(r'\]\((\d\d_\w+\.ipynb)\)', r'](nbs/\1)', src)   # lesson links from the root
            src = src.replace(CLAIM_MARK, claim_summary()) if CLAIM_MARK in src else src
            src = src.replace(GENERAL_MARK, general_summary()) if GENERAL_MARK in src else src
            parts.append(src.strip('\n')); continue
        if c['cell_type'] != 'code': continue
        dirs, code = _directives(src)
        if any(d.startswith(('hide', 'export', 'default_exp')) for d in dirs): continue
        if any(d.replace(' ', '') == 'echo:false' for d in dirs): continue     # output only: a figure
        if code: parts.append(f'```python\n{code}\n```')
        outs = [''.join(o.get('text', '')) for o in c.get('outputs', []) if o.get('output_type') == 'stream']
        if any(outs): parts.append('```\n' + ''.join(outs).rstrip('\n') + '\n```')
    head = '<!-- Generated from nbs/index.ipynb by tools/make_readme.py: edit the notebook, not this file. -->\n\n'
    return head + '\n\n'.join(p for p in parts if p) + '\n'

if __name__ == '__main__':
    txt, out = render(), ROOT / 'README.md'
    if '--check' in sys.argv:
        if not out.exists() or out.read_text() != txt:
            print('README.md is out of date: run `python tools/make_readme.py`', file=sys.stderr); sys.exit(1)
        print('README.md matches nbs/index.ipynb')
    else:
        out.write_text(txt); print(f'wrote {out}')
