"""Training parity over seeds: the multiseed.json of `bsdual demo --seeds S --precision bf16` against that of
`--precision fp32` (the same seeds, the same code), per method and metric.

Usage: python benchmarks/parity_table.py runs/parity/fp32/multiseed.json runs/parity/bf16/multiseed.json

For each metric: the float32 value per seed, its standard deviation over seeds and the mean |difference|
between two float32 seeds (the run-to-run spread), the bfloat16 - float32 difference at each seed, their
mean and a paired t-test over seeds (is there a systematic difference?). Prints a Markdown table.
"""
import itertools, json, statistics, sys

from scipy import stats

NAMES = {'none': 'one supervised branch', 'none-dual': 'two supervised branches, confident pick',
         'both': 'dual branch (APS + ACS)'}
METRICS = {'mae': ('MAE', 'px', 3), 'out3': ('>3 px', '%', 2)}


def per_seed(path):
    d = json.load(open(path))
    return {m: {int(s): v for s, v in d['methods'][m]['per_seed'].items()} for m in NAMES if m in d['methods']}


def rows(fp, bf):
    out = []
    for m, name in NAMES.items():
        if m not in fp or m not in bf: continue
        seeds = sorted(set(fp[m]) & set(bf[m]))
        for k, (label, unit, nd) in METRICS.items():
            a = [fp[m][s][k] for s in seeds]
            b = [bf[m][s][k] for s in seeds]
            diff = [y - x for x, y in zip(a, b)]
            pair = statistics.mean(abs(x - y) for x, y in itertools.combinations(a, 2))
            p = stats.ttest_rel(b, a).pvalue if len(seeds) > 1 else float('nan')
            out.append((f'{name}, {label}', ' / '.join(f'{x:.{nd}f}' for x in a), f'{statistics.stdev(a):.{nd}f}',
                        f'{pair:.{nd}f}', ' / '.join(f'{x:.{nd}f}' for x in b), ' / '.join(f'{x:+.{nd}f}' for x in diff),
                        f'{statistics.mean(diff):+.{nd}f}', f'{p:.2f}', sum(abs(x) < statistics.stdev(a) for x in diff),
                        len(seeds), unit))
    return seeds, out


def main(argv=None):
    fp_path, bf_path = (argv or sys.argv[1:])[:2]
    seeds, out = rows(per_seed(fp_path), per_seed(bf_path))
    s = '/'.join(map(str, seeds))
    print(f'| method, metric | float32, seeds {s} | sd over seeds | mean \\|difference\\| of two seeds | '
          f'bfloat16, seeds {s} | bf16 - fp32 per seed | mean | p (paired) | within 1 sd |')
    print('|---|---|---|---|---|---|---|---|---|')
    for r in out:
        print(f'| {r[0]} ({r[10]}) | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]} | {r[7]} | {r[8]} of {r[9]} |')


if __name__ == '__main__':
    main()
