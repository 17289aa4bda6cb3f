"""Pictures of the unprojection (notebook 02): channel slices, ray smears, shells, warps.

Slices are taken at a fixed ``y`` index ``j`` of the memory grid, i.e. a horizontal plane of the
(reference) camera: rows are the depth index ``k`` (drawn with the camera at the bottom, depth
increasing upward) and columns the ``x`` index ``i``. In such a slice a camera ray is a straight
line through the camera's position, so unprojected RGB shows as a fan of rays (the frustum).
"""
from __future__ import annotations

import numpy as np
import torch

from .metrics import dilate
from .unproject import CHANNELS


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _np(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def slice_y(volume, j: int) -> np.ndarray:
    """``(C, S, S, S)`` -> ``(C, S_k, S_i)``: the horizontal slice at ``y`` index ``j``."""
    return _np(volume)[:, :, j, :]


def best_slice(occupancy) -> int:
    """The ``y`` index whose horizontal slice holds the most occupied voxels."""
    occ = _np(occupancy) > 0.5
    return int(np.argmax(occ.sum(axis=(0, 2))))


def plot_inputs(rgb, depth, mask, row: int | None = None, title: str = ""):
    """RGB ``(3|H,W,3)``, depth ``(H, W)`` and mask ``(H, W)`` of one view; ``row`` marks an image row."""
    plt = _plt()
    rgb = _np(rgb)
    rgb = rgb.transpose(1, 2, 0) if rgb.shape[0] == 3 else rgb
    depth, mask = np.squeeze(_np(depth)), np.squeeze(_np(mask))
    fig, axes = plt.subplots(1, 3, figsize=(8, 2.8))
    d = np.where(depth > 0, depth, np.nan)
    for ax, im, name, kw in zip(axes, (rgb, d, mask), ("RGB", "z-depth", "mask"),
                                ({}, {"cmap": "viridis"}, {"cmap": "gray"})):
        h = ax.imshow(im, **kw)
        ax.set_title(name)
        ax.axis("off")
        if name == "z-depth":
            fig.colorbar(h, ax=ax, fraction=0.046)
        if row is not None:
            ax.axhline(row, color="r", lw=0.8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _show_slice(ax, img, title, cmap=None, vmin=None, vmax=None):
    h = ax.imshow(img, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    return h


def plot_channel_slices(volume, j: int, title: str = ""):
    """All 7 channels of ``volume (7, S, S, S)`` at the horizontal slice ``j`` (camera at the bottom)."""
    plt = _plt()
    sl = slice_y(volume, j)
    fig, axes = plt.subplots(1, 8, figsize=(15, 2.4))
    _show_slice(axes[0], rgb_slice(volume, j), "rgb (3 channels)")
    ranges = {"depth": (-0.5, 0.5), "mask": (0, 1), "surface": (0, 1), "grid_depth": (-1, 1)}
    for c, name in enumerate(CHANNELS):
        vmin, vmax = ranges.get(name, (-0.5, 0.5))
        _show_slice(axes[c + 1], sl[c], name, cmap="coolwarm" if vmin < 0 else "gray", vmin=vmin, vmax=vmax)
    axes[0].set_ylabel("depth index k  (camera below)")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def rgb_slice(volume, j: int) -> np.ndarray:
    """``(S_k, S_i, 3)`` color image of the RGB channels at slice ``j`` (out of view: grey)."""
    sl = slice_y(volume, j)
    return np.clip(sl[:3].transpose(1, 2, 0) + 0.5, 0, 1)


def plot_rgb_smears(volumes, j: int, titles, suptitle: str = ""):
    """The RGB channels of several ``(7, S, S, S)`` volumes at slice ``j``, side by side."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(volumes), figsize=(2.6 * len(volumes), 2.8))
    for ax, v, t in zip(np.atleast_1d(axes), volumes, titles):
        _show_slice(ax, rgb_slice(v, j), t)
    fig.suptitle(suptitle)
    fig.tight_layout()
    return fig


def _scatter(ax, occ, color, size, alpha, label=None):
    k, j, i = np.nonzero(occ)
    # plot in the camera's axes: x right, z away from the camera, -y up
    ax.scatter(i, k, -j, s=size, c=[color], alpha=alpha, depthshade=False, label=label, linewidths=0)


def _bounds(occ, margin=1):
    idx = np.argwhere(occ)
    if len(idx) == 0:
        return [(0, s) for s in occ.shape]
    lo, hi = idx.min(0) - margin, idx.max(0) + 1 + margin
    return list(zip(lo, hi))


def plot_shells_3d(shell_sets, occupancy, titles, suptitle: str = "", j: int | None = None,
                   elev: float = 20, azim: float = -70):
    """Shell voxels over the ground truth, one column per ``(S, S, S)`` shell set.

    Top row: 3D scatter of voxel centers (grey: GT, green: shell within one voxel of the GT, red:
    shell off the GT), cropped to the GT's bounding box. Bottom row (when ``j`` is given): the
    horizontal slice ``j`` (camera below): GT in grey, shell voxels occupied in the GT dark green,
    within one voxel of it light green, farther red.
    """
    plt = _plt()
    n = len(shell_sets)
    rows = 1 if j is None else 2
    fig = plt.figure(figsize=(3.2 * n, 3.3 * rows))
    occ = _np(occupancy) > 0.5
    near = dilate(occ)
    (k0, k1), (j0, j1), (i0, i1) = _bounds(occ)
    size = 8.0 * (32.0 / occ.shape[0]) ** 2 * 0.5
    for p, (sh, t) in enumerate(zip(shell_sets, titles)):
        sh = _np(sh) > 0.5
        ax = fig.add_subplot(rows, n, p + 1, projection="3d")
        _scatter(ax, occ & ~sh, (0.55, 0.55, 0.55), size, 0.18, "GT occupied")
        _scatter(ax, sh & near, (0.1, 0.65, 0.2), size, 0.9, "shell near GT")
        _scatter(ax, sh & ~near, (0.9, 0.1, 0.1), size * 1.2, 0.9, "shell off GT")
        ax.set_xlim(i0, i1)
        ax.set_ylim(k0, k1)
        ax.set_zlim(-j1, -j0)
        ax.set_box_aspect((i1 - i0, k1 - k0, j1 - j0))
        ax.set_xlabel("x", fontsize=7)
        ax.set_ylabel("depth", fontsize=7)
        ax.set_zlabel("-y", fontsize=7)
        ax.tick_params(labelsize=5)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(t, fontsize=9)
        if j is not None:
            ax2 = fig.add_subplot(rows, n, n + p + 1)
            img = np.ones(occ.shape[::2] + (3,))
            img[occ[:, j, :]] = (0.7, 0.7, 0.7)
            img[(sh & near)[:, j, :]] = (0.55, 0.85, 0.55)
            img[(sh & occ)[:, j, :]] = (0.05, 0.5, 0.15)
            img[(sh & ~near)[:, j, :]] = (0.9, 0.1, 0.1)
            _show_slice(ax2, img, f"slice y = {j}")
    fig.axes[0].legend(loc="upper left", fontsize=6, markerscale=1.5)
    if j is not None:
        suptitle = (suptitle + "\n" if suptitle else "") + ("slices: GT grey; shell voxels in the GT dark green, "
                                                             "within one voxel light green, farther red")
    fig.suptitle(suptitle)
    fig.tight_layout()
    return fig


def plot_warp_comparison(fused, two_step, j: int, channels=("r", "depth", "mask", "surface"), title: str = ""):
    """Fused vs two-step warps of one view ``(7, S, S, S)`` each at slice ``j``, and |difference|."""
    plt = _plt()
    a, b = slice_y(fused, j), slice_y(two_step, j)
    fig, axes = plt.subplots(3, len(channels), figsize=(2.4 * len(channels), 7))
    for col, name in enumerate(channels):
        c = CHANNELS.index(name)
        lo, hi = (0, 1) if name in ("mask", "surface") else (-0.5, 0.5)
        cm = "gray" if lo == 0 else "coolwarm"
        _show_slice(axes[0, col], a[c], f"fused: {name}", cm, lo, hi)
        _show_slice(axes[1, col], b[c], f"two-step: {name}", cm, lo, hi)
        h = _show_slice(axes[2, col], np.abs(a[c] - b[c]), f"|diff|, mean {np.abs(a[c] - b[c]).mean():.3f}",
                        "magma", 0, 0.5)
    fig.colorbar(h, ax=axes[2, -1], fraction=0.046)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def shell_table(stats: dict, angles) -> str:
    """A text table of :func:`garnet_lib.metrics.shell_stats` per view (``angles (T, 2)`` degrees)."""
    lines = ["view (elev, azim) | shell voxels occupied in GT (within 1 voxel) | GT covered by shells 0..t (within 1 voxel)"]
    for t, (e, a) in enumerate(np.asarray(angles)):
        lines.append(f"{t} ({e:.0f}, {a:3.0f})      | {100 * stats['on_gt'][t]:5.1f}% ({100 * stats['near_gt'][t]:5.1f}%)"
                     f"                    | {100 * stats['coverage'][t]:5.1f}% ({100 * stats['coverage_near'][t]:5.1f}%)")
    return "\n".join(lines)
