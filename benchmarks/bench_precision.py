"""bfloat16 vs float32 accuracy of a trained checkpoint: inference parity and which parts must stay float32.

Usage: python benchmarks/bench_precision.py --checkpoint runs/demo/runs/both/model.pt [--threads 2] [--limit N]
                                           [--parts parity,candidates,bn,losses]

`parity`: the Predictor (the production path: `bsdual.precision`, heads in float32, Confnet in bfloat16)
at --precision fp32 and bf16 on the synthetic test pairs of the checkpoint's preset (the pairs `bsdual demo`
scores): mean |D_bf16 - D_fp32| over all pixels, and each precision's >3 px rate and MAE against the ground truth.
`candidates`: the eval-mode forward of each branch with the 2D features, the cost volume and the 3D network in
bfloat16 (autocast), and each candidate part of the head (upsampling of the cost, the softmax of Eq. 3, the
soft-argmin of Eq. 4) and Confnet in bfloat16 or float32; errors against the float32 forward.
`bn`: train-mode forward (batch statistics) with every BatchNorm's parameters and statistics in bfloat16
instead of float32 (the mixed-type kernel), and the running statistics after 20 updates.
`head192`: the head alone at the paper's S = 192 on synthetic low-resolution costs with one minimum each.
`losses`: L_value (smooth L1) and the cross-entropy of L_dist / L_ACS evaluated in bfloat16 vs float32 from the
same inputs (relative error of the loss value and of its gradient with respect to C and D).
`grads`: the gradient of the pre-training loss of one batch in float32 and in bf16 against float64, with
BatchNorm in train mode (batch statistics) and in eval mode, at initialisation and for `--denet`.
Needs a CPU with bfloat16 (AMX or AVX512-BF16); elsewhere bfloat16 is emulated (slow, the same numbers).
"""
import argparse, copy, statistics, sys, time

import torch
import torch.nn.functional as F

BF = torch.bfloat16


def data(cfg, limit):
    from bsdual.datasets import get_dataset
    ds = get_dataset('synthetic', split='test', cfg=cfg)
    return [ds[i] for i in range(min(limit or len(ds), len(ds)))]


def part_parity(path, pairs, cfg):
    from bsdual.predict import Predictor
    from bsdual.metrics import disparity_metrics
    res = {}
    for prec in ('fp32', 'bf16'):
        p = Predictor.from_checkpoint(path, device='cpu', precision=prec)
        t0 = time.perf_counter()
        out = [p.predict(s['left'], s['right']) for s in pairs]
        res[prec] = {'out': out, 's': time.perf_counter() - t0, 'why': str(p.precision)}
    d = torch.stack([(a['disp'] - b['disp']).abs().mean() for a, b in zip(res['bf16']['out'], res['fp32']['out'])])
    mx = max(float((a['disp'] - b['disp']).abs().max()) for a, b in zip(res['bf16']['out'], res['fp32']['out']))
    kk = torch.stack([(a['conf'] - b['conf']).abs().mean() for a, b in zip(res['bf16']['out'], res['fp32']['out'])])
    picks = sum(int(a['branch'] != b['branch']) for a, b in zip(res['bf16']['out'], res['fp32']['out']))
    print(f"parity on {len(pairs)} test pairs of preset {cfg.name} (S={cfg.max_disp}, {pairs[0]['left'].shape[-2]}x"
          f"{pairs[0]['left'].shape[-1]}); fp32: {res['fp32']['why']}; bf16: {res['bf16']['why']}")
    print(f"  mean |D_bf16 - D_fp32|: {d.mean():.4f} px (per pair {d.min():.4f} .. {d.max():.4f}), largest pixel {mx:.3f} px")
    print(f"  mean |K_bf16 - K_fp32|: {kk.mean():.5f}; branch picks that differ: {picks} of {len(pairs)}")
    for prec in ('fp32', 'bf16'):
        m = [disparity_metrics(o['disp'], s['disp'], s['valid']) for o, s in zip(res[prec]['out'], pairs)]
        print(f"  {prec}: >3px {statistics.mean(r['out3'] for r in m):.3f} %, MAE {statistics.mean(r['mae'] for r in m):.4f} px, "
              f"{res[prec]['s']:.2f} s for the {len(pairs)} pairs")
    return res


