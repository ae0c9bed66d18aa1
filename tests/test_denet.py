"Tests of bsdual.features, bsdual.cost_volume and bsdual.denet (DEnet, Table I of the paper)."
import time

import pytest
import torch

from bsdual.config import load_preset
from bsdual.cost_volume import concat_volume, gwc_volume, feature_volume
from bsdual.denet import (DEnet, DisparityAttention, AttentionUNet3d, disparity_probability,
                          disparity_regression, head_outputs, upsample_cost)
from bsdual.features import FeatureExtractor
from bsdual.fast import band_gwc_volume, band_feature_volume, matrix_upsample_cost   # appendix 90


# ---------------------------------------------------------------- cost volumes vs. a plain loop
def loop_concat(fl, fr, D):
    B, C, H, W = fl.shape
    out = torch.zeros(B, 2 * C, D, H, W, dtype=fl.dtype)
    for s in range(D):
        for x in range(s, W):
            out[:, :C, s, :, x] = fl[:, :, :, x]
            out[:, C:, s, :, x] = fr[:, :, :, x - s]
    return out


def loop_gwc(fl, fr, D, G):
    B, C, H, W = fl.shape
    out = torch.zeros(B, G, D, H, W, dtype=fl.dtype)
    cg = C // G
    for s in range(D):
        for x in range(s, W):
            for g in range(G):
                a = fl[:, g * cg:(g + 1) * cg, :, x]
                b = fr[:, g * cg:(g + 1) * cg, :, x - s]
                out[:, g, s, :, x] = (G / C) * (a * b).sum(1)
    return out


@pytest.mark.parametrize('D,W', [(1, 7), (4, 9), (9, 9), (12, 7)])
def test_concat_volume_equals_loop(D, W):
    g = torch.Generator().manual_seed(D * 10 + W)
    fl, fr = torch.randn(2, 3, 4, W, generator=g), torch.randn(2, 3, 4, W, generator=g)
    v = concat_volume(fl, fr, D)
    assert v.shape == (2, 6, D, 4, W)
    assert torch.equal(v, loop_concat(fl, fr, D))


@pytest.mark.parametrize('D,W,G,block', [(1, 7, 2, None), (4, 9, 4, None), (5, 13, 2, 3),
                                         (6, 6, 8, None), (10, 7, 4, None), (3, 11, 1, 20)])
def test_gwc_volume_equals_loop(D, W, G, block):
    "Lesson 04's plain gwc_volume and appendix 90's band version (any block size) against the loop."
    g = torch.Generator().manual_seed(D * 100 + W)
    fl, fr = torch.randn(2, 8, 3, W, generator=g), torch.randn(2, 8, 3, W, generator=g)
    for v in (gwc_volume(fl, fr, D, G), band_gwc_volume(fl, fr, D, G, block=block)):
        assert v.shape == (2, G, D, 3, W)
        torch.testing.assert_close(v, loop_gwc(fl, fr, D, G), atol=1e-5, rtol=1e-5)


def test_gwc_gradients_equal_loop():
    g = torch.Generator().manual_seed(0)
    fl, fr = torch.randn(1, 8, 2, 10, generator=g), torch.randn(1, 8, 2, 10, generator=g)
    w = torch.randn(1, 4, 6, 2, 10, generator=g)
    a2, b2 = fl.clone().requires_grad_(), fr.clone().requires_grad_()
    (loop_gwc(a2, b2, 6, 4) * w).sum().backward()
    for volume in (gwc_volume, band_gwc_volume):                    # lesson 04, appendix 90
        a, b = fl.clone().requires_grad_(), fr.clone().requires_grad_()
        (volume(a, b, 6, 4) * w).sum().backward()
        torch.testing.assert_close(a.grad, a2.grad, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b.grad, b2.grad, atol=1e-5, rtol=1e-5)


def test_feature_volume_channels_paper_sizes():
    fl, fr = torch.randn(1, 320, 2, 8), torch.randn(1, 320, 2, 8)
    gl, gr = torch.randn(1, 12, 2, 8), torch.randn(1, 12, 2, 8)
    assert feature_volume(fl, fr, gl, gr, 5, 40).shape == (1, 64, 5, 2, 8)
    assert band_feature_volume(fl, fr, gl, gr, 5, 40).shape == (1, 64, 5, 2, 8)


