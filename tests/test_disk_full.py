"""A full disk is one clear error: `atomic_save` and `RunLog` raise DiskFullError (the file, the
bytes it needs, the bytes left), leave no temporary file and keep the previous checkpoint; `bsdual
train` on a real 2 MiB tmpfs stops with one line, and the run, moved to a larger disk, resumes to
the weights of an uninterrupted run."""
import errno, io, json, os, re, shutil, subprocess, sys
from pathlib import Path
import pytest
import torch
import bsdual.engine as E

ROOT = Path(__file__).resolve().parents[1]
CLI = 'import sys; from bsdual.cli import main; sys.exit(main(sys.argv[1:]))'
# micro: 2 pre-training steps (DEnet checkpoint, 0.3 MiB), then the warm-up's first dual-branch
# checkpoint (1.9 MiB) does not fit next to it on 2 MiB. fp32: the comparison tests resume only.
RUN = ['--preset', 'micro', '--precision', 'fp32', '--num-workers', '0', '--no-progress']
MSG = re.compile(r'^bsdual train: .*(disk full|disk quota exceeded) writing (?P<file>\S+): '
                 r'it needs (?P<need>[\d,]+) bytes.*?, (?P<free>[\d,]+) bytes.* '
                 r'left on the filesystem at (?P<mount>[^;]+)')


def _oserror(code=errno.ENOSPC): return OSError(code, os.strerror(code))
REAL_SAVE = torch.save


def _failing_save(exc):
    "A torch.save that writes some bytes to a real file, then raises `exc`; other writers work."
    def save(obj, f, *a, **kw):
        if not isinstance(f, io.BufferedWriter): return REAL_SAVE(obj, f, *a, **kw)
        f.write(b'PK\x03\x04' * 256)
        raise exc
    return save


def _torch_error():
    "What torch raises at a full disk: a RuntimeError of the zip writer, while handling ENOSPC."
    e = RuntimeError('[enforce fail at inline_container.cc:672] . '
                     'unexpected pos 1746944 vs 1746836')
    e.__context__ = _oserror()
    return e


@pytest.fixture
def old_checkpoint(tmp_path):
    "A checkpoint already on disk, and its bytes."
    p = E.atomic_save({'format': 'bsdual', 'model': torch.ones(3)}, tmp_path / 'ck' / 'last.pt')
    return p, p.read_bytes()


BIG = {'format': 'bsdual', 'model': torch.arange(50_000, dtype=torch.float32), 'history': [1, 2]}


@pytest.mark.parametrize('how', ['save-enospc', 'save-edquot', 'torch-zip-error', 'fsync-enospc'])
def test_full_disk_is_one_line_naming_file_bytes_and_space(old_checkpoint, monkeypatch, how):
    path, before = old_checkpoint
    if how == 'fsync-enospc':
        def fsync(fd): raise _oserror()
        monkeypatch.setattr(E.os, 'fsync', fsync)
    else:
        exc = {'save-enospc': _oserror(), 'save-edquot': _oserror(errno.EDQUOT),
               'torch-zip-error': _torch_error()}[how]
        monkeypatch.setattr(E.torch, 'save', _failing_save(exc))
    with pytest.raises(E.DiskFullError) as ei:
        E.atomic_save(BIG, path)
    e, msg = ei.value, str(ei.value)
    print(msg)
    assert isinstance(e, OSError)
    assert e.errno == (errno.EDQUOT if how == 'save-edquot' else errno.ENOSPC)
    assert '\n' not in msg and 'Errno' not in msg
    assert msg.startswith('disk quota exceeded' if how == 'save-edquot' else 'disk full')
    assert f'writing {path}:' in msg
    need = len(_bytes(BIG))
    assert e.needed == need and f'it needs {need:,} bytes (' in msg
    assert f'{e.free:,} bytes' in msg and e.free >= 0
    assert f'left on the filesystem at {E._mount(path.parent)}' in msg
    assert msg.endswith('; the previous last.pt is unchanged')
    assert e.filename == str(path)
    assert sorted(os.listdir(path.parent)) == ['last.pt']              # the temporary file is gone
    assert path.read_bytes() == before                       # the old checkpoint, bit for bit


def _bytes(obj) -> bytes:
    buf = io.BytesIO(); torch.save(obj, buf); return buf.getvalue()


def test_no_previous_file_no_promise(tmp_path, monkeypatch):
    monkeypatch.setattr(E.torch, 'save', _failing_save(_oserror()))
    with pytest.raises(E.DiskFullError) as ei:
        E.atomic_save(BIG, tmp_path / 'model.pt')
    assert 'unchanged' not in str(ei.value)
    assert os.listdir(tmp_path) == []


def test_torch_error_counts_as_full_only_when_the_file_does_not_fit(old_checkpoint, monkeypatch):
    path, before = old_checkpoint
    bare = lambda: RuntimeError('[enforce fail at inline_container.cc:672] unexpected pos 1 vs 2')
    monkeypatch.setattr(E.torch, 'save', _failing_save(bare()))
    with pytest.raises(RuntimeError) as ei:                  # plenty of space: torch's error
        E.atomic_save(BIG, path)
    assert type(ei.value) is RuntimeError and 'unexpected pos' in str(ei.value)
    real_usage = shutil.disk_usage
    monkeypatch.setattr(E.shutil, 'disk_usage', lambda p: real_usage(p)._replace(free=1000))
    monkeypatch.setattr(E.torch, 'save', _failing_save(bare()))
    with pytest.raises(E.DiskFullError) as ei:               # 1000 bytes free: a full disk
        E.atomic_save(BIG, path)
    assert '1,000 bytes left' in str(ei.value)
    assert sorted(os.listdir(path.parent)) == ['last.pt'] and path.read_bytes() == before