class _Grab:
    "Forward hook that keeps a module's output."
    def __call__(self, mod, inp, out): self.out = out.detach()


def _pad(s):
    from bsdual.data import pad_to_multiple
    l, pads = pad_to_multiple(s['left'][None], 16)
    r, _ = pad_to_multiple(s['right'][None], 16)
    return l, r, pads


def _head(c, S, H, W, up, soft, reg):
    "C, P, D of a low-res cost with the upsampling, the softmax and the soft-argmin in the given dtypes."
    from bsdual.denet import disparity_regression
    from bsdual.fast import matrix_upsample_cost               # the upsampling training runs
    C = matrix_upsample_cost(c.to(up), S, H, W)                # interpolation matrices in c's dtype
    P = torch.softmax(-C.to(soft), 1)
    return C, P, disparity_regression(P.to(reg)).float()


ROWS = [('float32 everywhere (reference)', None),
        ('trunk in bf16, heads float32 (the policy)', (torch.float32, torch.float32, torch.float32)),
        ('+ upsampling of the cost in bf16', (BF, torch.float32, torch.float32)),
        ('+ softmax (Eq. 3) in bf16', (torch.float32, BF, torch.float32)),
        ('+ soft-argmin (Eq. 4) in bf16', (torch.float32, torch.float32, BF)),
        ('whole head in bf16 (plain autocast)', (BF, BF, BF))]


def _confnet(br, C):
    "K of the last head: the branch's last Confnet on its input (-log P or C, as the preset says)."
    from bsdual.confnet import offset_free
    net = br.confnet[-1] if isinstance(br.confnet, torch.nn.ModuleList) else br.confnet
    return net(offset_free(C) if getattr(br.cfg, 'confnet_input', 'cost') == 'nll' else C)


def _unpad(x, pads):
    from bsdual.data import unpad
    return unpad(x, pads)


@torch.no_grad()
def candidates(model, kind, pairs, cfg):
    "Errors of each candidate part in bf16 against the float32 forward, per branch and over the test pairs."
    from bsdual.precision import float32_region
    branches = model.branches if kind == 'dual' else (model,)
    S = cfg.max_disp
    err = {name: [] for name, _ in ROWS}
    out3 = {name: [] for name, _ in ROWS}
    kerr, kpick = [], 0
    for s in pairs:
        l, r, pads = _pad(s)
        H, W = l.shape[-2:]
        Ks = {'fp32': [], 'bf16': []}
        for br in branches:
            br.eval()
            g = _Grab(); hk = br.denet.heads[-1].register_forward_hook(g)
            br.denet(l, r); c32 = g.out                               # float32 forward
            with torch.autocast('cpu', dtype=BF): br.denet(l, r)
            c16 = g.out.float(); hk.remove()                          # the trunk's cost in bf16 (exact in float32)
            with float32_region('cpu'):
                C32, _, D32 = _head(c32, S, H, W, torch.float32, torch.float32, torch.float32)
                for name, dt in ROWS:
                    D = D32 if dt is None else _head(c16, S, H, W, *dt)[2]
                    e = _unpad((D - D32).abs(), pads)
                    err[name].append(float(e.mean()))
                    gt, v = s['disp'], s['valid']
                    out3[name].append(float(((_unpad(D, pads)[0] - gt).abs() > 3)[v].float().mean() * 100))
                C16 = _head(c16, S, H, W, torch.float32, torch.float32, torch.float32)[0]
                K32 = _confnet(br, C32)
            with torch.autocast('cpu', dtype=BF):
                K16 = _confnet(br, C16).float()                         # Confnet in bf16 on the policy's C
            with float32_region('cpu'):
                K16f = _confnet(br, C16)                                # Confnet in float32 on the same C
            kerr.append((float((_unpad(K16, pads) - _unpad(K32, pads)).abs().mean()),
                         float((_unpad(K16f, pads) - _unpad(K32, pads)).abs().mean())))
            Ks['fp32'].append(float(K32.mean())); Ks['bf16'].append(float(K16.mean()))
        if len(branches) == 2:
            kpick += int((Ks['fp32'][1] > Ks['fp32'][0]) != (Ks['bf16'][1] > Ks['bf16'][0]))
    base = statistics.mean(out3[ROWS[0][0]])
    print(f"candidates ({len(pairs)} test pairs x {len(branches)} branch(es), eval mode; error vs the float32 forward):")
    print(f"  {'what':46s} {'mean |dD| px':>12s} {'worst pair':>10s} {'>3px %':>8s} {'d(>3px) pts':>11s}")
    for name, _ in ROWS:
        o = statistics.mean(out3[name])
        print(f"  {name:46s} {statistics.mean(err[name]):12.4f} {max(err[name]):10.4f} {o:8.3f} {o - base:+11.3f}")
    print(f"  Confnet in bf16 (on the policy's C): mean |dK| {statistics.mean(a for a, _ in kerr):.5f} "
          f"(Confnet float32 on the same C: {statistics.mean(b for _, b in kerr):.5f}); branch picks changed: {kpick} of {len(pairs)}")


