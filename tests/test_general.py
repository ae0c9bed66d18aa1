"""bsdual.general (lesson 19): the generalisation data, the unseen test sets, the adaptation study and
`bsdual general` (its bad input); the bundled model itself is checked in lesson 19."""
import json, shutil
import numpy as np
import pytest
import torch

from bsdual.general import (HELD_OUT_TEXTURES, TRAIN_TEXTURES, Interleave, NaturalShapes,
                            OtherEndoscope, adaptation_study, build_general, general_dataset,
                            general_main, motorcycle_pair, natural_texture, summarize_study,
                            write_pairs)
from bsdual.data import FlyingShapes, SyntheticStereo
from bsdual.datasets import get_dataset, synthetic_dataset
from bsdual.config import load_preset


def test_natural_shapes_deterministic_and_exact():
    a = NaturalShapes(2, 48, 96, 32, seed=4)
    b = NaturalShapes(2, 48, 96, 32, seed=4)
    assert torch.equal(a[1]['left'], b[1]['left'])
    s = a[0]
    # the right view shows the left's texture shifted by the GT disparity (valid pixels)
    ys, xs = torch.nonzero(s['valid'], as_tuple=True)
    xr = (xs.float() - s['disp'][ys, xs]).round().long()
    ok = (xr >= 0)
    err = (s['left'][:, ys[ok], xs[ok]] - s['right'][:, ys[ok], xr[ok]]).abs().mean()
    assert float(err) < 0.12


def test_natural_shapes_uses_photographs():
    p = FlyingShapes(1, 48, 96, 32, seed=9)[0]['left']
    n = NaturalShapes(1, 48, 96, 32, seed=9, natural=1.0)[0]['left']
    assert not torch.equal(p, n)


def test_natural_texture_bad_input():
    with pytest.raises(ValueError, match='natural'):
        NaturalShapes(1, 48, 96, 32, natural=1.5)
    with pytest.raises(ValueError, match='no image'):
        NaturalShapes(1, 48, 96, 32, textures=('no_such_picture',))


def test_textures_split():
    assert not set(TRAIN_TEXTURES) & set(HELD_OUT_TEXTURES)
    U, Y = np.meshgrid(np.arange(40.0), np.arange(20.0))
    t = natural_texture(np.random.default_rng(1), U, Y, HELD_OUT_TEXTURES)
    assert t.shape == (3, 20, 40)


def test_interleave_balanced():
    ds = general_dataset(5, 48, 96, 32, seed=1)
    names = [ds[i]['name'] for i in range(len(ds))]
    assert len(ds) == 5
    assert [n.split('_')[0] for n in names] == ['naturalshapes', 'synthetic'] * 2 + ['naturalshapes']
    with pytest.raises(ValueError, match='no datasets'):
        Interleave([])


def test_general_keys_route_synthetic_data():
    cfg = load_preset('micro').replace(synth_pretrain_domain='general', synth_label_domain='general')
    assert isinstance(synthetic_dataset('pretrain', cfg=cfg), Interleave)
    assert isinstance(synthetic_dataset('train', cfg=cfg), Interleave)
    assert isinstance(synthetic_dataset('train', labelled=False, cfg=cfg), SyntheticStereo)
    assert isinstance(synthetic_dataset('test', cfg=cfg), SyntheticStereo)
    with pytest.raises(ValueError, match='synth_pretrain_domain'):
        load_preset('micro').replace(synth_pretrain_domain='kittens')


def test_other_endoscope_keeps_gt():
    o = OtherEndoscope(2, 48, 96, 32, seed=3)[1]
    b = SyntheticStereo(2, 48, 96, 32, seed=3, noise=0.0, disp_range=(0.3, 0.95))[1]
    assert torch.equal(o['disp'], b['disp'])
    assert torch.equal(o['valid'], b['valid'])
    assert float((o['left'] - b['left']).abs().mean()) > 0.02


def test_motorcycle_pair():
    m = motorcycle_pair()
    assert m['left'].shape == m['right'].shape == (3, 500, 741)
    assert 0.85 < float(m['valid'].float().mean()) < 1
    assert float(m['disp'][m['valid']].max()) < 96


def test_write_pairs_reads_back_as_folder(tmp_path):
    ds = OtherEndoscope(3, 48, 96, 32, seed=2)
    write_pairs(ds, tmp_path / 'f')
    f = get_dataset('folder', str(tmp_path / 'f'), labelled=True, check=False)
    assert len(f) == 3
    s = f[2]
    assert torch.allclose(s['disp'][s['valid']], ds[2]['disp'][s['valid']])


