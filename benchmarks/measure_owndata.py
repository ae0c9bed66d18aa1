"""Measurements behind the rules of bsdual.scale and bsdual.rectify (prints the figures lessons 22 and 20 quote).

1. Saturation (`--checkpoint CKPT`, a trained model): how far up its range the model predicts on
   synthetic pairs whose true disparities span 0.67 S .. 2 S, and how often the rule
   "99th percentile of the prediction > SATURATION_P99 * S" fires inside the range, at its edge,
   and beyond it.
2. Rectification check (`--rect`): median and 90th percentile of the vertical offsets of matched
   features on rectified synthetic pairs and on the same pairs with the right view rotated.

    python benchmarks/measure_owndata.py --checkpoint runs/demo/dual/model.pt
    python benchmarks/measure_owndata.py --checkpoint bsdual/models/tiny-demo.pt --scales --n 3 \
        --out experiments/scale/auto.json
    python benchmarks/measure_owndata.py --rect
"""

import argparse, json, platform, sys, time
from pathlib import Path

import numpy as np
import torch

from bsdual.data import FlyingShapes, SyntheticStereo
from bsdual.rectify import derectify, rectification_check, to_u8
from bsdual.scale import SATURATION_P99, predict_at_scale, predict_scaled


def saturation(ckpt: str, n: int, height: int, width: int):
    "Per-pair GT range vs the prediction's 99th percentile, and the rule's hit rates."
    from bsdual.predict import Predictor

    P = Predictor.from_checkpoint(ckpt, device='cpu')
    S = P.cfg.max_disp
    rows = []
    for gen in (SyntheticStereo, FlyingShapes):
        for k in (0.67, 0.83, 1.0, 1.17, 1.33, 1.5, 1.75, 2.0):
            sg = k * S
            ds = gen(n, height, width, sg, seed=21 + int(10 * k))
            for i in range(n):
                s = ds[i]
                d = predict_at_scale(P, s['left'], s['right'], 1.0)['disp'].numpy()
                gt, v = s['disp'].numpy(), s['valid'].numpy()
                rows.append(
                    (
                        float(np.percentile(gt[v], 99)),
                        float((gt[v] > S - 1).mean()),
                        float(np.percentile(d, 99)),
                        float(d.max()),
                        float(np.abs(d - gt)[v].mean()),
                    )
                )
    r = np.array(rows)
    print(
        f'model {ckpt}: S = {S}; {len(r)} pairs of {width}x{height}; '
        f'largest prediction {r[:, 3].max():.1f} px'
        f' = {r[:, 3].max() / S:.2f} S'
    )
    groups = (
        ('true p99 < 0.7 S', r[:, 0] < 0.7 * S),
        ('0.7 S <= true p99 < S', (r[:, 0] >= 0.7 * S) & (r[:, 0] < S)),
        ('> 5 % of pixels beyond S', r[:, 1] >= 0.05),
    )
    for lab, m in groups:
        g = r[m]
        if not len(g):
            continue
        print(
            f'  {lab:26s} n={m.sum():3d}  prediction p99 {g[:, 2].min() / S:.2f}..'
            f'{g[:, 2].max() / S:.2f} S  EPE {g[:, 4].mean():.2f} px  '
            f'rule (p99 > {SATURATION_P99} S) '
            f'fires on {np.mean(g[:, 2] > SATURATION_P99 * S) * 100:.0f} %'
            + ''.join(f'; > {t} S: {np.mean(g[:, 2] > t * S) * 100:.0f} %' for t in (0.7, 0.8))
        )


