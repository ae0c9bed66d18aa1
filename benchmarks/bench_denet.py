"""DEnet benchmark on 2 CPU threads: paper-preset training step and inference, and the tiny training step.

Usage: python benchmarks/bench_denet.py [--phases matmul,train,infer,tiny] [--reps 3] [--batch 1|3] [--no-attention]
                                        [--loss sum|mean] [--recompute-features preset|on|off] [--mmap-threshold BYTES]
                                        [--fast preset|on|off] [--cpu-heap preset|retain|system]
                                        [--precisions fp32,bf16] [--rounds N]

`--precisions fp32,bf16` runs every phase at each precision (`bsdual.precision`: bf16 = autocast with the heads
in float32, as `bsdual train` and the Predictor run it), in turn and each in a fresh subprocess, for `--rounds`
rounds, and prints the figures side by side with their ratio (bf16 / fp32) per round: both sides of a ratio ran in
the same round, one after the other, on the same machine.

Each phase runs in a fresh subprocess, so its peak memory is its own. Memory is the process's peak
resident set size, `resource.getrusage(RUSAGE_SELF).ru_maxrss` (the whole Python process: interpreter,
torch libraries, model, activations); `above model` subtracts the RSS measured just before the first step
(after imports, model construction and input creation). Times are the best (minimum) of `--reps` steps after one
warm-up step (the minimum, because other processes may share the CPU; the load average is printed).
Training step = forward through all 4 DEnet heads and the Confnet on each U-Net head (`bsdual.confnet.Branch`),
backward of a stand-in loss that reaches every output (C, P, D of every head, K of every U-Net head), Adam step;
as in `bsdual.train`, the outputs are passed to the loss and dropped before backward.
The stand-in is the plain sum of every output (`--loss sum`, the default: its gradients are stride-0
broadcasts, so the figure is the network's own memory) or the sum of their means (`--loss mean`, the
default before 2026-12-14: each mean's backward materialises a full-size gradient, 8 x 48 MiB at the paper
size, that no paper loss produces). `--recompute-features on|off` overrides the preset key of that name
(on in the paper presets). `--fast on|off` overrides the preset key `fast` (on in every preset): the fast
path of `bsdual.fast` (appendix 90) or the plain modules of the lessons, the same weights.
`--mmap-threshold N` runs the phases with glibc's MALLOC_MMAP_THRESHOLD_=N (blocks >= N bytes are
mmapped and returned to the OS when freed; without it glibc raises the threshold dynamically up to
32 MiB and freed 25 MiB volumes stay in the heap, fragmenting it: peak RSS > peak live memory).
`--cpu-heap` overrides the preset key `cpu_heap` (retain in every preset; appendix 90, `bsdual.fast.retain_heap`):
`retain` has glibc serve blocks up to 1 GiB from the heap and never trim it, so a step reuses the memory the
previous step freed instead of page-faulting fresh pages (as `bsdual train` and the Predictor do); `system`
leaves malloc alone. It does nothing when `--mmap-threshold` (or any MALLOC_* variable) tunes malloc already.
`CPU` is the process CPU time of that run (user + system, both threads; OpenMP spin-waits included).
FLOPs are counted by `torch.utils.flop_counter.FlopCounterMode` in an untimed run: every convolution and
matrix product, forward and (for the training step) backward, as executed.
"""
import argparse, json, os, resource, statistics, subprocess, sys, time

import torch


def rss_mb():
    "Current resident set size in MiB (Linux /proc)."
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def counted_flops(run):
    "FLOPs of `run()` as counted by torch.utils.flop_counter (convolutions and matrix products, fwd and bwd)."
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as fc:
        run()
    return fc.get_total_flops()


def build(preset, args):
    from bsdual.config import load_preset
    over = {'precision': args.precision}
    if args.no_attention: over['attention'] = False
    if args.recompute_features != 'preset': over['recompute_features'] = args.recompute_features == 'on'
    if args.fast != 'preset': over['fast'] = args.fast == 'on'
    if args.cpu_heap != 'preset': over['cpu_heap'] = args.cpu_heap
    cfg = load_preset(preset, **over)
    torch.manual_seed(0)
    from bsdual.fast import use_fast, retain_heap        # the preset's `fast` and `cpu_heap`, as train and predict
    args.heap = retain_heap(cfg.cpu_heap, 'cpu')
    try:
        from bsdual.confnet import Branch
        return cfg, use_fast(Branch(cfg), cfg.fast), True
    except ImportError:
        from bsdual.denet import DEnet
        return cfg, use_fast(DEnet(cfg), cfg.fast), False


def autocast(cfg):
    "The autocast context of the preset's precision (a no-op for fp32)."
    from bsdual.precision import resolve_precision
    return resolve_precision(cfg.precision, 'cpu', torch.float32).autocast()


def timed(fn, reps):
    "Best (min) wall time of `reps` runs after one warm-up run: robust to other load on a shared machine."
    fn()                                                   # warm-up
    ts = []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append((time.perf_counter() - t0, time.process_time() - c0))
    return min(ts)                                         # (wall s, process CPU s) of the fastest run


