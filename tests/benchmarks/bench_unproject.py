"""Benchmark: fused vs two-step unprojection (vs the naive per-voxel loop), time and error.

Run: ``.venv/bin/python tests/benchmarks/bench_unproject.py``. Prints a table; asserts nothing
about time. Error is measured against the exact analytic sphere (the rays of every reference voxel
into every view intersected with the sphere, no pixel interpolation), as the mean absolute error of
the 5 smooth channels (r, g, b, depth, mask) over in-frustum voxels. The naive numpy loop
(``tests/test_unproject.py::naive_unproject``) is timed at 16^3 for one view and extrapolated per
voxel to the benchmark sizes.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tests/, for the naive reference and the exact sphere
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))  # repo root

from garnet_lib.camera import ViewSphere, rotation_world_to_camera  # noqa: E402
from garnet_lib.unproject import analytic_sphere_views, unproject_sequence  # noqa: E402
from test_unproject import (  # noqa: E402
    EXTENT, FOV, RADIUS, SPHERE_C, SPHERE_R, _exact_reference_channels, naive_unproject,
)


def _timeit(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _sequences(B, T, image_size, seed=0):
    sph = ViewSphere(radius=RADIUS, fov_deg=FOV)
    rng = np.random.default_rng(seed)
    views = np.stack([sph.random_walk(rng, T) for _ in range(B)])  # (B, T)
    angles = sph.all_angles()[views]  # (B, T, 2)
    v = analytic_sphere_views(angles.reshape(-1, 2), image_size, FOV, RADIUS, SPHERE_C, SPHERE_R)
    ims = [torch.from_numpy(v[k]).reshape(B, T, *v[k].shape[1:]) for k in ("rgb", "depth", "mask")]
    return ims, angles


def _error(vol, angles, S):
    """Mean |error| of the 5 smooth channels vs the exact sphere, over in-frustum voxels."""
    errs = []
    for b in range(vol.shape[0]):
        exact, inside = _exact_reference_channels(angles[b], S)
        sel = np.broadcast_to(inside[:, None], exact.shape)
        errs.append(np.abs(vol[b, :, :5].numpy() - exact)[sel].mean())
    return float(np.mean(errs))


def naive_time_per_voxel(S=16, image_size=32):
    (rgb, depth, mask), angles = _sequences(1, 2, image_size, seed=1)
    R = rotation_world_to_camera(*angles[0, 1]) @ rotation_world_to_camera(*angles[0, 0]).T
    t0 = time.perf_counter()
    naive_unproject(rgb[0, 1].numpy(), depth[0, 1].numpy(), mask[0, 1].numpy(), R, FOV, RADIUS, S, EXTENT)
    return (time.perf_counter() - t0) / S ** 3


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=max(1, min(os.cpu_count() or 1, 2)),
                    help="torch threads (default: the cores available, at most 2)")
    args = ap.parse_args(argv)
    threads = args.threads
    torch.set_num_threads(threads)
    B, T = 4, 4
    per_voxel = naive_time_per_voxel()
    print(f"torch {torch.__version__}, {threads} threads, B={B}, T={T} (B*T = {B * T} views per call)")
    print(f"naive numpy loop at 16^3, one view: {per_voxel * 1e6:.1f} us per voxel (extrapolated below)\n")
    header = f"{'grid':>6} {'image':>7} {'method':>9} {'ms/call':>10} {'x fused':>8} {'err vs exact':>13}"
    print(header)
    print("-" * len(header))
    rows = []
    for S, img in ((32, 64), (64, 128)):
        (rgb, depth, mask), angles = _sequences(B, T, img)
        ang = torch.tensor(angles, dtype=torch.float32)
        res = {}
        for method in ("fused", "two_step"):
            fn = lambda: unproject_sequence(rgb, depth, mask, ang, FOV, RADIUS, S, EXTENT, method=method)  # noqa: E731
            t = _timeit(fn, repeats=5 if S == 32 else 3)
            res[method] = (t, _error(fn(), angles, S))
        res["naive"] = (per_voxel * S ** 3 * B * T, float("nan"))
        for method in ("fused", "two_step", "naive"):
            t, e = res[method]
            est = " (extrap.)" if method == "naive" else ""
            err = "same as fused" if method == "naive" else f"{e:.4f}"
            print(f"{S:>4}^3 {img:>4}^2 {method:>9} {t * 1e3:>10.1f} {t / res['fused'][0]:>8.1f} {err:>13}{est}")
        rows.append((S, res))
    print()
    for S, res in rows:
        (tf, ef), (tt, et) = res["fused"], res["two_step"]
        print(f"{S}^3: fused is {tt / tf:.1f}x faster than two-step and its error is {et / ef:.1f}x lower "
              f"({ef:.4f} vs {et:.4f}); naive/fused = {res['naive'][0] / tf:.0f}x")
    return rows


if __name__ == "__main__":
    main()
