"""Timings of the evaluation code: the two baselines and the Predictor (untrained weights) on synthetic pairs, CPU.

Run: OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py [--sizes 256x320,512x640] [--repeat 3]
"""
import argparse, os, time

import numpy as np
import torch

from bsdual.baselines import sgm, stereo_ucl
from bsdual.config import load_preset
from bsdual.data import SyntheticStereo
from bsdual.metrics import disparity_metrics


def _time(fn, repeat):
    "Best wall time of `repeat` calls, and the last result."
    best, out = float('inf'), None
    for _ in range(repeat):
        t = time.perf_counter(); out = fn(); best = min(best, time.perf_counter() - t)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sizes', default='256x320,512x640'); ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--presets', default='micro,tiny')
    a = ap.parse_args(argv)
    print(f'torch {torch.__version__}, threads {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS")}')
    from bsdual.dual import DualBranch
    from bsdual.predict import Predictor
    for size in a.sizes.split(','):
        h, w = map(int, size.split('x'))
        s = SyntheticStereo(1, h, w, 192, seed=0)[0]
        for name, fn in (('SGM (S=192)', lambda: sgm(s['left'], s['right'], 192)), ('Stereo-UCL', lambda: stereo_ucl(s['left'], s['right']))):
            t, d = _time(fn, a.repeat)
            m = disparity_metrics(d, s['disp'], s['valid'])
            print(f'{size:>9s}  {name:22s} {t * 1000:8.1f} ms   density {m["density"]:5.1f} %   MAE {m["mae"]:.2f} px')
        for p in a.presets.split(','):
            cfg = load_preset(p)
            torch.manual_seed(0)
            P = Predictor(DualBranch(cfg), cfg, 'dual', device='cpu')
            t, _ = _time(lambda: P.predict(s['left'], s['right']), a.repeat)
            print(f'{size:>9s}  Predictor dual {p:7s} {t * 1000:8.1f} ms   (S={cfg.max_disp}, untrained)')


if __name__ == '__main__':
    main()
