"bsdual.predict: Predictor, `predict_main` and `evaluate_main`, in-process and as a subprocess, incl. bad input."
import json, subprocess, sys

import cv2
import numpy as np
import pytest
import torch

from bsdual.config import load_preset
from bsdual.datasets import read_kitti_disp, write_example_tree
from bsdual.predict import Predictor, CheckpointError, save_checkpoint, predict_main, evaluate_main
from bsdual.reconstruct import read_ply


@pytest.fixture(scope='module')
def ck(tmp_path_factory):
    "A micro dual checkpoint (untrained) and a folder pair of two stereo images (sizes not multiples of 16)."
    from bsdual.dual import DualBranch
    d = tmp_path_factory.mktemp('pred')
    cfg = load_preset('micro')
    torch.manual_seed(0)
    path = save_checkpoint(d / 'model.pt', DualBranch(cfg), cfg, 'dual')
    rng = np.random.default_rng(0)
    for side in ('left', 'right'):
        (d / side).mkdir()
        for n in ('p1', 'p2'):
            cv2.imwrite(str(d / side / f'{n}.png'), rng.integers(0, 255, (30, 45, 3), dtype=np.uint8))
    return d, path


def _run(fn, argv, capsys):
    rc = fn([str(a) for a in argv])
    return rc, capsys.readouterr()


def test_predict_one_pair_with_calibration(ck, tmp_path, capsys):
    d, path = ck
    rc, out = _run(predict_main, [d / 'left/p1.png', d / 'right/p1.png', '--checkpoint', path, '--out', tmp_path,
                                  '--f', 100, '--baseline', 5, '--device', 'cpu'], capsys)
    assert rc == 0, out.err
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ['p1.ply', 'p1_conf.png', 'p1_depth.tiff', 'p1_disp.png', 'p1_disp_color.png']
    disp, valid = read_kitti_disp(tmp_path / 'p1_disp.png')
    ref = Predictor.from_checkpoint(path, device='cpu')
    from bsdual.datasets import read_image
    want = ref.predict(read_image(d / 'left/p1.png'), read_image(d / 'right/p1.png'))['disp'].numpy()
    assert disp.shape == (30, 45) and np.allclose(disp[valid], want[valid], atol=1 / 512 + 1e-6)
    xyz, rgb = read_ply(tmp_path / 'p1.ply')
    assert len(xyz) == int((want > 0).sum()) and np.allclose(np.sort(xyz[:, 2]), np.sort(100 * 5 / want[want > 0]), rtol=1e-4)


def test_predict_folders_and_calib_file(ck, tmp_path, capsys):
    d, path = ck
    (tmp_path / 'calib.txt').write_text('cam0=[100 0 22; 0 100 15; 0 0 1]\ncam1=[100 0 22; 0 100 15; 0 0 1]\ndoffs=0\nbaseline=5\n')
    rc, out = _run(predict_main, [d / 'left', d / 'right', '--checkpoint', path, '--out', tmp_path / 'o', '--calib', tmp_path / 'calib.txt', '--quiet'], capsys)
    assert rc == 0, out.err
    assert {p.name for p in (tmp_path / 'o').iterdir()} >= {'p1_disp.png', 'p2_disp.png', 'p1.ply', 'p2.ply', 'p2_conf.png'}


def test_predict_baseline_no_checkpoint(ck, tmp_path, capsys):
    d, _ = ck
    rc, out = _run(predict_main, [d / 'left/p1.png', d / 'right/p1.png', '--method', 'sgm', '--max-disp', 16, '--out', tmp_path], capsys)
    assert rc == 0, out.err and (tmp_path / 'p1_disp.png').exists() and not (tmp_path / 'p1_conf.png').exists()


@pytest.mark.parametrize('case, expect', [
    ('unreadable', 'cannot decode'), ('mismatch', 'size mismatch'), ('missing', 'not found'),
    ('badckpt', 'not a bsdual checkpoint'), ('nockpt', '--checkpoint')])
def test_predict_bad_input(ck, tmp_path, capsys, monkeypatch, case, expect):
    d, path = ck
    monkeypatch.setenv('BSDUAL_MODELS', str(tmp_path / 'no-models'))      # nockpt: no default model either
    left, right, ckpt = d / 'left/p1.png', d / 'right/p1.png', path
    if case == 'unreadable': (tmp_path / 'bad.png').write_bytes(b'no image'); right = tmp_path / 'bad.png'
    if case == 'mismatch': cv2.imwrite(str(tmp_path / 's.png'), np.zeros((20, 45, 3), np.uint8)); right = tmp_path / 's.png'
    if case == 'missing': right = tmp_path / 'nope.png'
    if case == 'badckpt': torch.save({'state': 1}, tmp_path / 'x.pt'); ckpt = tmp_path / 'x.pt'
    argv = [left, right, '--out', tmp_path / 'o'] + ([] if case == 'nockpt' else ['--checkpoint', ckpt])
    rc, out = _run(predict_main, argv, capsys)
    assert rc == 2 and expect in out.err and out.err.startswith('bsdual predict: error:'), out.err
    if case in ('unreadable', 'mismatch'): assert str(right) in out.err


