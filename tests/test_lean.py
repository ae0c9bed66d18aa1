"Tests of the fast path (bsdual.fast, appendix 90: lean BN+ReLU, recomputation, BN folding) against the plain modules."
import gc

import pytest
import torch

import bsdual.fast as fm
from bsdual.fast import use_fast
from bsdual.features import conv_bn
from bsdual.config import load_preset
from bsdual.confnet import Branch
from bsdual.denet import DEnet
from bsdual.precision import resolve_precision


@pytest.fixture(autouse=True)
def lean_everywhere():
    "The micro/tiny presets' activations are below the lean threshold: make every layer lean here."
    with fm.lean_bn(True, min_numel=0):
        yield


def _pair(cfg, B=2, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g, dtype=dtype),
            torch.rand(B, 3, cfg.crop_h, cfg.crop_w, generator=g, dtype=dtype))


def _loss(heads):
    "A loss that reaches every output of every head, with non-uniform weights."
    total = 0
    for i, h in enumerate(heads):
        for k, v in h.items():
            w = torch.linspace(-1, 1, v.shape[-1], dtype=v.dtype)
            total = total + (i + 1) * (v * w).mean()
    return total


def _grads_and_stats(model, l, r, lean: bool):
    model.zero_grad(set_to_none=True)
    with fm.lean_bn(lean):
        heads = model(l, r)
        _loss(heads).backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return heads, grads, {n: b.clone() for n, b in model.named_buffers()}


@pytest.mark.parametrize('recompute', [False, True])
def test_lean_training_matches_plain_pytorch(recompute):
    cfg = load_preset('micro', recompute_features=recompute)
    torch.manual_seed(0)
    lean_m = use_fast(Branch(cfg).double().train())
    plain_m = Branch(cfg).double().train()                       # the plain modules of lessons 03-06
    plain_m.load_state_dict(lean_m.state_dict())
    l, r = _pair(cfg)
    h1, g1, b1 = _grads_and_stats(lean_m, l, r, True)
    h2, g2, b2 = _grads_and_stats(plain_m, l, r, True)
    for a, b in zip(h1, h2):
        for k in a:
            assert torch.allclose(a[k], b[k], rtol=1e-10, atol=1e-12), k
    assert g1.keys() == g2.keys() and len(g1) == len(list(lean_m.parameters()))
    for n in g1:
        assert torch.allclose(g1[n], g2[n], rtol=1e-7, atol=1e-10), n
    for n in b1:                                   # running statistics and batch counters: updated once
        assert torch.allclose(b1[n].double(), b2[n].double(), rtol=1e-12, atol=1e-14), n


def test_recompute_features_gives_the_same_numbers():
    torch.manual_seed(0)
    a = use_fast(DEnet(load_preset('micro', recompute_features=False)).double().train())
    b = use_fast(DEnet(load_preset('micro', recompute_features=True)).double().train())
    b.load_state_dict(a.state_dict())
    l, r = _pair(a.cfg)
    ha, ga, sa = _grads_and_stats(a, l, r, True)
    hb, gb, sb = _grads_and_stats(b, l, r, True)
    assert all(torch.equal(x['D'], y['D']) for x, y in zip(ha, hb))
    for n in ga: assert torch.allclose(ga[n], gb[n], rtol=1e-12, atol=1e-14), n
    for n in sa: assert torch.equal(sa[n], sb[n]), n          # no double update in the recomputation


def test_retain_graph_and_repeated_grads():
    "Several autograd.grad calls on one graph (as the gradient-routing tests do) see the same recomputed values."
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = use_fast(Branch(cfg).double().train())
    l, r = _pair(cfg)
    heads = m(l, r)
    loss = _loss(heads)
    ps = list(m.denet.parameters())
    g1 = torch.autograd.grad(loss, ps, retain_graph=True)
    g2 = torch.autograd.grad(loss, ps, retain_graph=True)
    g3 = torch.autograd.grad(loss, ps)
    for a, b, c in zip(g1, g2, g3):
        assert torch.equal(a, b) and torch.equal(a, c)


