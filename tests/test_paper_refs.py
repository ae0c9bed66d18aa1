"""Every reference a lesson makes to the paper's Tables, Figs. and Eqs. names an item that exists,
and the text around it says what that item is about.

The paper's numbered items (as printed: a commented-out equation has no number), each with a
description and keywords, are in tests/data/paper_numbers.json. Every cell of every nbs/*.ipynb is
read, markdown and code (comments and strings included). A reference passes if the item exists and
one of the item's own keywords is in its clause (markdown: the part of its sentence between commas
and semicolons outside brackets; code: its line), in the nearest markdown heading above it, or, in
code, in the `def`/`class` line it belongs to. A swapped number then fails, because the words around
it speak of the other item. A reference next to another work's name ('Fig. 2 of Tonioni et al.') is
skipped; the project's own lessons ('lesson 15') are not paper references at all.
"""
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NUMBERS = json.loads((ROOT / 'tests' / 'data' / 'paper_numbers.json').read_text())
NOTEBOOKS = sorted((ROOT / 'nbs').glob('*.ipynb'))

# References whose clause does not name the item, though the place makes it plain: (notebook, the
# reference as written, words of its sentence or line). Each says why; keep this list short.
ALLOWED = {
    # The list of every loss the lesson implements; each is cited again under its own heading.
    ('08_losses.ipynb', 'Eqs. 5-6, 9-15)', 'every loss of the paper'),
    # Code: the line is Eq. 4 itself (D = P @ s), the function holds Eqs. 3-4 (C, P, D of a head).
    ('90_fast.ipynb', 'Eq. 4', 'Dv = Pm @ s'),
    ('90_fast.ipynb', 'Eqs. 3-4', 'in float32 under autocast'),
    # Eq. 12 is the loss that trains K to predict the 3 px event (the event itself is Eq. 11).
    ('98_claim.ipynb', 'Eq. 12)', 'the event $K$ is trained to predict'),
    # Lesson 15's summary of what it runs: Table II and the SCARED ablations V-VIII. Written here
    # with the right numbers: the wrong ones ('Tables II, VI-IX', 'Tables VI-IX') still fail.
    ('15_experiments.ipynb', 'Tables II, V-VIII)', "run the paper's comparisons"),
    ('15_experiments.ipynb', 'Table II)', 'compares BSDual-CNN with classical stereo'),
    ('15_experiments.ipynb', 'Tables V-VIII)', 'takes it apart'),
}

_ROMAN = {'I': 1, 'V': 5, 'X': 10, 'L': 50, 'C': 100}
_NUM = r'(?:[IVXLC]+|\d+)'
_ITEM = rf'\(?{_NUM}\b\)?'
# A reference: the kind, then one item, then more items joined by '-', '–', '/', ',', 'and' or
# 'to'. The singular ('Eq. 13, 4 heads') takes a range or '/' only, the plural a list as well.
_REF = re.compile(
    rf'\b(?P<kind>Tables?|Figs?\.|Figures?|Eqs?\.|Equations?)\s*~?'
    rf'(?P<items>{_ITEM}(?:\s*(?:-|–|/|,|\band\b|\bto\b)\s*{_ITEM})*)')
_SPLIT = re.compile(r'\s*(-|–|/|,|\band\b|\bto\b)\s*')
_KIND = {'table': 'Table', 'tables': 'Table', 'fig.': 'Fig', 'figs.': 'Fig', 'figure': 'Fig',
         'figures': 'Fig', 'eq.': 'Eq', 'eqs.': 'Eq', 'equation': 'Eq', 'equations': 'Eq'}
_OTHER_WORK = re.compile(r'et al\b', re.I)
# Abbreviations whose full stop does not end a sentence.
_ABBREV = re.compile(r'\b(Figs?|Eqs?|Sec|Secs|e\.g|i\.e|et al|vs|cf|resp|approx|No|etc)\.')


def roman(s):
    "The value of the Roman numeral `s` (None if it is not one in canonical form)."
    if not s or not re.fullmatch(r'[IVXLC]+', s): return None
    total = 0
    for a, b in zip(s, s[1:] + ' '):
        v = _ROMAN[a]
        total += -v if b != ' ' and _ROMAN[b] > v else v
    return total if to_roman(total) == s else None


def to_roman(n):
    out = ''
    for v, r in ((100, 'C'), (90, 'XC'), (50, 'L'), (40, 'XL'), (10, 'X'), (9, 'IX'), (5, 'V'),
                 (4, 'IV'), (1, 'I')):
        while n >= v: out, n = out + r, n - v
    return out


