"Integration, multiprocess and bad-input tests of bsdual.data (synthetic scenes, reflective mask, augmentation)."
import math

import pytest
import torch
from torch.utils.data import DataLoader

from bsdual.config import load_preset
from bsdual.data import (Augment, AugmentedDataset, DataError, FlyingShapes, SyntheticStereo, collate, hflip_stereo,
                         item_seed, pad_to_multiple, reflective_mask, sanitize_disp, unpad, warp_right_to_left)

GT = {'disp', 'valid', 'disp_right', 'valid_right'}
MAPS = ('left', 'right', 'disp', 'valid', 'disp_right', 'valid_right', 'specular', 'specular_right')


def warp_mae(s, disp):
    "Mean |left - right warped by disp| over valid pixels without a highlight in either view."
    w, _ = warp_right_to_left(s['right'], disp)
    sr, _ = warp_right_to_left(s['specular_right'][None].float(), s['disp'])
    m = s['valid'] & ~s['specular'] & (sr[0] == 0)
    return float((w - s['left']).abs().mean(0)[m].mean())


@pytest.fixture(scope='module')
def cfg():
    return load_preset('tiny')


# ---------------------------------------------------------------- the generator
def test_contract_labelled_and_unlabelled():
    s = SyntheticStereo(3, 64, 128, 32, seed=2)[1]
    assert set(s) == set(MAPS) | {'f', 'baseline', 'doffs', 'Q', 'name'}
    assert s['left'].dtype == s['right'].dtype == s['disp'].dtype == torch.float32
    assert s['valid'].dtype == s['valid_right'].dtype == s['specular'].dtype == torch.bool
    assert all(s[k].shape[-2:] == (64, 128) for k in MAPS) and s['left'].shape == (3, 64, 128)
    assert s['Q'].dtype == torch.float64 and s['Q'].shape == (4, 4)
    assert all(isinstance(s[k], float) for k in ('f', 'baseline', 'doffs')) and 4 <= s['baseline'] <= 5
    for d, v in (('disp', 'valid'), ('disp_right', 'valid_right')):
        assert (s[d][~s[v]] == 0).all() and (s[d][s[v]] > 0).all() and (s[d] < 32).all() and s[v].float().mean() > 0.5
    u = SyntheticStereo(3, 64, 128, 32, seed=2, labelled=False)[1]
    assert set(u) == set(s) - GT and torch.equal(u['left'], s['left']) and u['name'] == s['name']


def test_deterministic_per_seed_and_index():
    a, b = SyntheticStereo(5, 48, 96, 24, seed=4), SyntheticStereo(50, 48, 96, 24, seed=4)
    for k in MAPS: assert torch.equal(a[3][k], b[3][k])
    assert torch.equal(a[-1]['left'], a[4]['left'])
    assert not torch.equal(a[3]['left'], a[2]['left'])
    assert not torch.equal(a[3]['left'], SyntheticStereo(5, 48, 96, 24, seed=5)[3]['left'])


def test_disparity_spread():
    S = 64
    ds = SyntheticStereo(8, 96, 192, S, seed=0)
    d = torch.cat([ds[i]['disp'][ds[i]['valid']] for i in range(8)])
    assert d.min() > 0.05 * S and d.max() < S and d.max() > 0.5 * S and d.std() > 0.05 * S


@pytest.mark.parametrize('noise', [0.0, 0.01])
def test_warp_with_gt_reproduces_left(noise):
    "At valid, highlight-free pixels the warp error is the noise level (1.13 sigma for two noisy views)."
    ds = SyntheticStereo(4, 96, 192, 64, seed=8, instrument=1.0, noise=noise)
    for i in range(4):
        s = ds[i]
        e, e0 = warp_mae(s, s['disp']), warp_mae(s, torch.zeros_like(s['disp']))
        assert e < 1.13 * noise + 0.005, (i, e)
        assert e0 > 5 * (1.13 * noise + 0.005), (i, e0)


