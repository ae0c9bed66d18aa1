"""Stacked copies of multi-panel figures, for the site on narrow screens (tools/build_docs.py).

A lesson draws its figures for the desktop column (about 750 px). On a phone a figure of three
panels side by side would shrink to a thumbnail, so while the docs build executes a notebook, every
matplotlib figure whose panels stand in two or more columns is also rendered panel by panel, and the
panels are stacked in one column (`stacked_png`). The page then offers both (a `<picture>`): the
browser shows the stacked one below 760 px.

Each panel is rendered from the figure itself, the other panels hidden, so nothing is cut or
redrawn differently, except that a figure whose panels are wider than a phone's column allows
(`PANEL_IN`) is drawn smaller for its copy: the same text on narrower panels. A panel carries
what belongs to it on its own: its colorbar, the figure texts nearest to it, and, where the
figure left them to the panel's column or row, the column's title, the row's y label and tick
labels (a grid with shared axes labels only its outer panels), and its subfigure's title or row
label before its own title. A figure's legend, which speaks for every panel, comes last, on its
own. The figure is restored afterwards: what the notebook shows is unchanged.
"""
from __future__ import annotations

import base64, io

MIME = 'image/x-bsdual-stacked+png'   # the stacked copy, beside the figure's image/png
MIN_WIDTH_IN = 4.8                    # narrower figures stay legible at a phone's width as they are
GAP_IN, PAD_IN = 0.12, 0.04           # between stacked panels; around each panel
PANEL_IN = 4.0     # widest stacked panel: shown in a phone's column of 352 px, its text keeps
                   # >= 0.79 of its size: >= 9 pt for the course's 11 pt (test_docs_browser.py)


def _figures(fig):
    "The figure and its subfigures, depth first."
    out = [fig]
    for sf in getattr(fig, 'subfigs', []): out += _figures(sf)
    return out


def _is_colorbar(ax) -> bool: return hasattr(ax, '_colorbar')


def _shows_something(ax) -> bool:
    "An axes worth a panel: it has data, texts, a legend or visible axis lines."
    return ax.has_data() or bool(ax.texts) or ax.get_legend() is not None or ax.axison


def _box(ax) -> tuple:
    "The axes' position (x0, y0, x1, y1) in fractions of the root figure."
    p = ax.get_position(original=False)
    t = ax.figure.transSubfigure + ax.get_figure(root=True).transFigure.inverted()
    (x0, y0), (x1, y1) = t.transform([(p.x0, p.y0), (p.x1, p.y1)])
    return x0, y0, x1, y1


def _key(ax) -> tuple: return tuple(round(v, 4) for v in _box(ax))   # one per position


def panels(fig) -> list:
    "The visible non-colorbar axes that show something, one per position (twins go to their host)."
    out, seen = [], set()
    for f in _figures(fig):
        for a in f.axes:
            if not a.get_visible() or _is_colorbar(a) or not _shows_something(a): continue
            if _key(a) not in seen: seen.add(_key(a)); out.append(a)
    return out


def _clusters(spans) -> list:
    "A cluster index per (lo, hi) span: spans that overlap share one, numbered from low to high."
    order = sorted(range(len(spans)), key=lambda i: spans[i][0])
    gid, g, end = [0] * len(spans), -1, 0
    for i in order:
        lo, hi = spans[i]
        if g < 0 or lo >= end - 1e-6: g, end = g + 1, hi
        else: end = max(end, hi)
        gid[i] = g
    return gid


def layout(axes) -> list:
    "(row, column) of each panel: clusters of overlapping y (top first) and x ranges."
    boxes = [_box(a) for a in axes]
    rows = _clusters([(-b[3], -b[1]) for b in boxes])
    cols = _clusters([(b[0], b[2]) for b in boxes])
    return list(zip(rows, cols))


def needs_stacking(fig) -> bool:
    "A figure wider than a phone shows legibly, with panels in two or more columns."
    if fig.get_figwidth() < MIN_WIDTH_IN: return False
    axes = panels(fig)
    return len(axes) > 1 and len({c for _, c in layout(axes)}) >= 2


def _sup(f, key):
    t = getattr(f, key, None)
    return t if t is not None and t.get_visible() and t.get_text() else None


def _fig_texts(fig) -> list:
    "Figure-level texts of the root figure and its subfigures (no sup-titles/labels)."
    out = []
    for f in _figures(fig):
        sups = {id(_sup(f, k)) for k in ('_suptitle', '_supxlabel', '_supylabel')}
        out += [t for t in f.texts if t.get_visible() and t.get_text() and id(t) not in sups]
    return out


def _fig_legends(fig) -> list:
    "Figure-level legends (they explain every panel: stacked last, on their own)."
    return [lg for f in _figures(fig) for lg in f.legends if lg.get_visible()]


