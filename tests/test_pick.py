"""The confident-branch pick: comparable confidences (no free cost offset) and a per-pair choice."""
import torch
from torch import nn

from bsdual.config import load_preset
from bsdual.dual import DualBranch, predict_pair


def _pair(cfg, B=3):
    g = torch.Generator().manual_seed(0)
    return (torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g),
            torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g))


def _shifted(model, left, right, c):
    "predict with a constant c added to branch B's final cost (a shift the softmax cannot see)."
    h = model.b.denet.heads[-1].register_forward_hook(lambda mod, i, o: o + c)
    try: return model.predict(left, right)
    finally: h.remove()


def test_confidence_ignores_the_free_cost_offset():
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = DualBranch(cfg).eval()
    left, right = _pair(cfg)
    base, shifted = m.predict(left, right), _shifted(m, left, right, 7.0)
    assert torch.allclose(shifted['disp_b'], base['disp_b'], atol=1e-4)      # P does not move
    assert torch.allclose(shifted['conf_b'], base['conf_b'], atol=1e-5)      # nor does K
    assert torch.equal(shifted['branch'], base['branch'])


def test_raw_cost_confidence_moves_with_the_offset():
    cfg = load_preset('micro', confnet_input='cost', confnet_init='default')
    torch.manual_seed(0)
    m = DualBranch(cfg).eval()
    left, right = _pair(cfg)
    base, shifted = m.predict(left, right), _shifted(m, left, right, 7.0)
    assert torch.allclose(shifted['disp_b'], base['disp_b'], atol=1e-4)
    assert (shifted['conf_b'] - base['conf_b']).abs().mean() > 1e-3


class _Stub(nn.Module):
    "A 'branch' whose disparity is d and whose confidence of sample i is k[i]."
    def __init__(self, d, k):
        super().__init__()
        self.d, self.k = d, torch.tensor(k)

    def forward(self, left, right):
        B, _, H, W = left.shape
        return [{'D': torch.full((B, H, W), self.d), 'K': self.k.view(B, 1, 1).expand(B, H, W)}]


def test_pick_is_per_pair_not_constant():
    a, b = _Stub(1.0, [0.9, 0.2, 0.5, 0.6]), _Stub(2.0, [0.1, 0.8, 0.5, 0.7])
    left = right = torch.zeros(4, 3, 16, 16)
    r = predict_pair((a, b), left, right)
    assert r['branch'].tolist() == [0, 1, 0, 1]                  # ties (0.5, 0.5) go to A
    assert r['disp'][:, 0, 0].tolist() == [1.0, 2.0, 1.0, 2.0]