@torch.no_grad()
def head192(S=192, H=256, W=320, n=4):
    "The head alone at the paper's S: synthetic low-res costs with one sharp minimum at a smooth random D."
    from bsdual.precision import float32_region
    g = torch.Generator().manual_seed(0)
    d, h, w = S // 4, H // 4, W // 4
    err = {name: [] for name, _ in ROWS[1:]}
    for _ in range(n):
        Dl = F.interpolate(torch.rand(1, 1, 4, 5, generator=g), size=(h, w), mode='bicubic', align_corners=False)
        Dl = (Dl.clamp(0, 1) * (d - 2) + 1)[:, 0]                              # [1, h, w] in low-res disparity units
        s = torch.arange(d, dtype=torch.float32).view(1, d, 1, 1)
        c = (4.0 * (s - Dl[:, None]).abs() + 0.3 * torch.randn(1, d, h, w, generator=g))[:, None]   # [1, 1, d, h, w]
        with float32_region('cpu'):
            D32 = _head(c, S, H, W, torch.float32, torch.float32, torch.float32)[2]
            cq = c.bfloat16().float()                                          # the trunk delivers a bf16 cost
            for name, dt in ROWS[1:]:
                err[name].append(float((_head(cq, S, H, W, *dt)[2] - D32).abs().mean()))
    print(f"head alone at S={S} ({H}x{W}, {n} synthetic costs with one minimum, D up to {S - 8} px): mean |dD| vs float32 head")
    for name, _ in ROWS[1:]:
        print(f"  {name:46s} {statistics.mean(err[name]):.4f} px")