def parse_items(kind, items):
    "The item names of one reference: 'VI-IX' -> VI, VII, VIII, IX; '6 and 9' -> 6, 9."
    toks = [t.strip('()') for t in _SPLIT.split(items) if t.strip()]
    plural = kind.lower().rstrip('.').endswith('s')
    names, i = [], 0
    val = (lambda t: roman(t)) if kind.lower().startswith('table') else (
        lambda t: int(t) if t.isdigit() else None)
    out = (lambda v: to_roman(v)) if kind.lower().startswith('table') else str
    while i < len(toks):
        t = toks[i]
        if t in ('-', '–', 'to') and names and i + 1 < len(toks):
            a, b = val(names[-1]), val(toks[i + 1])
            if a is not None and b is not None and a < b:
                names += [out(v) for v in range(a + 1, b + 1)]
            else: names.append(toks[i + 1])
            i += 2
            continue
        if t in (',', 'and'):
            if not plural: break
            i += 1
            continue
        if t == '/':
            i += 1
            continue
        names.append(t)
        i += 1
    return names


_LATEX = re.compile(r'\\(?:mathcal|mathrm|mathbf|mathit|text|textrm|operatorname)\{([^{}]*)\}')


def _kw_in(kw, text):
    "`kw` where a word starts in `text`; a keyword of three characters or less is a whole word."
    end = r'(?![a-z0-9])' if len(kw) <= 3 else ''
    return re.search(r'(?<![a-z0-9])' + re.escape(kw) + end, text) is not None


def normalize(text):
    "Lower case, LaTeX wrappers dropped: '\\mathcal{L}_{conf}' -> 'l_{conf}'."
    return _LATEX.sub(r'\1', text.lower())


def has_keyword(kind, name, *texts):
    kws = NUMBERS[kind][name]['keywords']
    return any(_kw_in(k, normalize(t)) for k in kws for t in texts if t)


def _protect(s):
    return _ABBREV.sub(lambda m: m.group(0)[:-1] + '\0', s)


def markdown_units(src):
    "The sentences of a markdown cell: headings, table rows and list items apart, then sentences."
    units, para = [], []

    def flush():
        if para:
            text = _protect(' '.join(para))
            units.extend(s.replace('\0', '.')
                         for s in re.split(r'(?<=[.!?])\s+(?=[A-Z(\[*`$>])', text))
            para.clear()
    for line in src.splitlines():
        s = line.strip()
        if not s or s.startswith(('#', '|', '```')) or s == '>':
            flush()
            if s: units.append(s)
        elif re.match(r'([-*+]|\d+\.)\s', s):
            flush()
            para.append(s)
        else: para.append(s)
    flush()
    return units


_OPEN, _CLOSE = '([{', ')]}'


def clauses(unit, spans):
    """Split a sentence at the commas and semicolons outside brackets, maths, code and the
    references themselves (`spans`); a clause with no word of its own but a reference joins the
    one before. -> [(start, end)]. 'Error maps (Figs. 6 and 8), the confidence maps (Fig. 9)' has
    two clauses, so a swap of 8 and 9 fails although the sentence names both kinds of map."""
    cuts, depth, quote = [], 0, None
    for i, ch in enumerate(unit):
        if any(a <= i < b for a, b in spans): continue
        if quote:
            if ch == quote: quote = None
        elif ch in '$`': quote = ch
        elif ch in _OPEN: depth += 1
        elif ch in _CLOSE: depth = max(0, depth - 1)
        elif ch in ',;' and depth == 0: cuts.append(i)
    bounds = list(zip([0] + [c + 1 for c in cuts], cuts + [len(unit)]))
    out = []
    for a, b in bounds:
        words = unit[a:b]
        for x, y in sorted(spans, reverse=True):
            if a <= x < b: words = words[:x - a] + words[y - a:]
        if out and not re.search(r'[A-Za-z]{2}', words): out[-1] = (out[-1][0], b)
        else: out.append((a, b))
    return out


def _enclosing_def(lines, n):
    "The `def`/`class` line that line `n` of a code cell documents or is inside ('' at top level)."
    line = lines[n]
    ind = len(line) - len(line.lstrip())
    if ind == 0:                                  # a decorator or the def line: the def at or below
        for x in lines[n:]:
            if x.startswith(('def ', 'class ', 'async def ')): return x
            if not x.startswith('@'): return ''
        return ''
    for x in reversed(lines[:n]):
        s = x.lstrip()
        if s.startswith(('def ', 'class ', 'async def ')) and len(x) - len(s) < ind: return x
    return ''


def cell_references(name, cells):
    """The paper references in the cells of notebook `name`:
    (notebook, cell, kind, item, as written, its sentence or line, the context that may say what it
    is: its clause, the nearest heading above, and for code the function or class it is in)."""
    heading = ''
    for ci, cell in enumerate(cells):
        src = ''.join(cell['source'])
        code = cell['cell_type'] != 'markdown'
        lines = src.splitlines()
        for n, unit in enumerate(lines if code else markdown_units(src)):
            if not code and unit.startswith('#'): heading = unit
            refs = [m for m in _REF.finditer(unit)
                    if not _OTHER_WORK.search(unit[max(0, m.start() - 40):m.end() + 40])]
            if not refs: continue
            split = not code and not unit.startswith(('|', '#'))
            parts = clauses(unit, [m.span() for m in refs]) if split else [(0, len(unit))]
            for m in refs:
                a, b = next(p for p in parts if p[0] <= m.start() < p[1])
                context = [unit[a:b], heading] + ([_enclosing_def(lines, n)] if code else [])
                kind = _KIND[m.group('kind').lower()]
                for item in parse_items(m.group('kind'), m.group('items')):
                    yield name, ci, kind, item, m.group(0).strip(), unit, context


