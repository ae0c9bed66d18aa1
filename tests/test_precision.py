"""bsdual.precision through the trainer, the Predictor and the command line: forced fp32, `auto` on a CPU
without bfloat16 instructions (the detection result simulated with monkeypatch), clear errors for
impossible precisions, bfloat16 training and inference on the micro preset, checkpoints of older versions."""
import json
from pathlib import Path
import pytest
import torch

import bsdual.precision as prec
from bsdual.config import Config, load_preset
from bsdual.precision import resolve_precision, PrecisionError

NO_BF16 = {'amx_bf16': False, 'avx512_bf16': False, 'source': 'simulated'}
AMX = {'amx_bf16': True, 'avx512_bf16': True, 'source': 'simulated'}
RUN = ['--preset', 'micro', '--pretrain-epochs', '1', '--warmup-epochs', '1', '--semi-epochs', '1', '--no-progress']


@pytest.fixture
def no_bf16(monkeypatch):
    "A CPU without AMX-BF16 and AVX512-BF16, as the detection would report it."
    monkeypatch.setattr(prec, 'cpu_bf16_support', lambda: NO_BF16)


@pytest.fixture
def has_bf16(monkeypatch):
    monkeypatch.setattr(prec, 'cpu_bf16_support', lambda: AMX)


def _start(out):
    return json.loads((Path(out) / 'log.jsonl').read_text().splitlines()[0])


def test_auto_falls_back_to_fp32_without_the_instructions(no_bf16, tmp_path):
    paper = load_preset('paper')
    assert resolve_precision('auto', 'cpu', cfg=paper).name == 'fp32'
    from bsdual.train import train_main
    assert train_main(['--out', str(tmp_path / 'r'), *RUN, '--precision', 'auto']) == 0
    assert _start(tmp_path / 'r')['precision'].startswith('fp32 on cpu (CPU has neither AMX-BF16 nor AVX512-BF16')


def test_auto_picks_bf16_with_the_instructions(has_bf16):
    assert resolve_precision('auto', 'cpu', cfg=load_preset('paper')).name == 'bf16'
    assert resolve_precision('auto', 'cpu', cfg=load_preset('tiny')).name == 'bf16'
    assert resolve_precision('auto', 'cpu', dtype=torch.float64).name == 'fp32'         # float64 checks stay exact


def test_fp32_is_forced_on_a_cpu_with_bf16(tmp_path, has_bf16):
    from bsdual.train import train_main
    assert train_main(['--out', str(tmp_path / 'a'), *RUN, '--precision', 'fp32']) == 0
    assert _start(tmp_path / 'a')['precision'] == 'fp32 on cpu (float32 requested)'
    ck = torch.load(tmp_path / 'a' / 'model.pt', weights_only=True)
    assert ck['config']['precision'] == 'fp32'
    assert all(v.dtype == torch.float32 for v in ck['model'].values() if v.is_floating_point())