def bn_part(model, kind, pairs, cfg, updates=20):
    "BatchNorm parameters and statistics in bf16 vs float32 (mixed-type kernel), train-mode forward."
    from torch import nn
    br = model.branches[0] if kind == 'dual' else model
    ref, low = copy.deepcopy(br).train(), copy.deepcopy(br).train()
    for m in low.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm): m.to(BF)
    batch = torch.cat([_pad(s)[0] for s in pairs[:2]]), torch.cat([_pad(s)[1] for s in pairs[:2]])
    with torch.no_grad():
        with torch.autocast('cpu', dtype=BF):
            Dm = ref(*batch)[-1]['D']                                 # mixed: float32 BN statistics
            Dl = low(*batch)[-1]['D']
        D32 = copy.deepcopy(br).train()(*batch)[-1]['D']
    print(f"BatchNorm (train mode, batch statistics, {len(batch[0])} pairs): mean |dD| vs float32: "
          f"float32 statistics (the policy) {float((Dm - D32).abs().mean()):.4f} px, bf16 statistics {float((Dl - D32).abs().mean()):.4f} px")
    a, b, c = copy.deepcopy(br).train(), copy.deepcopy(br).train(), copy.deepcopy(br).train()
    for m in b.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm): m.to(BF)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for k in range(updates):
            s = pairs[k % len(pairs)]
            l, r, _ = _pad(s)
            gain = 0.8 + 0.4 * torch.rand(1, generator=g).item()
            a(l * gain, r * gain)
            with torch.autocast('cpu', dtype=BF):
                b(l * gain, r * gain); c(l * gain, r * gain)
    def stats(m): return torch.cat([x.running_var.float().flatten() for x in m.modules() if isinstance(x, nn.modules.batchnorm._BatchNorm)])
    va, vb, vc = stats(a), stats(b), stats(c)
    rel = lambda x: float(((x - va).abs() / va.abs().clamp(min=1e-6)).median())
    relmax = lambda x: float(((x - va).abs() / va.abs().clamp(min=1e-6)).max())
    print(f"  running_var after {updates} updates vs float32: float32 statistics median rel. error {rel(vc):.2e} (max {relmax(vc):.2e}), "
          f"bf16 statistics {rel(vb):.2e} (max {relmax(vb):.2e})")
    for m in (a, b, c): m.eval()
    errs = {'policy': [], 'bf16 stats': []}
    with torch.no_grad():
        for s in pairs:
            l, r, pads = _pad(s)
            Da = a(l, r)[-1]['D']
            with torch.autocast('cpu', dtype=BF):
                errs['policy'].append(float((c(l, r)[-1]['D'] - Da).abs().mean()))
                errs['bf16 stats'].append(float((b(l, r)[-1]['D'] - Da).abs().mean()))
    print(f"  eval with those statistics, mean |dD| vs float32: policy {statistics.mean(errs['policy']):.4f} px, "
          f"bf16 statistics {statistics.mean(errs['bf16 stats']):.4f} px")


def losses_part(model, kind, pairs, cfg):
    "L_value and the cross-entropy of L_dist in bf16 vs float32 from the same float32 inputs."
    from bsdual.unimodal import unimodal
    from bsdual.losses import smooth_l1, value_alpha, gt_valid
    br = model.branches[0] if kind == 'dual' else model
    br.eval()
    rows = {'L_value': [], 'CE (L_dist, L_ACS)': []}
    grads = {'L_value': [], 'CE (L_dist, L_ACS)': []}
    for s in pairs:
        l, r, pads = _pad(s)
        with torch.no_grad():
            h = br(l, r)[-1]
        C = _unpad(h['C'], pads).detach()
        D = _unpad(h['D'], pads).detach()
        K = _unpad(h['K'], pads).detach()
        Dgt, keep = s['disp'][None], gt_valid(s['disp'][None], cfg.max_disp, s['valid'][None])
        Dgt0 = torch.where(keep, Dgt, torch.zeros_like(Dgt))
        for dt in (torch.float32, BF):
            Dv = D.to(dt).clone().requires_grad_()
            al = value_alpha(Dgt0, keep).to(dt)
            lv = (al * smooth_l1(Dv - Dgt0.to(dt)))[keep].mean()
            lv.backward()
            Cv = C.to(dt).clone().requires_grad_()
            tgt = unimodal(Dgt0, K, cfg.max_disp).to(dt)
            ce = (-(tgt * torch.log_softmax(-Cv, 1)).sum(1))[keep].mean()
            ce.backward()
            if dt == torch.float32: ref = (lv.item(), ce.item(), Dv.grad.float(), Cv.grad.float())
            else:
                rows['L_value'].append(abs(lv.item() - ref[0]) / abs(ref[0]))
                rows['CE (L_dist, L_ACS)'].append(abs(ce.item() - ref[1]) / abs(ref[1]))
                grads['L_value'].append(float((Dv.grad.float() - ref[2]).norm() / ref[2].norm()))
                grads['CE (L_dist, L_ACS)'].append(float((Cv.grad.float() - ref[3]).norm() / ref[3].norm()))
    for k in rows:
        print(f"loss {k} in bf16 vs float32 ({len(pairs)} pairs): relative error of the value {statistics.mean(rows[k]):.2e} "
              f"(max {max(rows[k]):.2e}), of its gradient {statistics.mean(grads[k]):.2e}")


