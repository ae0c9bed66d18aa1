"""bsdual.train: exact resume after a real SIGKILL, NaN stop, checkpoints, CLI errors (micro preset, CPU)."""
import json, os, re, signal, subprocess, sys, time
from pathlib import Path
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
MAIN = 'import sys; from bsdual.train import train_main; sys.exit(train_main(sys.argv[1:]))'
# micro preset, a few epochs per stage: 4 pre-training + 6 warm-up + 8 semi steps, a checkpoint every 3
# global steps (3, 6, 9, 12, 15, 18) and at the end of each stage (4, 10, 18)
RUN = ['--preset', 'micro', '--pretrain-epochs', '2', '--warmup-epochs', '3', '--semi-epochs', '2',
       '--checkpoint-every', '3', '--no-progress']
N_STEPS = 18


def _env():
    env = dict(os.environ, OMP_NUM_THREADS='1', MKL_NUM_THREADS='1', PYTHONPATH=str(ROOT))
    for k in ('RANK', 'WORLD_SIZE', 'LOCAL_RANK', 'MASTER_ADDR', 'MASTER_PORT'): env.pop(k, None)
    return env


def _cli(*args, check=True, timeout=120):
    r = subprocess.run([sys.executable, '-c', MAIN, *args], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)
    if check and r.returncode: raise AssertionError(f'exit {r.returncode}\n{r.stdout}\n{r.stderr}')
    return r


def _events(out, kind=None):
    p = Path(out) / 'log.jsonl'
    if not p.exists(): return []
    recs = []
    for line in p.read_text().splitlines():
        try: recs.append(json.loads(line))
        except json.JSONDecodeError: pass               # a line being written
    return [r for r in recs if kind is None or r['event'] == kind]