def test_right_gt_consistent_with_left():
    ds = SyntheticStereo(3, 96, 192, 64, seed=3, instrument=1.0, noise=0.0)
    for i in range(3):
        s = ds[i]
        dr, _ = warp_right_to_left(s['disp_right'][None], s['disp'])
        vr, _ = warp_right_to_left(s['valid_right'][None].float(), s['disp'])
        err = (dr[0] - s['disp'])[s['valid'] & (vr[0] == 1)].abs()
        assert err.quantile(0.95) < 0.05 and (err > 0.5).float().mean() < 0.02
        # and the right view warped "the other way" (left sampled at x + d_right) reproduces the right view
        wl, _ = warp_right_to_left(s['left'].flip(-1), s['disp_right'].flip(-1))
        m = s['valid_right'] & ~s['specular_right']
        assert (wl.flip(-1) - s['right']).abs().mean(0)[m & ~reflective_mask(s['right'])].median() < 0.01


def test_instrument_occludes_and_is_closer():
    ds = SyntheticStereo(4, 96, 192, 64, seed=1, instrument=True)
    for i in range(4):
        s = ds[i]
        border = int(math.ceil(float(s['disp'].max())))
        inner = ~s['valid'][:, border:]                        # invalid pixels away from the left border strip
        assert inner.any(), 'an instrument in front must hide some tissue from the right camera'
    none = SyntheticStereo(2, 96, 192, 64, seed=1, instrument=False)[0]
    border = int(math.ceil(float(none['disp'].max())))
    assert none['valid'][:, border:].all()


def test_highlights_are_view_dependent():
    "Lambertian scenes are photo-consistent everywhere; highlights are not, and they move between views."
    s0 = SyntheticStereo(1, 96, 192, 64, seed=6, instrument=True, specular=False, noise=0.0)[0]
    w, _ = warp_right_to_left(s0['right'], s0['disp'])
    assert not s0['specular'].any() and (w - s0['left']).abs().mean(0)[s0['valid']].mean() < 0.005
    ds = SyntheticStereo(6, 96, 192, 64, seed=6, noise=0.0)
    both = either = left_only = n_left = 0
    for i in range(6):
        s = ds[i]
        w, _ = warp_right_to_left(s['right'], s['disp'])
        sr, _ = warp_right_to_left(s['specular_right'][None].float(), s['disp'])
        hl, hr = s['valid'] & s['specular'], s['valid'] & (sr[0] > 0.5)   # right highlights carried to the left
        e = (w - s['left']).abs().mean(0)
        assert e[hl].mean() > 5 * e[s['valid'] & ~hl & (sr[0] == 0)].mean()
        both, either = both + (hl & hr).sum(), either + (hl | hr).sum()
        left_only, n_left = left_only + (hl & ~hr).sum(), n_left + hl.sum()
    assert n_left > 100
    assert both / either < 0.8 and left_only > 0.1 * n_left   # not the same surface points in both views


def test_dataloader_workers():
    ds = SyntheticStereo(4, 32, 64, 16, seed=0)
    a = list(DataLoader(ds, batch_size=2, collate_fn=collate, num_workers=0))
    b = list(DataLoader(ds, batch_size=2, collate_fn=collate, num_workers=2))
    assert all(torch.equal(x[k], y[k]) for x, y in zip(a, b) for k in MAPS)


# ---------------------------------------------------------------- reflective mask
def test_reflective_mask_rule_and_shapes():
    img = torch.tensor([[1., .95, .95], [.95, .95, .95], [.9, .9, .9], [1., .5, .5], [.2, .2, .2]]).T.reshape(3, 1, 5)
    assert reflective_mask(img).tolist() == [[True, True, False, False, False]]   # V > 0.9 strictly
    assert reflective_mask(img, val=0.8).tolist() == [[True, True, True, False, False]]
    assert reflective_mask(img[None].expand(4, -1, -1, -1)).shape == (4, 1, 5)
    assert reflective_mask(torch.zeros(3, 2, 2)).sum() == 0                      # black: no division by zero