# The study's machinery on the small bundled model (the general one is slower, not different here);
# one study serves the tests below.
STUDY = dict(seeds=(0, 1), model='tiny-demo', n_pairs=6, holdout=3, epochs=1, progress=False)


@pytest.fixture(scope='module')
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp('general') / 'study'
    return out, adaptation_study(out, **STUDY)


def test_study_resumes_and_summarises(study):
    out, r = study
    assert r['seeds'] == [0, 1]
    assert (out / 'study.md').read_text().startswith('| signal |')
    stamp = (out / 'seed-0' / 'adapt_report.json').stat().st_mtime_ns
    r2 = adaptation_study(out, **STUDY)
    assert (out / 'seed-0' / 'adapt_report.json').stat().st_mtime_ns == stamp
    assert r2['rows']['epe']['after'] == r['rows']['epe']['after']
    runs = {s: json.loads((out / f'seed-{s}' / 'adapt_report.json').read_text()) for s in (0, 1)}
    assert summarize_study(runs) == r


def test_build_registers_an_existing_run(tmp_path):
    import bsdual
    from pathlib import Path
    run = tmp_path / 'run'
    run.mkdir()
    shutil.copy(Path(bsdual.__file__).parent / 'models' / 'tiny-demo.pt', run / 'model.pt')
    card = build_general(run, registry=tmp_path / 'reg', name='g-test', n=2, progress=False)
    assert card['default'] is True
    assert set(card['metrics']) == {'endoscopic test', 'unseen textures', 'another endoscope',
                                    'Middlebury Motorcycle'}
    assert (tmp_path / 'reg' / 'g-test.json').is_file()


def test_curve_points_once_per_checkpoint(tmp_path):
    import bsdual
    from pathlib import Path
    from bsdual.general import curve_point, follow_curve
    run = tmp_path / 'run'
    with pytest.raises(ValueError, match='no checkpoint yet'):
        curve_point(run, n=1)
    (run / 'checkpoints').mkdir(parents=True)
    shutil.copy(Path(bsdual.__file__).parent / 'models' / 'tiny-demo.pt', run / 'checkpoints' / 'last.pt')
    rec = curve_point(run, n=1)
    assert set(rec['scores']) == {'endoscopic test', 'unseen textures', 'another endoscope',
                                  'Middlebury Motorcycle'}
    assert 0 <= rec['scores']['unseen textures']['out3_holes'] <= 100
    assert curve_point(run, n=1) is None                      # the same step is scored once
    shutil.copy(run / 'checkpoints' / 'last.pt', run / 'model.pt')
    assert follow_curve(run, n=1, every=3600) == []           # the build is done: no wait
    ck = torch.load(run / 'model.pt', weights_only=False)   # a training checkpoint: its progress
    torch.save({**ck, 'progress': {'stage': 'warmup', 'global_step': 7}},
               run / 'checkpoints' / 'last.pt')
    point = curve_point(run, n=1)
    assert point['global_step'] == 7 and point['stage'] == 'warmup'
    assert curve_point(run, n=1) is None
    assert len((run / 'curve.jsonl').read_text().splitlines()) == 2


@pytest.mark.parametrize('argv, msg', [
    (['study', '--pairs', '3'], '--pairs'),
    (['study', '--seeds', 'x'], '--seeds'),
    (['evaluate', '--n', '0'], '--n'),
    (['curve', '--n', '0'], '--n'),
    (['curve', '--out', '/nonexistent/run'], 'no checkpoint yet'),
])
def test_cli_bad_input(argv, msg, capsys):
    assert general_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith('bsdual general: error:')
    assert msg in err


def test_control_is_scored_on_the_target(study):
    from bsdual.general import adaptation_control, control_summary
    out, r = study
    c = adaptation_control(out, **STUDY)
    assert c[0]['scored_on'] == str(out / 'target')
    assert c[0]['unlabelled'] == str(out / 'control' / 'source')
    runs = {s: json.loads((out / f'seed-{s}' / 'adapt_report.json').read_text()) for s in (0, 1)}
    res = control_summary(runs, c, out)
    assert res['rows']['epe']['before'] == r['rows']['epe']['before']
    assert (out / 'control.md').read_text().startswith('| on the target')
