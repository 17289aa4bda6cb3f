"""Benchmark: fused vs two-step unprojection (vs the naive per-voxel loop), time and error.

Run: ``.venv/bin/python tests/benchmarks/bench_unproject.py [--sizes 32:64,64:128] [--repeats N]``.
Prints a table; asserts nothing about time. Times are the median (and spread, half the
interquartile range) of repeated calls after a warm-up (:func:`garnet_lib.testing.time_call`);
ratios are of medians measured side by side in one run. Error is measured against the exact
analytic sphere (the rays of every reference voxel into every view intersected with the sphere, no
pixel interpolation), as the mean absolute error of the 5 smooth channels (r, g, b, depth, mask)
over in-frustum voxels. The naive numpy loop (:func:`garnet_lib.testing.naive_unproject`) is timed
at 16^3 for one view and extrapolated per voxel to the benchmark sizes.
"""
from __future__ import annotations

import argparse
import os

import numpy as np
import torch

from garnet_lib.camera import Grid, ViewSphere, rotation_world_to_camera
from garnet_lib.testing import (
    SPHERE_CENTER,
    SPHERE_RADIUS,
    analytic_sphere_views,
    exact_sphere_reference_channels,
    naive_unproject,
    time_call,
)
from garnet_lib.unproject import unproject_sequence

SPHERE = ViewSphere(radius=2.0, fov_deg=30.0)  # the cameras
EXTENT = 1.0  # the memory grid's side, world units


def _sequences(B, T, image_size, seed=0):
    rng = np.random.default_rng(seed)
    views = np.stack([SPHERE.random_walk(rng, T) for _ in range(B)])  # (B, T)
    angles = SPHERE.all_angles()[views]  # (B, T, 2)
    v = analytic_sphere_views(angles.reshape(-1, 2), image_size, SPHERE, SPHERE_CENTER, SPHERE_RADIUS)
    ims = [torch.from_numpy(v[k]).reshape(B, T, *v[k].shape[1:]) for k in ("rgb", "depth", "mask")]
    return ims, angles


def _error(vol, angles, S):
    """Mean |error| of the 5 smooth channels vs the exact sphere, over in-frustum voxels."""
    errs = []
    for b in range(vol.shape[0]):
        exact, inside = exact_sphere_reference_channels(angles[b], S, SPHERE, EXTENT, SPHERE_CENTER, SPHERE_RADIUS)
        sel = np.broadcast_to(inside[:, None], exact.shape)
        errs.append(np.abs(vol[b, :, :5].numpy() - exact)[sel].mean())
    return float(np.mean(errs))


def naive_time_per_voxel(S=16, image_size=32):
    """Seconds per voxel of the naive loop: one call (no warm-up) for one view at ``S^3``."""
    (rgb, depth, mask), angles = _sequences(1, 2, image_size, seed=1)
    R = rotation_world_to_camera(*angles[0, 1]) @ rotation_world_to_camera(*angles[0, 0]).T
    t = time_call(lambda: naive_unproject(rgb[0, 1].numpy(), depth[0, 1].numpy(), mask[0, 1].numpy(), R,
                                          SPHERE.fov_deg, SPHERE.radius, S, EXTENT), repeats=1, warmup=0)
    return t.median / S ** 3


def _sizes(text):
    """``"32:64,64:128"`` -> ((32, 64), (64, 128)): grid size S and image size per row."""
    try:
        return tuple((int(s), int(i)) for s, i in (pair.split(":") for pair in text.split(",")))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"sizes must be GRID:IMAGE pairs separated by commas, got {text!r}") from e


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=max(1, min(os.cpu_count() or 1, 2)),
                    help="torch threads (default: the cores available, at most 2)")
    ap.add_argument("--sizes", type=_sizes, default=((32, 64), (64, 128)),
                    help="GRID:IMAGE pairs to benchmark, comma separated (default 32:64,64:128)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed calls per method (default 5 for grids up to 32^3, else 3), after one warm-up")
    args = ap.parse_args(argv)
    threads = args.threads
    torch.set_num_threads(threads)
    B, T = 4, 4
    per_voxel = naive_time_per_voxel()
    print(f"torch {torch.__version__}, {threads} threads, B={B}, T={T} (B*T = {B * T} views per call)")
    print(f"naive numpy loop at 16^3, one view: {per_voxel * 1e6:.1f} us per voxel (extrapolated below)")
    print("times: median +- spread (half the interquartile range) of the timed calls\n")
    header = (f"{'grid':>6} {'image':>7} {'method':>9} {'ms/call':>10} {'+- ms':>8} {'x fused':>8} "
              f"{'err vs exact':>13}")
    print(header)
    print("-" * len(header))
    rows = []
    for S, img in args.sizes:
        (rgb, depth, mask), angles = _sequences(B, T, img)
        ang = torch.tensor(angles, dtype=torch.float32)
        grid = Grid(S, EXTENT)
        repeats = args.repeats or (5 if S <= 32 else 3)
        res = {}
        for method in ("fused", "two_step"):
            fn = lambda: unproject_sequence(rgb, depth, mask, ang, SPHERE, grid, method=method)  # noqa: E731
            t = time_call(fn, repeats=repeats, warmup=1)
            res[method] = (t.median, t.spread, _error(fn(), angles, S))
        res["naive"] = (per_voxel * S ** 3 * B * T, float("nan"), float("nan"))
        for method in ("fused", "two_step", "naive"):
            t, spread, e = res[method]
            est = " (extrap.)" if method == "naive" else ""
            spr = "" if method == "naive" else f"{spread * 1e3:.1f}"
            err = "same as fused" if method == "naive" else f"{e:.4f}"
            print(f"{S:>4}^3 {img:>4}^2 {method:>9} {t * 1e3:>10.1f} {spr:>8} {t / res['fused'][0]:>8.1f} "
                  f"{err:>13}{est}")
        rows.append((S, res))
    print()
    for S, res in rows:
        (tf, _, ef), (tt, _, et) = res["fused"], res["two_step"]
        print(f"{S}^3: fused is {tt / tf:.1f}x faster than two-step and its error is {et / ef:.1f}x lower "
              f"({ef:.4f} vs {et:.4f}); naive/fused = {res['naive'][0] / tf:.0f}x")
    return rows


if __name__ == "__main__":
    main()