def phase_matmul(args):
    n = 4096
    a, b = torch.randn(n, n), torch.randn(n, n)
    t, _ = timed(lambda: a @ b, 5)
    return {'matmul_gflops': 2 * n ** 3 / t / 1e9}


def phase_train(args, preset='paper', H=256, W=256, B=None):
    cfg, model, with_conf = build(preset, args)
    B = args.batch if B is None else B                     # 1 (the figures before 2026-12-15) or the preset's 3
    if preset != 'paper': H, W, B = cfg.crop_h, cfg.crop_w, cfg.batch_size
    g = torch.Generator().manual_seed(0)
    l, r = torch.rand(B, 3, H, W, generator=g), torch.rand(B, 3, H, W, generator=g)
    model.train()
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    red = (lambda v: v.float().sum()) if args.loss == 'sum' else (lambda v: v.float().mean())
    def fwd_bwd():
        with autocast(cfg):
            heads = model(l, r)
            loss = sum(red(v) for h in heads for v in h.values())
        del heads                                          # as bsdual.train: the loss holds what backward needs
        loss.backward()
    base = rss_mb()
    def step():
        opt.zero_grad(set_to_none=True)
        fwd_bwd()
        opt.step()
    t, cpu = timed(step, args.reps)
    peak = peak_mb()
    flops = counted_flops(fwd_bwd)                         # after the timed steps: not in the peak
    return {'preset': preset, 'size': f'{B}x3x{H}x{W}', 'S': cfg.max_disp, 'attention': cfg.attention,
            'confnet': with_conf, 'train_step_s': t, 'cpu_s': cpu, 'load': os.getloadavg()[0], 'peak_rss_mb': peak, 'rss_before_mb': base,
            'train_gflop': flops / 1e9, 'gflops': flops / t / 1e9, 'heap': args.heap}


def phase_infer(args, H=256, W=512):
    cfg, model, with_conf = build('paper', args)
    g = torch.Generator().manual_seed(0)
    l, r = torch.rand(1, 3, H, W, generator=g), torch.rand(1, 3, H, W, generator=g)
    model.eval()
    def run():
        with torch.no_grad(), autocast(cfg):
            model(l, r)
    base = rss_mb()
    t, cpu = timed(run, args.reps)
    peak = peak_mb()
    flops = counted_flops(run)
    return {'preset': 'paper', 'size': f'1x3x{H}x{W}', 'S': cfg.max_disp, 'attention': cfg.attention,
            'confnet': with_conf, 'infer_s': t, 'cpu_s': cpu, 'load': os.getloadavg()[0], 'peak_rss_mb': peak, 'rss_before_mb': base,
            'infer_gflop': flops / 1e9, 'gflops': flops / t / 1e9, 'heap': args.heap}


def phase_tiny(args):
    return phase_train(args, preset='tiny')