def test_reflective_mask_flags_synthetic_highlights():
    ds = SyntheticStereo(6, 96, 192, 64, seed=9)
    tp = fp = core = hit = 0
    for i in range(6):
        s = ds.render(i)
        rm, c = reflective_mask(s['left']), s['spec_left'] >= 1
        tp, fp = tp + (rm & s['specular']).sum(), fp + (rm & ~s['specular']).sum()
        core, hit = core + c.sum(), hit + (rm & c).sum()
    assert core > 50 and tp / (tp + fp) > 0.95 and hit / core > 0.95


# ---------------------------------------------------------------- augmentation
def test_crop_size_and_determinism(cfg):
    base = SyntheticStereo(4, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=1)
    ad = AugmentedDataset(base, cfg, seed=5)
    x = ad[2]
    assert x['left'].shape == (3, cfg.crop_h, cfg.crop_w)
    assert all(x[k].shape == (cfg.crop_h, cfg.crop_w) for k in ('disp', 'valid', 'reflective', 'reflective_right'))
    y = AugmentedDataset(base, cfg, seed=5)[2]
    assert all(torch.equal(x[k], y[k]) for k in x if isinstance(x[k], torch.Tensor))
    ad.set_epoch(3); z = ad[2]
    assert not torch.equal(z['left'], x['left'])
    assert item_seed(5, 3, 2) == item_seed(5, 3, 2) != item_seed(5, 2, 3)


def test_augmented_identical_whatever_the_workers(cfg):
    base = SyntheticStereo(6, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=2)
    ad = AugmentedDataset(base, cfg, seed=1)
    ad.set_epoch(2)
    a = list(DataLoader(ad, batch_size=2, collate_fn=collate, num_workers=0))
    b = list(DataLoader(ad, batch_size=3, collate_fn=collate, num_workers=2))
    ca, cb = (torch.cat([x['left'] for x in l]) for l in (a, b))
    assert torch.equal(ca, cb)


def test_flip_keeps_geometry(cfg):
    base = SyntheticStereo(6, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=3, instrument=1.0, noise=0.0)
    ad, n_flip = AugmentedDataset(base, cfg, seed=0), 0
    for e in range(4):
        ad.set_epoch(e)
        for i in range(6):
            x = ad[i]
            n_flip += x['flipped']
            assert warp_mae(x, x['disp']) < 0.005 and warp_mae(x, torch.zeros_like(x['disp'])) > 0.02
            dq = x['Q'] @ torch.tensor([10., 10., 20., 1.], dtype=torch.float64)
            assert torch.isclose(dq[2] / dq[3], torch.tensor(base.f * base.baseline / 20, dtype=torch.float64))
    assert 0 < n_flip < 24
    s = base[0]
    t = hflip_stereo(s)
    assert warp_mae(t, t['disp']) < 0.005
    mirrored = {k: v.flip(-1) if isinstance(v, torch.Tensor) and k != 'Q' else v for k, v in s.items()}
    assert warp_mae(mirrored, mirrored['disp']) > 0.02         # flipping without the swap breaks the geometry


def test_flip_eligibility(cfg):
    s = SyntheticStereo(1, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=4)[0]
    aug, g = Augment(cfg), torch.Generator().manual_seed(0)
    lab = {k: v for k, v in s.items() if k not in ('disp_right', 'valid_right')}
    unl = {k: v for k, v in s.items() if k not in GT}
    assert not any(aug(lab, g)['flipped'] for _ in range(30))
    assert 5 < sum(aug(unl, g)['flipped'] for _ in range(30)) < 25
    assert not any(Augment(cfg.replace(hflip=False))(unl, g)['flipped'] for _ in range(10))
    with pytest.raises(DataError, match='disp_right'):
        hflip_stereo(lab)


