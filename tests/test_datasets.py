"""bsdual.datasets: file formats (checked against hand-made bytes and OpenCV), loaders on trees written in
the real on-disk formats, and one clear error per kind of bad input."""
import json, shutil, struct, warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import torch

from bsdual.datasets import (DATASET_NAMES, DatasetError, ETH3D, KITTI2012, Middlebury, SCARED, SERVCT, SERVCT_COLOURS, SceneFlow,
                             depth_to_disparity, example_eth3d, example_kitti2012, example_middlebury, example_scared,
                             example_sceneflow, example_servct, get_dataset, image_to_tensor, q_matrix, read_calib_txt,
                             read_filestorage, read_image, read_kitti_calib, read_kitti_disp, read_pfm, read_png16,
                             read_scared_calib, read_scared_depth, stereo_rectify, warp_by_disp, write_example_tree,
                             write_filestorage, write_kitti_disp, write_pfm, write_png16, write_scared_depth)


def err(f, *a, **kw) -> str:
    with pytest.raises(DatasetError) as e: f(*a, **kw)
    return str(e.value)


def check_sample(s, labelled=True):
    "The data contract, for any sample."
    H, W = s['left'].shape[1:]
    assert s['left'].dtype == s['right'].dtype == torch.float32 and s['left'].shape == s['right'].shape == (3, H, W)
    assert 0 <= s['left'].min() and s['left'].max() <= 1 and isinstance(s['name'], str)
    for k in ('f', 'baseline', 'doffs'):
        if k in s: assert isinstance(s[k], float)
    if 'Q' in s: assert s['Q'].dtype == torch.float64 and s['Q'].shape == (4, 4)
    if not labelled:
        assert not {'disp', 'valid', 'valid_noc', 'disp_right', 'valid_right'} & set(s)
        return
    for d, v in (('disp', 'valid'), ('disp_right', 'valid_right')):
        if d not in s: continue
        assert s[d].dtype == torch.float32 and s[v].dtype == torch.bool and s[d].shape == s[v].shape == (H, W)
        assert torch.isfinite(s[d]).all() and (s[d][~s[v]] == 0).all() and (s[d][s[v]] > 0).all()
    if 'valid_noc' in s: assert not (s['valid_noc'] & ~s['valid']).any()


# ---------------------------------------------------------------- PFM
@pytest.mark.parametrize('order,scale', [('<', b'-1.0'), ('>', b'1.0')])
def test_read_pfm_handmade_bytes_both_orders(tmp_path, order, scale):
    top_down = np.array([[1.5, 2, 3], [4, np.inf, -6]], np.float32)
    raw = b'Pf\n3 2\n' + scale + b'\n' + struct.pack(f'{order}6f', *top_down[::-1].ravel())   # bottom row first
    (tmp_path/'a.pfm').write_bytes(raw)
    a = read_pfm(tmp_path/'a.pfm')
    assert a.dtype == np.float32 and np.array_equal(a, top_down)
    rgb = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)
    (tmp_path/'c.pfm').write_bytes(b'PF\n2 2\n' + scale + b'\n' + struct.pack(f'{order}12f', *rgb[::-1].ravel()))
    assert np.array_equal(read_pfm(tmp_path/'c.pfm'), rgb)


@pytest.mark.parametrize('little', [True, False])
def test_write_pfm_header_and_opencv(tmp_path, little):
    a = np.random.default_rng(0).random((5, 7)).astype(np.float32); a[0, 0] = np.inf
    p = write_pfm(tmp_path/'w.pfm', a, little_endian=little)
    assert p.read_bytes().startswith(b'Pf\n7 5\n' + (b'-1.0\n' if little else b'1.0\n'))
    assert np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), a)          # OpenCV agrees (rows, byte order)
    assert np.array_equal(read_pfm(p), a)
    a3 = np.random.default_rng(1).random((3, 4, 3)).astype(np.float32)
    assert np.array_equal(read_pfm(write_pfm(tmp_path/'w3.pfm', a3, little)), a3)


def test_read_pfm_from_opencv(tmp_path):
    a = np.random.default_rng(2).random((6, 9)).astype(np.float32)
    cv2.imwrite(str(tmp_path/'cv.pfm'), a)
    assert np.array_equal(read_pfm(tmp_path/'cv.pfm'), a)