@pytest.mark.parametrize('W', [7, 8, 12, 16, 20, 64])              # padded and exact band blocks
def test_band_feature_volume_equals_plain(W):
    "Appendix 90's feature volume (channels_last_3d, one copy) equals lesson 04's, and the loops."
    g = torch.Generator().manual_seed(W)
    fl, fr, gl, gr = (torch.randn(2, c, 3, W, generator=g) for c in (8, 8, 3, 3))
    fast, plain = band_feature_volume(fl, fr, gl, gr, 6, 4), feature_volume(fl, fr, gl, gr, 6, 4)
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(fast, plain, atol=1e-5, rtol=1e-5)
    ref = torch.cat([loop_concat(gl, gr, 6), loop_gwc(fl, fr, 6, 4)], 1)
    torch.testing.assert_close(plain, ref, atol=1e-5, rtol=1e-5)


def test_cost_volume_bad_input():
    with pytest.raises(ValueError, match='groups'):
        gwc_volume(torch.randn(1, 6, 2, 8), torch.randn(1, 6, 2, 8), 3, 4)
    with pytest.raises(ValueError, match='groups'):
        band_gwc_volume(torch.randn(1, 6, 2, 8), torch.randn(1, 6, 2, 8), 3, 4)
    with pytest.raises(ValueError, match='same shape'):
        gwc_volume(torch.randn(1, 8, 2, 8), torch.randn(1, 8, 2, 9), 3, 4)
    with pytest.raises(ValueError, match='same shape'):
        concat_volume(torch.randn(1, 6, 2, 8), torch.randn(1, 6, 2, 9), 3)


# ---------------------------------------------------------------- regression (Eqs. 3-4)
def test_probability_sign_and_regression():
    S = 40
    s = torch.arange(S, dtype=torch.float32).view(1, S, 1, 1)
    C = 0.3 * (s - 21.6) ** 2                      # a cost: lowest at 21.6
    P = disparity_probability(C)
    torch.testing.assert_close(P.sum(1), torch.ones(1, 1, 1))
    assert P.argmax(1).item() in (21, 22)          # low cost = high probability
    assert abs(disparity_regression(P).item() - 21.6) < 0.01
    P2 = torch.softmax(torch.randn(3, S, 4, 5), 1)
    torch.testing.assert_close(disparity_regression(P2), (P2 * s).sum(1))


def test_head_outputs_upsampling():
    c = torch.randn(2, 1, 4, 3, 5)
    out = head_outputs(c, 16, 12, 20)
    ref = torch.nn.functional.interpolate(c, (16, 12, 20), mode='trilinear', align_corners=False)[:, 0]
    torch.testing.assert_close(out['C'], ref)
    torch.testing.assert_close(upsample_cost(c, 16, 12, 20), ref)
    assert ((out['D'] >= 0) & (out['D'] <= 15)).all()