def test_no_recipe_outlives_its_graph():
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = use_fast(Branch(cfg).train())
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    l, r = _pair(cfg, dtype=torch.float32)
    for _ in range(3):
        opt.zero_grad()
        heads = m(l, r)
        assert len(fm._RECIPES) == 0                  # every lean output died after the forward
        _loss(heads).backward(); opt.step()
        del heads
    heads = m(l, r)                                   # a graph dropped without backward frees them too
    del heads; gc.collect()
    assert len(fm._RECIPES) == 0


def test_training_memory_does_not_grow():
    "The reverted first attempt leaked 25-50 MB per step; 20 micro steps must stay flat."
    def rss():
        with open('/proc/self/statm') as f: return int(f.read().split()[1]) * 4096 / 2**20
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = use_fast(Branch(cfg).train())
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    l, r = _pair(cfg, B=4, dtype=torch.float32)
    def step():
        opt.zero_grad(); _loss(m(l, r)).backward(); opt.step()
    for _ in range(5): step()
    gc.collect(); before = rss()
    for _ in range(20): step()
    gc.collect()
    assert rss() - before < 64, (before, rss())


def test_eval_folding_matches_unfolded():
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = use_fast(Branch(cfg).double())
    l, r = _pair(cfg)
    m.train()
    with torch.no_grad(): m(l, r)                      # non-trivial running statistics
    m.eval()
    with torch.no_grad():
        folded = m(l, r)[-1]
        with fm.lean_bn(False): unfolded = m(l, r)[-1]
        plain = use_fast(m, False)(l, r)[-1]           # the plain modules
    for k in ('C', 'P', 'D', 'K'):
        assert torch.allclose(folded[k], unfolded[k], rtol=1e-9, atol=1e-10), k
    for k in ('C', 'P', 'D', 'K'):
        assert torch.allclose(folded[k], plain[k], rtol=1e-9, atol=1e-10), k


def test_inplace_change_after_forward_is_an_error():
    cb = use_fast(conv_bn(3, 4))
    x = torch.randn(2, 3, 8, 8, requires_grad=True)
    with fm.recompute_activations():
        h = cb[0](x)
        y = fm.bn_act(h, cb[1])
        z = (y * y).sum()
    with torch.no_grad(): h.add_(1)
    with pytest.raises(RuntimeError, match='modified in place'):
        z.backward()


def test_eval_folding_float32_paper_layout():
    "Folded BN in float32 with channels_last volumes (the inference path) agrees with unfolded BN."
    cfg = load_preset('tiny')
    torch.manual_seed(0)
    m = use_fast(DEnet(cfg))
    l, r = _pair(cfg, B=1, dtype=torch.float32)
    m.train()
    with torch.no_grad(): m(l, r)
    m.eval()
    with torch.no_grad():
        folded = m(l, r)[-1]
        plain = use_fast(m, False)(l, r)[-1]
    assert (folded['D'] - plain['D']).abs().max() < 1e-3
    assert torch.allclose(folded['P'], plain['P'], atol=1e-5)


def test_small_activations_take_the_plain_path():
    with fm.lean_bn(True, min_numel=1 << 18):
        cb = use_fast(conv_bn(3, 4))
        y = cb(torch.randn(1, 3, 8, 8, requires_grad=True))
        assert y not in fm._RECIPES
        y = cb(torch.randn(1, 3, 256, 256, requires_grad=True))
        assert y in fm._RECIPES


def test_unused_graph_leaves_nothing_alive():
    "An unlabelled step uses K detached: its never-backpropagated Confnet graphs must be freed."
    cfg = load_preset('micro')
    br = use_fast(Branch(cfg).train())
    def alive():
        gc.collect()
        return sum(1 for o in gc.get_objects() if torch.is_tensor(o))
    for lean in (True, False):
        with fm.lean_bn(lean, 0):
            counts = []
            for _ in range(4):
                hs = br(torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64))
                hs[-1]['D'].mean().backward()                 # K of every head: never backpropagated
                del hs
                counts.append(alive())
            assert counts[-1] == counts[1], (lean, counts)