def _nearest(ext, exts) -> int:
    "The index of the box in `exts` nearest to `ext` (display coordinates; gap between boxes)."
    def d(b):
        dx = max(b.x0 - ext.x1, ext.x0 - b.x1, 0); dy = max(b.y0 - ext.y1, ext.y0 - b.y1, 0)
        return dx * dx + dy * dy
    return min(range(len(exts)), key=lambda i: d(exts[i]))


class _Saved:
    "Set values through setters; `restore` puts every old value back, last first."
    def __init__(self): self.undo = []

    def set(self, getter, setter, value):
        self.undo.append((setter, getter())); setter(value)

    def restore(self):
        for setter, old in reversed(self.undo): setter(old)
        self.undo = []


def _cell(ax):
    "(gridspec shape, row, column) of the axes in its own gridspec, or None."
    ss = ax.get_subplotspec()
    if ss is None: return None
    return ss.get_gridspec().get_geometry(), ss.rowspan.start, ss.colspan.start


def _title_for(a, axes, titles) -> str:
    "A title for an untitled panel: its gridspec column's header, else its cell's in a twin grid."
    c = _cell(a)
    if c is None: return ''
    gs = a.get_subplotspec().get_gridspec()
    same_gs = [b for b in axes if b.get_subplotspec() is not None
               and b.get_subplotspec().get_gridspec() is gs]
    above = [b for b in same_gs if _cell(b)[2] == c[2] and _cell(b)[1] < c[1] and titles[b]]
    if above: return titles[max(above, key=lambda b: _cell(b)[1])]
    twin = [b for b in axes if b is not a and _cell(b) == c and titles[b]]
    return titles[twin[0]] if twin else ''


def _tick_labels(ax) -> dict:
    "{'labelbottom': bool, 'labelleft': bool} of the axes' major ticks."
    get = lambda axis, k: axis.get_tick_params(which='major').get(k, True)
    return {'labelbottom': get(ax.xaxis, 'labelbottom'), 'labelleft': get(ax.yaxis, 'labelleft')}


def _tick_setter(axis, k):
    return (lambda: axis.get_tick_params(which='major').get(k, True),
            lambda v: axis.set_tick_params(which='major', **{k: v}))


def _lend_labels(axes, where, s: _Saved):
    "Give each panel what its column, row or subfigure carries once: titles, labels, tick labels."
    titles = {a: a.get_title() for a in axes}          # as the figure has them, before lending
    xlabels, ylabels = ({a: a.get_xlabel() for a in axes}, {a: a.get_ylabel() for a in axes})
    for a, (r, c) in zip(axes, where):
        row = [b for b, (r2, _) in zip(axes, where) if r2 == r and b is not a]
        col = [b for b, (_, c2) in zip(axes, where) if c2 == c and b is not a]
        title = titles[a] or _title_for(a, axes, titles)
        sub = a.figure
        tag = ' · '.join(t.get_text().replace('\n', ' ') for t in
                         (_sup(sub, '_suptitle'), _sup(sub, '_supylabel')) if t is not None)
        if sub is not a.get_figure(root=True) and tag: title = f'{tag} · {title}' if title else tag
        if title != a.get_title(): s.set(a.get_title, a.set_title, title)
        if not a.axison: continue
        for get, put, label, sib, near in (
                (a.get_ylabel, a.set_ylabel, ylabels.get, a.get_shared_y_axes(), row),
                (a.get_xlabel, a.set_xlabel, xlabels.get, a.get_shared_x_axes(), col)):
            twins = [b for b in near + axes if b is not a and sib.joined(a, b)]  # row/col first
            lab = '' if get() else next((label(b) for b in twins if label(b)), '')
            if lab: s.set(get, put, lab)
        for k, axis in (('labelleft', a.yaxis), ('labelbottom', a.xaxis)):
            get, put = _tick_setter(axis, k)
            if not get(): s.set(get, put, True)


def _union(exts):
    from matplotlib.transforms import Bbox
    return Bbox.union([e for e in exts if e is not None and e.width > 0 and e.height > 0])


def _extent(a, r):
    return a.get_tightbbox(r) if hasattr(a, 'get_tightbbox') else a.get_window_extent(r)


def _png(fig, ext, dpi) -> bytes:
    "The part `ext` (display coordinates) of the figure as PNG, with PAD_IN around it."
    from matplotlib.transforms import Bbox
    b = ext.transformed(fig.dpi_scale_trans.inverted())
    box = Bbox([[b.x0 - PAD_IN, b.y0 - PAD_IN], [b.x1 + PAD_IN, b.y1 + PAD_IN]])
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=dpi, bbox_inches=box, facecolor=fig.get_facecolor())
    return buf.getvalue()