@pytest.mark.parametrize('size', [(16, 12, 20), (13, 7, 9), (48, 32, 64)])
def test_matrix_upsampling_equals_interpolate(size):
    "Appendix 90's upsampling as matrix products equals lesson 05's F.interpolate (align_corners=False)."
    g = torch.Generator().manual_seed(sum(size))
    c = torch.randn(2, 1, 4, 3, 5, generator=g, dtype=torch.float64)
    ref = torch.nn.functional.interpolate(c, size, mode='trilinear', align_corners=False)[:, 0]
    torch.testing.assert_close(upsample_cost(c, *size), ref, rtol=0, atol=0)
    torch.testing.assert_close(matrix_upsample_cost(c, *size), ref, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(matrix_upsample_cost(c.float(), *size), ref.float())


# ---------------------------------------------------------------- features
def test_feature_extractor_paper_channels():
    cfg = load_preset('paper')
    fe = FeatureExtractor(cfg.stage_channels, cfg.stage_blocks).eval()
    with torch.no_grad():
        f = fe(torch.rand(1, 3, 32, 48))
    assert f.shape == (1, 320, 8, 12)
    assert len(fe.stages[1]) == 16


# ---------------------------------------------------------------- attention and U-Net
def test_attention_keeps_disparity_axis():
    att = DisparityAttention(8, 2)
    x = torch.randn(2, 8, 10, 3, 4)
    a = att.weights(x)
    assert a.shape == (2, 8, 10)
    # a change at one disparity level (only) changes the weights at a neighbouring level
    x2 = x.clone(); x2[:, :, 5] *= 3
    a2 = att.weights(x2)
    assert not torch.allclose(a[:, :, 4], a2[:, :, 4])
    assert torch.allclose(a[:, :, :3], a2[:, :, :3])
    # swapping two disparity levels of the input swaps nothing in channels: weights stay [B, C, D]
    assert att(x).shape == x.shape


def test_unet_shapes():
    u = AttentionUNet3d(4, True, 2)
    x = torch.randn(1, 4, 8, 12, 16)
    assert u(x).shape == x.shape
    assert isinstance(AttentionUNet3d(4, False).att, torch.nn.Identity)


# ---------------------------------------------------------------- DEnet
def _pair(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g),
            torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g))


def test_tiny_train_and_eval_heads():
    cfg = load_preset('tiny')
    torch.manual_seed(0)
    net = DEnet(cfg)
    l, r = _pair(cfg)
    heads = net(l, r)
    assert len(heads) == cfg.n_unets + 1 == 4
    for h in heads:
        assert set(h) == {'C', 'P', 'D'}
        assert h['C'].shape == h['P'].shape == (2, cfg.max_disp, cfg.crop_h, cfg.crop_w)
        assert h['D'].shape == (2, cfg.crop_h, cfg.crop_w)
        torch.testing.assert_close(h['P'], torch.softmax(-h['C'], 1))
    sum(h['D'].mean() + h['C'].mean() for h in heads).backward()
    assert all(p.grad is not None for p in net.parameters())
    net.eval()
    with torch.no_grad():
        ev = net(l, r)
    assert len(ev) == 1
    assert ((ev[0]['D'] >= 0) & (ev[0]['D'] <= cfg.max_disp - 1)).all()


def test_eval_matches_last_training_head_without_bn_drift():
    # in eval mode the single head is the network's last head (same computation as heads[-1])
    cfg = load_preset('micro')
    net = DEnet(cfg).eval()
    l, r = _pair(cfg, B=1)
    with torch.no_grad():
        ev = net(l, r)[0]['D']
        net.train(); net.apply(lambda m: m.eval() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) else None)
        tr = net(l, r)
    assert len(tr) == 4
    torch.testing.assert_close(ev, tr[-1]['D'])


@pytest.mark.parametrize('shape', [(1, 3, 64, 120), (1, 3, 72, 128)])
def test_bad_size_raises(shape):
    net = DEnet(load_preset('micro'))
    x = torch.rand(*shape)
    with pytest.raises(ValueError, match=f'{shape[2]}x{shape[3]}'):
        net(x, x)


def test_bad_channels_raise():
    net = DEnet(load_preset('micro'))
    with pytest.raises(ValueError, match='3, H, W'):
        net(torch.rand(1, 1, 32, 64), torch.rand(1, 1, 32, 64))
    with pytest.raises(ValueError, match='one shape'):
        net(torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 48))


def test_attention_switch_changes_output():
    cfg = load_preset('tiny')
    torch.manual_seed(3)
    on = DEnet(cfg).eval()
    off = DEnet(cfg.replace(attention=False)).eval()
    missing, unexpected = off.load_state_dict(on.state_dict(), strict=False)
    assert not missing and unexpected and all('.att.' in k for k in unexpected)
    assert not any('.att.' in k for k in off.state_dict())
    l, r = _pair(cfg, B=1)
    with torch.no_grad():
        assert not torch.allclose(on(l, r)[0]['D'], off(l, r)[0]['D'])