def scales(ckpt: str, n: int, out: str | None = None):
    "EPE of fixed scales and of 'auto' on 640x384 pairs whose disparities reach about 3 S (-> OUT)."
    import warnings

    from bsdual.predict import Predictor

    P = Predictor.from_checkpoint(ckpt, device='cpu')
    S = P.cfg.max_disp
    ds = SyntheticStereo(n, 384, 640, 4 * S, seed=5)
    print(f'model {ckpt}: S = {S}; {n} synthetic pairs of 640x384 (disparities up to 3.2 S)')
    res = {'model': Path(ckpt).name, 'S': S, 'size': '640x384', 'cpu': _cpu(),
           'date': time.strftime('%Y-%m-%d'), 'command': 'python ' + ' '.join(sys.argv),
           'pairs': []}
    for i in range(n):
        s = ds[i]
        v = s['valid']
        row, pair = [], {'max_disp': round(float(s['disp'][v].max()), 1), 'scales': {}}
        for sc in (1.0, 0.5, 0.25, 'auto'):
            with warnings.catch_warnings():
                warnings.simplefilter('ignore')
                r = predict_scaled(P, s['left'], s['right'], sc)
            e = (r['disp'] - s['disp'])[v].abs().mean().item()
            pair['scales'][str(sc)] = {'epe': round(e, 2), 'saturated': bool(r['saturated']),
                                       'scale': round(float(r['scale']), 4)}
            row.append(
                f"{sc}: EPE {e:.2f} px{' (saturated)' if r['saturated'] else ''}"
                + (f" at {r['scale']:.3f}" if sc == 'auto' else '')
            )
        print(f'  pair {i} (max {float(s["disp"][v].max()):.0f} px): ' + '; '.join(row))
        res['pairs'].append(pair)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(res, indent=1) + '\n')
        print(f'wrote {out}')


def _cpu() -> str:
    "The CPU's model name (Linux), else platform.processor()."
    try:
        return next(l.split(':', 1)[1].strip() for l in open('/proc/cpuinfo')
                    if l.startswith('model name'))
    except (OSError, StopIteration):
        return platform.processor()


def rect(n: int):
    "Vertical offsets of matches on rectified and rotated pairs."
    cases = {
        'rectified': (0, 0, 0),
        'roll 0.5 deg': (0, 0, 0.5),
        'roll 1 deg': (0, 0, 1),
        'roll 2 deg': (0, 0, 2),
        'tilt 0.25 deg': (0.25, 0, 0),
        'tilt 0.5 deg': (0.5, 0, 0),
        'tilt 1 deg': (1, 0, 0),
    }
    for H, W in ((96, 160), (256, 320), (480, 640)):
        K = np.array([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1]])
        res, t0 = {}, time.time()
        for gen in (SyntheticStereo, FlyingShapes):
            ds = gen(n, H, W, 48, seed=5)
            for i in range(n):
                s = ds[i]
                L, R = to_u8(s['left']), to_u8(s['right'])
                for c, rv in cases.items():
                    res.setdefault(c, []).append(
                        rectification_check(L, derectify(R, K, rv) if any(rv) else R)
                    )
        dt = (time.time() - t0) / (2 * n * len(cases))
        print(f'{W}x{H}: {dt * 1000:.0f} ms per check')
        for c, rs in res.items():
            med = [x['median_dy'] for x in rs if x['median_dy'] is not None]
            p90 = [x['p90_dy'] for x in rs if x['p90_dy'] is not None]
            fl = np.mean([x['rectified'] is False for x in rs]) * 100
            print(
                f'  {c:14s} median |dy| {min(med):5.2f} .. {max(med):5.2f} px   '
                f'p90 {min(p90):5.2f} .. {max(p90):5.2f} px'
                f'   flagged {fl:3.0f} %   ({len(med)}/{len(rs)} with enough matches)'
            )


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--checkpoint', help='a trained dual checkpoint (saturation measurement)')
    ap.add_argument('--rect', action='store_true', help='the rectification-check measurement')
    ap.add_argument('--scales', action='store_true', help='with --checkpoint: EPE at 4 scales')
    ap.add_argument('--n', type=int, default=6, help='pairs per setting')
    ap.add_argument('--out', help='with --scales: write the figures to this JSON file')
    ap.add_argument(
        '--size', default='96x160', help='HxW of the saturation pairs [96x160: the tiny preset]'
    )
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.checkpoint and a.scales:
        scales(a.checkpoint, a.n, a.out)
    elif a.checkpoint:
        h, w = (int(x) for x in a.size.split('x'))
        saturation(a.checkpoint, a.n, h, w)
    if a.rect:
        rect(max(a.n, 12))
    if not (a.checkpoint or a.rect):
        ap.print_help()
