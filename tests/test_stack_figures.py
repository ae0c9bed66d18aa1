"""tools/stack_figures.py: the stacked copy of a multi-panel figure, shown on phones by the site."""
import io, sys
from pathlib import Path

import matplotlib
matplotlib.use('agg')
import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'tools'))
import stack_figures as sf  # noqa: E402


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close('all')


def _png(fig) -> np.ndarray:
    b = io.BytesIO(); fig.savefig(b, format='png', bbox_inches='tight')
    return np.asarray(Image.open(b))


def _rows(png: bytes) -> list:
    "(start, end) of the bands of non-white rows of an image: one per stacked part."
    a = np.asarray(Image.open(io.BytesIO(png)).convert('L'))
    ink = (a < 250).any(1)
    edges = np.flatnonzero(np.diff(np.r_[0, ink.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2]))


def _three(**kw):
    fig, ax = plt.subplots(1, 3, figsize=(9, 2.5), sharey=True, **kw)
    for i, a in enumerate(ax): a.plot([0, i + 1, 0]); a.set_title(f'panel {i}')
    ax[0].set_ylabel('MAE (px)')
    return fig, ax


def test_panels_side_by_side_are_stacked_one_under_another():
    fig, _ = _three()
    png, w, h = sf.stacked_png(fig)
    assert h > 2 * w                    # three panels of about 3 x 2.5 in, one above the other
    assert w < fig.get_figwidth() / 2
    assert len(_rows(png)) >= 3         # three bands of ink with white between them


def test_what_needs_no_stacking_gets_none():
    fig, ax = plt.subplots(figsize=(9, 3)); ax.plot([0, 1])
    assert sf.stacked_png(fig) is None                       # one panel
    fig, ax = plt.subplots(2, 1, figsize=(9, 5)); ax[0].plot([0, 1]); ax[1].plot([1, 0])
    assert sf.stacked_png(fig) is None                       # already one column
    fig, ax = plt.subplots(1, 2, figsize=(4, 2)); ax[0].plot([0, 1]); ax[1].plot([1, 0])
    assert sf.stacked_png(fig) is None                       # narrow enough for a phone


def test_the_figure_is_unchanged_afterwards():
    fig, ax = _three()
    before, ticks = _png(fig), [sf._tick_labels(a) for a in ax]
    sf.stacked_png(fig)
    assert np.array_equal(_png(fig), before)
    assert [sf._tick_labels(a) for a in ax] == ticks
    assert [a.get_title() for a in ax] == ['panel 0', 'panel 1', 'panel 2']
    assert [a.get_ylabel() for a in ax] == ['MAE (px)', '', '']
    assert all(a.get_visible() for a in fig.axes)


def test_each_panel_gets_the_labels_its_row_or_column_carried_once():
    fig, ax = plt.subplots(2, 2, figsize=(8, 5), sharex=True, sharey=True)
    for a in ax.flat: a.plot([0, 1])
    ax[0, 0].set_title('A'); ax[0, 1].set_title('B'); ax[1, 0].set_xlabel('epoch')
    ax[0, 0].set_ylabel('MAE')
    axes = sf.panels(fig)
    where = sf.layout(axes)
    assert where == [(0, 0), (0, 1), (1, 0), (1, 1)]
    s = sf._Saved()
    sf._lend_labels(axes, where, s)
    assert [a.get_title() for a in axes] == ['A', 'B', 'A', 'B']   # column headers
    assert ax[1, 1].get_xlabel() == 'epoch' and ax[0, 1].get_ylabel() == 'MAE'
    assert all(sf._tick_labels(a) == {'labelbottom': True, 'labelleft': True} for a in axes)
    s.restore()
    assert [a.get_title() for a in axes] == ['A', 'B', '', '']
    assert sf._tick_labels(ax[0, 1]) == {'labelbottom': False, 'labelleft': False}


def test_repeated_subfigure_grids_name_each_panel_by_row_and_cell():
    fig = plt.figure(figsize=(7, 6), layout='constrained')
    for r, sub in enumerate(fig.subfigures(2, 1)):
        ax = sub.subplots(1, 2)
        for c, a in enumerate(ax):
            a.imshow(np.zeros((4, 6))); a.set_axis_off()
            if r == 0: a.set_title(['left', 'right'][c])
        sub.supylabel(f'scene {r + 1}')
    axes = sf.panels(fig)
    s = sf._Saved()
    sf._lend_labels(axes, sf.layout(axes), s)
    assert [a.get_title() for a in axes] == ['scene 1 · left', 'scene 1 · right',
                                             'scene 2 · left', 'scene 2 · right']
    s.restore()
    assert sf.stacked_png(fig) is not None


def test_a_colorbar_and_a_twin_axes_go_with_their_panel():
    fig, ax = plt.subplots(1, 2, figsize=(9, 3))
    im = ax[0].imshow(np.random.default_rng(0).random((8, 8)))
    cb = fig.colorbar(im, ax=ax[0])
    ax[1].plot([0, 1]); tw = ax[1].twinx(); tw.plot([1, 0], color='r')
    axes = sf.panels(fig)
    assert axes == [ax[0], ax[1]]                        # the twin and the colorbar: no panels
    fig.canvas.draw()
    own = sf._owners(fig, axes, fig.canvas.get_renderer())
    assert own[cb.ax] == 0
    assert own[tw] == 1


def test_the_formatter_gives_css_sizes_as_the_retina_image():
    fig, _ = _three()
    b64, meta = sf.stacked_b64(fig)
    png, w, h = sf.stacked_png(fig)
    assert meta == {'width': round(w * fig.dpi), 'height': round(h * fig.dpi)}
    assert Image.open(io.BytesIO(png)).size == (round(w * 2 * fig.dpi), round(h * 2 * fig.dpi))
    assert b64[:8] == 'iVBORw0K'                          # base64 of a PNG's signature


def test_panels_wider_than_a_phone_are_drawn_smaller_with_the_same_text():
    fig, ax = plt.subplots(1, 2, figsize=(9.5, 3.6), sharey=True)
    for a in ax: a.plot([0, 1, 0]); a.set_title('a title'); a.set_xlabel('epoch')
    before, size = _png(fig), fig.get_size_inches().copy()
    png, w, h = sf.stacked_png(fig)
    assert w <= sf.PANEL_IN + 2 * sf.PAD_IN + 0.01       # each panel about 4.6 in at the figure's
    assert np.array_equal(fig.get_size_inches(), size)   # size; the figure itself unchanged
    assert np.array_equal(_png(fig), before)


def test_a_figure_legend_comes_last_on_its_own():
    fig, ax = plt.subplots(1, 2, figsize=(9.5, 3.4), sharey=True, layout='constrained')
    for a in ax:
        for j in range(4): a.plot([0, j + 1], label=f'a long legend entry {j}')
    fig.legend(*ax[0].get_legend_handles_labels(), loc='outside lower center', ncol=2)
    png, w, h = sf.stacked_png(fig)
    bands = _rows(png)
    assert w < 4.8                                       # not the legend beside a whole panel
    assert (bands[-1][1] - bands[-1][0]) / (2 * fig.dpi) < 1.0   # last: the legend, < 1 in tall
