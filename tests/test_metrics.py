"Metrics, baselines and 3D reconstruction against hand-computed values (bsdual.metrics, .baselines, .reconstruct)."
import math

import cv2
import numpy as np
import pytest
import torch

from bsdual.metrics import (disparity_metrics, summarize, paired_ttest, scared_depth_protocol, disp_to_depth,
                            format_table, table_columns, colorize_error, ERROR_COLORS)
from bsdual.baselines import sgm, stereo_ucl, baseline
from bsdual.reconstruct import point_cloud, q_matrix, write_ply, read_ply, depth_to_disp


def _example():
    "2x3 image: 5 GT pixels, one hole, one invalid."
    gt = np.array([[10, 10, 20], [20, 30, 0]], np.float32)
    pred = np.array([[10.5, 11.5, 22.5], [26, np.nan, 99]], np.float32)
    return pred, gt, gt > 0


def test_outliers_mae_rmse_by_hand():
    pred, gt, valid = _example()
    m = disparity_metrics(pred, gt, valid)
    assert m['n_px'] == 4 and m['density'] == pytest.approx(80.0)
    assert [m[f'out{t}'] for t in (1, 2, 3, 4, 5)] == pytest.approx([75, 50, 25, 25, 25])
    assert m['mae'] == pytest.approx(10.5 / 4)
    assert m['rmse'] == pytest.approx(math.sqrt((0.25 + 2.25 + 6.25 + 36) / 4))
    assert m['out3_holes'] == pytest.approx(40.0)          # (1 outlier + 1 hole) / 5
    assert m['coverage'] == pytest.approx(5 / 6)


def test_invalid_pixels_never_scored():
    pred, gt, valid = _example()
    pred2 = pred.copy(); pred2[1, 2] = -1000.0              # the invalid pixel changes: nothing else does
    assert disparity_metrics(pred2, gt, valid) == disparity_metrics(pred, gt, valid)


def test_dense_prediction_holes_rule_equal():
    gt = np.arange(1, 13, dtype=np.float32).reshape(3, 4)
    pred = gt + np.array([0.5, 1.5, 3.5, -6.0] * 3, np.float32).reshape(3, 4)
    m = disparity_metrics(pred, gt, np.ones_like(gt, bool))
    assert m['density'] == 100.0 and all(m[f'out{t}'] == m[f'out{t}_holes'] for t in (1, 2, 3, 4, 5))
    assert m['out3'] == pytest.approx(50.0) and m['out5'] == pytest.approx(25.0)


def test_depth_metrics_by_hand():
    g, p, v = np.array([[10.0, 20.0]]), np.array([[12.5, 20.0]]), np.ones((1, 2), bool)
    m = disparity_metrics(p, g, v, f=100, baseline=5)     # depths 50, 25 vs 40, 25
    assert m['depth_mae'] == pytest.approx(5.0) and m['depth_rmse'] == pytest.approx(math.sqrt(50))
    m = disparity_metrics(p, g, v, f=100, baseline=5, doffs=5)
    assert m['depth_mae'] == pytest.approx(abs(500 / 17.5 - 500 / 15) / 2)
    assert np.isnan(disp_to_depth(np.array([0.0, -2.0]), 100, 5)).all()
    # a non-positive prediction has no depth: a hole for the depth numbers only
    m = disparity_metrics(np.array([[0.0, 20.0]]), g, v, f=100, baseline=5)
    assert m['depth_density'] == pytest.approx(50.0) and m['depth_mae'] == pytest.approx(0.0) and m['density'] == 100.0


def test_noc_split():
    pred, gt, valid = _example()
    noc = valid.copy(); noc[1, 0] = False
    m = disparity_metrics(torch.tensor(pred), torch.tensor(gt), torch.tensor(valid), valid_noc=torch.tensor(noc))
    assert m['n_px_noc'] == 3 and m['out3_noc'] == 0.0 and m['out3'] == pytest.approx(25.0)
    assert m['mae_noc'] == pytest.approx(1.5)


def test_shape_mismatch_is_an_error():
    pred, gt, valid = _example()
    with pytest.raises(ValueError, match='shapes differ'):
        disparity_metrics(pred[:, :2], gt, valid)


