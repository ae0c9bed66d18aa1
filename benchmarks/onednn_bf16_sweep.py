"""Where oneDNN's bfloat16 convolution gradients are not repeatable on this CPU: a standalone sweep.

On AVX512-BF16 CPUs without AMX (seen on an AMD EPYC, torch 2.13.0 CPU) the weight gradient of a bf16
3x3x3 convolution whose input has a spatial size of 2 changes from call to call and is sometimes NaN.
This script calls the aten operators directly (no bsdual code), `--repeats` times per case, and prints
every case in which a gradient (or the forward) is not bit-identical across calls, or is non-finite.

    OMP_NUM_THREADS=1 python benchmarks/onednn_bf16_sweep.py            # the full sweep (~1-2 min)
    OMP_NUM_THREADS=1 python benchmarks/onednn_bf16_sweep.py --minimal  # the one-case reproduction
    python benchmarks/onednn_bf16_sweep.py --minimal --no-mkldnn         # PyTorch's own kernels instead
    python benchmarks/onednn_bf16_sweep.py --report                      # the text of a bug report

Columns: op, input shape [B, C, D, H, W] (or [B, C, H, W] / [B, C, L]), layout, stride, and for each of
forward / input gradient / weight gradient the number of calls (of repeats - 1) that differ from the
first, then whether any call was non-finite. Exit status 0 always: this is a measurement.
"""
from __future__ import annotations
import argparse, datetime, itertools, platform, sys
from pathlib import Path
import torch

def cpu_model() -> str:
    "The CPU model name (from /proc/cpuinfo) and its bf16-relevant flags."
    name, flags = platform.processor() or 'unknown', set()
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            k, _, v = line.partition(':')
            if k.strip() == 'model name': name = v.strip()
            if k.strip() == 'flags': flags = set(v.split())
    except OSError: pass
    have = sorted(f for f in flags if f.startswith(('amx', 'avx512_bf16', 'avx512f')))
    return f'{name} [{", ".join(have) or "no AVX-512/AMX flags"}]'

def _make(shape, op, stride, cl, dtype, seed=0):
    "Input, weight and output gradient of one case (seeded), in the layout asked for."
    g = torch.Generator().manual_seed(seed)
    C, nd = shape[1], len(shape) - 2
    x = torch.randn(*shape, generator=g).to(dtype)
    w = torch.randn(C, C, *[3] * nd, generator=g).to(dtype)
    transposed = op.startswith('deconv')
    with torch.no_grad():
        y = _forward(x.float(), w.float(), op, stride, nd)
    gy = torch.randn(*y.shape, generator=g).to(dtype)
    if cl and nd in (2, 3):
        fmt = torch.channels_last_3d if nd == 3 else torch.channels_last
        x, gy = x.contiguous(memory_format=fmt), gy.contiguous(memory_format=fmt)
    return x, w, gy, transposed

def _forward(x, w, op, stride, nd):
    "The forward of one case."
    if op.startswith('deconv'):
        return torch.ops.aten.convolution(x, w, None, [stride] * nd, [1] * nd, [1] * nd, True,
                                          [stride - 1] * nd, 1)
    return torch.ops.aten.convolution(x, w, None, [stride] * nd, [1] * nd, [1] * nd, False,
                                      [0] * nd, 1)

def run_case(shape, op='conv', stride=1, cl=True, dtype=torch.bfloat16, repeats=20):
    "(forward, input-grad, weight-grad) calls that differ from the first, and any non-finite."
    x, w, gy, transposed = _make(shape, op, stride, cl, dtype)
    nd = len(shape) - 2
    outs = []
    for _ in range(repeats):
        y = _forward(x, w, op, stride, nd)
        gx, gw, _ = torch.ops.aten.convolution_backward(
            gy, x, w, None, [stride] * nd, [1] * nd, [1] * nd, transposed,
            [stride - 1 if transposed else 0] * nd, 1, [True, True, False])
        outs.append([t.float() for t in (y, gx, gw)])
    differ = [sum(not torch.equal(outs[0][j], o[j]) for o in outs[1:]) for j in range(3)]
    nonfinite = any(not bool(torch.isfinite(t).all()) for o in outs for t in o)
    return differ, nonfinite

def cases(full: bool):
    "The sweep: 3D conv / deconv over small spatial sizes, channels, batch, layout; 2D and 1D too."
    sizes = (1, 2, 3, 4, 6) if full else (2,)
    for B, C, (D, H, W), cl in itertools.product(
            (1, 2), (4, 8, 16, 32), itertools.product(sizes, (1, 2, 4, 8), (2, 4, 8, 16)), (True, False)):
        yield 'conv3d', (B, C, D, H, W), 1, cl
    for C, (D, H, W), cl in itertools.product((8, 16), itertools.product(sizes, (2, 4), (4, 8)),
                                             (True, False)):
        yield 'conv3d', (1, C, 2 * D, 2 * H, 2 * W), 2, cl        # the U-Nets' stride-2 encoders
        yield 'deconv3d', (1, C, D, H, W), 2, cl                  # their stride-2 decoders
    for C, (H, W), cl in itertools.product((8, 16, 32), itertools.product((1, 2, 3, 4), (2, 4, 8)),
                                          (True, False)):
        yield 'conv2d', (1, C, H, W), 1, cl                       # features, Confnet
    for C, L in itertools.product((8, 16, 32), (1, 2, 3, 4, 12)):
        yield 'conv1d', (1, C, L), 1, False                       # the disparity attention