def test_reset_last_layers():
    cfg = load_preset('micro')
    torch.manual_seed(0)
    a = DEnet(cfg)
    b, c = DEnet(cfg), DEnet(cfg)
    b.load_state_dict(a.state_dict()); c.load_state_dict(a.state_dict())
    before = {k: v.clone() for k, v in a.state_dict().items()}
    a.reset_last_layers(1); b.reset_last_layers(1); c.reset_last_layers(2)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    changed = [k for k in sa if not torch.equal(sa[k], before[k])]
    head, out = f'heads.{cfg.n_unets}.', f'unets.{cfg.n_unets - 1}.out.'   # Table I: U-Net out + head
    assert changed and all(k.startswith((head, out)) for k in changed)
    assert head + 'net.0.weight' in changed
    assert out + '0.weight' in changed
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa[head + 'net.0.weight'], sc[head + 'net.0.weight'])


def test_reset_last_layers_release_head():
    cfg = load_preset('micro', cost_head='release')
    a = DEnet(cfg)
    before = {k: v.clone() for k, v in a.state_dict().items()}
    a.reset_last_layers(3)
    changed = [k for k in a.state_dict() if not torch.equal(a.state_dict()[k], before[k])]
    assert changed and all(k.startswith(f'heads.{cfg.n_unets}.') for k in changed)
    assert f'heads.{cfg.n_unets}.net.1.weight' in changed


def test_init_is_seeded():
    cfg = load_preset('micro')
    torch.manual_seed(5); a = DEnet(cfg)
    torch.manual_seed(5); b = DEnet(cfg)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    bn = a.dres0[0][1]
    assert torch.equal(bn.weight, torch.ones_like(bn.weight)) and torch.equal(bn.bias, torch.zeros_like(bn.bias))


def test_paper_shapes():
    "Paper preset at 1x3x256x256 (eval, no_grad): C [1,192,256,256], D [1,256,256] in [0, 191]."
    cfg = load_preset('paper')
    torch.manual_seed(0)
    net = DEnet(cfg).eval()
    l, r = _pair(cfg, B=1)
    t0 = time.perf_counter()
    with torch.no_grad():
        heads = net(l, r)
    print(f"paper forward 1x3x256x256: {time.perf_counter() - t0:.1f} s")
    assert len(heads) == 1
    C, D = heads[0]['C'], heads[0]['D']
    assert C.shape == (1, 192, 256, 256)
    assert D.shape == (1, 256, 256)
    assert torch.isfinite(C).all() and (D >= 0).all() and (D <= 191).all()


# one training step of the tiny branch (fp32 and bf16 autocast, one thread) at crops whose strided
# 1x1 shortcut (8 -> 16 channels, channels-last) crashed oneDNN's weight gradient before lesson
# 03's Conv1x1
CRASH_STEP = r'''
import sys, torch
torch.set_num_threads(1)
from bsdual.config import load_preset
from bsdual.confnet import Branch
from bsdual.fast import use_fast
H, W, fast, prec = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == 'fast', sys.argv[4]
cfg = load_preset('tiny', fast=fast, precision='fp32')
torch.manual_seed(0)
model = use_fast(Branch(cfg), cfg.fast).train()
l, r = torch.rand(2, 3, H, W), torch.rand(2, 3, H, W)
with torch.autocast('cpu', torch.bfloat16, enabled=prec == 'bf16'):
    heads = model(l, r)
    loss = sum(h['D'].float().mean() for h in heads)
loss.backward()
for _ in range(3): junk = [torch.rand(1000, 1000) for _ in range(50)]   # reuse the heap
print('ok', all(p.grad is not None for p in model.denet.parameters() if p.requires_grad))
'''


@pytest.mark.parametrize('size, path, prec', [
    ((96, 160), 'fast', 'fp32'), ((96, 160), 'plain', 'fp32'), ((128, 256), 'fast', 'fp32'),
    ((64, 256), 'plain', 'fp32'), ((96, 160), 'fast', 'bf16')])
def test_tiny_training_step_survives_crops_that_crashed_onednn(size, path, prec):
    import subprocess, sys
    res = subprocess.run([sys.executable, '-c', CRASH_STEP, *map(str, size), path, prec],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, (res.returncode, res.stderr[-2000:])
    assert res.stdout.strip().splitlines()[-1] == 'ok True'