PHASES = {'matmul': phase_matmul, 'train': phase_train, 'infer': phase_infer, 'tiny': phase_tiny}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--phases', default='matmul,train,infer,tiny')
    p.add_argument('--reps', type=int, default=3)
    p.add_argument('--batch', type=int, default=1, help='batch of the paper training step [1; the [paper] preset trains with 3]')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--no-attention', action='store_true')
    p.add_argument('--loss', choices=('mean', 'sum'), default='sum')
    p.add_argument('--recompute-features', choices=('preset', 'on', 'off'), default='preset')
    p.add_argument('--fast', choices=('preset', 'on', 'off'), default='preset',
                   help='the fast path of bsdual.fast (preset key `fast`, on in every preset) or the plain modules')
    p.add_argument('--mmap-threshold', type=int, default=0)
    p.add_argument('--cpu-heap', choices=('preset', 'retain', 'system'), default='preset',
                   help="the preset key `cpu_heap` (retain in every preset: freed large blocks kept for reuse) or an override")
    p.add_argument('--precisions', default='fp32', help='comma list of fp32|bf16|auto, each phase at each [default: fp32]')
    p.add_argument('--rounds', type=int, default=1, help='repeat every phase and precision this many times, in turn')
    p.add_argument('--precision', default='fp32', help=argparse.SUPPRESS)
    p.add_argument('--child', default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child:
        print(json.dumps(PHASES[args.child](args)))
        return
    precs = args.precisions.split(',')
    rounds = []
    for k in range(args.rounds):
        out = {}
        for ph in args.phases.split(','):
            for prec in (precs if ph != 'matmul' else precs[:1]):
                cmd = [sys.executable, __file__, '--child', ph, '--reps', str(args.reps), '--threads', str(args.threads),
                       '--batch', str(args.batch),
                       '--loss', args.loss, '--precision', prec]
                if args.no_attention: cmd.append('--no-attention')
                cmd += ['--recompute-features', args.recompute_features, '--fast', args.fast, '--cpu-heap', args.cpu_heap]
                env = dict(os.environ, **({'MALLOC_MMAP_THRESHOLD_': str(args.mmap_threshold)} if args.mmap_threshold else {}))
                res = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if res.returncode: sys.exit(f"phase {ph} ({prec}) failed:\n{res.stderr}")
                out[(ph, prec)] = json.loads(res.stdout.strip().splitlines()[-1])
        rounds.append(out)
        report(out, args, precs, k)
    if len(precs) > 1 and args.rounds > 1: summary(rounds, precs)


def _same_work(out, ph, prec, ref, kind):
    "A phase's record with the FLOPs of the `ref` precision's run: the same network, and torch's FLOP counter does"
    " not see the fused oneDNN convolutions of bf16 inference."
    o = dict(out[(ph, prec)])
    if prec != ref and (ph, ref) in out:
        key, t = f'{kind}_gflop', o['train_step_s' if kind == 'train' else 'infer_s']
        o[key] = out[(ph, ref)][key]
        o['gflops'] = o[key] / t
    return o


def report(out, args, precs, k):
    "Print one round's figures (and the ratios of the second precision to the first)."
    mm = out.get(('matmul', precs[0]), {}).get('matmul_gflops')
    print(f"[round {k + 1}] torch {torch.__version__}, {args.threads} threads, attention={'off' if args.no_attention else 'on'}, "
          f"best of {args.reps} after 1 warm-up, loss={args.loss}, recompute_features={args.recompute_features}, fast={args.fast}, "
          f"cpu_heap={args.cpu_heap}, MALLOC_MMAP_THRESHOLD_={args.mmap_threshold or 'glibc default'}, load average at end {os.getloadavg()[0]:.1f}")
    if mm: print(f"fp32 matmul 4096^2: {mm:.0f} GFLOP/s")
    for prec in precs:
        for ph in ('train', 'tiny'):
            if (ph, prec) in out:
                o = _same_work(out, ph, prec, precs[0], 'train')
                frac = f", {o['gflops'] / mm:.0%} of fp32 matmul" if mm else ''
                print(f"[{prec}] {o['preset']} training step {o['size']} S={o['S']} (confnet: {o['confnet']}): "
                      f"{o['train_step_s']:.2f} s (CPU {o['cpu_s']:.2f} s, load {o['load']:.1f}), peak RSS {o['peak_rss_mb']:.0f} MiB "
                      f"({o['peak_rss_mb'] - o['rss_before_mb']:.0f} above model, heap {'retained' if o.get('heap') else 'system'}), "
                      f"{o['train_gflop']:.0f} GFLOP -> {o['gflops']:.0f} GFLOP/s{frac}")
        if ('infer', prec) in out:
            o = _same_work(out, 'infer', prec, precs[0], 'infer')
            frac = f", {o['gflops'] / mm:.0%} of fp32 matmul" if mm else ''
            print(f"[{prec}] paper inference {o['size']} S={o['S']} (eval, no_grad, confnet: {o['confnet']}): "
                  f"{o['infer_s']:.2f} s (CPU {o['cpu_s']:.2f} s, load {o['load']:.1f}), peak RSS {o['peak_rss_mb']:.0f} MiB "
                  f"({o['peak_rss_mb'] - o['rss_before_mb']:.0f} above model, heap {'retained' if o.get('heap') else 'system'}), "
                  f"{o['infer_gflop']:.0f} GFLOP -> {o['gflops']:.0f} GFLOP/s{frac}")
    if len(precs) > 1:
        a, b = precs[0], precs[1]
        for ph, key in (('train', 'train_step_s'), ('tiny', 'train_step_s'), ('infer', 'infer_s')):
            if (ph, a) in out and (ph, b) in out:
                x, y = out[(ph, a)], out[(ph, b)]
                print(f"ratio {b}/{a} {ph}: time {y[key] / x[key]:.2f}x ({y[key]:.2f} / {x[key]:.2f} s), "
                      f"peak RSS {y['peak_rss_mb'] / x['peak_rss_mb']:.2f}x ({y['peak_rss_mb']:.0f} / {x['peak_rss_mb']:.0f} MiB)")


def summary(rounds, precs):
    "The range of each ratio over the rounds."
    a, b = precs[0], precs[1]
    for ph, key in (('train', 'train_step_s'), ('tiny', 'train_step_s'), ('infer', 'infer_s')):
        rs = [(o[(ph, b)][key] / o[(ph, a)][key], o[(ph, b)]['peak_rss_mb'] / o[(ph, a)]['peak_rss_mb'])
              for o in rounds if (ph, a) in o and (ph, b) in o]
        if rs:
            t, m = zip(*rs)
            print(f"over {len(rs)} rounds, {b}/{a} {ph}: time {min(t):.2f}-{max(t):.2f}x (median {statistics.median(t):.2f}), "
                  f"peak RSS {min(m):.2f}-{max(m):.2f}x")


if __name__ == '__main__':
    main()
