"""Time the SCARED loader at the real size (1280x1024): rectification, depth TIFF -> disparity, video frames.

Run: OMP_NUM_THREADS=1 python benchmarks/bench_datasets.py
"""
import tempfile, time

from bsdual.datasets import SCARED, example_scared


def best(f, n=3):
    "Best of n wall-clock timings of f(), in seconds."
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return min(ts)


if __name__ == '__main__':
    with tempfile.TemporaryDirectory() as d:
        example_scared(d, subjects=(1,), keyframes=1, height=1024, width=1280, f=1000.0, distortion=0.05, rotation=0.01, video_frames=4)
        for gt in ('splat', 'remap'):
            ds = SCARED(d, subjects=(1,), gt=gt)
            t0 = best(lambda: SCARED(d, subjects=(1,), gt=gt)[0], 1)        # includes the rectification maps
            t = best(lambda: ds[0])                                          # maps cached
            print(f"SCARED keyframe 1280x1024, gt={gt!r}: {t0:.2f} s first load, {t:.2f} s per sample (maps cached), valid {ds[0]['valid'].float().mean():.3f}")
        vd = SCARED(d, subjects=(1,), labelled=False)
        print(f'SCARED video frame 1280x1024 (decode + split + rectify): {best(lambda: vd[2]):.3f} s per sample')
