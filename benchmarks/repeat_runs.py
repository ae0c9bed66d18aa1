"""Train the same run N times in one process and print each run's weight hash: a repeatable precision
gives N identical hashes and no NaN (issue: bf16 on AVX512-BF16 CPUs without AMX, lesson 91).

    OMP_NUM_THREADS=1 python benchmarks/repeat_runs.py --runs 20 --precision auto
"""
from __future__ import annotations
import argparse, hashlib, sys, tempfile
from pathlib import Path
import torch
sys.path.insert(0, str(Path(__file__).resolve().parent))
from onednn_bf16_sweep import cpu_model                       # noqa: E402
from bsdual.config import load_preset                         # noqa: E402
from bsdual.precision import resolve_precision                # noqa: E402
from bsdual.train import NonFiniteLossError, train            # noqa: E402

def weight_hash(path) -> str:
    "sha1 of every tensor of a model.pt, in order (first 12 hex digits)."
    sd = torch.load(path, map_location='cpu', weights_only=True)['model']
    return hashlib.sha1(b''.join(v.numpy().tobytes() for v in sd.values())).hexdigest()[:12]

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--runs', type=int, default=20)
    ap.add_argument('--precision', default='auto')
    ap.add_argument('--preset', default='micro')
    a = ap.parse_args(argv)
    cfg = load_preset(a.preset, precision=a.precision, checkpoint_every=2, semi_epochs=2)
    print(f'CPU: {cpu_model()}; torch {torch.__version__}; threads {torch.get_num_threads()}; '
          f'{a.preset}: {resolve_precision(a.precision, "cpu", cfg=cfg)}')
    hashes, nan = [], 0
    for i in range(a.runs):
        with tempfile.TemporaryDirectory() as d:
            try: h = weight_hash(train(cfg, Path(d) / 'run', progress=False)['model'])
            except NonFiniteLossError as e: h, nan = f'stopped: {e}', nan + 1
            else: hashes.append(h)
        print(f'run {i}: {h}', flush=True)
    print(f'{a.runs} runs: {len(set(hashes))} distinct weight hash(es), {nan} stopped on NaN')

if __name__ == '__main__':
    main()
