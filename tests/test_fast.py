"Tests of the preset switch `fast` (bsdual.fast, appendix 90): checkpoints load into both paths, same outputs."
import json
from pathlib import Path

import pytest
import torch

from bsdual.config import load_preset
from bsdual.datasets import synthetic_dataset
from bsdual.fast import FastDEnet, is_fast, use_fast
from bsdual.predict import Predictor, build_model, load_checkpoint, save_checkpoint

REF = json.loads((Path(__file__).parent / 'data' / 'tiny_demo_reference.json').read_text())


def _grid(t):
    return t[4::8, 4::8].flatten()


@pytest.fixture(scope='module')
def pair():
    s = synthetic_dataset('test', cfg=load_preset('tiny'))[0]
    assert abs(s['left'].double().sum().item() - REF['left_sum']) < 1e-2      # the same test pair
    assert abs(s['right'].double().sum().item() - REF['right_sum']) < 1e-2
    return s['left'], s['right']


def test_the_switch_is_on_in_every_preset():
    for name in ('paper', 'tiny', 'micro', 'release', 'release-tiny'):
        assert load_preset(name).fast
    assert not load_preset('tiny', fast=False).fast


@pytest.mark.parametrize('fast', [True, False])
def test_tiny_demo_loads_and_predicts_as_before(pair, fast):
    "tiny-demo's state dict loads strictly either way, and gives the outputs recorded before the switch."
    p = Predictor.pretrained('tiny-demo', precision='fp32')
    assert is_fast(p.model) and p.cfg.fast                       # its checkpoint has no `fast` key: true
    use_fast(p.model, fast)
    assert is_fast(p.model) == fast
    o = p.predict(*pair)
    assert list(o['disp'].shape) == REF['shape'] and int(o['branch']) == REF['branch']
    d = (_grid(o['disp']) - torch.tensor(REF['disp'])).abs().max().item()
    k = (_grid(o['conf']) - torch.tensor(REF['conf'])).abs().max().item()
    # seen on the recording machine: fast 0 (bit for bit, up to the 6 decimals stored), plain 1.7e-5 px
    assert d < (2e-4 if fast else 1e-3), d
    assert k < 1e-5, k


def test_checkpoint_keys_do_not_depend_on_the_switch(tmp_path):
    "A checkpoint written on either path (as a run being trained now writes it) loads into the other."
    cfg = load_preset('micro')
    for kind in ('dual', 'branch', 'denet'):
        torch.manual_seed(0)
        plain = build_model(kind, cfg)
        fast = use_fast(build_model(kind, cfg))
        assert list(plain.state_dict()) == list(fast.state_dict())
        path = save_checkpoint(tmp_path / f'{kind}.pt', fast, cfg, kind)
        ck, _ = load_checkpoint(path)
        plain.load_state_dict(ck['model'])                         # strict
        for k, v in fast.state_dict().items(): assert torch.equal(plain.state_dict()[k], v), k


def test_plain_and_fast_tiny_demo_training_step_agree(pair):
    "One training forward + backward of tiny-demo's branch A on a 64x128 crop: plain vs fast."
    p = Predictor.pretrained('tiny-demo', precision='fp32')
    fast = p.model.a.train()
    plain = use_fast(build_model('branch', p.cfg), False).train()
    plain.load_state_dict(fast.state_dict())
    assert type(fast.denet) is FastDEnet and not is_fast(plain)
    l, r = pair[0][None, :, :64, :128], pair[1][None, :, :64, :128]
    out = {}
    for name, m in (('fast', fast), ('plain', plain)):
        heads = m(l, r)
        sum((i + 1) * h['D'].mean() + h.get('K', h['D']).mean() for i, h in enumerate(heads)).backward()
        out[name] = ([h['D'].detach() for h in heads], {n: q.grad for n, q in m.named_parameters()},
                     {n: b.clone() for n, b in m.named_buffers()})
    (d1, g1, b1), (d2, g2, b2) = out['fast'], out['plain']
    for a, b in zip(d1, d2): assert (a - b).abs().max() < 1e-3
    for n in g1:
        assert g1[n] is not None and g2[n] is not None, n
        rel = ((g1[n] - g2[n]).norm() / g2[n].norm().clamp_min(1e-30)).item()
        assert rel < 1e-4, (n, rel)                                # float32 round-off: seen < 1e-5
    # BN statistics: float32 round-off; the plain upsampling (F.interpolate, lesson 05) rounds
    # otherwise than the fast one (matrix products): seen 1.9e-6 relative in a Confnet's running mean
    for n in b1: assert torch.allclose(b1[n].double(), b2[n].double(), rtol=1e-5, atol=1e-7), n


def test_a_resume_may_switch_paths():
    "`fast` changes memory and speed, not the numbers: a run may resume on the other path."
    from bsdual.train import TrainSetupError, _check_resume
    cfg = load_preset('micro')
    ck = {'config': cfg.to_dict(), 'run': {'data': 'synthetic'}}
    _check_resume(ck, cfg.replace(fast=False), {'data': 'synthetic'}, 'last.pt')
    old = {k: v for k, v in cfg.to_dict().items() if k != 'fast'}          # written before the key existed
    _check_resume({'config': old, 'run': ck['run']}, cfg, {'data': 'synthetic'}, 'last.pt')
    with pytest.raises(TrainSetupError, match='lr'):
        _check_resume(ck, cfg.replace(lr=1.0), {'data': 'synthetic'}, 'last.pt')


def test_plain_lessons_never_import_the_fast_path():
    "The imports go one way: bsdual.fast imports the lessons' modules, never the reverse."
    import subprocess, sys
    code = ('import sys, bsdual.features, bsdual.cost_volume, bsdual.denet, bsdual.confnet; '
            "print('bsdual.fast' in sys.modules)")
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == 'False', r.stdout + r.stderr


@pytest.mark.parametrize('train', [True, False])
def test_moved_pieces_agree_with_the_lessons(train):
    "FastDEnet's C_feat (appendix 90's band volume) and heads (matrix upsampling) vs lesson 04/05's."
    from bsdual.denet import DEnet
    cfg = load_preset('micro')
    torch.manual_seed(0)
    plain = DEnet(cfg).double().train(train)
    fast = use_fast(DEnet(cfg).double().train(train))
    fast.load_state_dict(plain.state_dict())
    g = torch.Generator().manual_seed(1)
    l, r = (torch.rand(2, 3, cfg.crop_h, cfg.crop_w, generator=g, dtype=torch.float64) for _ in range(2))
    with torch.no_grad():
        vf, vp = fast.volume(l, r), plain.volume(l, r)
        assert vf.is_contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(vf, vp, rtol=1e-12, atol=1e-13)
        c = torch.randn(2, 1, cfg.max_disp // 4, cfg.crop_h // 4, cfg.crop_w // 4, generator=g,
                        dtype=torch.float64)
        hf, hp = fast.outputs(c, cfg.crop_h, cfg.crop_w), plain.outputs(c, cfg.crop_h, cfg.crop_w)
    for k in ('C', 'P', 'D'): torch.testing.assert_close(hf[k], hp[k], rtol=1e-12, atol=1e-13)