REPORT = '''\
Title: bf16 convolution backward-weights of a 3D convolution with input depth 2 is nondeterministic
(sometimes NaN) on AVX512-BF16 CPUs without AMX

Environment: torch {torch} (CPU wheel, bundled oneDNN), {cpu}, 1 thread (OMP_NUM_THREADS=1).

The weight gradient of a 3x3x3, stride-1, padding-1 convolution in bfloat16 whose input has depth
D = 2 changes from call to call on identical inputs, and is sometimes NaN. The forward pass and the
input gradient are bit-identical across calls. Depth 1 and depths >= 3 are fine; H and W do not matter
(1..16 tried); channels-last fails at 4-32 channels, contiguous at 16 and 32; float32 is fine; with
torch.backends.mkldnn.flags(enabled=False) it is fine. It looks like a read of uninitialised memory
(padding larger than the remaining depth in the backward-weights kernel).

Reproduction (no other code):

    import torch
    x = torch.randn(1, 8, 2, 4, 8).bfloat16().contiguous(memory_format=torch.channels_last_3d)
    w = torch.randn(8, 8, 3, 3, 3).bfloat16()
    g = torch.randn(1, 8, 2, 4, 8).bfloat16().contiguous(memory_format=torch.channels_last_3d)
    gw = [torch.ops.aten.convolution_backward(g, x, w, None, [1] * 3, [1] * 3, [1] * 3, False,
          [0] * 3, 1, [False, True, False])[1] for _ in range(20)]
    print(sum(not torch.equal(gw[0], t) for t in gw[1:]), 'of 19 calls differ;',
          any(t.isnan().any().item() for t in gw), 'NaN')

Expected: 0 of 19 calls differ; False NaN. Seen: {seen}.
'''

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--minimal', action='store_true', help='only the one-case reproduction')
    ap.add_argument('--repeats', type=int, default=20)
    ap.add_argument('--all', action='store_true', help='print every case, not only the bad ones')
    ap.add_argument('--no-mkldnn', action='store_true', help="PyTorch's own kernels (oneDNN off)")
    ap.add_argument('--report', action='store_true', help='print the text of a bug report')
    a = ap.parse_args(argv)
    if a.no_mkldnn:
        with torch.backends.mkldnn.flags(enabled=False): return _main(a, argv)
    return _main(a, argv)

def _main(a, argv):
    "The sweep (or the minimal case, or the report) of `main`."
    if a.report:
        d, nf = run_case((1, 8, 2, 4, 8), repeats=20)
        print(REPORT.format(torch=torch.__version__, cpu=cpu_model(),
                            seen=f'{d[2]} of 19 calls differ; {nf} NaN'))
        return
    print(f'CPU: {cpu_model()}; torch {torch.__version__}; threads {torch.get_num_threads()}; '
          f'oneDNN {"on" if torch._C._get_mkldnn_enabled() else "off"}')
    print(f'{datetime.datetime.now():%Y-%m-%d %H:%M}: python benchmarks/onednn_bf16_sweep.py '
          + ' '.join(sys.argv[1:] if argv is None else argv))
    if a.minimal:
        for dt in (torch.bfloat16, torch.float32):
            d, nf = run_case((1, 8, 2, 4, 8), dtype=dt, repeats=a.repeats)
            print(f'conv3d [1, 8, 2, 4, 8] channels_last {str(dt)[6:]}: weight-grad calls that differ '
                  f'{d[2]}/{a.repeats - 1}, non-finite {nf}')
        return
    n = bad = 0
    for op, shape, stride, cl in cases(True):
        for dt in (torch.bfloat16, torch.float32):
            d, nf = run_case(shape, op, stride, cl, dt, a.repeats)
            n += 1
            if any(d) or nf or a.all:
                bad += bool(any(d) or nf)
                lay = 'channels_last' if cl else 'contiguous'
                print(f'{op:8s} {str(list(shape)):18s} {lay:13s} stride {stride} {str(dt)[6:]:8s} '
                      f'differ fwd {d[0]:2d} dx {d[1]:2d} dw {d[2]:2d} non-finite {nf}')
    print(f'{bad} of {n} cases not repeatable or non-finite ({a.repeats} calls each)')

if __name__ == '__main__':
    main()
