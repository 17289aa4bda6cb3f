"""Benchmark: drawing voxels with ``Axes3D.voxels`` against :func:`garnet_lib.viz.voxel_image`.

Run: ``.venv/bin/python tests/benchmarks/bench_viz.py [--size 32] [--panels 8] [--repeats 3]``.
Prints, asserts nothing. One call = a figure of ``--panels`` 3D panels of the same two-object
label grid (a ball and a slab, about 2300 filled voxels at 32^3, like a reconstruction figure's
panels), saved as a PNG at dpi 80 (drawing happens at save). ``Axes3D.voxels`` makes one artist
per voxel; ``voxel_image`` draws the exposed faces as one collection with the same shading. Times
are the median (and spread) of ``--repeats`` calls after a warm-up
(:func:`garnet_lib.testing.time_call`), both measured in this run, so their ratio is side by side.
"""
from __future__ import annotations

import argparse
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from garnet_lib.testing import time_call  # noqa: E402
from garnet_lib.viz import INSTANCE_COLORS, exposed_faces, voxel_image  # noqa: E402


def labels(size: int) -> np.ndarray:
    """``(S, S, S)`` uint8: a ball (label 1) and a slab (label 2), scaled with ``size``."""
    z, y, x = np.mgrid[:size, :size, :size] / size
    lab = np.zeros((size,) * 3, np.uint8)
    lab[(x - 0.38) ** 2 + (y - 0.56) ** 2 + (z - 0.44) ** 2 < 0.048] = 1
    lab[(abs(x - 0.69) < 0.16) & (abs(y - 0.38) < 0.25) & (abs(z - 0.62) < 0.12)] = 2
    return lab


def with_mpl_voxels(lab: np.ndarray, ax) -> None:
    """The drawing :func:`voxel_image` replaced: ``Axes3D.voxels`` with per-voxel face colors."""
    vol = np.transpose(lab, (2, 0, 1))[:, :, ::-1]
    colors = np.ones(vol.shape + (4,))
    colors[..., :3] = INSTANCE_COLORS[vol % len(INSTANCE_COLORS)]
    ax.voxels(vol > 0, facecolors=colors, edgecolor=(0, 0, 0, 0.15), linewidth=0.2)
    ax.set_axis_off()


def figure(draw, lab: np.ndarray, panels: int) -> int:
    fig = plt.figure(figsize=(2 * panels, 2))
    for k in range(panels):
        draw(lab, fig.add_subplot(1, panels, k + 1, projection="3d"))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.tell()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--panels", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    lab = labels(args.size)
    print(f"{args.size}^3 grid, {int((lab > 0).sum())} filled voxels, {len(exposed_faces(lab > 0)[0])} exposed faces, "
          f"{args.panels} panels per figure")
    old = time_call(lambda: figure(with_mpl_voxels, lab, args.panels), repeats=args.repeats)
    new = time_call(lambda: figure(lambda v, ax: voxel_image(v, ax=ax), lab, args.panels), repeats=args.repeats)
    print(f"Axes3D.voxels     {old.median:7.3f} +- {old.spread:.3f} s per figure")
    print(f"viz.voxel_image   {new.median:7.3f} +- {new.spread:.3f} s per figure")
    print(f"speedup {old.median / new.median:.1f}x")


if __name__ == "__main__":
    main()