def test_summarize_and_ttest():
    rows = [{'mae': 1.0, 'name': 'a'}, {'mae': 2.0, 'name': 'b'}, {'mae': 6.0, 'name': 'c'}, {'mae': float('nan'), 'name': 'd'}]
    s = summarize(rows)
    assert s['mae']['mean'] == pytest.approx(3.0) and s['mae']['n'] == 3
    assert s['mae']['std'] == pytest.approx(math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 2))
    t = paired_ttest([2.0, 4.0, 6.0], [1.0, 2.0, 3.0])    # differences 1, 2, 3
    assert t['t'] == pytest.approx(2 * math.sqrt(3)) and t['n'] == 3
    with pytest.raises(ValueError, match='pairs must match'):
        paired_ttest([1.0, 2.0], [1.0])


def test_scared_protocol():
    kept, skipped = scared_depth_protocol([{'name': 'a', 'coverage': 0.05}, {'name': 'b', 'coverage': 0.1}, {'name': 'c', 'coverage': 0.9}])
    assert [r['name'] for r in kept] == ['b', 'c'] and skipped == ['a']


def test_tables_have_the_papers_columns():
    pred, gt, valid = _example()
    s = summarize([disparity_metrics(pred, gt, valid, valid_noc=valid, f=100, baseline=5)])
    assert [t for t, _ in table_columns('kitti2012', s)] == ['3px Out Noc (%)', '3px Out All (%)', '5px Out Noc (%)', '5px Out All (%)', 'Density (%)']
    assert [t for t, _ in table_columns('eth3d', s)][:4] == ['Bad 4.0 (%)', 'Bad 1.0 (%)', 'AvgErr (px)', 'RMSE (px)']
    txt = format_table({'m': s}, 'servct')
    assert 'Depth RMSE Noc (mm)' in txt and 'Disp. RMSE All (px)' in txt and '±' in txt


def test_error_colours_are_discrete():
    c = colorize_error(np.array([[0.2, 0.9, 2.9, 3.0, 100.0]]))
    assert (c[0] == ERROR_COLORS[[0, 1, 3, 4, 6]]).all()


def _plane(h=64, w=128, d=8, seed=0):
    t = cv2.GaussianBlur(np.random.default_rng(seed).random((h, w + 2 * d)).astype(np.float32), (0, 0), 1.0)
    t = cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return t[:, d:d + w], t[:, 2 * d:2 * d + w]


def test_sgm_finds_the_plane():
    L, R = _plane()
    d = sgm(L, R, max_disp=32)
    assert d.dtype == np.float32 and np.isnan(d[:, :32]).all()
    assert np.nanmedian(d) == pytest.approx(8.0, abs=0.25)
    lt = torch.tensor(np.repeat(L[None] / 255.0, 3, 0), dtype=torch.float32)
    rt = torch.tensor(np.repeat(R[None] / 255.0, 3, 0), dtype=torch.float32)
    assert np.array_equal(baseline('sgm', 32)(lt, rt), d, equal_nan=True)


def test_stereo_ucl_signed_with_holes():
    L, R = _plane()
    d = stereo_ucl(L, R)
    assert 0 < np.isfinite(d).mean() < 1 and np.nanmedian(d) == pytest.approx(8.0, abs=0.5)
    assert np.nanmedian(stereo_ucl(R, L)) < 0


def test_baselines_reject_bad_input():
    L, R = _plane()
    with pytest.raises(ValueError, match='differ in size'):
        sgm(L, R[:10])
    with pytest.raises(ValueError, match='unknown baseline'):
        baseline('nope')


def test_q_matches_stereo_rectify_and_plane():
    f, B, cx, cy, w, h = 420.0, 5.5, 80.0, 48.0, 160, 96
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    out = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (w, h), np.eye(3), np.array([[-B], [0.0], [0.0]]), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    assert np.allclose(q_matrix(f, B, cx, cy), out[4])
    d = np.full((h, w), 12.0, np.float32); d[0, 0] = np.nan; d[0, 1] = 0
    xyz, rgb = point_cloud(d, Q=out[4])
    assert len(xyz) == h * w - 2 and np.allclose(xyz[:, 2], f * B / 12, rtol=1e-5)
    assert np.allclose(depth_to_disp(disp_to_depth(d, f, B), f, B)[1:], 12.0)


def test_ply_round_trip(tmp_path):
    xyz = np.array([[0.5, -1.25, 30.0], [1.0, 2.0, 3.0]], np.float32)
    rgb = np.array([[255, 0, 10], [1, 2, 3]], np.uint8)
    p = write_ply(tmp_path / 'c.ply', xyz, rgb)
    lines = p.read_text().splitlines()
    assert lines[:3] == ['ply', 'format ascii 1.0', 'element vertex 2'] and lines[9] == 'end_header'
    x2, c2 = read_ply(p)
    assert np.allclose(x2, xyz) and (c2 == rgb).all()
