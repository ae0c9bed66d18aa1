"""Seconds per semi-stage optimiser step of bsdual.train (one labelled + one unlabelled batch, both branches,
forward + backward + Adam), on the CPU with a fixed number of threads.

    python benchmarks/bench_train.py                       # tiny and paper presets, 2 threads
    python benchmarks/bench_train.py --presets tiny --steps 10 --threads 1
"""
import argparse, statistics, tempfile, time
import torch
from bsdual.config import load_preset
from bsdual.train import Trainer, make_data, DistContext, from_denet, build_model


def bench(preset: str, steps: int, warmup: int) -> dict:
    cfg = load_preset(preset, synth_labelled=max(4, 3), synth_unlabelled=8, synth_val=1, unlabelled_per_labelled=1)
    data = make_data(cfg, stages=('semi',))
    with tempfile.TemporaryDirectory() as d:
        t = Trainer(cfg, d, data, {'single': False}, DistContext(), progress=False)
        model = t.prepare(from_denet(build_model('denet', cfg).state_dict(), cfg, False))
        opt, sched, scaler = t.make_optim(model, 1000)
        streams = t.streams('semi')
        times = []
        for k, (lab, unl) in enumerate(t.batches('semi', streams, 0, warmup + steps)):
            t0 = time.perf_counter()
            rec = t.step('semi', 'dual', model, opt, scaler, lab, unl)
            assert '_bad' not in rec, rec
            scaler.step(opt); scaler.update(); sched.step()
            if k >= warmup: times.append(time.perf_counter() - t0)
    return {'preset': preset, 'S': cfg.max_disp, 'crop': f'{cfg.crop_h}x{cfg.crop_w}', 'batch': cfg.batch_size,
            'median_s': statistics.median(times), 'min_s': min(times), 'n': len(times)}


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--presets', default='tiny,paper')
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--steps', type=int, default=5, help='timed steps per preset (the paper preset uses min(steps, 2))')
    ap.add_argument('--warmup', type=int, default=1, help='untimed steps first')
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads, CPU')
    for p in a.presets.split(','):
        r = bench(p, a.steps if not p.startswith('paper') else min(a.steps, 2), a.warmup)
        print(f"{r['preset']:8s} S={r['S']:3d} crop {r['crop']:8s} batch {r['batch']}: "
              f"{r['median_s']:.3f} s/step median, {r['min_s']:.3f} s min over {r['n']} steps "
              f"(labelled + unlabelled batch, both branches, backward, Adam)")