def _stack(pngs, gap_px) -> bytes:
    "PNG images one under the other, centred, on white."
    from PIL import Image
    ims = [Image.open(io.BytesIO(p)).convert('RGBA') for p in pngs]
    w, h = max(i.width for i in ims), sum(i.height for i in ims) + gap_px * (len(ims) - 1)
    out, y = Image.new('RGBA', (w, h), (255, 255, 255, 255)), 0
    for i in ims:
        out.alpha_composite(i, ((w - i.width) // 2, y)); y += i.height + gap_px
    buf = io.BytesIO(); out.convert('RGB').save(buf, format='PNG', optimize=True)
    return buf.getvalue()


def _owners(fig, axes, r) -> dict:
    "{artist: panel index} for colorbars, twin axes and figure texts."
    exts, keys, own = [a.get_tightbbox(r) for a in axes], [_key(a) for a in axes], {}
    for f in _figures(fig):
        for a in f.axes:
            if a in axes or not a.get_visible(): continue
            m = getattr(getattr(a, '_colorbar', None), 'mappable', None)
            if m is not None and getattr(m, 'axes', None) in axes: own[a] = axes.index(m.axes)
            elif _key(a) in keys: own[a] = keys.index(_key(a))                # a twin axes
            elif _is_colorbar(a): own[a] = _nearest(a.get_tightbbox(r), exts)
    for t in _fig_texts(fig): own[t] = _nearest(_extent(t, r), exts)
    return own


def stacked_png(fig, dpi=None):
    "The figure's panels rendered one by one, stacked top to bottom. -> (png, w_in, h_in) | None"
    if not needs_stacking(fig): return None
    dpi = dpi or 2 * fig.dpi                                  # as the notebook's retina image
    axes = panels(fig)
    where = layout(axes)
    order = sorted(range(len(axes)), key=lambda i: where[i])  # row by row, left to right
    axes, where = [axes[i] for i in order], [where[i] for i in order]
    head = _sup(fig, '_suptitle')
    s, pngs = _Saved(), []
    try:
        _lend_labels(axes, where, s)
        fig_axes = {a for f in _figures(fig) for a in f.axes}
        for k in range(4):        # too wide: a smaller figure, the same text on narrower panels
            fig.canvas.draw()
            r = fig.canvas.get_renderer()
            own = _owners(fig, axes, r)
            widest = max(_union([_extent(a, r)] + [_extent(o, r) for o, j in own.items()
                                                   if j == i and o in fig_axes])
                         .width for i, a in enumerate(axes)) / fig.dpi  # text does not shrink
            if widest <= PANEL_IN * 1.001 or k == 3: break
            s.set(fig.get_size_inches, fig.set_size_inches,
                  fig.get_size_inches() * PANEL_IN / widest)
        if fig.get_layout_engine() is not None:              # the layout, then frozen
            s.set(fig.get_layout_engine, fig.set_layout_engine, 'none')
        sups = [t for f in _figures(fig) for t in (_sup(f, k) for k in
                ('_suptitle', '_supxlabel', '_supylabel')) if t is not None]
        exts = [a.get_tightbbox(r) for a in axes]
        for t in sups:                              # the root's sup-labels go with the nearest
            if t.figure is fig and t is not head: own[t] = _nearest(_extent(t, r), exts)
        legends = _fig_legends(fig)
        for a in list(axes) + list(own) + sups + legends:
            s.set(a.get_visible, a.set_visible, False)

        def render(group):
            for a in group: a.set_visible(True)
            fig.canvas.draw()
            png = _png(fig, _union([_extent(a, r) for a in group]), dpi)
            for a in group: a.set_visible(False)
            return png
        if head is not None: pngs.append(render([head]))
        for i, a in enumerate(axes):
            pngs.append(render([a] + [o for o, j in own.items() if j == i]))
        for lg in legends: pngs.append(render([lg]))
    finally:
        s.restore()
    out = _stack(pngs, round(GAP_IN * dpi))
    from PIL import Image
    w, h = Image.open(io.BytesIO(out)).size
    return out, w / dpi, h / dpi


def stacked_b64(fig):
    "The IPython formatter of MIME: -> (base64 PNG, {'width', 'height'} in CSS px) | None"
    res = stacked_png(fig)
    if res is None: return None
    png, w, h = res
    px = fig.dpi   # CSS px per inch, as matplotlib-inline's retina image (2x the pixels)
    return base64.b64encode(png).decode('ascii'), {'width': round(w * px), 'height': round(h * px)}


def install(shell):
    "Register MIME for matplotlib figures in an IPython shell (the docs build's CaptureShell)."
    from IPython.core.formatters import BaseFormatter
    from matplotlib.figure import Figure

    class StackedFormatter(BaseFormatter):
        format_type = MIME
        print_method = '_repr_bsdual_stacked_'
        _return_type = (str, tuple)

    f = StackedFormatter(parent=shell.display_formatter)
    shell.display_formatter.formatters[MIME] = f
    f.for_type(Figure, stacked_b64)
    return f