def references(notebooks=NOTEBOOKS):
    "Every paper reference in the lessons (see `cell_references`)."
    for nb in notebooks:
        yield from cell_references(nb.name, json.loads(nb.read_text())['cells'])


def problems(refs=None):
    "One line per wrong reference: where it is, what is wrong, and its clause."
    found = {}
    for nb, ci, kind, name, written, unit, context in (references() if refs is None else refs):
        if name not in NUMBERS[kind]: why = f'{kind} {name}: no such item in the paper'
        elif any((nb, written) == (a, w) and words in unit for a, w, words in ALLOWED): continue
        elif has_keyword(kind, name, *context): continue
        else: why = f'{kind} {name} ({NUMBERS[kind][name]["about"]}): not what the text speaks of'
        key = (nb, ci, written, context[0].strip())
        found.setdefault(key, []).append(why)
    return [f'{nb} cell {ci}: {written!r}: {"; ".join(whys)}: {clause!r}'
            for (nb, ci, written, clause), whys in found.items()]


def test_parse_items():
    assert parse_items('Tables', 'VI-IX') == ['VI', 'VII', 'VIII', 'IX']
    assert parse_items('Tables', 'V and VI') == ['V', 'VI']
    assert parse_items('Tables', 'II-V, X, XI') == ['II', 'III', 'IV', 'V', 'X', 'XI']
    assert parse_items('Eqs.', '(5)-(7)') == ['5', '6', '7']
    assert parse_items('Eq.', '13, 4') == ['13']
    assert parse_items('Fig.', '6 / 9') == ['6', '9']
    assert [m.group(0) for m in _REF.finditer('see Eq. (7) and lesson 15; Table of runs')] == \
        ['Eq. (7)']


def test_keywords_catch_a_swap():
    assert has_keyword('Table', 'V', 'the APS/ACS ablation (Table V)')
    assert not has_keyword('Table', 'VI', 'the APS/ACS ablation (Table VI)')
    assert not has_keyword('Fig', '9', 'Figs. 6 and 9 show the absolute error')
    assert not has_keyword('Eq', '6', 'perhaps a pass')          # 'aps' only where a word starts


def _cells(*texts):
    "Notebook cells from texts: 'def ...' or '#| ...' makes a code cell, anything else markdown."
    return [{'cell_type': 'code' if t.startswith(('def ', '#|')) else 'markdown', 'source': [t]}
            for t in texts]


def _check(*texts):
    return problems(cell_references('x.ipynb', _cells(*texts)))


def test_clauses_catch_a_swap_within_a_sentence():
    "Both kinds of map in one sentence: each reference must sit in the clause of its own kind."
    assert len(_check("Error maps of Figs. 6 and 9 (a scale), the confidence maps (Fig. 8).")) == 2
    assert not _check("Error maps of Figs. 6 and 8 (one scale), the confidence maps (Fig. 9).")
    assert not _check("L_self (Eq. 10: APS, Eq. 6, and ACS, Eq. 9; each branch teaches)")
    assert len(_check("Each dataset has its own columns (Tables II-V, X, XI).")) == 1


def test_heading_code_and_other_works():
    assert not _check('## APS (Eq. 6)', '> *"the first item in Eq. (6) only updates DEnet_b"*')
    assert _check('## APS (Eq. 6)', '> *"the first item in Eq. (7) only updates DEnet_b"*')
    assert not _check('def concat_loop(fl, fr, D):\n    "Eq. 1 with a Python loop."')
    assert _check('def gwc_loop(fl, fr, D):\n    "Eq. 1 with a Python loop."')
    assert not _check('As in Fig. 2 of Tonioni et al., the confidence is learnt.', 'See lesson 15.')


def test_paper_numbers_complete():
    "Ten tables, ten figures, seventeen numbered equations, each with keywords."
    assert list(NUMBERS['Table']) == [to_roman(i) for i in range(1, 11)]
    assert list(NUMBERS['Fig']) == [str(i) for i in range(1, 11)]
    assert list(NUMBERS['Eq']) == [str(i) for i in range(1, 18)]
    for kind in ('Table', 'Fig', 'Eq'):
        for item in NUMBERS[kind].values():
            assert item['about'] and item['keywords']
            assert all(k == k.lower() for k in item['keywords'])


def test_lessons_cite_the_paper_right():
    found = problems()
    assert not found, f'{len(found)} wrong paper references:\n' + '\n'.join(found)


if __name__ == '__main__':                        # python tests/test_paper_refs.py: every reference
    for r in references(): print(*r[:5], '|', r[6][0][:150], '|', *(c[:60] for c in r[6][1:]))