def test_other_os_errors_stay_themselves(old_checkpoint, monkeypatch):
    path, before = old_checkpoint
    monkeypatch.setattr(E.torch, 'save', _failing_save(_oserror(errno.EIO)))
    with pytest.raises(OSError) as ei:
        E.atomic_save(BIG, path)
    assert not isinstance(ei.value, E.DiskFullError)
    assert ei.value.errno == errno.EIO
    assert sorted(os.listdir(path.parent)) == ['last.pt']
    assert path.read_bytes() == before


def test_saved_size_is_the_size_written(tmp_path):
    ck = {'model': {'w': torch.randn(7, 5), 'b': torch.zeros(5, dtype=torch.float16)},
          'rng': E.rng_state(), 'history': [{'epoch': 0, 'val_epe': 1.5}]}
    assert E.saved_size(ck) == len(_bytes(ck))
    assert E.saved_size(ck) == E.atomic_save(ck, tmp_path / 'c.pt').stat().st_size


class _FullFile:
    "A text file on a full disk: writes are buffered, flushing (and so closing) fails."
    def write(self, s): return len(s)
    def flush(self): raise _oserror()
    def close(self): self.flush()


def test_run_log_on_a_full_disk(tmp_path):
    log = E.RunLog(tmp_path / 'log.jsonl')
    log.write('start', config={})
    log.f.close(); log.f = _FullFile()
    with pytest.raises(E.DiskFullError) as ei:
        log.write('step', global_step=1, loss=0.5)
    msg = str(ei.value)
    assert f'disk full writing {tmp_path / "log.jsonl"}: it needs ' in msg and 'left on' in msg
    assert ei.value.needed > 20
    log.close()                                                        # no second error
    assert [r['event'] for r in E.read_log(tmp_path)] == ['start']


# --- a real full disk: a 2 MiB tmpfs (needs root, or CAP_SYS_ADMIN) ------------------------------

def _env():
    env = dict(os.environ, OMP_NUM_THREADS='1', MKL_NUM_THREADS='1', PYTHONPATH=str(ROOT))
    for k in ('RANK', 'WORLD_SIZE', 'LOCAL_RANK', 'MASTER_ADDR', 'MASTER_PORT'): env.pop(k, None)
    return env


def _bsdual(*args, timeout=120):
    return subprocess.run([sys.executable, '-c', CLI, *args], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _events(out, kind):
    recs = []
    for line in (Path(out) / 'log.jsonl').read_text().splitlines():
        try: recs.append(json.loads(line))
        except json.JSONDecodeError: pass
    return [r for r in recs if r['event'] == kind]


@pytest.fixture
def tiny_fs(tmp_path):
    "A 2 MiB tmpfs mounted in tmp_path (skips where mounting is not permitted)."
    if not sys.platform.startswith('linux'): pytest.skip('tmpfs mounts need Linux')
    mnt = tmp_path / 'tiny'; mnt.mkdir()
    try: r = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=2m', 'tmpfs', str(mnt)],
                            capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e: pytest.skip(f'cannot mount a tmpfs here: {e}')
    if r.returncode:
        why = ((r.stderr or r.stdout).strip().splitlines() or ['no message'])[0]
        pytest.skip(f'cannot mount a tmpfs here (mount exit {r.returncode}: {why})')
    try: yield mnt
    finally: subprocess.run(['umount', str(mnt)], check=True, timeout=30)


def test_train_on_a_full_disk_stops_with_one_line_and_resumes(tiny_fs, tmp_path):
    run = tiny_fs / 'run'
    r = _bsdual('train', '--out', str(run), *RUN)
    assert r.returncode != 0, f'the micro run fit on 2 MiB, nothing was tested:\n{r.stdout}'
    assert 'Traceback' not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2, r.stderr                  # the precision line (lesson 91), then the error
    assert lines[0] == 'bsdual train: precision fp32 on cpu (float32 requested)'
    m = MSG.match(lines[1])
    assert m, lines[1]
    need, free = (int(m[k].replace(',', '')) for k in ('need', 'free'))
    assert Path(m['file']).parent == run / 'checkpoints'
    assert Path(m['mount'].strip()) == tiny_fs
    assert free == shutil.disk_usage(tiny_fs).free         # measured after the temp file went
    assert need > free                                                # and it truly did not fit
    ckdir = run / 'checkpoints'
    assert not [p.name for p in ckdir.iterdir() if p.name.startswith('.')]     # no temp file
    assert not (run / 'model.pt').exists()
    good = E.load_checkpoint(ckdir / 'last.pt')            # the last good checkpoint loads
    logged = _events(run, 'checkpoint')
    assert logged and good['progress']['global_step'] == logged[-1]['global_step']
    # free space = move the run to a larger disk; --resume takes its settings from the checkpoint
    moved = tmp_path / 'moved'
    shutil.copytree(run, moved)
    r = _bsdual('train', '--out', str(moved), '--resume', '--no-progress')
    assert r.returncode == 0, r.stderr
    ref = tmp_path / 'ref'
    r = _bsdual('train', '--out', str(ref), *RUN)
    assert r.returncode == 0, r.stderr
    a, b = (torch.load(p / 'model.pt', map_location='cpu', weights_only=True) for p in (ref, moved))
    assert a['global_step'] == b['global_step'] > good['progress']['global_step']
    assert a['model'].keys() == b['model'].keys()
    bad = [k for k in a['model'] if not torch.equal(a['model'][k], b['model'][k])]
    assert not bad, f'tensors differ after the resume: {bad[:5]}'
    steps = lambda out: [(s['global_step'], s['loss']) for s in _events(out, 'step')]
    assert steps(moved) == steps(ref)
