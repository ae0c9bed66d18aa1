"""bsdual.scale's `auto` (lesson 22): one pair gets one scale, a step of the ladder, whatever the last
digits of the prediction; and `bsdual predict` says which model, precision and scale it used."""
import math

import cv2
import numpy as np
import pytest
import torch

from bsdual.data import SyntheticStereo
from bsdual.predict import Predictor, predict_main
from bsdual.scale import AUTO_STEPS_PER_OCTAVE, auto_start_scale, ladder_step, predict_scaled


class Off:
    "A model with every disparity of `P` multiplied by k (another precision's last digits)."

    def __init__(self, P, k): self.P, self.k, self.cfg = P, k, P.cfg

    def predict(self, left, right):
        out = self.P.predict(left, right)
        return dict(out, disp=out['disp'] * self.k)


@pytest.fixture(scope='module')
def demo():
    torch.set_num_threads(1)
    return Predictor.pretrained('tiny-demo', device='cpu', precision='fp32')


def _is_step(s: float) -> bool:
    n = -AUTO_STEPS_PER_OCTAVE * math.log2(s)
    return abs(n - round(n)) < 1e-9


def test_ladder_step():
    assert ladder_step(1.0) == 1.0
    assert ladder_step(0.5) == 0.5
    assert ladder_step(0.49) == 2 ** -1.25
    assert ladder_step(2 ** -1.75 * (1 - 1e-12)) == 2 ** -1.75          # rounding is not a step
    assert all(_is_step(auto_start_scale(w, 48)) for w in (100, 256, 512, 641, 1280, 1920))


def test_one_pair_one_scale(demo):
    pairs = SyntheticStereo(3, 256, 512, 96, seed=5)
    for i in range(3):
        L, R = pairs[i]['left'], pairs[i]['right']
        got = [predict_scaled(Off(demo, k), L, R, warn=False) for k in (0.99, 1.0, 1.0, 1.01)]
        scales = {g['scale'] for g in got}
        assert len(scales) == 1, (i, [g['scale_why'] for g in got])
        assert _is_step(scales.pop())
        assert got[1]['scale_why'].startswith('auto: start ')
        assert torch.equal(got[1]['disp'], got[2]['disp'])               # the same pair, twice


def test_given_scale_says_so(demo):
    s = SyntheticStereo(1, 64, 128, 32, seed=1)[0]
    r = predict_scaled(demo, s['left'], s['right'], 0.5, warn=False)
    assert r['scale'] == 0.5 and r['scale_why'] == 'given (--scale)'


def test_predict_prints_model_precision_and_scale(tmp_path, capsys):
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((96, 232)) * 255).astype(np.uint8), (5, 5), 0)
    cv2.imwrite(str(tmp_path / 'l.png'), np.dstack([tex[:, 20:212]] * 3))
    cv2.imwrite(str(tmp_path / 'r.png'), np.dstack([tex[:, 28:220]] * 3))
    assert predict_main([str(tmp_path / 'l.png'), str(tmp_path / 'r.png'), '--out',
                         str(tmp_path / 'out'), '--model', 'tiny-demo', '--no-ply',
                         '--precision', 'fp32']) == 0
    err = capsys.readouterr().err
    assert 'bsdual predict: model tiny-demo (S = 48), precision fp32' in err
    assert 'bsdual predict: scale 1 (auto: start 1' in err