def grads_part(cfg, denet_path=None):
    "Gradient of the pre-training loss in float32 and bf16 against float64, train- and eval-mode BatchNorm."
    from bsdual.denet import DEnet
    from bsdual.train import supervised_loss
    from bsdual.datasets import get_dataset
    from bsdual.data import AugmentedDataset, collate
    torch.manual_seed(0)
    from bsdual.fast import use_fast
    net = use_fast(DEnet(cfg), cfg.fast)                  # the preset's path, as the trainer runs it
    if denet_path: net.load_state_dict(torch.load(denet_path, weights_only=True, map_location='cpu')['model'])
    ds = AugmentedDataset(get_dataset('synthetic', split='pretrain', cfg=cfg), cfg, seed=0)
    def grad(idx, mode, bn_train=True):
        m, b = copy.deepcopy(net).train(), collate([ds[i] for i in idx])
        if mode == 'fp64':
            m = m.double(); b = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in b.items()}
        if not bn_train:
            for x in m.modules():
                if isinstance(x, torch.nn.modules.batchnorm._BatchNorm): x.eval()
        with torch.autocast('cpu', dtype=BF, enabled=mode == 'bf16'):
            loss, _ = supervised_loss(m(b['left'], b['right']), b, cfg, 'denet')
        loss.backward()
        return torch.cat([p.grad.double().flatten() for p in m.parameters()])
    cos = lambda a, b: float(F.cosine_similarity(a, b, 0))
    rel = lambda a, b: float((a - b).norm() / b.norm())
    B = cfg.batch_size
    what = f"DEnet of {denet_path}" if denet_path else 'DEnet at initialisation'
    for bn_train in (True, False):
        ref = grad(range(B), 'fp64', bn_train)
        g32, g16 = grad(range(B), 'fp32', bn_train), grad(range(B), 'bf16', bn_train)
        print(f"gradient of the pre-training loss, {what}, BN {'train (batch statistics)' if bn_train else 'eval (running statistics)'}: "
              f"vs float64, float32 rel. error {rel(g32, ref):.2e} (cos {cos(g32, ref):.4f}), bf16 {rel(g16, ref):.2e} (cos {cos(g16, ref):.4f})")
    other = grad(range(B, 2 * B), 'fp32')
    print(f"  for scale: two different batches' float32 gradients, cos {cos(grad(range(B), 'fp32'), other):.3f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--checkpoint', required=True)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--limit', type=int, default=None, help='first N test pairs [default: all]')
    p.add_argument('--parts', default='parity,candidates,head192,bn,losses,grads')
    p.add_argument('--denet', default=None, help='a trained DEnet checkpoint for `grads` (e.g. runs/demo/runs/pretrain/model.pt)')
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from bsdual.predict import load_checkpoint, build_model
    ck, cfg = load_checkpoint(a.checkpoint)
    model = build_model(ck['kind'], cfg); model.load_state_dict(ck['model']); model.eval()
    from bsdual.fast import use_fast
    use_fast(model, cfg.fast)                             # the preset's path, as the Predictor runs it
    pairs = data(cfg, a.limit)
    print(f"torch {torch.__version__}, {a.threads} threads, checkpoint {a.checkpoint} ({ck['kind']}, preset {cfg.name})")
    parts = a.parts.split(',')
    if 'parity' in parts: part_parity(a.checkpoint, pairs, cfg)
    if 'candidates' in parts: candidates(model, ck['kind'], pairs, cfg)
    if 'head192' in parts: head192()
    if 'bn' in parts: bn_part(model, ck['kind'], pairs, cfg)
    if 'losses' in parts: losses_part(model, ck['kind'], pairs, cfg)
    if 'grads' in parts:
        grads_part(cfg)
        if a.denet: grads_part(cfg, a.denet)


if __name__ == '__main__':
    main()
