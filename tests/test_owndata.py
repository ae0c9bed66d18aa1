"bsdual.owndata: registry and cards, --scale, folder/video datasets, rectification, adapt."

import json, os, shutil, warnings

import cv2
import numpy as np
import pytest
import torch

import bsdual.scale
from bsdual import owndata as od
from bsdual.cli import main as cli_main
from bsdual.config import load_preset
from bsdual.data import SyntheticStereo
from bsdual.datasets import (
    DatasetError,
    get_dataset,
    read_kitti_disp,
    read_image,
    write_filestorage,
    write_example_tree,
)
from bsdual.predict import Predictor, predict_main, evaluate_main, read_calib
from bsdual.train import train, train_main


def _cli(argv, capsys):
    rc = cli_main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _err(f, *a, **kw):
    with pytest.raises(Exception) as e:
        f(*a, **kw)
    return str(e.value)


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    "A micro dual model after a short warm-up (a real run folder: log.jsonl, run record)."
    d = tmp_path_factory.mktemp('owndata')
    res = train(
        load_preset('micro', warmup_epochs=2), d / 'run', stages=('warmup',), progress=False
    )
    return d, res['model']


@pytest.fixture
def registry(run, tmp_path, monkeypatch):
    "A registry holding the micro model (default), pointed at by $BSDUAL_MODELS."
    reg = tmp_path / 'models'
    od.register_model(
        run[1], 'micro-demo', reg, command='train(micro, stages=warmup)', default=True
    )
    monkeypatch.setenv(od.MODELS_ENV, str(reg))
    return reg


def _pair_files(d, n=1, h=48, w=80, seed=0):
    "n synthetic pairs as PNG files in d/left, d/right."
    ds = SyntheticStereo(n, h, w, 16, seed=seed)
    for i in range(n):
        for side in ('left', 'right'):
            (d / side).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / side / f'p{i}.png'), od.to_u8(ds[i][side]))
    return ds


# ------------------------------------------------------------------ registry
def test_card_from_a_run(run, tmp_path):
    card = od.register_model(run[1], 'm', tmp_path, metrics=od.card_metrics(run[1], n=2))
    assert (
        card['stages'] == ['warmup']
        and card['epochs'] == {'warmup': 2}
        and card['preset'] == 'micro'
    )
    assert (
        card['wall_time_s'] > 0
        and card['device'] == 'cpu'
        and card['data'] == {'data': 'synthetic', 'pretrain_data': 'synthetic'}
    )
    assert (
        card['sha256'] == od.sha256_file(tmp_path / 'm.pt')
        and card['size_bytes'] == (tmp_path / 'm.pt').stat().st_size
    )
    assert card['metrics']['synthetic_test']['n'] == 2 and np.isfinite(
        card['metrics']['flyingshapes_unseen']['epe']
    )
    on_disk = json.loads((tmp_path / 'm.json').read_text())
    assert on_disk == card


def test_models_cli(run, tmp_path, capsys):
    reg = tmp_path / 'reg'
    rc, out, err = _cli(['models', '--registry', reg], capsys)
    assert rc == 0 and 'no models in' in out
    rc, out, err = _cli(
        [
            'models',
            '--registry',
            reg,
            'add',
            run[1],
            '--name',
            'tiny-x',
            '--evaluate',
            2,
            '--command',
            'bsdual train ...',
            '--default',
        ],
        capsys,
    )
    assert rc == 0, err
    rc, out, _ = _cli(['models', '--registry', reg], capsys)
    assert '* tiny-x' in out and 'synthetic test EPE' in out
    rc, out, _ = _cli(['models', '--registry', reg, 'show'], capsys)
    assert 'command: bsdual train ...' in out and 'stages: ["warmup"]' in out
    rc, out, _ = _cli(['models', '--registry', reg, 'path', 'tiny-x'], capsys)
    assert out.strip() == str(reg / 'tiny-x.pt')
    rc, _, err = _cli(['models', '--registry', reg, 'show', 'nope'], capsys)
    assert rc == 2 and "'nope' is not in the registry" in err