def _kill_after(out, n_checkpoints, args):
    "Start a run, SIGKILL it as soon as its n-th checkpoint is logged; return the killed run's info."
    p = subprocess.Popen([sys.executable, '-c', MAIN, *args], cwd=ROOT, env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while len(_events(out, 'checkpoint')) < n_checkpoints:
        if p.poll() is not None: raise AssertionError(f'run ended before checkpoint {n_checkpoints}: {p.stderr.read().decode()}')
        if time.time() - t0 > 90: p.kill(); raise AssertionError('timeout waiting for a checkpoint')
        time.sleep(0.005)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    return p.returncode


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    "One uninterrupted micro run."
    out = tmp_path_factory.mktemp('ref') / 'run'
    _cli('--out', str(out), *RUN)
    return out


def _weights(out):
    ck = torch.load(Path(out) / 'model.pt', map_location='cpu', weights_only=True)
    return ck


def test_reference_run_outputs(reference):
    ck = _weights(reference)
    assert ck['format'] == 'bsdual' and ck['kind'] == 'dual' and ck['config']['name'] == 'micro'
    assert any(k.startswith('a.') for k in ck['model']) and any(k.startswith('b.') for k in ck['model'])
    for name in ('last.pt', 'pretrain.pt', 'warmup.pt', 'semi.pt'):
        c = torch.load(reference / 'checkpoints' / name, map_location='cpu', weights_only=True)   # weights_only loads
        assert c['format'] == 'bsdual' and 'rng' in c and 'progress' in c
    assert torch.load(reference / 'checkpoints' / 'pretrain.pt', weights_only=True)['kind'] == 'denet'
    steps, epochs = _events(reference, 'step'), _events(reference, 'epoch')
    assert [s['global_step'] for s in steps] == list(range(1, N_STEPS + 1))
    assert {s['stage'] for s in steps} == {'pretrain', 'warmup', 'semi'}
    assert all('self' in s and 'full' in s for s in steps if s['stage'] == 'semi')
    assert all('val_epe' in e and 'val_bad3' in e for e in epochs)
    semi = [e for e in epochs if e['stage'] in ('warmup', 'semi')]
    assert semi and all('scu' in e and 'disagreement' in e and 0 < e['scu'] <= e['unl_n'] for e in semi)
    lrs = [s['lr'] for s in steps if s['stage'] == 'semi']                      # halved every quarter of the stage
    assert lrs == [1e-3] * 2 + [5e-4] * 2 + [2.5e-4] * 2 + [1.25e-4] * 2
    assert _events(reference, 'done')


@pytest.mark.parametrize('n_ck', [4, 7])   # killed after step 9 (warm-up, mid-epoch) or 15 (semi, mid-epoch), or later
def test_sigkill_resume_is_bit_identical(reference, tmp_path, n_ck):
    out = tmp_path / 'run'
    rc = _kill_after(out, n_ck, ['--out', str(out), *RUN])
    assert rc == -signal.SIGKILL and not (out / 'model.pt').exists()
    killed_at = torch.load(out / 'checkpoints' / 'last.pt', weights_only=True)['progress']['global_step']
    assert 0 < killed_at < N_STEPS
    r = _cli('--out', str(out), '--resume', '--no-progress')                    # settings come from the checkpoint
    a, b = _weights(reference), _weights(out)
    assert a['model'].keys() == b['model'].keys()
    bad = [k for k in a['model'] if not torch.equal(a['model'][k], b['model'][k])]
    assert not bad, f'tensors differ after resume: {bad[:5]}'
    # the log of the resumed run is the uninterrupted run's, step for step
    ra = [(s['global_step'], s['loss']) for s in _events(reference, 'step')]
    rb = [(s['global_step'], s['loss']) for s in _events(out, 'step')]
    assert ra == rb
    assert len(_events(out, 'resume')) == 1


def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    import bsdual.train as T
    from bsdual.config import load_preset
    calls = {'n': 0}
    real = T.self_loss
    def poisoned(*a, **kw):
        calls['n'] += 1
        l, t = real(*a, **kw)
        return (l * float('nan'), {**t, 'self': float('nan')}) if calls['n'] >= 3 else (l, t)
    import bsdual.steps as S                    # the steps (lesson 10) look self_loss up there
    monkeypatch.setattr(S, 'self_loss', poisoned)
    cfg = load_preset('micro', checkpoint_every=2, semi_epochs=2)
    with pytest.raises(T.NonFiniteLossError) as e:
        T.train(cfg, tmp_path / 'run', progress=False)
    msg = str(e.value)
    print(msg)
    assert "stage 'semi'" in msg and 'epoch 0' in msg and 'step 2' in msg and 'L_self' in msg and 'last.pt' in msg
    ck = torch.load(tmp_path / 'run' / 'checkpoints' / 'last.pt', weights_only=True)
    assert ck['progress']['stage'] == 'semi' and ck['progress']['global_step'] == 6           # 2 + 2 + 2 good steps
    assert all(torch.isfinite(v).all() for v in ck['model'].values() if v.is_floating_point())
    assert not (tmp_path / 'run' / 'model.pt').exists()
    nan = _events(tmp_path / 'run', 'nan')
    assert len(nan) == 1 and nan[0]['loss'] == 'L_self' and nan[0]['stage'] == 'semi'


def test_nan_confidence_is_one_clear_error_not_a_bce_crash(tmp_path, monkeypatch):
    "A NaN K (Confnet's output) stops the run naming K, its branch and head, before the BCE sees it."
    import bsdual.train as T
    from bsdual.config import load_preset
    from bsdual.fast import FastConfnet
    real, calls = FastConfnet.forward, {'n': 0}
    def poisoned(self, C):
        calls['n'] += 1
        K = real(self, C)
        return K * float('nan') if calls['n'] > 30 else K     # after a few steps
    monkeypatch.setattr(FastConfnet, 'forward', poisoned)
    with pytest.raises(T.NonFiniteLossError) as e:
        T.train(load_preset('micro', checkpoint_every=2, semi_epochs=2), tmp_path / 'run', progress=False)
    msg = str(e.value)
    assert re.search(r"non-finite output K \(branch [ab], head [123]\) of the (labelled|unlabelled) "
                     r"batch.* = nan in stage '\w+', epoch \d+, step \d+", msg), msg
    assert 'between 0 and 1' not in msg
    ck = torch.load(tmp_path / 'run' / 'checkpoints' / 'last.pt', weights_only=True)
    assert all(torch.isfinite(v).all() for v in ck['model'].values() if v.is_floating_point())
    nan = _events(tmp_path / 'run', 'nan')
    assert len(nan) == 1 and nan[0]['what'] == 'output'


def test_nan_gradient_stops_before_adam_and_debug_names_the_operator(tmp_path, monkeypatch):
    """A finite loss with a NaN gradient (d sqrt(z)/dz at z = 0, times 0) stops before the optimiser step
    would write NaN into the weights; --debug-nonfinite names the first operator that made a NaN."""
    import bsdual.train as T
    from bsdual.config import load_preset
    real, calls = T.self_loss, {'n': 0}
    def poisoned(ha, hb, *a, **kw):
        calls['n'] += 1
        l, t = real(ha, hb, *a, **kw)
        if calls['n'] < 3: return l, t
        D = hb[-1]['D']
        return l + (D - D.detach()).square().sum().sqrt(), t  # + 0 in value, NaN in gradient
    import bsdual.steps as S                    # the steps (lesson 10) look self_loss up there
    monkeypatch.setattr(S, 'self_loss', poisoned)
    with pytest.raises(T.NonFiniteLossError) as e:
        T.train(load_preset('micro', checkpoint_every=2, semi_epochs=2), tmp_path / 'run',
                progress=False, debug_nonfinite=True)
    msg = str(e.value)
    print(msg)
    assert "non-finite gradient of b.denet." in msg and "stage 'semi'" in msg and 'step 2' in msg
    assert 'First non-finite value: aten.' in msg
    ck = torch.load(tmp_path / 'run' / 'checkpoints' / 'last.pt', weights_only=True)
    assert ck['progress']['global_step'] == 6
    assert all(torch.isfinite(v).all() for v in ck['model'].values() if v.is_floating_point())
    r = _cli('--out', str(tmp_path / 'cli'), '--preset', 'micro', '--no-progress', '--pretrain-epochs',
             '0', '--warmup-epochs', '0', '--semi-epochs', '0', '--debug-nonfinite', check=False)
    assert r.returncode == 0, r.stderr                       # the flag exists and runs
    assert r.stderr.splitlines()[0].startswith('bsdual train: precision ')


def test_single_branch_baseline(tmp_path):
    import bsdual.train as T
    from bsdual.config import load_preset
    r = T.train(load_preset('micro'), tmp_path / 'one', stages='pretrain,warmup', single=True, progress=False)
    ck = torch.load(r['model'], weights_only=True)
    assert ck['kind'] == 'branch' and not any(k.startswith('b.') for k in ck['model'])
    assert r['history'][-1]['stage'] == 'warmup' and 'scu' in r['history'][-1] and 'disagreement' not in r['history'][-1]
    # --init: a pre-trained DEnet checkpoint starts the two branches without re-running pre-training
    r2 = T.train(load_preset('micro'), tmp_path / 'two', stages='warmup', init=tmp_path / 'one/checkpoints/pretrain.pt', progress=False)
    assert torch.load(r2['model'], weights_only=True)['kind'] == 'dual'


# ---------------------------------------------------------------- CLI errors, all before any training
@pytest.mark.parametrize('args, words', [
    (['--data', 'nope'], ['--data', 'invalid choice', 'nope']),
    (['--data', 'scared', '--root', '/no/such/folder'], ['/no/such/folder', 'does not exist']),
    (['--data', 'kitti2012'], ['kitti2012', 'root']),
    (['--learning-rate', '1'], ['unrecognized arguments', '--learning-rate']),
    (['--max-disp', '50'], ['max_disp', 'multiple of 16']),
    (['--lr', 'fast'], ["'lr'"]),
    (['--preset', 'nope'], ['no preset [nope]']),
    (['--stages', 'pretrain,fit'], ['--stages', 'fit']),
    (['--single', '--stages', 'warmup,semi'], ['--single', 'semi']),
    (['--resume'], ['--resume', 'nothing to resume']),
    (['--init', '/no/such.pt', '--stages', 'warmup'], ['--init', '/no/such.pt']),
    (['--device', 'cuda:7'], ['--device']),
    (['--seeds', '3,3'], ['--seeds']),
])
def test_cli_errors(tmp_path, capsys, args, words):
    from bsdual.train import train_main
    out = tmp_path / 'run'
    with pytest.raises(SystemExit) as e:
        train_main(['--out', str(out), '--preset', 'micro', '--no-progress', *args] if '--preset' not in args
                   else ['--out', str(out), '--no-progress', *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (out / 'log.jsonl').exists()                                     # nothing started


def test_cli_refuses_to_overwrite_a_run(reference, capsys):
    from bsdual.train import train_main
    with pytest.raises(SystemExit):
        train_main(['--out', str(reference), *RUN])
    assert 'already holds a run' in capsys.readouterr().err


def test_cli_help_documents_every_option():
    from bsdual.config import Config
    from dataclasses import fields
    r = _cli('--help')
    for opt in ('--data', '--root', '--unlabelled-root', '--resume', '--stages', '--device', '--single', '--init',
                '--pretrain-data', '--pretrain-root', '--out', '--preset'):
        assert opt in r.stdout, opt
    for f in fields(Config):
        if f.name != 'name': assert '--' + f.name.replace('_', '-') in r.stdout, f.name


def test_training_mask_is_the_highlight_before_the_brightness_change():
    "The loss mask of an augmented batch is the reflective mask of the un-augmented view."
    from bsdual.config import load_preset
    from bsdual.data import AugmentedDataset, SyntheticStereo, collate, reflective_mask
    from bsdual.train import loss_mask
    cfg = load_preset('micro', crop_h=96, crop_w=160, synth_h=96, synth_w=160,
                      gamma_range=(1.0, 1.0),
                      brightness_range=(0.8, 0.8), hflip=False)
    ds = SyntheticStereo(6, 96, 160, 16, seed=5)
    hits = [i for i in range(len(ds)) if reflective_mask(ds[i]['left']).sum() > 20]
    assert hits, 'no synthetic pair with a highlight: the test would prove nothing'
    batch = collate([AugmentedDataset(ds, cfg, seed=0)[i] for i in hits])
    before = torch.stack([reflective_mask(ds[i]['left']) for i in hits])
    assert batch['left'].amax() <= 0.8 + 1e-6
    assert torch.equal(loss_mask(batch, cfg), before)
    assert not reflective_mask(batch['left']).any()        # recomputing would lose every highlight


def _old_inline_step(t, stage, kind, model, opt, scaler, lab, unl):
    """Trainer.step as it was written inline before `warmup_step` / `semi_step` (the reference; one process,
    so DDP's no_sync / zero_touch and the all-reduce of the loss values were no-ops)."""
    from bsdual.train import supervised_loss, unsupervised_loss
    opt.zero_grad(set_to_none=True)
    if not (t.cfg.aps or t.cfg.acs): unl = []
    to = lambda b: {k: (v.to(t.ctx.device, t.dtype if v.is_floating_point() else None) if torch.is_tensor(v) else v)
                    for k, v in b.items()}
    lab = to(lab)
    with t.precision.autocast():
        loss, terms = supervised_loss(model(lab['left'], lab['right']), lab, t.cfg, kind)
    values = [loss.item()]
    scaler.scale(loss).backward()
    for ub in unl:
        ub = to(ub)
        with t.precision.autocast():
            ls, st = unsupervised_loss(model(ub['left'], ub['right']), ub, t.cfg)
        values.append(ls.item())
        scaler.scale(ls / len(unl)).backward()
        for k, v in st.items(): terms[k] = terms.get(k, 0.0) + v / len(unl)
    return {**terms, 'loss': values[0] + (sum(values[1:]) / len(unl) if unl else 0.0)}


@pytest.mark.parametrize('stage, kind, over', [
    ('pretrain', 'denet', {}), ('warmup', 'dual', {}), ('warmup', 'branch', {}),
    ('semi', 'dual', {'unlabelled_per_labelled': 2}), ('semi', 'dual', {'aps': False, 'acs': False}),
    ('semi', 'dual', {'precision': 'auto'})])
def test_step_functions_equal_the_old_inline_step(tmp_path, stage, kind, over):
    "Trainer.step (now warmup_step / semi_step) gives the old inline step's loss values and gradients, bit for bit."
    import copy
    import bsdual.train as T
    from bsdual.config import load_preset
    cfg = load_preset('micro', **{'precision': 'fp32', **over})
    t = T.Trainer(cfg, tmp_path, T.make_data(cfg), {'single': kind == 'branch'}, T.DistContext(), progress=False)
    torch.manual_seed(0)
    den = T.build_model('denet', cfg)
    model = t.prepare(den if kind == 'denet' else T.from_denet(den.state_dict(), cfg, kind == 'branch'))
    state = copy.deepcopy(model.state_dict())
    opt, sched, scaler = t.make_optim(model, 10)
    lab, unl = next(iter(t.batches(stage, t.streams(stage), 0, 1)))
    assert len(unl) == (cfg.unlabelled_per_labelled if stage == 'semi' else 0)
    runs = []
    for step in (_old_inline_step, T.Trainer.step):
        model.load_state_dict(state)
        rec = step(t, stage, kind, model, opt, scaler, lab, unl)
        runs.append((rec, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None},
                     copy.deepcopy(model.state_dict())))
    (r0, g0, s0), (r1, g1, s1) = runs
    assert r0 == r1
    assert g0.keys() == g1.keys() and len(g0) > 0
    assert all(torch.equal(g0[n], g1[n]) for n in g0)
    assert all(torch.equal(s0[k], s1[k]) for k in s0)                  # BatchNorm statistics too
    if stage == 'semi' and cfg.aps:
        assert 'self' in r1 and r1['loss'] > r1['full']


def test_load_checkpoint_names_a_missing_or_unreadable_file(tmp_path):
    from bsdual.engine import TrainSetupError, load_checkpoint
    junk = tmp_path / 'junk.pt'
    junk.write_bytes(b'not a torch file')
    with pytest.raises(TrainSetupError, match=r'none\.pt: file not found'):
        load_checkpoint(tmp_path / 'none.pt')
    with pytest.raises(TrainSetupError, match=r'junk\.pt: not a readable torch checkpoint'):
        load_checkpoint(junk)