def test_photometric_shift_shared_and_reflective_before_it(cfg):
    s = SyntheticStereo(1, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=5, noise=0.0)[0]
    dark = cfg.replace(brightness_range=(0.7, 0.7), gamma_range=(1.2, 1.2), hflip=False)
    x = Augment(dark)(s, torch.Generator().manual_seed(1))
    assert float(x['left'].max()) <= 0.7 + 1e-6 and not reflective_mask(x['left']).any()
    assert x['reflective'].any() and (x['reflective'] & ~x['specular']).sum() == 0   # still flags the highlights
    assert warp_mae(x, x['disp']) < 0.005                        # the same shift in both views
    asym = Augment(cfg.replace(brightness_range=(0.6, 1.0), hflip=False), asymmetric=True)
    y = asym(s, torch.Generator().manual_seed(1))
    assert warp_mae(y, y['disp']) > 0.01


def test_random_camera_off_keeps_every_draw_and_on_keeps_the_geometry(cfg):
    from bsdual.config import ConfigError
    base = SyntheticStereo(4, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=8, noise=0.0)
    off, on = cfg.replace(camera_p=0.0, vignette_max=0.9), cfg.replace(camera_p=1.0)
    for i in range(len(base)):
        a, b = AugmentedDataset(base, cfg, seed=2)[i], AugmentedDataset(base, off, seed=2)[i]
        assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
        c = AugmentedDataset(base, on, seed=2)[i]
        assert torch.equal(a['disp'], c['disp']) and a['flipped'] == c['flipped']
        assert not torch.equal(a['left'], c['left'])
        assert 0 <= float(c['left'].min()) and float(c['left'].max()) <= 1
    loader = lambda w: next(iter(DataLoader(AugmentedDataset(base, on, seed=2), batch_size=4,
                                            num_workers=w, collate_fn=collate)))
    assert torch.equal(loader(0)['left'], loader(2)['left'])
    for k, v in (('camera_p', 1.5), ('vignette_max', 1.0), ('cast_max', -0.1), ('blur_max', 9)):
        with pytest.raises(ConfigError, match=k):
            load_preset('tiny', **{k: v})


# ---------------------------------------------------------------- bad input
def test_bad_input_to_augment(cfg):
    s = SyntheticStereo(1, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=6)[0]
    aug, g = Augment(cfg), torch.Generator().manual_seed(0)
    with pytest.raises(DataError, match='differ in size'):
        aug({**s, 'right': s['right'][:, :-2]}, g)
    with pytest.raises(DataError, match=r'RGB image.*\(1, '):
        aug({**s, 'left': s['left'][:1], 'right': s['right'][:1]}, g)
    with pytest.raises(DataError, match="'valid'"):
        aug({**s, 'valid': s['valid'][:, :5]}, g)
    with pytest.raises(DataError, match="missing 'right'"):
        aug({k: v for k, v in s.items() if k != 'right'}, g)
    with pytest.raises(DataError, match='smaller than the crop'):
        aug({k: v[..., :cfg.crop_h - 1, :] if isinstance(v, torch.Tensor) and k != 'Q' else v for k, v in s.items()}, g)


def test_nan_inf_gt_never_propagates(cfg):
    s = SyntheticStereo(1, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=7)[0]
    d = s['disp'].clone(); d[:, ::3] = float('nan'); d[::4] = float('inf'); d[5, 5] = -3
    dr = s['disp_right'].clone(); dr[::2] = float('-inf')
    aug, g = Augment(cfg), torch.Generator().manual_seed(0)
    for _ in range(6):
        x = aug({**s, 'disp': d, 'disp_right': dr}, g)
        for k, v in (('disp', 'valid'), ('disp_right', 'valid_right')):
            assert torch.isfinite(x[k]).all() and (x[k][~x[v]] == 0).all() and (x[k][x[v]] > 0).all()
    d2, v2 = sanitize_disp(torch.tensor([[float('nan'), 2., 60., float('inf')]]), max_disp=48)
    assert d2.tolist() == [[0., 2., 0., 0.]] and v2.tolist() == [[False, True, False, False]]
    with pytest.raises(DataError, match='valid'):
        sanitize_disp(torch.ones(2, 3), torch.ones(3, 2, dtype=torch.bool))


