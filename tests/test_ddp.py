"""bsdual.train under torchrun: 2 gloo CPU processes with batch B/2 each == 1 process with batch B."""
import json, os, socket, subprocess, sys
from pathlib import Path
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
MAIN = 'import sys; from bsdual.train import train_main; sys.exit(train_main(sys.argv[1:]))'
# micro preset with a global batch of 2: 2 pre-training, 2 warm-up and 4 semi steps
RUN = ['--preset', 'micro', '--batch-size', '2', '--synth-pretrain', '4', '--synth-unlabelled', '8',
       '--pretrain-epochs', '1', '--warmup-epochs', '2', '--semi-epochs', '1', '--checkpoint-every', '3', '--no-progress']
# Tolerance: the two runs compute the same sums in a different order (per-process partial sums, then an
# all-reduce), so they agree to float32 round-off, which Adam then carries through a few steps.
ATOL, RTOL = 1e-5, 1e-4


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0)); return s.getsockname()[1]


def _env():
    env = dict(os.environ, OMP_NUM_THREADS='1', MKL_NUM_THREADS='1', PYTHONPATH=str(ROOT))
    for k in ('RANK', 'WORLD_SIZE', 'LOCAL_RANK', 'MASTER_ADDR', 'MASTER_PORT'): env.pop(k, None)
    return env


def _run(cmd):
    r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f'{cmd}\nexit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}'
    return r


def _steps(out):
    return [json.loads(l) for l in (out / 'log.jsonl').read_text().splitlines() if '"event": "step"' in l]


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp('ddp')
    _run([sys.executable, '-c', MAIN, '--out', str(d / 'one'), *RUN])
    _run([sys.executable, '-m', 'torch.distributed.run', '--nnodes', '1', '--nproc_per_node', '2',
          '--master_addr', '127.0.0.1', '--master_port', str(_free_port()), '-m', 'bsdual.train',
          '--out', str(d / 'two'), '--device', 'cpu', *RUN])
    return d / 'one', d / 'two'


def test_two_processes_equal_one(runs):
    one, two = runs
    a = torch.load(one / 'model.pt', weights_only=True)
    b = torch.load(two / 'model.pt', weights_only=True)
    assert a['run']['world'] == 1 and b['run']['world'] == 2 and a['kind'] == b['kind'] == 'dual'
    assert a['model'].keys() == b['model'].keys()
    worst = 0.0
    for k, x in a['model'].items():
        y = b['model'][k]
        if not x.is_floating_point(): assert torch.equal(x, y), k; continue        # num_batches_tracked
        assert torch.allclose(x, y, atol=ATOL, rtol=RTOL), (k, (x - y).abs().max().item())
        worst = max(worst, (x - y).abs().max().item())
    print(f'largest |difference| over all weights and BN statistics: {worst:.2e}')
    # the training actually moved the weights, far more than the tolerance
    init = torch.load(one / 'checkpoints' / 'pretrain.pt', weights_only=True)['model']
    moved = max((a['model'][f'a.denet.{k}'] - v).abs().max().item() for k, v in init.items() if v.is_floating_point())
    assert moved > 100 * ATOL


def test_logged_losses_agree(runs):
    one, two = runs
    sa, sb = _steps(one), _steps(two)
    assert [s['global_step'] for s in sa] == [s['global_step'] for s in sb] == list(range(1, 9))
    for x, y in zip(sa, sb):
        assert x['stage'] == y['stage'] and abs(x['loss'] - y['loss']) <= 1e-4 * max(1.0, abs(x['loss'])), (x, y)


def test_batch_must_split_evenly(tmp_path):
    cmd = [sys.executable, '-m', 'torch.distributed.run', '--nnodes', '1', '--nproc_per_node', '2',
           '--master_addr', '127.0.0.1', '--master_port', str(_free_port()), '-m', 'bsdual.train',
           '--out', str(tmp_path / 'x'), '--preset', 'micro', '--batch-size', '3', '--no-progress']
    r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and 'not divisible by the 2 processes' in r.stderr
