"""The confident pick after a per-branch logistic calibration of K.

Each branch's K is mapped by sigmoid(a * logit(K) + b), with (a, b) fitted by binary cross-entropy
against the label |D - GT| < 3 px on the labelled training pairs, or on the validation pairs; the
pick then compares the calibrated mean confidences on the test pairs.

Usage: python experiments/calibrated_pick.py SEED RUN_FOLDER   (a `bsdual demo --seed SEED` folder)
"""
import sys

import numpy as np
import torch

from bsdual.config import load_preset
from bsdual.datasets import get_dataset
from bsdual.dual import predict_pair
from bsdual.predict import Predictor


def maps(p, ds):
    "predict_pair results and samples of every pair of `ds`."
    samples = [ds[i] for i in range(len(ds))]
    return [(predict_pair(p.model.branches, s['left'], s['right']), s) for s in samples]


def logit(K):
    "logit of K, clamped away from 0 and 1, in float64."
    return torch.logit(K.clamp(1e-6, 1 - 1e-6)).double()


def fit(K, y):
    "(a, b) of the logistic calibration sigmoid(a logit(K) + b) minimising BCE against y."
    z, y = logit(K), y.double()
    ab = torch.tensor([1.0, 0.0], dtype=torch.double, requires_grad=True)
    opt = torch.optim.LBFGS([ab], max_iter=100)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(ab[0] * z + ab[1], y)
        loss.backward()
        return loss
    opt.step(closure)
    return ab.detach()


def main(seed: int, root: str):
    torch.set_num_threads(1)
    cfg = load_preset('tiny', seed=seed)
    sets = {'train': get_dataset('synthetic', split='train', cfg=cfg),
            'val': get_dataset('synthetic', split='val', cfg=cfg)}
    test = get_dataset('synthetic', split='test', cfg=cfg)
    for m in ('none', 'both'):
        p = Predictor.from_checkpoint(f'{root}/runs/{m}/model.pt')
        tm = maps(p, test)
        for name, ds in sets.items():
            cal, ab = maps(p, ds), {}
            for b in 'ab':
                K = torch.cat([r[f'conf_{b}'][s['valid']] for r, s in cal])
                y = torch.cat([((r[f'disp_{b}'] - s['disp']).abs() < 3)[s['valid']].float()
                               for r, s in cal])
                ab[b] = fit(K, y)
            picks, right = [], []
            for r, s in tm:
                v = s['valid']
                kbar = {b: torch.sigmoid(ab[b][0] * logit(r[f'conf_{b}']) + ab[b][1]).mean()
                        for b in 'ab'}
                mae = {b: float((r[f'disp_{b}'] - s['disp']).abs()[v].mean()) for b in 'ab'}
                k = int(kbar['b'] > kbar['a'])
                picks.append(k)
                right.append(mae['ab'[k]] <= min(mae.values()))
            print(f'{m}: calibrated on {name}: picks B {sum(picks)} / {len(picks)}, '
                  f'pick accuracy {100 * np.mean(right):.0f} %')


if __name__ == '__main__':
    main(int(sys.argv[1]), sys.argv[2])