@pytest.mark.parametrize('precision', ['fp32', 'bf16'])
@pytest.mark.parametrize('recompute', [False, True])
def test_lean_training_is_bit_identical_to_plain_at_each_precision(recompute, precision):
    """At float32 and under bsdual's bfloat16 autocast (emulated where the CPU lacks it; with lesson 91's
    float32 route for the shallow 3D convolutions that oneDNN gets wrong on some CPUs) the lean layers
    call BatchNorm's own kernels and recompute its output with the same arithmetic and one rounding:
    outputs, every gradient and the running statistics equal plain PyTorch's, bit for bit. No
    tolerance: the two paths run the same operators in the same order."""
    cfg = load_preset('micro', recompute_features=recompute)
    torch.manual_seed(0)
    lean_m = use_fast(Branch(cfg).train())
    plain_m = use_fast(Branch(cfg).train())             # lean_bn(False) below: BatchNorm's own forward
    plain_m.load_state_dict(lean_m.state_dict())
    l, r = _pair(cfg, dtype=torch.float32)
    with resolve_precision(precision, 'cpu', emulate=True).autocast():
        h1, g1, b1 = _grads_and_stats(lean_m, l, r, True)
        h2, g2, b2 = _grads_and_stats(plain_m, l, r, False)
    assert h1[0]['D'].dtype == torch.float32                        # the heads run in float32 (lesson 91)
    for a, b in zip(h1, h2):
        for k in a: assert torch.equal(a[k], b[k]), k
    assert g1.keys() == g2.keys() and len(g1) == len(list(lean_m.parameters()))
    for n in g1: assert torch.equal(g1[n], g2[n]), n
    for n in b1: assert torch.equal(b1[n], b2[n]), n


def test_fused_bf16_inference_matches_unfused():
    "bf16 inference on a CPU: conv (+ skip) + ReLU as one oneDNN call rounds once instead of three times."
    if fm._POINTWISE is None:
        why = ('this torch build has no oneDNN' if not torch.backends.mkldnn.is_available() else
               "oneDNN's bfloat16 convolutions need AVX512BW/VL/DQ or AVX-NE-CONVERT, which this CPU "
               'lacks (torch.ops.mkldnn._is_mkldnn_bf16_supported() is False)')
        pytest.skip(why)
    cfg = load_preset('micro')
    torch.manual_seed(0)
    m = use_fast(Branch(cfg).train())
    l, r = _pair(cfg, dtype=torch.float32)
    with torch.no_grad(): m(l, r)                                    # non-trivial running statistics
    m.eval()
    with torch.no_grad():
        ref = m(l, r)[-1]
        with torch.autocast('cpu', dtype=torch.bfloat16):
            fused = m(l, r)[-1]
            pw, fm._POINTWISE = fm._POINTWISE, None
            try: unfused = m(l, r)[-1]
            finally: fm._POINTWISE = pw
    d_fused, d_unfused = (fused['D'] - ref['D']).abs().mean(), (unfused['D'] - ref['D']).abs().mean()
    assert not torch.equal(fused['D'], unfused['D'])                 # the fused path did run
    assert d_fused < 0.05 and d_unfused < 0.05                       # untrained micro model, S = 16: seen ~0.02 px
    assert (fused['K'].float() - ref['K']).abs().mean() < 0.01


def test_plain_modules_under_bf16_autocast_stay_close_to_the_fast_path():
    "The plain lesson modules under bfloat16 autocast: float32 heads (keep_float32), D close to the fast path's."
    cfg = load_preset('micro')
    torch.manual_seed(0)
    plain_m = Branch(cfg).train()
    fast_m = use_fast(Branch(cfg).train())
    fast_m.load_state_dict(plain_m.state_dict())
    l, r = _pair(cfg, dtype=torch.float32)
    with resolve_precision('bf16', 'cpu', emulate=True).autocast():
        h1, g1, _ = _grads_and_stats(fast_m, l, r, True)
        h2, g2, _ = _grads_and_stats(plain_m, l, r, True)
    assert h2[0]['D'].dtype == h2[0]['P'].dtype == torch.float32
    # bf16 round-off, S = 16. The plain path rounds Eq. 2 (lesson 04's loop) and the upsampling
    # (F.interpolate) otherwise than the fast one (matrix products), so the two may lie as far apart
    # as bfloat16 moves the fast path from float32, not further (seen: 0.28 px apart, 1.0 px)
    with torch.no_grad(): d32 = fast_m(l, r)[-1]['D']                  # float32, the same weights
    bf16_noise = (h1[-1]['D'] - d32).abs().max()
    assert (h1[-1]['D'] - h2[-1]['D']).abs().max() < max(0.05, bf16_noise)
    assert g1.keys() == g2.keys()