def test_pfm_corrupt(tmp_path):
    (tmp_path/'magic.pfm').write_bytes(b'P5\n3 2\n255\n' + bytes(6))
    assert 'magic.pfm' in err(read_pfm, tmp_path/'magic.pfm') and 'bad PFM header' in err(read_pfm, tmp_path/'magic.pfm')
    (tmp_path/'dims.pfm').write_bytes(b'Pf\nx 2\n-1.0\n' + bytes(24))
    assert 'not numbers' in err(read_pfm, tmp_path/'dims.pfm')
    (tmp_path/'zero.pfm').write_bytes(b'Pf\n3 2\n0\n' + bytes(24))
    assert 'scale 0' in err(read_pfm, tmp_path/'zero.pfm')
    (tmp_path/'trunc.pfm').write_bytes(b'PF\n3 2\n-1.0\n' + bytes(70))
    m = err(read_pfm, tmp_path/'trunc.pfm'); assert 'truncated' in m and 'expected 72' in m
    assert 'not found' in err(read_pfm, tmp_path/'missing.pfm')
    assert 'shape' in err(write_pfm, tmp_path/'x.pfm', np.zeros((2, 2, 2)))


# ---------------------------------------------------------------- PNG
def test_kitti_disp_round_trip_and_raw_format(tmp_path):
    rng = np.random.default_rng(0)
    d = (rng.random((20, 30)) * 250).astype(np.float32)
    valid = rng.random((20, 30)) < 0.6
    d[0, 0], d[0, 1] = np.nan, np.inf
    write_kitti_disp(tmp_path/'k.png', d, valid)
    raw = cv2.imread(str(tmp_path/'k.png'), cv2.IMREAD_UNCHANGED)
    ok = valid & np.isfinite(d) & (d > 0)
    assert raw.dtype == np.uint16 and raw.ndim == 2
    assert np.array_equal(raw[ok], np.round(d[ok] * 256).astype(np.uint16)) and (raw[~ok] == 0).all()   # value = 256 d
    dd, vv = read_kitti_disp(tmp_path/'k.png')
    assert np.array_equal(vv, ok) and np.abs(dd - d)[ok].max() <= 1 / 512 + 1e-6
    assert 'exceeds' in err(write_kitti_disp, tmp_path/'big.png', np.full((2, 2), 300.0))


def test_png16_scale(tmp_path):
    z = np.array([[10.0, 123.456], [0, 255.9]])
    write_png16(tmp_path/'z.png', z, 256)
    raw = cv2.imread(str(tmp_path/'z.png'), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 2560 and raw[1, 0] == 0
    assert np.allclose(read_png16(tmp_path/'z.png', 256), z, atol=1 / 512)
    cv2.imwrite(str(tmp_path/'rgb16.png'), np.zeros((2, 2, 3), np.uint16))
    assert 'single-channel 16-bit' in err(read_png16, tmp_path/'rgb16.png')


def test_read_image_depths_and_channels(tmp_path):
    rng = np.random.default_rng(0)
    bgr8 = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path/'a.png'), bgr8)
    x = read_image(tmp_path/'a.png')
    assert x.shape == (3, 6, 8) and x.dtype == torch.float32
    assert torch.allclose(x, torch.from_numpy(bgr8[..., ::-1].transpose(2, 0, 1).astype(np.float32) / 255))
    g16 = rng.integers(0, 65536, (6, 8), dtype=np.uint16); cv2.imwrite(str(tmp_path/'g16.png'), g16)
    g = read_image(tmp_path/'g16.png')
    assert g.shape == (3, 6, 8) and torch.allclose(g[1], torch.from_numpy(g16 / 65535).float()) and torch.equal(g[0], g[2])
    cv2.imwrite(str(tmp_path/'a.jpg'), bgr8); assert read_image(tmp_path/'a.jpg').shape == (3, 6, 8)
    cv2.imwrite(str(tmp_path/'rgba.png'), np.dstack([bgr8, np.zeros((6, 8), np.uint8)]))
    assert torch.equal(read_image(tmp_path/'rgba.png'), x)                      # alpha dropped, not used as a colour
    assert 'channels' in err(image_to_tensor, np.zeros((4, 4, 2), np.uint8), 'two.png')
    assert '8- or 16-bit' in err(image_to_tensor, np.zeros((4, 4, 3), np.float32), 'f.tiff')


