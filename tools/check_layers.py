"""The module graph of `bsdual/`: print its layers, and fail on a circle, an upward import, an
import of bsdual inside a function, or a private name imported from another module.

    python tools/check_layers.py          # exit status 1 when any rule is broken

Every import of a bsdual module counts, wherever it is written, and so does a string that names
one ('bsdual.train': what `importlib.import_module` and the command table of `bsdual.cli` load).
The layers are the table below, the lowest first; a module may import modules of lower layers
only. A new module must be given a layer here (CONTRIBUTING.md shows the same table).
"""
from __future__ import annotations
import ast, sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / 'bsdual'

LAYERS = [  # (name, modules), the lowest first
    ('foundations', ['config', 'renderer', 'metrics', 'unimodal', 'features', 'cost_volume',
                     'baselines']),
    ('data and model parts; analysis over seeds', ['data', 'precision', 'losses', 'analysis']),
    ('formats, geometry, DEnet', ['formats', 'reconstruct', 'denet']),
    ('calibration; the dataset loaders; Confnet', ['rectify', 'surgical', 'stereo_sets',
                                                   'confnet']),
    ('your pairs; the fast path', ['pairs', 'fast']),
    ('datasets; the dual model', ['datasets', 'dual']),
    ('plumbing', ['engine']),
    ('the release; the training steps', ['authors', 'steps']),
    ('the registry; scale', ['models', 'scale']),
    ('training', ['train']),
    ('inference; the unseen sets', ['predict', 'unseen']),
    ('experiments; adaptation', ['experiments', 'adapt']),
    ('studies', ['claim', 'general']),
    ('commands', ['cli']),
    ('the own-data gathering', ['owndata']),
]
LAYER = {m: i for i, (_, ms) in enumerate(LAYERS) for m in ms}


def _targets(node: ast.ImportFrom) -> list[str]:
    "The bsdual modules an ImportFrom names: `from .x import`, `from bsdual.x import`, "
    "`from bsdual import x`."
    if node.level == 1 and node.module: return [node.module.split('.')[0]]
    if node.module and node.module.startswith('bsdual.'): return [node.module.split('.')[1]]
    if node.level == 1 or node.module == 'bsdual':
        return [a.name for a in node.names if (PKG / f'{a.name}.py').is_file()]
    return []


def read(path: Path) -> dict:
    "{'deps': {module: [(line, how)]}, 'inner': [(line, module)], 'private': [(line, module, name)]}"
    tree = ast.parse(path.read_text(), str(path))
    deps, inner, private = {}, [], []
    funcs = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    in_func = {id(s) for f in funcs for s in ast.walk(f) if s is not f}
    for node in ast.walk(tree):
        mods = []
        if isinstance(node, ast.ImportFrom) and (mods := _targets(node)):
            private += [(node.lineno, mods[0], a.name) for a in node.names
                        if a.name.startswith('_') and not a.name.startswith('__')]
        elif isinstance(node, ast.Import):
            mods = [a.name.split('.')[1] for a in node.names if a.name.startswith('bsdual.')]
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and node.value.startswith('bsdual.') and node.value[7:].isidentifier()):
            mods = [node.value[7:]] if (PKG / f'{node.value[7:]}.py').is_file() else []
        for m in mods:
            deps.setdefault(m, []).append(node.lineno)
            if id(node) in in_func and not isinstance(node, ast.Constant):
                inner.append((node.lineno, m))
    return {'deps': deps, 'inner': inner, 'private': private}


def circles(graph: dict) -> list[list[str]]:
    "The strongly connected components with more than one module (Tarjan)."
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]
    def visit(v):
        index[v] = low[v] = n[0]; n[0] += 1; stack.append(v); on.add(v)
        for w in graph.get(v, ()):
            if w not in index: visit(w); low[v] = min(low[v], low[w])
            elif w in on: low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v: break
            if len(comp) > 1: out.append(sorted(comp))
    for v in sorted(graph): 
        if v not in index: visit(v)
    return out


def main() -> int:
    "Print the layers and every broken rule; 1 if any."
    mods = {p.stem: read(p) for p in sorted(PKG.glob('*.py')) if p.stem not in ('__init__',
                                                                                 '_modidx')}
    graph = {m: sorted(set(r['deps']) - {m}) for m, r in mods.items()}
    errors = [f'{m}.py: no layer in tools/check_layers.py LAYERS' for m in mods if m not in LAYER]
    errors += [f'{m}: in LAYERS but there is no bsdual/{m}.py' for m in LAYER if m not in mods]
    for c in circles(graph): errors.append('circle: ' + ' <-> '.join(c))
    for m, r in mods.items():
        for d, lines in sorted(r['deps'].items()):
            if d != m and m in LAYER and d in LAYER and LAYER[d] >= LAYER[m]:
                errors.append(f'{m}.py:{lines[0]}: imports {d} (layer {LAYER[d]}, '
                              f'{LAYERS[LAYER[d]][0]}) from layer {LAYER[m]} '
                              f'({LAYERS[LAYER[m]][0]}): not downward')
        errors += [f'{m}.py:{ln}: imports bsdual.{d} inside a function' for ln, d in r['inner']]
        errors += [f'{m}.py:{ln}: imports the private name {n} of {d}'
                   for ln, d, n in r['private'] if d != m]
    for i, (name, ms) in reversed(list(enumerate(LAYERS))):
        uses = sorted({d for m in ms if m in graph for d in graph[m]})
        print(f'{i:2d} {name:28s} {", ".join(ms):32s} <- {", ".join(uses) or "-"}')
    for e in errors: print('ERROR', e)
    print(f'{len(mods)} modules, {sum(map(len, graph.values()))} imports between them: '
          + (f'{len(errors)} broken rules' if errors else 'no circle, every import downward'))
    return 1 if errors else 0


if __name__ == '__main__':
    sys.exit(main())