def test_bad_input_elsewhere():
    with pytest.raises(DataError, match=r'reflective_mask.*\(4, 8, 8\)'):
        reflective_mask(torch.rand(4, 8, 8))
    with pytest.raises(DataError, match=r'reflective_mask.*\(8, 8\)'):
        reflective_mask(torch.rand(8, 8))
    with pytest.raises(DataError, match='warp_right_to_left'):
        warp_right_to_left(torch.rand(3, 8, 9), torch.rand(8, 8))
    for kw in (dict(n=-1), dict(height=4), dict(max_disp=0), dict(seed=-1), dict(disp_range=(0.8, 0.2)), dict(instrument=2.0)):
        args = dict(n=2, height=32, width=64, max_disp=16) | kw
        with pytest.raises(DataError, match=next(iter(kw))):
            SyntheticStereo(**args)
    with pytest.raises(IndexError, match='out of range'):
        SyntheticStereo(2, 32, 64, 16)[2]
    with pytest.raises(DataError, match='different shapes'):
        collate([SyntheticStereo(1, 32, 64, 16)[0], SyntheticStereo(1, 32, 48, 16)[0]])
    with pytest.raises(DataError, match='empty'):
        collate([])
    with pytest.raises(DataError, match='m=0'):
        pad_to_multiple(torch.rand(3, 5, 5), 0)


# ---------------------------------------------------------------- padding, collate
def test_pad_unpad_and_collate():
    x = torch.rand(2, 3, 37, 61)
    xp, pads = pad_to_multiple(x, 16)
    assert xp.shape == (2, 3, 48, 64) and torch.equal(unpad(xp, pads), x)
    v, pv = pad_to_multiple(torch.rand(37, 61) > 0.5, 16)
    assert v.dtype == torch.bool and v.shape == (48, 64) and pv == pads
    ss = [SyntheticStereo(2, 32, 64, 16)[i] for i in range(2)]
    b = collate(ss)
    assert b['left'].shape == (2, 3, 32, 64) and b['f'].dtype == torch.float32 and b['f'].shape == (2,)
    assert b['Q'].shape == (2, 4, 4) and b['name'] == [s['name'] for s in ss]


# ---------------------------------------------------------------- FlyingShapes (the SceneFlow stand-in)
def photo_mae(left, right, disp, valid):
    "Mean |left - right warped by disp| over valid pixels."
    return float((warp_right_to_left(right, disp)[0] - left).abs().mean(0)[valid].mean())


def test_flyingshapes_contract_labelled_and_unlabelled():
    s = FlyingShapes(3, 64, 128, 32, seed=2)[1]
    assert set(s) == {'left', 'right', 'f', 'baseline', 'doffs', 'Q', 'name'} | GT
    assert s['left'].shape == s['right'].shape == (3, 64, 128) and s['left'].dtype == s['disp'].dtype == torch.float32
    assert 0 <= s['left'].min() and s['right'].max() <= 1 and s['Q'].dtype == torch.float64 and s['Q'].shape == (4, 4)
    assert s['valid'].dtype == s['valid_right'].dtype == torch.bool and all(s[k].shape == (64, 128) for k in GT)
    assert all(isinstance(s[k], float) for k in ('f', 'baseline', 'doffs')) and s['name'].startswith('flyingshapes')
    u = FlyingShapes(3, 64, 128, 32, seed=2, labelled=False)[1]
    assert set(u) == set(s) - GT and torch.equal(u['left'], s['left']) and torch.equal(u['right'], s['right'])


