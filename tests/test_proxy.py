"""Proxy-supervised adaptation (`bsdual adapt --proxy sgm`, lessons 10, 12, 24): labels only where
SGM's checks pass, one clear error for bad input, and a resumed proxy run equal to an
uninterrupted one."""
import json

import numpy as np
import pytest
import torch

import bsdual.steps as S
from bsdual.adapt import adapt
from bsdual.baselines import lr_check, sgm, sgm_proxy, sgm_right
from bsdual.cli import main as cli_main
from bsdual.config import ConfigError, load_preset
from bsdual.data import SyntheticStereo
from bsdual.engine import TrainSetupError
from bsdual.datasets import write_example_tree
from bsdual.train import train


@pytest.fixture(scope='module')
def pairs():
    return [SyntheticStereo(3, 64, 112, 32, seed=5)[i] for i in range(3)]


def test_labels_only_where_both_checks_pass(pairs):
    for s in pairs:
        prox = sgm_proxy(s['left'], s['right'], 32, lr_tol=1.0, uniqueness=15)
        D_L = sgm(s['left'], s['right'], 32, uniqueness=15)
        D_R = sgm_right(s['left'], s['right'], 32, uniqueness=15)
        lab = np.isfinite(prox)
        assert lab.any()
        assert np.array_equal(lab, lr_check(D_L, D_R, 1.0))
        assert np.array_equal(prox[lab], D_L[lab])
        # every label re-checked by hand: the right view agrees where the pixel lands
        y, x = np.nonzero(lab)
        x_r = np.rint(x - prox[y, x]).astype(int)
        assert (x_r >= 0).all()
        assert (np.abs(prox[y, x] - D_R[y, x_r]) <= 1.0).all()


def test_stricter_checks_label_fewer_pixels(pairs):
    s = pairs[0]
    n = lambda **kw: int(np.isfinite(sgm_proxy(s['left'], s['right'], 32, **kw)).sum())
    assert n(uniqueness=30) <= n(uniqueness=15) <= n(uniqueness=0)
    assert n(lr_tol=0.25) <= n(lr_tol=1.0) <= n(lr_tol=4.0)


def test_right_disparity_of_a_mirrored_pair_is_the_left_one_mirrored(pairs):
    s = pairs[1]
    flip = lambda t: t.flip(-1)
    D_R = sgm_right(s['left'], s['right'], 32)
    assert np.array_equal(D_R, sgm(flip(s['right']), flip(s['left']), 32)[:, ::-1],
                          equal_nan=True)


def test_bad_input_is_one_clear_error(pairs, tmp_path, capsys):
    s = pairs[0]
    with pytest.raises(ValueError, match='differ in size'):
        sgm_proxy(s['left'], s['right'][:, :, :100], 32)
    with pytest.raises(ValueError, match='lr_tol'):
        sgm_proxy(s['left'], s['right'], 32, lr_tol=-1)
    with pytest.raises(ConfigError, match='proxy'):
        load_preset('micro', proxy='census')
    with pytest.raises(ConfigError, match='proxy_uniqueness'):
        load_preset('micro', proxy_uniqueness=100)
    write_example_tree('folder', tmp_path / 'm', n=3, height=40, width=72)
    base = ['adapt', '--unlabelled', tmp_path / 'm', '--out', tmp_path / 'a', '--no-progress']
    rc = cli_main([str(a) for a in base + ['--proxy-only']])
    err = capsys.readouterr().err
    assert rc == 2 and '--proxy-only' in err and err.count('\n') == 1, err
    with pytest.raises(SystemExit):
        cli_main([str(a) for a in base + ['--proxy', 'census']])
    assert "--proxy: invalid choice: 'census'" in capsys.readouterr().err
    rc = cli_main([str(a) for a in base + ['--proxy', 'sgm', '--set', 'proxy_weight=-1']])
    err = capsys.readouterr().err
    assert rc == 2 and 'proxy_weight' in err, err
    assert not (tmp_path / 'a').exists()                     # nothing written half-way


@pytest.fixture(scope='module')
def start(tmp_path_factory):
    "A micro dual model after a short warm-up, and a folder of unlabelled pairs with ground truth."
    d = tmp_path_factory.mktemp('proxy')
    res = train(load_preset('micro', warmup_epochs=2), d / 'run', stages=('warmup',),
                progress=False)
    write_example_tree('folder', d / 'mine', n=6, height=40, width=72, max_disp=12)
    return res['model'], d / 'mine'


KW = dict(epochs=2, holdout=3, progress=False, proxy='sgm', proxy_only=True,
          overrides={'checkpoint_every': 1, 'precision': 'fp32'})


def _weights(path):
    return torch.load(path, map_location='cpu', weights_only=True)['model']


def test_a_resumed_proxy_adaptation_equals_an_uninterrupted_one(start, tmp_path, monkeypatch):
    init, mine = start
    ref = adapt(tmp_path / 'ref', mine, checkpoint=init, **KW)
    steps = [json.loads(l) for l in (tmp_path / 'ref' / 'log.jsonl').read_text().splitlines()]
    steps = [r for r in steps if r['event'] == 'step']
    assert len(steps) == 8 and all(r['proxy_labelled'] > 0 and 'aps' not in r for r in steps)
    real, calls = S.proxy_loss, {'n': 0}

    def interrupted(*a, **kw):
        calls['n'] += 1
        if calls['n'] == 6: raise KeyboardInterrupt   # in step 6, after the checkpoint of step 5
        return real(*a, **kw)
    monkeypatch.setattr(S, 'proxy_loss', interrupted)
    with pytest.raises(KeyboardInterrupt):
        adapt(tmp_path / 'cut', mine, checkpoint=init, **KW)
    monkeypatch.setattr(S, 'proxy_loss', real)
    assert not (tmp_path / 'cut' / 'model.pt').exists()
    with pytest.raises(TrainSetupError, match='proxy'):      # other settings: refused
        adapt(tmp_path / 'cut', mine, checkpoint=init, **{**KW, 'proxy_only': False},
              resume=True)
    res = adapt(tmp_path / 'cut', mine, checkpoint=init, **KW, resume=True)
    assert res['global_step'] == ref['global_step'] == 8
    a, b = _weights(ref['model']), _weights(res['model'])
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