def test_pretrained_and_predict_default(registry, run, tmp_path, capsys):
    P = Predictor.pretrained()
    assert P.name == 'micro-demo'
    assert all(
        torch.equal(a, b)
        for a, b in zip(
            P.model.state_dict().values(),
            Predictor.from_checkpoint(run[1]).model.state_dict().values(),
        )
    )
    _pair_files(tmp_path)
    l, r = tmp_path / 'left/p0.png', tmp_path / 'right/p0.png'
    assert predict_main([str(l), str(r), '--out', str(tmp_path / 'a'), '--quiet']) == 0
    assert (
        predict_main([str(l), str(r), '--checkpoint', str(run[1]), '--out', str(tmp_path / 'b')])
        == 0
    )
    assert (
        predict_main([str(l), str(r), '--model', 'micro-demo', '--out', str(tmp_path / 'c')]) == 0
    )
    a, b, c = (read_kitti_disp(tmp_path / x / 'p0_disp.png')[0] for x in 'abc')
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_predict_without_any_model(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(od.MODELS_ENV, str(tmp_path / 'empty'))
    _pair_files(tmp_path)
    rc = predict_main(
        [
            str(tmp_path / 'left/p0.png'),
            str(tmp_path / 'right/p0.png'),
            '--out',
            str(tmp_path / 'o'),
        ]
    )
    err = capsys.readouterr().err
    assert (
        rc == 2
        and 'no model is registered' in err
        and '--checkpoint' in err
        and err.count('\n') == 1
    )
    assert not (tmp_path / 'o').exists()


def test_registry_checks_the_hash(registry, tmp_path, capsys):
    with open(registry / 'micro-demo.pt', 'ab') as f:
        f.write(b'\0')
    _pair_files(tmp_path)
    rc = predict_main(
        [
            str(tmp_path / 'left/p0.png'),
            str(tmp_path / 'right/p0.png'),
            '--out',
            str(tmp_path / 'o'),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and 'changed or corrupt' in err and 'micro-demo.pt' in err


def test_registry_ambiguity(run, tmp_path):
    od.register_model(run[1], 'a', tmp_path)
    od.register_model(run[1], 'b', tmp_path)
    assert 'none is marked' in _err(od.default_model, tmp_path)
    od.register_model(run[1], 'b', tmp_path, default=True)
    od.register_model(run[1], 'a', tmp_path, default=True)  # moves the default
    assert (
        od.default_model(tmp_path) == 'a'
        and not json.loads((tmp_path / 'b.json').read_text())['default']
    )
    (tmp_path / 'c.json').write_text('{not json')
    assert 'not readable JSON' in _err(od.list_models, tmp_path)


# ------------------------------------------------------------------ --scale
def test_predict_scaled_values(run):
    P = Predictor.from_checkpoint(run[1])
    s = SyntheticStereo(1, 64, 96, 16, seed=1)[0]
    r = od.predict_scaled(P, s['left'], s['right'], 0.5, warn=False)
    lh, rh = od.resize_pair(s['left'], s['right'], 0.5)
    d = P.predict(lh, rh)['disp']
    assert r['disp'].shape == (64, 96) and r['conf'].shape == (64, 96)
    assert torch.allclose(r['disp'], od.upsample_map(d, (64, 96), 2.0))
    assert 'must be auto or a number' in _err(od.predict_scaled, P, s['left'], s['right'], 'big')


def test_predict_cli_scale_and_saturation_warning(run, tmp_path, capsys, monkeypatch):
    _pair_files(tmp_path, h=64, w=96)
    l, r = tmp_path / 'left/p0.png', tmp_path / 'right/p0.png'
    assert (
        predict_main(
            [
                str(l),
                str(r),
                '--checkpoint',
                str(run[1]),
                '--scale',
                '0.5',
                '--out',
                str(tmp_path / 'h'),
            ]
        )
        == 0
    )
    d, _ = read_kitti_disp(tmp_path / 'h/p0_disp.png')
    want = od.predict_scaled(
        Predictor.from_checkpoint(run[1]), read_image(l), read_image(r), 0.5, warn=False
    )['disp'].numpy()
    assert d.shape == (64, 96) and np.abs(d - want).max() <= 1 / 512 + 1e-5
    capsys.readouterr()
    monkeypatch.setattr(bsdual.scale, "SATURATION_P99", 0.0)  # every prediction saturates
    assert (
        predict_main(
            [
                str(l),
                str(r),
                '--checkpoint',
                str(run[1]),
                '--scale',
                '1',
                '--out',
                str(tmp_path / 's'),
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert (
        'bsdual predict: warning:' in err
        and 'saturates' in err
        and str(l) in err
        and 'try --scale 0.5' in err
    )
    rc = predict_main(
        [str(l), str(r), '--checkpoint', str(run[1]), '--scale', 'x', '--out', str(tmp_path / 'x')]
    )
    assert rc == 2 and "--scale 'x'" in capsys.readouterr().err


def test_auto_scale_recovers_a_large_range():
    "A stand-in model that knows the truth but stops at 0.86 S: auto picks a scale where it fits."
    s = SyntheticStereo(1, 160, 320, 120, seed=2, disp_range=(0.3, 0.8))[
        0
    ]  # disparities up to 96 px

    class Truth:
        cfg = load_preset('micro', max_disp=32)

        def predict(self, l, r):
            h, w = l.shape[-2:]
            return {
                'disp': od.upsample_map(s['disp'], (h, w), w / 320).clamp(max=0.86 * 32),
                'conf': None,
            }

    with pytest.warns(od.SaturationWarning):
        full = od.predict_scaled(Truth(), s['left'], s['right'], 1.0)
    auto = od.predict_scaled(Truth(), s['left'], s['right'], 'auto')
    v = s['valid']
    assert full['saturated'] and not auto['saturated'] and auto['scale'] < 1
    assert (
        (auto['disp'] - s['disp'])[v].abs().mean()
        < 1.0
        < (full['disp'] - s['disp'])[v].abs().mean()
    )


# ------------------------------------------------------------------ folder dataset
def test_folder_formats_and_truth(tmp_path):
    ex = write_example_tree('folder', tmp_path, n=3, height=40, width=64)
    assert sorted(p.suffix for p in (tmp_path / 'disp').iterdir()) == ['.npy', '.pfm', '.png']
    ds = get_dataset('folder', tmp_path)
    assert len(ds) == 3 and ds.names == ['pair_000', 'pair_001', 'pair_002']
    for i, n in enumerate(ds.names):
        t = ex['pairs'][n]['disp']
        ok = np.isfinite(t)
        s = ds[i]
        assert np.abs(s['disp'].numpy()[ok] - t[ok]).max() <= 1 / 512 + 1e-6 and torch.equal(
            s['valid'], torch.from_numpy(ok)
        )
        assert s['f'] == pytest.approx(ex['f']) and s['baseline'] == pytest.approx(ex['baseline'])
    un = get_dataset('folder', tmp_path, labelled=False)
    assert 'disp' not in un[0]
    assert get_dataset('folder', tmp_path, split='heldout', holdout=2).names == ['pair_001']
    assert get_dataset('folder', tmp_path, split='train', holdout=2).names == [
        'pair_000',
        'pair_002',
    ]


def test_folder_splits_and_calibrations(tmp_path):
    for sp in ('train', 'test'):
        write_example_tree(
            'folder', tmp_path / sp, n=2 if sp == 'train' else 1, height=32, width=64
        )
    assert (
        len(get_dataset('folder', tmp_path, split='train')) == 2
        and len(get_dataset('folder', tmp_path, split='test')) == 1
    )
    d = tmp_path / 'train'
    (d / 'calib.yaml').unlink()
    assert 'f' not in get_dataset('folder', d)[0]
    (d / 'calib.json').write_text(json.dumps({'f': 50.0, 'baseline': 2.0}))
    s = get_dataset('folder', d)[0]
    assert s['f'] == 50.0 and s['baseline'] == 2.0
    (d / 'calib.json').unlink()
    (d / 'calib.txt').write_text(
        'cam0=[60 0 31.5; 0 60 15.5; 0 0 1]\ncam1=[60 0 31.5; 0 60 15.5; 0 0 1]\n'
        'doffs=0\nbaseline=3\n'
    )
    s = get_dataset('folder', d, scale=0.5)[0]
    assert s['left'].shape == (3, 16, 32) and s['f'] == 30.0 and s['baseline'] == 3.0


def test_folder_bad_input(tmp_path):
    write_example_tree('folder', tmp_path, n=2, height=32, width=64)
    (tmp_path / 'right/pair_001.png').rename(tmp_path / 'right/pair_x.png')
    m = _err(get_dataset, 'folder', tmp_path)
    assert (
        'do not match' in m
        and 'only in left/: pair_001.png' in m
        and 'only in right/: pair_x.png' in m
    )
    (tmp_path / 'right/pair_x.png').rename(tmp_path / 'right/pair_001.png')
    np.save(tmp_path / 'disp/pair_002.npy', np.zeros((2, 2, 2)))
    (tmp_path / 'disp/pair_001.png').unlink()
    m = _err(get_dataset, 'folder', tmp_path)
    assert 'no disparity' in m and 'pair_001' in m
    np.save(tmp_path / 'disp/pair_001.npy', np.zeros((3, 3, 3)))
    m = _err(lambda: get_dataset('folder', tmp_path)[1])
    assert 'pair_001.npy' in m and '2-D' in m
    write_filestorage(
        tmp_path / 'calib.yaml',
        {'K1': np.eye(3), 'D1': np.zeros(5), 'R': np.eye(3), 'T': [1.0, 0, 0]},
    )
    m = _err(get_dataset, 'folder', tmp_path, labelled=False)
    assert str(tmp_path / 'calib.yaml') in m and 'K2, D2' in m
    assert 'needs left/ and right/' in _err(get_dataset, 'folder', tmp_path / 'disp')
    assert 'not found' in _err(get_dataset, 'folder', tmp_path / 'nope')


def test_train_and_evaluate_on_a_folder(tmp_path, capsys):
    write_example_tree('folder', tmp_path / 'data', n=2, height=32, width=64, max_disp=12)
    rc = train_main(
        [
            '--preset',
            'micro',
            '--data',
            'folder',
            '--root',
            str(tmp_path / 'data'),
            '--stages',
            'warmup',
            '--single',
            '--out',
            str(tmp_path / 'run'),
            '--no-progress',
        ]
    )
    assert rc == 0 and (tmp_path / 'run/model.pt').is_file()
    rc = evaluate_main(
        [
            '--checkpoint',
            str(tmp_path / 'run/model.pt'),
            '--data',
            'folder',
            '--root',
            str(tmp_path / 'data'),
            '--out',
            str(tmp_path / 'ev'),
            '--quiet',
        ]
    )
    assert rc == 0 and 'folder / test: 2 samples' in capsys.readouterr().out


# ------------------------------------------------------------------ videos
@pytest.mark.parametrize('layout', ['sbs', 'tb', 'two'])
def test_video_layouts_and_frames(tmp_path, capsys, layout):
    files = od.example_video(
        tmp_path / ('v' if layout == 'two' else 'v.mp4'),
        n_frames=7,
        layout=layout,
        height=32,
        width=64,
    )
    src = tmp_path / 'v' if layout == 'two' else files[0]
    vs = get_dataset('video', src, labelled=False, stride=3)
    assert vs.layout == layout and len(vs) == 3 and vs.names[-1].endswith('frame_000006')
    rc, out, err = _cli(['frames', src, '--out', tmp_path / 'f', '--stride', 3, '--quiet'], capsys)
    assert rc == 0, err
    fo = get_dataset('folder', tmp_path / 'f', labelled=False)
    assert fo.names == ['frame_000000', 'frame_000003', 'frame_000006']
    for i in range(3):
        assert torch.equal(fo[i]['left'], vs[i]['left']) and torch.equal(
            fo[i]['right'], vs[i]['right']
        )
    truth = SyntheticStereo(7, 32, 64, 32, seed=0)[6]
    assert (vs[2]['left'] - truth['left']).abs().mean() < 8 / 255 and (
        vs[2]['right'] - truth['right']
    ).abs().mean() < 8 / 255
    every = get_dataset('video', src, labelled=False)
    od.write_frames(src, tmp_path / 'all')
    allf = get_dataset('folder', tmp_path / 'all', labelled=False)
    for i in (6, 0, 3, 4, 1, 5):  # seeks backwards and forwards
        assert torch.equal(every[i]['left'], allf[i]['left'])
        assert torch.equal(every[i]['right'], allf[i]['right'])
    sel = get_dataset('video', src, labelled=False, start=1, max_frames=2)
    assert sel.names[0].endswith('frame_000001') and len(sel) == 2


def test_video_bad_input(tmp_path, capsys):
    v = od.example_video(tmp_path / 'v.mp4', n_frames=3, layout='sbs', height=32, width=64)[0]
    cut = tmp_path / 'cut.mp4'
    cut.write_bytes(v.read_bytes()[: v.stat().st_size // 3])
    for bad in (cut, tmp_path / 'noise.avi'):
        if bad.suffix == '.avi':
            bad.write_bytes(os.urandom(3000))
        m = _err(get_dataset, 'video', bad, labelled=False)
        assert str(bad) in m and 'cannot decode the video' in m
        rc, _, err = _cli(['frames', bad, '--out', tmp_path / 'o'], capsys)
        assert rc == 2 and str(bad) in err and not (tmp_path / 'o').exists()
    assert 'no ground truth' in _err(get_dataset, 'video', v)
    assert 'not empty' in _err(od.write_frames, v, tmp_path)
    od.example_video(tmp_path / 'big', n_frames=3, layout='two', height=32, width=64)
    small = od.example_video(tmp_path / 'small', n_frames=3, layout='two', height=32, width=48)[1]
    rc, _, err = _cli(
        ['frames', tmp_path / 'big/left.mp4', '--right', small, '--out', tmp_path / 'o2'], capsys
    )
    assert rc == 2 and 'left and right differ in size' in err and 'frame 0' in err
    assert not (tmp_path / 'o2').exists() and not [
        p for p in tmp_path.iterdir() if p.name.startswith('.o2')
    ]
    assert "layout is 'sbs'" in _err(od.resolve_video, tmp_path / 'big', layout='sbs')
    assert "layout 'two' needs the right video" in _err(od.resolve_video, v, layout='two')


# ------------------------------------------------------------------ rectification
def _derectified(tmp_path):
    s = SyntheticStereo(1, 256, 320, 48, seed=11)[0]
    L, R, cal = od.derectified_pair(s, (0.2, 0.3, -0.3), (1.2, -0.4, 0.6))
    for side, im in (('left', L), ('right', R)):
        (tmp_path / 'raw' / side).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / 'raw' / side / 'a.png'), im)
    return s, L, R, cal


def test_rectify_a_derectified_pair(tmp_path, capsys):
    s, L, R, cal = _derectified(tmp_path)
    assert od.rectification_check(od.to_u8(s['left']), od.to_u8(s['right']))['rectified'] is True
    before = od.rectification_check(L, R)
    assert before['rectified'] is False and before['median_dy'] > 2
    js = tmp_path / 'stereo.json'  # plain JSON lists, as many tools write
    js.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in cal.items()}))
    rc, out, err = _cli(
        [
            'rectify',
            tmp_path / 'raw/left/a.png',
            tmp_path / 'raw/right/a.png',
            '--calib',
            js,
            '--out',
            tmp_path / 'rect',
        ],
        capsys,
    )
    assert rc == 0, err
    assert 'before: median |dy|' in out
    Lr, Rr = cv2.imread(str(tmp_path / 'rect/left/a.png')), cv2.imread(
        str(tmp_path / 'rect/right/a.png')
    )
    after = od.rectification_check(Lr, Rr)
    assert after['rectified'] is True and after['median_dy'] <= 0.5
    k = read_calib(tmp_path / 'rect/calib.yaml')
    assert k['baseline'] == pytest.approx(float(s['baseline'])) and k['f'] > 0
    # a folder with the raw calibration is rectified on load; without it, the check warns
    write_filestorage(tmp_path / 'raw' / 'calib.yaml', cal)
    assert get_dataset('folder', tmp_path / 'raw', labelled=False).check[0]['rectified'] is True
    (tmp_path / 'raw' / 'calib.yaml').unlink()
    with pytest.warns(od.UnrectifiedWarning, match='worst a'):
        get_dataset('folder', tmp_path / 'raw', labelled=False)


def test_rectification_warnings_in_predict_and_adapt(tmp_path, run, capsys):
    _derectified(tmp_path)
    rc = predict_main(
        [
            str(tmp_path / 'raw/left/a.png'),
            str(tmp_path / 'raw/right/a.png'),
            '--checkpoint',
            str(run[1]),
            '--scale',
            '0.25',
            '--out',
            str(tmp_path / 'o'),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0 and 'does not look rectified' in err and 'raw/left/a.png' in err
    rc = predict_main(
        [
            str(tmp_path / 'raw/left/a.png'),
            str(tmp_path / 'raw/right/a.png'),
            '--checkpoint',
            str(run[1]),
            '--scale',
            '0.25',
            '--no-check',
            '--out',
            str(tmp_path / 'o2'),
        ]
    )
    assert rc == 0 and 'rectified' not in capsys.readouterr().err


def test_rectify_bad_calibration(tmp_path, capsys):
    _, _, _, cal = _derectified(tmp_path)
    write_filestorage(tmp_path / 'c.yaml', {k: v for k, v in cal.items() if k not in ('D2', 'T')})
    argv = ['rectify', tmp_path / 'raw/left', tmp_path / 'raw/right',
            '--calib', tmp_path / 'c.yaml', '--out', tmp_path / 'r']
    rc, _, err = _cli(argv, capsys)
    assert rc == 2 and str(tmp_path / 'c.yaml') in err and "'D2'" in err and err.count('\n') == 1
    (tmp_path / 'c.yaml').write_text('%YAML:1.0\nK1: [1, 2\n')
    rc, _, err = _cli(argv, capsys)
    assert rc == 2 and str(tmp_path / 'c.yaml') in err


# ------------------------------------------------------------------ adaptation
def test_adapt_cli_on_a_folder_from_the_default_model(registry, run, tmp_path, capsys):
    write_example_tree('folder', tmp_path / 'mine', n=6, height=40, width=72, max_disp=12)
    rc, out, err = _cli(
        [
            'adapt',
            '--unlabelled',
            tmp_path / 'mine',
            '--out',
            tmp_path / 'ad',
            '--holdout',
            3,
            '--epochs',
            1,
            '--precision',
            'fp32',
            '--no-progress',
        ],
        capsys,
    )
    assert rc == 0, err
    assert '| left-right consistent (%) |' in out and '| EPE (px, ground truth) |' in out
    rep = json.loads((tmp_path / 'ad/adapt_report.json').read_text())
    assert rep['init'] == str(registry / 'micro-demo.pt') and rep['heldout'] == [
        'pair_002',
        'pair_005',
    ]
    assert (
        set(rep['before'])
        == set(rep['after'])
        >= {'mean_conf', 'lr_consistent_pct', 'lr_diff_px', 'photo_err', 'epe'}
    )
    log = [json.loads(l) for l in (tmp_path / 'ad/log.jsonl').read_text().splitlines()]
    steps = [r for r in log if r['event'] == 'step']
    assert len(steps) == 4 and all(r['stage'] == 'semi' and 'self' in r for r in steps)
    start = next(r for r in log if r['event'] == 'start')
    assert start['run']['unlabelled_data'] == 'folder' and start['run']['data'] == 'synthetic'
    assert start['precision'].startswith('fp32')                     # --precision reaches the trainer
    w0 = torch.load(run[1], weights_only=True)['model']
    w1 = torch.load(tmp_path / 'ad/model.pt', weights_only=True)['model']
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)


def test_adapt_on_a_video_and_resume(run, tmp_path):
    v = od.example_video(tmp_path / 'clip.mp4', n_frames=8, layout='tb', height=40, width=72)[0]
    rep = od.adapt(
        tmp_path / 'ad', v, checkpoint=run[1], epochs=1, holdout=4, stride=1, progress=False
    )
    assert (
        rep['unlabelled_data'] == 'video'
        and len(rep['heldout']) == 2
        and 'epe' not in rep['before']
    )
    assert np.isfinite(rep['after']['photo_err'])
    assert 'already holds a run' in _err(
        od.adapt, tmp_path / 'ad', v, checkpoint=run[1], epochs=1, holdout=4, progress=False
    )
    rep2 = od.adapt(
        tmp_path / 'ad', v, checkpoint=run[1], epochs=1, holdout=4, progress=False, resume=True
    )
    assert rep2['global_step'] == rep['global_step']


def test_train_cli_unlabelled_data_of_another_kind(run, tmp_path):
    write_example_tree('folder', tmp_path / 'unl', n=3, height=40, width=72, labelled=False)
    rc = train_main(
        [
            '--preset',
            'micro',
            '--data',
            'synthetic',
            '--unlabelled-data',
            'folder',
            '--unlabelled-root',
            str(tmp_path / 'unl'),
            '--stages',
            'semi',
            '--init',
            str(run[1]),
            '--out',
            str(tmp_path / 'r'),
            '--no-progress',
        ]
    )
    assert rc == 0
    ck = torch.load(tmp_path / 'r/model.pt', weights_only=True)
    assert ck['run']['unlabelled_data'] == 'folder' and ck['run']['data'] == 'synthetic'


def test_adapt_bad_input(run, tmp_path, capsys):
    from bsdual.denet import DEnet
    from bsdual.predict import save_checkpoint

    cfg = load_preset('micro')
    dn = save_checkpoint(tmp_path / 'dn.pt', DEnet(cfg), cfg, 'denet')
    write_example_tree('folder', tmp_path / 'm', n=3, height=40, width=72)
    rc, _, err = _cli(
        ['adapt', '--unlabelled', tmp_path / 'm', '--checkpoint', dn, '--out', tmp_path / 'a'],
        capsys,
    )
    assert rc == 2 and 'needs a dual checkpoint' in err
    rc, _, err = _cli(
        [
            'adapt',
            '--unlabelled',
            tmp_path / 'nothing',
            '--checkpoint',
            run[1],
            '--out',
            tmp_path / 'a',
        ],
        capsys,
    )
    assert rc == 2 and 'nothing' in err
    rc, _, err = _cli(
        [
            'adapt',
            '--unlabelled',
            tmp_path / 'm',
            '--checkpoint',
            run[1],
            '--out',
            tmp_path / 'a',
            '--set',
            'lr=abc',
        ],
        capsys,
    )
    assert rc == 2 and 'lr' in err


def test_package_registry_folder(monkeypatch):
    monkeypatch.delenv(od.MODELS_ENV, raising=False)
    import bsdual
    from pathlib import Path

    d = od.models_dir()
    assert d == Path(bsdual.__file__).resolve().parent / 'models' and (d / 'README.md').is_file()
    assert isinstance(od.list_models(), list)


def test_frames_rectified_while_written(tmp_path, capsys):
    s, L, R, cal = _derectified(tmp_path)
    ws = [
        cv2.VideoWriter(str(tmp_path / f'{n}.mp4'), cv2.VideoWriter_fourcc(*'mp4v'), 5, (320, 256))
        for n in ('left', 'right')
    ]
    for _ in range(3):
        ws[0].write(L)
        ws[1].write(R)
    for w in ws:
        w.release()
    write_filestorage(tmp_path / 'stereo.yaml', cal)
    rc, out, err = _cli(
        [
            'frames',
            tmp_path / 'left.mp4',
            '--right',
            tmp_path / 'right.mp4',
            '--calib',
            tmp_path / 'stereo.yaml',
            '--out',
            tmp_path / 'f',
            '--quiet',
        ],
        capsys,
    )
    assert rc == 0 and '(rectified;' in out, err
    fo = get_dataset('folder', tmp_path / 'f', labelled=False)
    assert len(fo) == 3 and fo.check[0]['rectified'] is True
    assert (
        od.rectification_check(
            cv2.imread(str(tmp_path / 'raw/left/a.png')),
            cv2.imread(str(tmp_path / 'raw/right/a.png')),
        )['rectified']
        is False
    )
    assert fo[0]['baseline'] == pytest.approx(float(s['baseline']))