@pytest.mark.parametrize('args, words', [
    (['--precision', 'bf16'], ['--precision bf16', 'neither AMX-BF16 nor AVX512-BF16', 'emulated', 'fp32']),
    (['--precision', 'fp16'], ['--precision fp16', 'CUDA']),
    (['--precision', 'fp64'], ['precision', 'fp64', 'auto, fp32, bf16, fp16']),
])
def test_train_refuses_impossible_precisions(no_bf16, tmp_path, capsys, args, words):
    from bsdual.train import train_main
    out = tmp_path / 'run'
    with pytest.raises(SystemExit) as e:
        train_main(['--out', str(out), *RUN, *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert 'Traceback' not in err
    assert not out.exists()                                                # nothing written


def test_predict_and_evaluate_refuse_bf16_without_the_instructions(no_bf16, tmp_path, capsys):
    from bsdual.dual import DualBranch
    from bsdual.predict import save_checkpoint, evaluate_main, predict_main, Predictor
    cfg = load_preset('micro')
    path = save_checkpoint(tmp_path / 'm.pt', DualBranch(cfg), cfg)
    assert evaluate_main(['--checkpoint', str(path), '--data', 'synthetic', '--precision', 'bf16', '--out', str(tmp_path / 'e')]) == 2
    assert 'would be emulated' in capsys.readouterr().err
    assert not (tmp_path / 'e').exists()
    with pytest.raises(PrecisionError, match='emulated'): Predictor.from_checkpoint(path, precision='bf16')
    assert Predictor.from_checkpoint(path).precision.name == 'fp32'                   # auto: float32 here
    with pytest.raises(SystemExit): predict_main(['a.png', 'b.png', '--checkpoint', str(path), '--out', 'x', '--precision', 'fp8'])
    assert "invalid choice: 'fp8'" in capsys.readouterr().err


def test_bf16_micro_training_and_inference(tmp_path, monkeypatch):
    "The bfloat16 path end to end (emulated where the CPU lacks it): finite losses, float32 weights and outputs."
    from bsdual.train import train
    from bsdual.predict import Predictor
    import bsdual.train as tr, bsdual.predict as pr
    orig = prec.resolve_precision
    emulated = lambda p, device=None, dtype=torch.float32, cfg=None, emulate=False: orig(p, device, dtype, cfg, emulate=True)
    monkeypatch.setattr(tr, 'resolve_precision', emulated)
    monkeypatch.setattr(pr, 'resolve_precision', emulated)
    cfg = load_preset('micro', precision='bf16', pretrain_epochs=1, warmup_epochs=1, semi_epochs=1)
    res = train(cfg, tmp_path / 'r', progress=False)
    steps = [r for r in map(json.loads, (tmp_path / 'r' / 'log.jsonl').read_text().splitlines()) if r['event'] == 'step']
    assert len(steps) == res['global_step'] > 0
    assert all(torch.isfinite(torch.tensor(s['loss'])) for s in steps)
    assert _start(tmp_path / 'r')['precision'].startswith('bf16 on cpu')
    ck = torch.load(res['model'], weights_only=True)
    assert all(v.dtype == torch.float32 for v in ck['model'].values() if v.is_floating_point())
    g = torch.Generator().manual_seed(0)
    l, r = torch.rand(3, 37, 53, generator=g), torch.rand(3, 37, 53, generator=g)
    p16 = Predictor.from_checkpoint(res['model'])                       # the checkpoint's key: bf16
    assert p16.precision.name == 'bf16'
    o16, o32 = p16.predict(l, r), Predictor.from_checkpoint(res['model'], precision='fp32').predict(l, r)
    assert o16['disp'].dtype == o16['conf'].dtype == torch.float32 and o16['disp'].shape == (37, 53)
    # each branch against itself: the pick (larger mean K) may flip between precisions when the two
    # branches' K are nearly equal (a few steps of micro), and then D moves by the branches' gap
    for b in 'ab':
        q16, q32 = (Predictor(getattr(p16.model, b), p16.cfg, 'branch', precision=x).predict(l, r)
                    for x in ('bf16', 'fp32'))
        assert (q16['disp'] - q32['disp']).abs().mean() < 0.2            # micro (S=16), a few steps
        assert (q16['conf'] - q32['conf']).abs().mean() < 0.02


def test_resume_may_change_the_precision(tmp_path, has_bf16):
    from bsdual.train import train_main
    out = tmp_path / 'r'
    assert train_main(['--out', str(out), *RUN, '--stages', 'pretrain,warmup', '--precision', 'fp32']) == 0
    assert train_main(['--out', str(out), '--resume', '--precision', 'bf16', '--no-progress']) == 0   # not refused
    events = [json.loads(l)['event'] for l in (out / 'log.jsonl').read_text().splitlines()]
    assert events[-2:] == ['resume', 'done']


def test_checkpoints_with_the_retired_amp_key_still_load():
    d = load_preset('micro').to_dict()
    del d['precision']
    d['amp'] = False                                                           # written before `precision`
    assert Config.from_dict(d).precision == 'auto'
