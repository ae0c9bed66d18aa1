"""Training parity over seeds: the multiseed.json of `bsdual demo --seeds S --precision bf16`
against that of `--precision fp32` (the same seeds, the same code), per method and metric.

Usage:
    python benchmarks/parity_table.py runs/parity/fp32/multiseed.json \
                                      runs/parity/bf16/multiseed.json

For each metric: the float32 value per seed, its standard deviation over seeds and the mean
|difference| between two float32 seeds (the run-to-run spread), the bfloat16 - float32 difference
at each seed, their mean and a paired t-test over seeds (is there a systematic difference?), and
how many same-seed differences are within one float32 seed sd. Prints a Markdown table.
"""
import itertools, json, statistics, sys

from scipy import stats

NAMES = {'none': 'one supervised branch', 'none-dual': 'two supervised branches, confident pick',
         'both': 'dual branch (APS + ACS)'}
METRICS = {'mae': ('MAE', 'px', 3), 'out3': ('>3 px', '%', 2)}


def per_seed(path):
    "{method: {seed: {metric: value}}} from a multiseed.json."
    d = json.load(open(path))['methods']
    return {m: {int(s): v for s, v in d[m]['per_seed'].items()} for m in NAMES if m in d}


def fmt(xs, nd, sign=''):
    "Values joined by ' / ' with nd decimals."
    return ' / '.join(f'{x:{sign}.{nd}f}' for x in xs)


def row(name, label, unit, nd, a, b):
    "One table row for float32 values a and bfloat16 values b (the same seeds, in order)."
    diff = [y - x for x, y in zip(a, b)]
    sd = statistics.stdev(a)
    pair = statistics.mean(abs(x - y) for x, y in itertools.combinations(a, 2))
    p = stats.ttest_rel(b, a).pvalue
    within = sum(abs(x) < sd for x in diff)
    return (f'| {name}, {label} ({unit}) | {fmt(a, nd)} | {sd:.{nd}f} | {pair:.{nd}f} '
            f'| {fmt(b, nd)} '
            f'| {fmt(diff, nd, "+")} | {statistics.mean(diff):+.{nd}f} | {p:.2f} '
            f'| {within} of {len(a)} |')


def main(argv=None):
    fp_path, bf_path = (argv or sys.argv[1:])[:2]
    fp, bf = per_seed(fp_path), per_seed(bf_path)
    lines, seeds = [], []
    for m, name in NAMES.items():
        if m not in fp or m not in bf: continue
        seeds = sorted(set(fp[m]) & set(bf[m]))
        for k, (label, unit, nd) in METRICS.items():
            a, b = [fp[m][s][k] for s in seeds], [bf[m][s][k] for s in seeds]
            lines.append(row(name, label, unit, nd, a, b))
    s = '/'.join(map(str, seeds))
    print(f'| method, metric | float32, seeds {s} | sd over seeds | mean \\|difference\\| of two '
          f'seeds | bfloat16, seeds {s} | bf16 - fp32 per seed | mean | p (paired) | within 1 sd |')
    print('|---|---|---|---|---|---|---|---|---|')
    print('\n'.join(lines))


if __name__ == '__main__':
    main()