def test_checkpoint_of_another_preset(ck, tmp_path, capsys):
    _, path = ck
    with pytest.raises(CheckpointError, match=r'trained with preset micro \(S=16\), not tiny \(S=48\)'):
        Predictor.from_checkpoint(path, cfg=load_preset('tiny'))
    rc, out = _run(evaluate_main, ['--checkpoint', path, '--data', 'synthetic', '--preset', 'tiny', '--out', tmp_path], capsys)
    assert rc == 2 and 'not tiny (S=48)' in out.err and str(path) in out.err
    # weights that do not fit the config stored with them
    bad = torch.load(path, weights_only=True); bad['config'] = load_preset('micro', channels_3d=8).to_dict()
    torch.save(bad, tmp_path / 'bad.pt')
    with pytest.raises(CheckpointError, match='do not fit'):
        Predictor.from_checkpoint(tmp_path / 'bad.pt')


def test_evaluate_synthetic_checkpoint_and_baselines(ck, tmp_path, capsys):
    _, path = ck
    rc, out = _run(evaluate_main, ['--checkpoint', path, '--data', 'synthetic', '--out', tmp_path, '--limit', 2, '--quiet'], capsys)
    assert rc == 0, out.err
    assert '>1px (%)' in out.out and 'MAE (px)' in out.out and 'Density (%)' in out.out
    j = json.loads((tmp_path / 'synthetic_test_model.json').read_text())
    assert j['preset'] == 'micro' and len(j['samples']) == 2 and j['summary']['density']['mean'] == 100.0
    lines = (tmp_path / 'synthetic_test_model.csv').read_text().splitlines()
    assert lines[0].startswith('name,') and lines[-2].startswith('mean,') and lines[-1].startswith('std,') and len(lines) == 5
    for m in ('sgm', 'stereo-ucl'):
        rc, out = _run(evaluate_main, ['--method', m, '--data', 'synthetic', '--preset', 'tiny', '--out', tmp_path, '--limit', 2, '--quiet'], capsys)
        assert rc == 0, out.err
        s = json.loads((tmp_path / f'synthetic_test_{m}.json').read_text())['summary']
        assert 0 < s['density']['mean'] < 100 and s['out3_holes']['mean'] >= s['out3']['mean']


@pytest.mark.parametrize('name, cols', [
    ('kitti2012', ['3px Out Noc (%)', '3px Out All (%)', '5px Out Noc (%)', '5px Out All (%)']),
    ('eth3d', ['Bad 4.0 (%)', 'Bad 1.0 (%)', 'AvgErr (px)', 'RMSE (px)']),
    ('servct', ['>3px Noc (%)', '>3px All (%)', 'Depth RMSE Noc (mm)', 'Depth RMSE All (mm)', 'Disp. RMSE Noc (px)', 'Disp. RMSE All (px)'])])
def test_evaluate_dataset_tables(tmp_path, capsys, name, cols):
    write_example_tree(name, tmp_path / 'data')
    rc, out = _run(evaluate_main, ['--method', 'sgm', '--max-disp', 32, '--data', name, '--root', tmp_path / 'data', '--out', tmp_path, '--quiet'], capsys)
    assert rc == 0, out.err
    head = next(l for l in out.out.splitlines() if l.startswith('Method'))
    assert all(c in head for c in cols), head
    assert head.index(cols[0]) < head.index(cols[-1])


def test_evaluate_missing_root(tmp_path, capsys):
    rc, out = _run(evaluate_main, ['--method', 'sgm', '--data', 'kitti2012', '--root', tmp_path / 'nothing'], capsys)
    assert rc == 2 and 'nothing' in out.err


def _sub(code):
    return subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=300)


def test_subprocess_predict_and_errors(ck, tmp_path):
    d, path = ck
    ok = _sub(f"import sys; from bsdual.predict import predict_main; sys.exit(predict_main([{str(d / 'left/p2.png')!r}, {str(d / 'right/p2.png')!r}, "
              f"'--checkpoint', {str(path)!r}, '--out', {str(tmp_path)!r}]))")
    assert ok.returncode == 0, ok.stderr and (tmp_path / 'p2_disp.png').exists()
    (tmp_path / 'bad.png').write_bytes(b'xx')
    bad = _sub(f"import sys; from bsdual.predict import predict_main; sys.exit(predict_main([{str(d / 'left/p2.png')!r}, {str(tmp_path / 'bad.png')!r}, "
               f"'--checkpoint', {str(path)!r}, '--out', {str(tmp_path)!r}]))")
    assert bad.returncode == 2 and 'bad.png' in bad.stderr and 'Traceback' not in bad.stderr
    ev = _sub(f"import sys; from bsdual.predict import evaluate_main; sys.exit(evaluate_main(['--checkpoint', {str(path)!r}, '--data', 'synthetic', "
              f"'--preset', 'tiny', '--out', {str(tmp_path)!r}]))")
    assert ev.returncode == 2 and 'trained with preset micro (S=16), not tiny (S=48)' in ev.stderr


@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs a CUDA device')
def test_predictor_cuda_matches_cpu(ck):
    _, path = ck
    g = torch.Generator().manual_seed(0)
    l, r = torch.rand(3, 37, 53, generator=g), torch.rand(3, 37, 53, generator=g)
    a = Predictor.from_checkpoint(path, device='cpu', precision='fp32').predict(l, r)
    b = Predictor.from_checkpoint(path, device='cuda', precision='fp32').predict(l, r)   # CUDA's auto is bf16/fp16
    assert b['disp'].device.type == 'cpu' and torch.allclose(a['disp'], b['disp'], atol=1e-3) and int(a['branch']) == int(b['branch'])
