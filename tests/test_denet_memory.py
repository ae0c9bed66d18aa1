"""The memory-saving training path of DEnet/Confnet (BN+ReLU recomputed in backward, fused head, recomputed
C_feat) against a plain-autograd reference written here with the pre-optimisation arithmetic."""
import pytest, torch
import torch.nn.functional as F
from bsdual.config import load_preset
from bsdual.confnet import Branch
from bsdual.cost_volume import feature_volume
from bsdual.denet import upsample_cost, disparity_probability, disparity_regression
from bsdual.features import conv_bn, bn_act, recompute_scope


def seq(m, x):
    "nn.Sequential semantics (conv, BN, ReLU modules called one after another), whatever m's class."
    for c in m: x = c(x)
    return x

def ref_res2d(b, x): return F.relu(seq(b.body[1], seq(b.body[0], x)) + (x if isinstance(b.short, torch.nn.Identity) else seq(b.short, x)))
def ref_res3d(b, x): return F.relu(seq(b.body[1], seq(b.body[0], x)) + x)

def ref_unet(u, x):
    y = seq(u.enc1[1], seq(u.enc1[0], x))
    z = seq(u.enc2[1], seq(u.enc2[0], y))
    z = u.att(z)
    y = F.relu(seq(u.dec2, z) + y)
    x = F.relu(seq(u.dec1, y) + x)
    return seq(u.out, x)

def ref_branch(m, left, right):
    "Branch.forward as it was before the memory work: every module through plain autograd."
    d = m.denet
    x = torch.cat([left, right], 0).contiguous(memory_format=torch.channels_last)
    fe = d.features
    x = seq(fe.stem, x)
    outs = []
    for i, st in enumerate(fe.stages):
        for b in st: x = ref_res2d(b, x)
        if i >= 1: outs.append(x)
    f = torch.cat(outs, 1)
    g = d.compress.net[1](seq(d.compress.net[0], f))
    B = left.shape[0]
    v = feature_volume(f[:B], f[B:], g[:B], g[B:], d.S // 4, d.cfg.groups).contiguous(memory_format=torch.channels_last_3d)
    x = ref_res3d(d.dres1, seq(d.dres0[1], seq(d.dres0[0], v)))
    costs = [d.heads[0].net[1](seq(d.heads[0].net[0], x))]
    for i, u in enumerate(d.unets):
        x = ref_unet(u, x)
        costs.append(d.heads[i + 1].net[1](seq(d.heads[i + 1].net[0], x)))
    H, W = left.shape[-2:]
    heads = []
    for c in costs:
        C = upsample_cost(c, d.S, H, W); P = disparity_probability(C)
        heads.append({'C': C, 'P': P, 'D': disparity_regression(P)})
    for h in heads[1:]:
        cn = m.confnet.net
        h['K'] = torch.sigmoid(cn[3](cn[2](cn[1](cn[0](h['C'].detach()))))).squeeze(1)
    return heads


def run(preset, ref):
    cfg = load_preset(preset)
    torch.manual_seed(0)
    m = Branch(cfg).train()
    g = torch.Generator().manual_seed(1)
    B, H, W = cfg.batch_size, cfg.crop_h, cfg.crop_w
    l, r = torch.rand(B, 3, H, W, generator=g), torch.rand(B, 3, H, W, generator=g)
    heads = ref_branch(m, l, r) if ref else m(l, r)
    g2 = torch.Generator().manual_seed(2)
    loss = sum((h[k] * torch.randn(h[k].shape, generator=g2)).sum() for h in heads for k in sorted(h))
    loss.backward()
    return ([{k: v.detach() for k, v in h.items()} for h in heads],
            {n: p.grad for n, p in m.named_parameters()}, m.state_dict())


@pytest.mark.parametrize('preset', ['micro', 'tiny'])
def test_memory_saving_path_equals_plain_autograd(preset):
    new_h, new_g, new_s = run(preset, ref=False)
    ref_h, ref_g, ref_s = run(preset, ref=True)
    assert len(new_h) == len(ref_h) == 4
    for a, b in zip(new_h, ref_h):                     # forward: the same kernels, bit for bit
        assert a.keys() == b.keys()
        for k in a: assert torch.equal(a[k], b[k]), k
    assert new_s.keys() == ref_s.keys()                 # BN running statistics updated once, identically
    for k in new_s: assert torch.equal(new_s[k], ref_s[k]), k
    for n in ref_g:                                     # backward: equal up to float32 round-off
        a, b = new_g[n], ref_g[n]
        assert a is not None and b is not None, n
        tol = 1e-4 * b.abs().max().item() + 1e-12
        assert (a - b).abs().max().item() <= tol, (n, (a - b).abs().max().item(), tol)


def test_bn_act_stores_less_and_matches():
    torch.manual_seed(0)
    m = torch.nn.Sequential(conv_bn(4, 8), conv_bn(8, 8)).train()
    x = torch.randn(2, 4, 16, 16, requires_grad=True)
    saved = []
    def count(fn):
        saved.clear()
        def pack(t):
            if isinstance(t, torch.Tensor) and t.numel() >= 2 * 8 * 16 * 16: saved.append(t.numel())
            return t
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t): out = fn()
        return out, len(saved)
    ref, n_ref = count(lambda: seq(m[1], seq(m[0], x)))
    g_ref = torch.autograd.grad(ref.square().sum(), [x] + list(m.parameters()))
    import bsdual.features as bf
    orig = bf._pack                                      # count what the recompute scope lets through
    try:
        bf._pack = lambda t: (lambda p: (saved.append(p.numel()) if isinstance(p, torch.Tensor) and p.numel() >= 2 * 8 * 16 * 16 else None, p)[1])(orig(t))
        saved.clear()
        with recompute_scope(): out = m(x)
        n_new = len(saved)
    finally:
        bf._pack = orig
    assert torch.equal(out, ref)
    assert n_new < n_ref, (n_new, n_ref)                 # y stored, ReLU(BN(y)) recomputed
    g_new = torch.autograd.grad(out.square().sum(), [x] + list(m.parameters()))
    for a, b in zip(g_new, g_ref): assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)


def test_bn_act_eval_and_no_grad_are_plain():
    torch.manual_seed(0)
    cb = conv_bn(3, 5).eval()
    x = torch.randn(1, 3, 8, 8)
    assert torch.equal(cb(x), seq(cb, x))
    cb.train()
    with torch.no_grad():
        n0 = int(cb[1].num_batches_tracked)
        cb(x)
        assert int(cb[1].num_batches_tracked) == n0 + 1  # running statistics still updated once