def test_flyingshapes_deterministic_per_seed_and_index():
    a, b = FlyingShapes(5, 48, 96, 24, seed=4), FlyingShapes(50, 48, 96, 24, seed=4)
    for k in ('left', 'right') + tuple(GT): assert torch.equal(a[3][k], b[3][k])
    assert torch.equal(a[-1]['left'], a[4]['left']) and not torch.equal(a[3]['left'], a[2]['left'])
    assert not torch.equal(a[3]['left'], FlyingShapes(5, 48, 96, 24, seed=5)[3]['left'])


def test_flyingshapes_range_and_occlusions():
    S = 48
    ds = FlyingShapes(8, 96, 160, S, seed=0)
    for i in range(8):
        s = ds[i]
        for d, v in (('disp', 'valid'), ('disp_right', 'valid_right')):
            assert (s[d][~s[v]] == 0).all() and (s[d][s[v]] > 0).all() and (s[d] < S).all()
        x = torch.arange(160).float()
        inside = (x - s['disp']) >= 0
        assert (inside & ~s['valid']).any(), i                        # occluded pixels: match inside but invalid
    d = torch.cat([ds[i]['disp'][ds[i]['valid']] for i in range(8)])
    assert d.min() >= 0.02 * S - 1e-3 and d.max() <= 0.97 * S + 1e-3 and d.min() < 0.3 * S and d.max() > 0.6 * S


@pytest.mark.parametrize('noise', [0.0, 0.01])
def test_flyingshapes_warp_with_gt_reproduces_both_views(noise):
    "Left view from the right one through the GT (and the right one from the left through the right GT, mirrored)."
    ds = FlyingShapes(4, 96, 192, 64, seed=8, noise=noise)
    for i in range(4):
        s = ds[i]
        e = photo_mae(s['left'], s['right'], s['disp'], s['valid'])
        off = [photo_mae(s['left'], s['right'], s['disp'] + o, s['valid']) for o in (-1, 1)]
        fl = {k: s[k].flip(-1) for k in ('left', 'right', 'disp_right', 'valid_right')}
        er = photo_mae(fl['right'], fl['left'], fl['disp_right'], fl['valid_right'])
        assert e < 0.02 + 1.13 * noise and er < 0.02 + 1.13 * noise, (i, e, er)
        assert e < min(off) / 3 and er < min(off) / 3, (i, e, er, off)


def test_flyingshapes_right_gt_consistent_with_left():
    ds = FlyingShapes(3, 96, 160, 48, seed=3)
    for i in range(3):
        s = ds[i]
        dr, _ = warp_right_to_left(s['disp_right'][None], s['disp'])
        vr, _ = warp_right_to_left(s['valid_right'][None].float(), s['disp'])
        err = (dr[0] - s['disp'])[s['valid'] & (vr[0] == 1)].abs()
        assert err.quantile(0.95) < 0.05 and (err > 0.5).float().mean() < 0.02


def test_flyingshapes_augment_flips_and_keeps_geometry(cfg):
    ad = AugmentedDataset(FlyingShapes(4, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=1), cfg, seed=0)
    flips = 0
    for e in range(3):
        ad.set_epoch(e)
        for i in range(4):
            x = ad[i]; flips += x['flipped']
            assert photo_mae(x['left'], x['right'], x['disp'], x['valid']) < photo_mae(x['left'], x['right'], 0 * x['disp'], x['valid']) / 3
    assert 0 < flips < 12


def test_flyingshapes_bad_input():
    for kw in (dict(n=-1), dict(width=4), dict(max_disp=1), dict(seed=-2), dict(disp_range=(0.5, 0.5)),
               dict(shapes=(5, 2)), dict(slant=1.5), dict(noise=0.7)):
        with pytest.raises(DataError, match=f'FlyingShapes.*{next(iter(kw))}'):
            FlyingShapes(**(dict(n=2, height=32, width=64, max_disp=16) | kw))
    with pytest.raises(IndexError, match='out of range'):
        FlyingShapes(2, 32, 64, 16)[-3]