def test_corrupt_png(tmp_path):
    cv2.imwrite(str(tmp_path/'a.png'), np.random.default_rng(0).integers(0, 256, (40, 40, 3), dtype=np.uint8))
    b = (tmp_path/'a.png').read_bytes()
    (tmp_path/'cut.png').write_bytes(b[:len(b) // 3])
    m = err(read_image, tmp_path/'cut.png'); assert 'cut.png' in m and 'cannot decode' in m
    (tmp_path/'junk.png').write_bytes(b'not a png at all')
    assert 'junk.png' in err(read_kitti_disp, tmp_path/'junk.png')
    assert 'not found' in err(read_image, tmp_path/'none.png')


# ---------------------------------------------------------------- calibration files
def test_filestorage_yaml_header_and_keys(tmp_path):
    K = np.array([[1000.0, 0, 640], [0, 1000, 512], [0, 0, 1]])
    p = write_filestorage(tmp_path/'endoscope_calibration.yaml', {'M1': K, 'D1': np.zeros((1, 5)), 'K2': K, 'D2': np.zeros((1, 5)),
                                                                  'R': np.eye(3), 'T': np.array([[-4.2], [0], [0]])})
    assert p.read_text().splitlines()[0] == '%YAML:1.0'
    c = read_scared_calib(p)
    assert np.array_equal(c['K1'], K) and np.array_equal(c['K2'], K) and c['T'].shape == (3, 1) and c['T'][0, 0] == -4.2
    p.write_text(p.read_text().replace('\nR:', '\nRR:'))
    m = err(read_scared_calib, p); assert 'endoscope_calibration.yaml' in m and "'R'" in m
    (tmp_path/'bad.yaml').write_text('%YAML:1.0\nM1: [1, 2\n')
    assert 'bad.yaml' in err(read_filestorage, tmp_path/'bad.yaml')


def test_filestorage_yaml_handwritten_old_style(tmp_path):
    "A file as older OpenCV wrote it (no '---' line), parsed with cv2.FileStorage."
    (tmp_path/'c.yaml').write_text('%YAML:1.0\nR: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n'
                                   'T: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ -5., 0., 0. ]\n')
    c = read_filestorage(tmp_path/'c.yaml', ['R', 'T'])
    assert np.array_equal(c['R'], np.eye(3)) and c['T'].ravel().tolist() == [-5, 0, 0]


def test_filestorage_json(tmp_path):
    P1 = np.arange(12.0).reshape(3, 4)
    write_filestorage(tmp_path/'001.json', {'P1': P1, 'Q': np.eye(4)})
    assert json.loads((tmp_path/'001.json').read_text())['P1']['type_id'] == 'opencv-matrix'
    c = read_filestorage(tmp_path/'001.json', ['P1', 'Q'])
    assert np.array_equal(c['P1'], P1)
    assert "'P2'" in err(read_filestorage, tmp_path/'001.json', ['P1', 'P2'])
    (tmp_path/'l.json').write_text(json.dumps({'P1': P1.tolist(), 'f': 3}))
    c = read_filestorage(tmp_path/'l.json'); assert np.array_equal(c['P1'], P1) and c['f'] == 3.0


def test_calib_txt_and_kitti_calib(tmp_path):
    (tmp_path/'calib.txt').write_text('cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\ncam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n'
                                      'doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\nisint=0\nvmin=31\nvmax=257\ndyavg=0.918\ndymax=1.516\n')
    c = read_calib_txt(tmp_path/'calib.txt')
    assert c['cam0'].shape == (3, 3) and c['cam0'][0, 0] == 3997.684 and c['doffs'] == 131.111 and c['ndisp'] == 280
    (tmp_path/'nob.txt').write_text('cam0=[1 0 0; 0 1 0; 0 0 1]\n')
    assert "'baseline'" in err(read_calib_txt, tmp_path/'nob.txt')
    (tmp_path/'k.txt').write_text(''.join(f'P{i}: ' + ' '.join(['1.0'] * 12) + '\n' for i in range(3)))
    assert "'P3'" in err(read_kitti_calib, tmp_path/'k.txt')


def test_q_matrix_depth():
    Q = q_matrix(700.0, 300, 200, 120.0, 4.0)
    X = cv2.reprojectImageTo3D(np.full((3, 3), 10, np.float32), Q.astype(np.float32))
    assert np.allclose(X[..., 2], 700 * 120 / (10 + 4))


# ---------------------------------------------------------------- SCARED
def test_scared_depth_tiff(tmp_path):
    xyz = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32) + 1
    xyz[0, 0] = np.nan; xyz[1, 1, 2] = 0
    write_scared_depth(tmp_path/'left_depth_map.tiff', xyz)
    t = tifffile.imread(str(tmp_path/'left_depth_map.tiff'))
    assert t.dtype == np.float32 and t.shape == (4, 5, 3)
    c = cv2.imread(str(tmp_path/'left_depth_map.tiff'), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(c[2, 2], xyz[2, 2, ::-1])                                # OpenCV reverses: Z, Y, X
    r = read_scared_depth(tmp_path/'left_depth_map.tiff')
    assert np.array_equal(r[2, 2], xyz[2, 2]) and np.isnan(r[0, 0]).all() and np.isnan(r[1, 1]).all()
    tifffile.imwrite(str(tmp_path/'one.tiff'), np.ones((4, 5), np.float32))
    assert 'H x W x 3' in err(read_scared_depth, tmp_path/'one.tiff')
    (tmp_path/'junk.tiff').write_bytes(b'II*\x00garbage')
    assert 'junk.tiff' in err(read_scared_depth, tmp_path/'junk.tiff')


def plane_depth(K_or_P, R1, normal, Z0, shape):
    "Depth Z' of the plane n.X = Z0 along each rectified pixel's ray (rays from P1, rotated back by R1)."
    h, w = shape
    yy, xx = np.mgrid[:h, :w]
    rays = np.stack([xx, yy, np.ones_like(xx)], -1).astype(float) @ np.linalg.inv(K_or_P[:, :3]).T   # z' = 1
    return Z0 / ((rays @ R1) @ normal)


def test_scared_identity_plane_gives_fB_over_Z(tmp_path):
    sc = example_scared(tmp_path, subjects=(1,), keyframes=1, height=64, width=96, f=90.0, baseline=4.5, Z0=45.0)
    s = SCARED(tmp_path, subjects=(1,))[0]
    check_sample(s)
    assert s['name'] == 'dataset_1/keyframe_1' and s['left'].shape == (3, 64, 96)
    assert abs(s['f'] - 90) < 1e-9 and abs(s['baseline'] - 4.5) < 1e-9 and s['doffs'] == 0
    Z = plane_depth(sc['K1'], np.eye(3), sc['normal'], 45.0, (64, 96))
    v = s['valid'].numpy()
    assert v.mean() > 0.95 and np.abs(s['disp'].numpy() - 90 * 4.5 / Z)[v].max() < 1e-3
    assert not v[:8, :12].any() and not v[-8:, -12:].any()                       # NaN and z == 0 are unknown
    # right-view GT: the same points splatted at their right-image position, consistent with the left view
    dr, vr = s['disp_right'].numpy(), s['valid_right'].numpy()
    yy, xx = np.nonzero(vr)
    xl = np.round(xx + dr[yy, xx]).astype(int); inb = xl < 96
    assert vr.mean() > 0.8 and np.abs(s['disp'].numpy()[yy[inb], xl[inb]] - dr[yy, xx][inb])[v[yy[inb], xl[inb]]].max() < 0.1
    # Q reprojects the disparity to the plane's depth
    X = cv2.reprojectImageTo3D(s['disp'].numpy(), s['Q'].numpy())
    assert np.allclose(X[..., 2][v], Z[v], rtol=1e-4)


def test_scared_distorted_rotated_rig(tmp_path):
    sc = example_scared(tmp_path, subjects=(2,), keyframes=1, distortion=0.1, rotation=0.03, seed=5)
    s = SCARED(tmp_path, subjects=[2])[0]
    check_sample(s)
    rect = stereo_rectify(read_scared_calib(tmp_path/'dataset_2/keyframe_1/endoscope_calibration.yaml'), (128, 96))
    assert np.abs(rect['R1'] - np.eye(3)).max() > 5e-3 and s['f'] == rect['f']
    v, d = s['valid'].numpy(), s['disp'].numpy()
    Zr = plane_depth(rect['P1'], rect['R1'], sc['normal'], sc['Z0'], (96, 128))
    assert v.mean() > 0.6 and np.abs(d - s['f'] * s['baseline'] / Zr)[v].max() < 0.25
    L, R = s['left'].permute(1, 2, 0).numpy(), s['right'].permute(1, 2, 0).numpy()
    inside = v & (warp_by_disp(np.ones_like(R), d)[..., 0] > 0.999)
    e_gt, e_0 = np.abs(warp_by_disp(R, d) - L)[inside].mean(), np.abs(R - L)[inside].mean()
    assert e_gt < 0.02 and e_0 > 4 * e_gt                                          # rectification and GT agree
    dense = SCARED(tmp_path, subjects=[2], gt='remap')[0]
    check_sample(dense)
    vd = dense['valid'].numpy()
    assert vd.mean() > v.mean() and np.abs(dense['disp'].numpy() - s['f'] * s['baseline'] / Zr)[vd].max() < 0.25


def test_depth_to_disparity_nearest_wins():
    K = np.array([[100.0, 0, 24], [0, 100, 8], [0, 0, 1]])
    P1 = np.c_[K, np.zeros(3)]; P2 = P1.copy(); P2[0, 3] = -500
    pts = np.array([[[0.0, 0, 50], [0.0, 0, 25]]])                                 # two points on one ray: the near one wins
    dl, dr = depth_to_disparity(pts, np.eye(3), P1, P2, (16, 32))
    assert dl[8, 24] == 20 and np.isnan(dl).sum() == 16 * 32 - 1 
    assert dr[8, 24 - 20] == 20 and dr[8, 24 - 10] == 10 and np.isnan(dr).sum() == 16 * 32 - 2   # both are seen by the right camera


def test_scared_video_frames(tmp_path):
    example_scared(tmp_path, subjects=(1, 6), keyframes=2, video_frames=5, distortion=0.05, rotation=0.01)
    mp4 = tmp_path/'dataset_6/keyframe_2/data/rgb.mp4'
    cap = cv2.VideoCapture(str(mp4)); ok, fr = cap.read(); cap.release()
    assert ok and fr.shape == (192, 128, 3)                                        # left stacked over right
    v = SCARED(tmp_path, labelled=False, subjects=(1, 6), frames_per_subject=3)
    assert len(v) == 6 and v.names[:3] == ['dataset_1/keyframe_1/frame_000000', 'dataset_1/keyframe_1/frame_000004', 'dataset_1/keyframe_2/frame_000004']
    last, first = v[2], v[0]
    check_sample(last, labelled=False)
    kf = SCARED(tmp_path, subjects=(1,), keyframes=(2,))[0]
    assert (last['left'] - kf['left']).abs().mean() < 0.03 and (last['right'] - kf['right']).abs().mean() < 0.03
    assert first['left'].mean() < 0.75 * last['left'].mean()                       # frame 0 is the dark one
    assert len(SCARED(tmp_path, labelled=False, subjects=(6,), frames_per_subject=None)) == 10
    assert 'no ground truth' in err(SCARED, tmp_path, source='video', subjects=(1,))


def test_scared_dataloader_workers(tmp_path):
    example_scared(tmp_path, subjects=(1,), keyframes=2)
    ds = SCARED(tmp_path, subjects=(1,))
    got = list(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2))
    assert [g['name'] for g in got] == ds.names and torch.equal(got[1]['disp'], ds[1]['disp'])


def test_scared_selection_and_folds(tmp_path):
    example_scared(tmp_path/'train', subjects=(1, 2, 3, 6, 7), keyframes=1, height=32, width=48)
    ds = SCARED(tmp_path, split='train', fold=2)                                  # root/train/dataset_N is found
    assert [n.split('/')[0] for n in ds.names] == ['dataset_1', 'dataset_2', 'dataset_6', 'dataset_7']
    assert SCARED(tmp_path, split='val', fold=2).names == ['dataset_3/keyframe_1']
    assert len(SCARED(tmp_path, split='train')) == 5
    assert 'fold must be 0..4' in err(SCARED, tmp_path, split='train', fold=5)
    assert 'no dataset_8' in err(SCARED, tmp_path, split='test')
    assert 'no keyframe_3' in err(SCARED, tmp_path, subjects=(1,), keyframes=(3,))
    assert len(get_dataset('scared', tmp_path, split='val', fold=0)) == 1


def test_scared_bad_input(tmp_path):
    example_scared(tmp_path, subjects=(1,), keyframes=3, height=32, width=48)
    kf = tmp_path/'dataset_1'
    assert 'not found' in err(SCARED, tmp_path/'nope', subjects=(1,))
    # missing GT: skipped with a warning, or an error on request; fine when unlabelled
    (kf/'keyframe_2/left_depth_map.tiff').unlink()
    with pytest.warns(UserWarning, match='keyframe_2'): assert len(SCARED(tmp_path, subjects=(1,))) == 2
    assert 'left_depth_map.tiff' in err(SCARED, tmp_path, subjects=(1,), missing_gt='error')
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert len(SCARED(tmp_path, subjects=(1,), labelled=False, source='keyframes')) == 3
    # no calibration under either name
    for n in ('endoscope_calibration.yaml', 'camera_calibration.yaml'): (kf/'keyframe_3'/n).unlink(missing_ok=True)
    m = err(SCARED, tmp_path, subjects=(1,)); assert 'keyframe_3' in m and 'camera_calibration.yaml' in m
    shutil.rmtree(kf/'keyframe_3')
    # left/right size mismatch
    r = cv2.imread(str(kf/'keyframe_1/Right_Image.png')); cv2.imwrite(str(kf/'keyframe_1/Right_Image.png'), r[:, :40])
    m = err(SCARED(tmp_path, subjects=(1,), keyframes=(1,)).__getitem__, 0); assert 'size mismatch' in m and 'Right_Image.png' in m
    # depth TIFF of the wrong size, and with one channel
    write_scared_depth(kf/'keyframe_1/left_depth_map.tiff', np.ones((16, 48, 3)))
    cv2.imwrite(str(kf/'keyframe_1/Right_Image.png'), r)
    assert 'depth map is 48x16' in err(SCARED(tmp_path, subjects=(1,), keyframes=(1,)).__getitem__, 0)
    tifffile.imwrite(str(kf/'keyframe_1/left_depth_map.tiff'), np.ones((32, 48), np.float32))
    assert 'H x W x 3' in err(SCARED(tmp_path, subjects=(1,), keyframes=(1,)).__getitem__, 0)
    # a corrupt left image
    (kf/'keyframe_1/Left_Image.png').write_bytes(b'\x89PNG\r\n\x1a\n' + bytes(30))
    assert 'Left_Image.png' in err(SCARED(tmp_path, subjects=(1,), keyframes=(1,)).__getitem__, 0)
    with pytest.raises(IndexError): SCARED(tmp_path, subjects=(1,), keyframes=(1,))[5]


# ---------------------------------------------------------------- SERV-CT
@pytest.mark.parametrize('gt_folder', ['Reference_CT', 'Ground_truth_CT'])
def test_servct(tmp_path, gt_folder):
    truth = example_servct(tmp_path, gt_folder=gt_folder, doffs=2.25, f=85.0, baseline=5.2)
    occ = cv2.imread(str(tmp_path/f'Experiment_2/{gt_folder}/OcclusionL/009.png'))
    for c in SERVCT_COLOURS.values(): assert (occ == c).all(-1).any()                   # the BGR colours are on disk
    assert cv2.imread(str(tmp_path/f'Experiment_2/{gt_folder}/DepthL/009.png'), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    ds = SERVCT(tmp_path)
    assert ds.names == ['Experiment_1/001', 'Experiment_1/002', 'Experiment_2/009', 'Experiment_2/010']
    for s in ds:
        check_sample(s)
        t = truth[s['name']]
        blue = (t['occ'] == SERVCT_COLOURS['blue']).all(-1)
        other = np.zeros_like(blue)
        for k in ('yellow', 'red', 'green'): other |= (t['occ'] == SERVCT_COLOURS[k]).all(-1)
        assert np.array_equal(s['valid'].numpy(), ~blue) and np.array_equal(s['valid_noc'].numpy(), ~blue & ~other)
        assert np.abs(s['disp'].numpy() - t['disp'])[~blue].max() <= 1 / 512 + 1e-5
        assert abs(s['f'] - 85) < 1e-9 and abs(s['baseline'] - 5.2) < 1e-9 and abs(s['doffs'] - 2.25) < 1e-9
        assert np.allclose(s['Q'].numpy(), q_matrix(85.0, 32, 24, 5.2, 2.25))
        assert np.abs(s['disp_right'].numpy() - t['disp_right'])[s['valid_right'].numpy()].max() < 0.02
    assert SERVCT(tmp_path, experiments=(2,), pairs=['010']).names == ['Experiment_2/010']
    assert len(SERVCT(tmp_path, split='train', fold=3)) == 3 and SERVCT(tmp_path, split='val', fold=3).names == ['Experiment_2/010']
    check_sample(SERVCT(tmp_path, labelled=False)[0], labelled=False)


def test_servct_bad_input(tmp_path):
    example_servct(tmp_path)
    ex = tmp_path/'Experiment_1'
    assert 'Experiment_3' in err(SERVCT, tmp_path, experiments=(3,))
    (ex/'Reference_CT/Disparity/002.png').unlink()
    assert '002.png' in err(SERVCT, tmp_path) and len(SERVCT(tmp_path, labelled=False)) == 4
    example_servct(tmp_path)
    cal = ex/'Rectified_calibration/001.json'
    cal.write_text(cal.read_text().replace('"P2"', '"P3"'))
    m = err(SERVCT(tmp_path).__getitem__, 0); assert '001.json' in m and "'P2'" in m
    example_servct(tmp_path)
    cv2.imwrite(str(ex/'Reference_CT/OcclusionL/001.png'), np.zeros((48, 64), np.uint8))
    assert 'colour' in err(SERVCT(tmp_path).__getitem__, 0)
    shutil.rmtree(tmp_path/'Experiment_2/Reference_CT')
    assert 'Ground_truth_CT or Reference_CT' in err(SERVCT, tmp_path)


# ---------------------------------------------------------------- KITTI 2012
def test_kitti2012(tmp_path):
    truth = example_kitti2012(tmp_path, n=3, f=72.0, baseline_m=0.537)
    calib = (tmp_path/'training/calib/000000.txt').read_text()
    assert [l.split(':')[0] for l in calib.splitlines()] == ['P0', 'P1', 'P2', 'P3', 'Tr']
    ds = KITTI2012(tmp_path)
    assert ds.names == ['training/000000_10', 'training/000001_10', 'training/000002_10']
    for s in ds:
        check_sample(s)
        t = truth[s['name']]
        assert np.array_equal(s['valid'].numpy(), t['valid']) and np.array_equal(s['valid_noc'].numpy(), t['valid_noc'])
        assert np.abs(s['disp'].numpy() - t['disp'])[t['valid']].max() <= 1 / 512 + 1e-5
        assert abs(s['f'] - 72) < 1e-9 and abs(s['baseline'] - 537) < 1e-6
    grey = KITTI2012(tmp_path, color=False, ids=[2])[0]
    assert grey['name'] == 'training/000002_10' and torch.equal(grey['left'][0], grey['left'][1]) and abs(grey['baseline'] - 537) < 1e-6
    un = KITTI2012(tmp_path, labelled=False)
    assert len(un) == 6 and un.names[1] == 'training/000000_11'
    check_sample(un[1], labelled=False)
    assert len(get_dataset('kitti2012', tmp_path, split='test', labelled=False, frames=('10',))) == 1


def test_kitti2012_bad_input(tmp_path):
    example_kitti2012(tmp_path)
    t = tmp_path/'training'
    assert 'no ground truth' in err(KITTI2012, tmp_path, split='test')
    assert "unknown split 'val'" in err(KITTI2012, tmp_path, split='val')
    (t/'disp_noc/000001_10.png').unlink()
    assert 'disp_noc/000001_10.png' in err(KITTI2012, tmp_path)
    example_kitti2012(tmp_path)
    cal = t/'calib/000000.txt'
    cal.write_text('\n'.join(l for l in cal.read_text().splitlines() if not l.startswith('P3')))
    m = err(KITTI2012(tmp_path).__getitem__, 0); assert '000000.txt' in m and "'P3'" in m
    r = cv2.imread(str(t/'colored_1/000001_10.png')); cv2.imwrite(str(t/'colored_1/000001_10.png'), r[:30])
    assert 'size mismatch' in err(KITTI2012(tmp_path).__getitem__, 1)
    shutil.rmtree(t/'colored_1'); shutil.rmtree(t/'image_1')
    assert 'colored_1' in err(KITTI2012, tmp_path)


# ---------------------------------------------------------------- ETH3D, Middlebury
def test_eth3d(tmp_path):
    truth = example_eth3d(tmp_path)
    assert cv2.imread(str(tmp_path/'two_view_training/delivery_area_1l/im0.png'), cv2.IMREAD_UNCHANGED).ndim == 2
    orders = {read.split(b'\n')[2] for read in (p.read_bytes()[:20] for p in tmp_path.glob('two_view_training_gt/*/disp0GT.pfm'))}
    assert orders == {b'-1.0', b'1.0'}                                                # both byte orders are exercised
    ds = ETH3D(tmp_path)
    for s in ds:
        check_sample(s)
        t = truth[s['name']]; fin = np.isfinite(t['disp'])
        assert np.array_equal(s['valid'].numpy(), fin) and np.array_equal(s['disp'].numpy()[fin], t['disp'][fin])
        assert np.array_equal(s['valid_noc'].numpy(), t['mask'] == 255) and (t['mask'] == 128).any()
        assert torch.equal(s['left'][0], s['left'][1]) and s['baseline'] == 60.1
    assert ETH3D(tmp_path, scenes=['playground_1s']).names == ['two_view_training/playground_1s']
    check_sample(ETH3D(tmp_path, split='test', labelled=False)[0], labelled=False)
    (tmp_path/'two_view_training_gt/playground_1s/mask0nocc.png').unlink()
    assert 'mask0nocc.png' in err(ETH3D, tmp_path)
    (tmp_path/'two_view_training/delivery_area_1l/calib.txt').write_text('baseline=60\n')
    assert "'cam0'" in err(ETH3D(tmp_path, scenes=['delivery_area_1l']).__getitem__, 0)
    (tmp_path/'two_view_training_gt/delivery_area_1l/disp0GT.pfm').write_bytes(b'Pf\n56 40\n-1.0\n' + bytes(100))
    (tmp_path/'two_view_training/delivery_area_1l/calib.txt').write_text('cam0=[60 0 28; 0 60 20; 0 0 1]\nbaseline=60\n')
    assert 'truncated' in err(ETH3D(tmp_path, scenes=['delivery_area_1l']).__getitem__, 0)


def test_middlebury(tmp_path):
    truth = example_middlebury(tmp_path, doffs=4.25)
    ds = Middlebury(tmp_path)
    assert ds.names == ['trainingQ/Adirondack', 'trainingQ/Motorcycle']
    for s in ds:
        check_sample(s)
        t = truth[s['name']]; fin = np.isfinite(t['disp'])
        assert np.array_equal(s['disp'].numpy()[fin], t['disp'][fin]) and np.array_equal(s['valid'].numpy(), fin)
        assert np.array_equal(s['disp_right'].numpy()[np.isfinite(t['disp_right'])], t['disp_right'][np.isfinite(t['disp_right'])])
        assert s['doffs'] == 4.25 and s['baseline'] == 176.25 and s['f'] == 90.0
        X = cv2.reprojectImageTo3D(s['disp'].numpy(), s['Q'].numpy())
        assert np.allclose(X[..., 2][fin], (176.25 * 90 / (s['disp'] + 4.25)).numpy()[fin], rtol=1e-5)   # Z = B f / (d + doffs)
    assert Middlebury(tmp_path, split='test').names == ['testQ/Australia'] and len(Middlebury(tmp_path, split='all')) == 3
    one = Middlebury(tmp_path/'trainingQ/Motorcycle'); assert len(one) == 1                 # root may be one scene
    sd = tmp_path/'trainingQ/Adirondack'
    (sd/'disp0.pfm').rename(sd/'disp0GT.pfm'); cv2.imwrite(str(sd/'mask0nocc.png'), np.full((40, 56), 255, np.uint8))
    s = Middlebury(tmp_path, scenes=['Adirondack'])[0]; check_sample(s); assert s['valid_noc'].sum() == s['valid'].sum()
    (sd/'disp0GT.pfm').unlink()
    assert 'disp0.pfm' in err(Middlebury, tmp_path)


# ---------------------------------------------------------------- SceneFlow
def test_sceneflow(tmp_path):
    truth = example_sceneflow(tmp_path)
    right_pfm = tmp_path/'monkaa/disparity/a_rain_of_stones_x2/right/0006.pfm'
    assert right_pfm.read_bytes().startswith(b'PF\n64 36\n1.0\n')                          # 3-channel, big endian
    ds = SceneFlow(tmp_path)
    assert ds.names == ['flyingthings3d/TRAIN/A/0000/left/0006', 'monkaa/a_rain_of_stones_x2/left/0006']
    for s in ds:
        check_sample(s)
        t = truth[s['name']]
        assert np.array_equal(s['disp'].numpy(), t['disp']) and np.array_equal(s['disp_right'].numpy(), t['disp_right'])
    assert SceneFlow(tmp_path, split='test').names == ['flyingthings3d/TEST/A/0000/left/0006']
    assert SceneFlow(tmp_path/'monkaa').names == ['a_rain_of_stones_x2/left/0006']      # root may be one subset
    check_sample(SceneFlow(tmp_path, render='final', labelled=False)[0], labelled=False)
    (tmp_path/'flyingthings3d/disparity/TRAIN/A/0000/left/0006.pfm').unlink()
    assert '0006.pfm' in err(SceneFlow, tmp_path)
    assert 'frames_cleanpass' in err(SceneFlow, tmp_path/'flyingthings3d/disparity')
    assert "'clean' or 'final'" in err(SceneFlow, tmp_path, render='dirty')


# ---------------------------------------------------------------- factory
def test_get_dataset(tmp_path):
    assert DATASET_NAMES == ('synthetic', 'scared', 'servct', 'kitti2012', 'eth3d', 'sceneflow', 'middlebury', 'folder', 'video')
    m = err(get_dataset, 'kitti'); assert all(n in m for n in DATASET_NAMES)
    assert 'needs root' in err(get_dataset, 'servct')
    assert 'not found' in err(get_dataset, 'middlebury', tmp_path/'absent')
    for name in DATASET_NAMES[1:-1]:                          # video: tests/test_owndata.py
        root = tmp_path/name
        write_example_tree(name, root, **({'subjects': (1,), 'keyframes': 1, 'height': 32, 'width': 48} if name == 'scared' else {}))
        ds = get_dataset(name, root, **({'subjects': (1,)} if name == 'scared' else {}))
        assert len(ds) >= 1
        check_sample(ds[0])
    assert 'unexpected keyword' in err(get_dataset, 'eth3d', tmp_path/'eth3d', subjects=(1,))


def test_get_dataset_synthetic():
    from bsdual.config import load_preset
    cfg = load_preset('micro')
    tr = get_dataset('synthetic', cfg=cfg)
    assert len(tr) == cfg.synth_labelled
    s = tr[0]; check_sample(s); assert s['left'].shape == (3, cfg.synth_h, cfg.synth_w)
    un = get_dataset('synthetic', split='train', labelled=False, cfg=cfg)
    assert len(un) == cfg.synth_unlabelled; check_sample(un[0], labelled=False)
    assert len(get_dataset('synthetic', split='val', cfg=cfg)) == cfg.synth_val
    assert len(get_dataset('synthetic', split='test', cfg=cfg)) == cfg.synth_test
    assert len(get_dataset('synthetic', split='pretrain', cfg=cfg)) == cfg.synth_pretrain
    lefts = [get_dataset('synthetic', split=sp, cfg=cfg)[0]['left'] for sp in ('train', 'val', 'test', 'pretrain')]
    assert all(not torch.equal(a, b) for i, a in enumerate(lefts) for b in lefts[i + 1:])
    assert torch.equal(get_dataset('synthetic', cfg=cfg)[0]['left'], s['left'])            # deterministic
    assert 'unknown split' in err(get_dataset, 'synthetic', split='holdout', cfg=cfg)
    assert get_dataset('synthetic', cfg=cfg, n=3, height=32, width=48)[2]['left'].shape == (3, 32, 48)
