"""The preset key `cpu_heap` (appendix 90, `bsdual.fast.retain_heap`): it changes where memory
comes from and no number; it steps aside when the user tunes malloc; the trainer and the Predictor
apply it; bad values give one clear error. Each process-level check runs in a fresh subprocess
(mallopt acts on the whole process)."""
import json, os, subprocess, sys
import pytest
import torch

from bsdual.config import ConfigError, load_preset
from bsdual.fast import _glibc, heap_tuned_by_user, retain_heap

GLIBC = _glibc() is not None

# three Adam steps of the tiny branch (fp32, one thread) on fixed inputs; prints whether the heap
# was retained, a digest of every parameter and BN buffer afterwards, and the last loss
STEPS = r'''
import hashlib, json, sys, torch
torch.set_num_threads(1)
from bsdual.config import load_preset
from bsdual.confnet import Branch
from bsdual.fast import use_fast, retain_heap
cfg = load_preset('tiny', cpu_heap=sys.argv[1], precision='fp32')
on = retain_heap(cfg.cpu_heap, 'cpu')
torch.manual_seed(0)
model = use_fast(Branch(cfg), cfg.fast).train()
g = torch.Generator().manual_seed(1)
l, r = torch.rand(2, 3, 64, 128, generator=g), torch.rand(2, 3, 64, 128, generator=g)
opt = torch.optim.Adam(model.parameters(), 1e-3)
for _ in range(3):
    opt.zero_grad(set_to_none=True)
    heads = model(l, r)
    loss = sum((h['D'] - 10).abs().mean() + h.get('K', h['D']).mean() for h in heads)
    del heads
    loss.backward()
    opt.step()
h = hashlib.sha256()
for t in model.state_dict().values():
    h.update(t.detach().reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
print(json.dumps({'retained': on, 'digest': h.hexdigest(), 'loss': loss.item()}))
'''


def _run(code, *args, env):
    res = subprocess.run([sys.executable, '-c', code, *args], capture_output=True, text=True,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def _clean_env():
    "os.environ without the variables that would make retain_heap step aside."
    return {k: v for k, v in os.environ.items() if not heap_tuned_by_user({k: v})}


@pytest.mark.skipif(not GLIBC, reason='cpu_heap = retain acts through glibc mallopt only')
def test_retained_heap_changes_no_number():
    kept = _run(STEPS, 'retain', env=_clean_env())
    plain = _run(STEPS, 'system', env=_clean_env())
    assert kept['retained'] is True
    assert plain['retained'] is False
    assert kept['digest'] == plain['digest']
    assert kept['loss'] == plain['loss']


def test_retain_heap_steps_aside_when_the_user_tunes_malloc():
    code = ('import json; from bsdual.fast import retain_heap; '
            'print(json.dumps(retain_heap("retain", "cpu")))')
    assert _run(code, env={**_clean_env(), 'MALLOC_MMAP_THRESHOLD_': '4194304'}) is False


def test_retain_heap_is_for_cpu_runs_only():
    code = ('import json; from bsdual.fast import retain_heap; '
            'print(json.dumps([retain_heap("retain", "cuda"), retain_heap("system", "cpu")]))')
    assert _run(code, env=_clean_env()) == [False, False]


def test_bad_cpu_heap_values_give_one_clear_error():
    with pytest.raises(ConfigError, match="cpu_heap.*'big'.*retain or system"):
        load_preset('tiny', cpu_heap='big')
    with pytest.raises(ValueError, match="cpu_heap: 'big': choose retain or system"):
        retain_heap('big')


def test_train_refuses_a_bad_cpu_heap_and_writes_nothing(tmp_path, capsys):
    from bsdual.train import train_main
    out = tmp_path / 'run'
    with pytest.raises(SystemExit) as e:
        train_main(['--out', str(out), '--preset', 'micro', '--no-progress', '--cpu-heap', 'big'])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert 'cpu_heap' in err, err
    assert 'retain or system' in err, err
    assert 'Traceback' not in err
    assert not out.exists()


def test_trainer_and_predictor_apply_the_preset_key(monkeypatch):
    import bsdual.fast
    from bsdual.confnet import Branch
    from bsdual.engine import DistContext
    from bsdual.predict import Predictor
    from bsdual.train import Trainer
    calls = []
    record = lambda mode, device: calls.append((mode, str(device)))
    monkeypatch.setattr(bsdual.fast, 'retain_heap', record)
    cfg = load_preset('micro', cpu_heap='system')
    Trainer(cfg, 'unused', None, {}, DistContext(0, 1, torch.device('cpu'))).prepare(Branch(cfg))
    Predictor(Branch(cfg), cfg, kind='branch', device='cpu')
    assert calls == [('system', 'cpu'), ('system', 'cpu')]
