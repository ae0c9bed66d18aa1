"""Every CPU gives the same run twice: whole micro training runs, repeated and resumed, are bit-identical
under the precision `auto` picks here and under each explicit precision this CPU offers (lesson 91). The
`micro` preset is the one whose U-Nets meet depth-2 volumes, where oneDNN's bfloat16 weight gradient is
unrepeatable on AVX512-BF16 CPUs without AMX; these tests fail on such a CPU without lesson 91's route."""
import hashlib
import pytest
import torch

from bsdual.config import load_preset
from bsdual.precision import cpu_bf16_support, cpu_has_bf16, resolve_precision
from bsdual.train import Trainer, train

# what this CPU offers: fp32 everywhere, bf16 where it runs natively (else it is an error, lesson 91)
OFFERED = ['auto', 'fp32'] + (['bf16'] if cpu_has_bf16() else [])


def _cfg(precision, **kw):
    return load_preset('micro', precision=precision, checkpoint_every=2, semi_epochs=2, **kw)


def _model(out):
    return torch.load(out / 'model.pt', map_location='cpu', weights_only=True)['model']


def _differ(a, b):
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


def _digest(sd):
    return hashlib.sha1(b''.join(v.numpy().tobytes() for v in sd.values())).hexdigest()


def test_the_cpu_and_the_chosen_precision_are_recorded(capsys):
    "The test log says which CPU this is and what `auto` picks on it (and why)."
    p = resolve_precision('auto', 'cpu', cfg=load_preset('micro'))
    print(f'CPU bf16 support: {cpu_bf16_support()}; auto -> {p}')
    assert p.name in ('fp32', 'bf16')


@pytest.mark.parametrize('precision', OFFERED)
def test_two_identical_runs_give_bit_identical_weights(tmp_path, precision):
    a = train(_cfg(precision), tmp_path / 'a', progress=False)
    b = train(_cfg(precision), tmp_path / 'b', progress=False)
    wa, wb = _model(tmp_path / 'a'), _model(tmp_path / 'b')
    assert not _differ(wa, wb)
    assert all(torch.isfinite(v).all() for v in wa.values() if v.is_floating_point())
    assert a['global_step'] == b['global_step'] > 0
    print(precision, _digest(wa))


@pytest.mark.parametrize('precision,arm', [(p, {}) for p in OFFERED] + [('fp32', {'teacher': 'ema'})])
def test_resume_after_an_interruption_is_bit_identical(tmp_path, monkeypatch, precision, arm):
    """Interrupted mid-stage (semi, after its checkpoint at global step 6), resumed: the same weights
    (also with the mean-teacher control, whose EMA teachers travel in the checkpoint)."""
    train(_cfg(precision, **arm), tmp_path / 'ref', progress=False)
    real, calls = Trainer.step, {'n': 0}

    def interrupted(self, *a, **kw):
        calls['n'] += 1
        if calls['n'] == 7: raise KeyboardInterrupt            # in step 7: the semi stage's 3rd
        return real(self, *a, **kw)
    monkeypatch.setattr(Trainer, 'step', interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(precision, **arm), tmp_path / 'run', progress=False)
    monkeypatch.setattr(Trainer, 'step', real)
    ck = torch.load(tmp_path / 'run' / 'checkpoints' / 'last.pt', weights_only=True)
    assert ck['progress']['global_step'] == 6 and ck['progress']['stage'] == 'semi'
    assert ('teachers' in ck) == bool(arm)
    train(_cfg(precision, **arm), tmp_path / 'run', progress=False, resume=True)
    assert not _differ(_model(tmp_path / 'ref'), _model(tmp_path / 'run'))
