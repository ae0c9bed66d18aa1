"""Benchmark of bsdual.data: synthetic pair generation (SyntheticStereo, FlyingShapes), augmentation and batching.

Run: `python benchmarks/bench_data.py [--n 100]` (set OMP_NUM_THREADS=1 for the single-thread figure).
Prints wall-clock and process CPU seconds; the target is 100 pairs at 128x256 in < 5 s on 2 cores.
"""
import argparse, os, time

import torch
from torch.utils.data import DataLoader

from bsdual.config import load_preset
from bsdual.data import AugmentedDataset, FlyingShapes, SyntheticStereo, collate


def timed(fn):
    "(wall s, cpu s) of fn()."
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def gen(ds, n):
    "Render items 0..n-1."
    for i in range(n): ds[i]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=100, help='pairs per measurement')
    a = ap.parse_args(argv)
    n = a.n
    print(f'torch {torch.__version__}, threads {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS", "unset")}, '
          f'cpus {os.cpu_count()}, load avg {os.getloadavg()[0]:.1f}')
    rows = []
    SyntheticStereo(1, 32, 64, 16)[0]                                  # warm-up (imports, caches)
    for (H, W, S, inst) in [(128, 256, 64, 0.5), (128, 256, 64, 1.0), (96, 160, 48, 0.5), (256, 320, 192, 0.5)]:
        ds = SyntheticStereo(n, H, W, S, seed=0, instrument=inst)
        wall, cpu = timed(lambda: gen(ds, n))
        rows.append((f'SyntheticStereo {H}x{W} S={S} instrument={inst}', n, wall, cpu))
    for (H, W, S) in [(128, 256, 64), (96, 160, 48)]:                  # the SceneFlow stand-in (split 'pretrain')
        ds = FlyingShapes(n, H, W, S, seed=0)
        wall, cpu = timed(lambda: gen(ds, n))
        rows.append((f'FlyingShapes {H}x{W} S={S}', n, wall, cpu))
    ds = SyntheticStereo(n, 128, 256, 64, seed=0)
    wall, cpu = timed(lambda: [b for b in DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate)])
    rows.append(('SyntheticStereo 128x256, DataLoader 2 workers, batch 4', n, wall, cpu))
    for preset in ('tiny', 'paper'):
        cfg = load_preset(preset)
        base = SyntheticStereo(n, cfg.synth_h, cfg.synth_w, cfg.max_disp, seed=0)
        samples = [base[i] for i in range(min(n, 20))]
        aug = AugmentedDataset(samples, cfg, seed=0)
        wall, cpu = timed(lambda: [collate([aug[i] for i in range(len(samples))])])
        rows.append((f'Augment+collate {preset} ({cfg.synth_h}x{cfg.synth_w} -> {cfg.crop_h}x{cfg.crop_w})', len(samples), wall, cpu))
    print(f'{"what":58s} {"pairs":>5s} {"wall s":>8s} {"cpu s":>8s} {"ms/pair":>8s}')
    for what, k, wall, cpu in rows:
        print(f'{what:58s} {k:5d} {wall:8.2f} {cpu:8.2f} {1000 * wall / k:8.1f}')
    ok = rows[0][2] < 5.0 * n / 100
    print(f'target: {n} pairs at 128x256 in < {5.0 * n / 100:.1f} s: {"met" if ok else "MISSED"} ({rows[0][2]:.2f} s)')


if __name__ == '__main__':
    main()
