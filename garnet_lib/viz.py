"""Pictures: galleries, contact sheets, view panels, voxel renderings, curves and data-set figures.

Every figure a notebook makes goes through :func:`save`: it is written under ``figures/`` and, in
a notebook, shown inline as that same PNG (so the executed notebook and the file agree).
Unprojection pictures are :mod:`garnet_lib.viz_unproject`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .camera import ViewSphere
from .config import CATEGORIES

INSTANCE_COLORS = np.array([[0.85, 0.85, 0.85], [0.90, 0.35, 0.20], [0.20, 0.50, 0.90],
                            [0.30, 0.75, 0.35], [0.80, 0.70, 0.20]])


def _plt():
    import matplotlib.pyplot as plt

    return plt


def save(fig, name: str, dpi: int = 110, show: bool | None = None) -> None:
    """Save ``fig`` as ``figures/<name>`` (:func:`garnet_lib.utils.figures_dir`; written to a
    temporary file, then renamed) and, in a notebook, show that same picture inline.

    ``show``: display it (default: when running in a Jupyter kernel). The figure is closed
    afterwards, so that the notebook backend does not show it a second time.
    """
    from .progress import in_notebook
    from .utils import atomic_path, figures_dir

    path = figures_dir() / name
    suffix = Path(name).suffix or ".png"
    with atomic_path(path, suffix=suffix) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=suffix.lstrip("."))
    if show is None:
        show = in_notebook()
    if show:
        from IPython.display import Image, SVG, display

        display(SVG(filename=str(path)) if suffix == ".svg" else Image(filename=str(path)))
    _plt().close(fig)


def image_grid(images, titles=None, ncols: int = 6, size: float = 1.6, cmap=None, suptitle=None):
    """A grid of images ``(N, H, W[, 3])``; titles per image."""
    plt = _plt()
    n = len(images)
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * size, nrows * size), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.axis("off")
        if k < n:
            ax.imshow(images[k], cmap=cmap, interpolation="nearest")
            if titles is not None:
                ax.set_title(titles[k], fontsize=7)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    return fig


def shape_gallery(images, titles, n_per: int):
    """The shapes :func:`garnet_lib.render.shape_gallery` rendered, ``n_per`` per row (one row per category)."""
    return image_grid(images, titles, ncols=n_per, size=1.5)


def contact_sheet(rgb: np.ndarray, sphere: ViewSphere, size: float = 0.9):
    """All views of a scene, ``rgb (V, H, W, 3)``, one row per elevation, one column per azimuth."""
    plt = _plt()
    fig, axes = plt.subplots(sphere.n_elev, sphere.n_azim, figsize=(sphere.n_azim * size, sphere.n_elev * size * 1.1))
    for v in range(sphere.n_views):
        e, a = sphere.view_coords(v)
        ax = axes[sphere.n_elev - 1 - e, a]
        ax.imshow(rgb[v], interpolation="nearest")
        ax.set_xticks([]), ax.set_yticks([])
        if e == sphere.n_elev - 1:
            ax.set_title(f"{a * sphere.azimuth_step:.0f}°", fontsize=7)
        if a == 0:
            ax.set_ylabel(f"el {sphere.elevations[e]:.0f}°", fontsize=7)
    fig.subplots_adjust(wspace=0.03, hspace=0.03)
    return fig


def view_panels(out: dict, view: int):
    """RGB, depth, mask and instance ids of one rendered view (``render_views`` output)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(11, 3))
    depth = np.where(out["mask"][view] | (out["depth"][view] > 0), out["depth"][view], np.nan)
    panels = [(out["rgb"][view], None, "RGB"), (depth, "viridis", "depth (z, world units)"),
              (out["mask"][view], "gray", "foreground mask"),
              (INSTANCE_COLORS[out["instance"][view] % len(INSTANCE_COLORS)], None, "instance ids")]
    for ax, (img, cmap, title) in zip(axes, panels):
        im = ax.imshow(img, cmap=cmap, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
        if title.startswith("depth"):
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return fig


def _unit_face_corners() -> dict:
    """``{(axis, side): (4, 3)}``: the corners, in order around the face, of the face of the unit cube
    ``[0, 1]^3`` normal to ``axis`` on its low (``side`` 0) or high (1) side."""
    out = {}
    for d in range(3):
        a, b = [k for k in range(3) if k != d]
        for side in (0, 1):
            quad = np.zeros((4, 3))
            quad[:, d] = side
            quad[:, a] = (0, 1, 1, 0)
            quad[:, b] = (0, 0, 1, 1)
            out[d, side] = quad
    return out


_FACE_CORNERS = _unit_face_corners()


def exposed_faces(filled: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces of a voxel set that separate a filled voxel from an empty one (or from outside).

    ``filled (X, Y, Z)`` bool, voxel ``[x, y, z]`` the unit cube at ``(x, y, z)``. Returns ``quads
    (N, 4, 3)`` corner coordinates, ``voxel (N, 3)`` the filled voxel each face belongs to and
    ``normal (N, 3)`` its outward unit normal (``+-e_axis``).
    """
    filled = np.asarray(filled, dtype=bool)
    if filled.ndim != 3:
        raise ValueError(f"filled must be a 3D array, got shape {filled.shape}")
    pad = np.pad(filled, 1)
    quads, voxel, normal = [], [], []
    for d in range(3):
        for side, step in ((0, -1), (1, 1)):
            neighbour = np.roll(pad, -step, axis=d)[1:-1, 1:-1, 1:-1]  # filled[v + step * e_d]
            ex = np.argwhere(filled & ~neighbour)
            quads.append(ex[:, None, :] + _FACE_CORNERS[d, side][None])
            voxel.append(ex)
            n = np.zeros((len(ex), 3))
            n[:, d] = step
            normal.append(n)
    return np.concatenate(quads), np.concatenate(voxel), np.concatenate(normal)


def voxel_image(labels: np.ndarray, ax=None, title: str | None = None, colors=None, elev=25, azim=-60):
    """Draw ``(S, S, S)`` labels (``[k, j, i]`` = (z, y, x) of the grid frame; 0 empty) as cubes.

    Drawn with the grid's ``x`` right, ``y`` down (as the reference camera sees it, y flipped
    to point up on screen) and ``z`` (depth) into the picture. Only the faces between a filled
    voxel and an empty one are drawn (:func:`exposed_faces`), all in one ``Poly3DCollection``,
    shaded as ``Axes3D.voxels`` shades (the same light, factor ``0.3 + 0.7 (n.l + 1) / 2``):
    the same picture as ``ax.voxels``, which makes an artist per voxel and takes about 100x longer
    (``tests/benchmarks/bench_viz.py``: 34.5 s against 0.36 s for a figure of 8 panels at 32^3).
    """
    from matplotlib.colors import LightSource
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    plt = _plt()
    if ax is None:
        fig = plt.figure(figsize=(4, 4))
        ax = fig.add_subplot(projection="3d")
    colors = INSTANCE_COLORS if colors is None else np.asarray(colors, dtype=float)
    lab = np.asarray(labels)
    # to plot axes (x, depth, up): x = i, depth = k, up = S - 1 - j
    vol = np.transpose(lab, (2, 0, 1))[:, :, ::-1]
    quads, voxel, normal = exposed_faces(vol > 0)
    if len(quads):
        light = LightSource(azdeg=225, altdeg=19.4712).direction  # Axes3D.voxels' default light
        rgb = colors[vol[tuple(voxel.T)] % len(colors)] * (0.3 + 0.35 * (normal @ light + 1))[:, None]
        face = np.concatenate([np.clip(rgb, 0, 1), np.ones((len(rgb), 1))], axis=1)
        ax.add_collection3d(Poly3DCollection(quads, facecolors=face, edgecolors=(0, 0, 0, 0.15), linewidths=0.2))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    S = lab.shape[0]
    ax.set_xlim(0, S), ax.set_ylim(0, S), ax.set_zlim(0, S)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def iou_curves(results: dict, title: str = "", ylabel: str = "IoU", ax=None):
    """``results``: {method: sequence of values per view} -> a line plot."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.2))
    for name, vals in results.items():
        vals = np.asarray(vals, dtype=float)
        ax.plot(np.arange(1, len(vals) + 1), vals, marker="o", label=name)
    ax.set_xlabel("number of views")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return ax


def reconstruction_figure(batch: dict, preds: dict, items, threshold: float, size: float = 1.9):
    """The paper's reconstruction figure: for each sequence ``b`` of ``items``, a row of input views,
    a row per method of its reconstruction after views 1..T, and the ground truth.

    ``preds``: ``{label: (B, T, 1, S, S, S)}`` probabilities in the first view's frame.
    """
    plt = _plt()
    T = batch["rgb"].shape[1]
    rows = [("input", None)] + [(k, v) for k, v in preds.items()] + [("ground truth", None)]
    fig = plt.figure(figsize=(T * size * len(items), len(rows) * size))
    for c, b in enumerate(items):
        for r, (label, pred) in enumerate(rows):
            for t in range(T):
                pos = r * (T * len(items)) + c * T + t + 1
                if label == "input":
                    ax = fig.add_subplot(len(rows), T * len(items), pos)
                    ax.imshow(batch["rgb"][b, t].permute(1, 2, 0).numpy())
                    ax.set_xticks([]), ax.set_yticks([])
                    ax.set_title(f"view {t + 1}", fontsize=8)
                    if t == 0 and c == 0:
                        ax.set_ylabel("input", fontsize=9)
                    continue
                if label == "ground truth" and t < T - 1:
                    continue
                ax = fig.add_subplot(len(rows), T * len(items), pos, projection="3d")
                if label == "ground truth":
                    lab = batch["instance_grid"][b].numpy()
                    voxel_image(lab, ax=ax, title="ground truth")
                else:
                    occ = pred[b, t, 0].float().numpy() >= threshold
                    voxel_image(occ.astype(np.uint8), ax=ax, title=f"{label}, {t + 1} view" + ("s" if t else ""),
                                colors=np.array([[0, 0, 0], [0.55, 0.6, 0.75]]))
    fig.subplots_adjust(wspace=0.02, hspace=0.12)
    return fig


# ---------------------------------------------------------------------------------------------
# Training curves
# ---------------------------------------------------------------------------------------------

def _smooth(y, k: int) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    if k <= 1 or len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[k:] - c[:-k]) / k
    return np.concatenate([np.cumsum(y[:k - 1]) / np.arange(1, k), out])


def plot_history(history: dict | str | os.PathLike, ax=None, smooth: int | None = None, label: str | None = None,
                 log: bool = True):
    """Training loss against iteration (raw, faint; moving average of ``smooth`` steps, solid).

    ``history`` is a history dict or the path of a ``history.json``. Returns the axes.
    """
    plt = _plt()
    if not isinstance(history, dict):
        history = json.loads(Path(history).read_text())
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.2))
    it = np.asarray(history["iteration"])
    k = smooth or max(1, len(it) // 30)
    series = [("total", history["loss"])]
    if history.get("aux"):
        if any(v != 0 for v in history["occupancy_loss"]):  # a part trained alone has no occupancy term
            series.append(("occupancy", history["occupancy_loss"]))
        series += [(k_, v) for k_, v in history["aux"].items()]
    prefix = f"{label}: " if label else ""
    for i, (nm, y) in enumerate(series):
        line, = ax.plot(it, _smooth(y, k), label=prefix + nm, lw=1.5 if i == 0 else 1.0)
        ax.plot(it, y, color=line.get_color(), alpha=0.2, lw=0.6)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    if log:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def loss_curves(histories: dict, title: str = "training loss"):
    """One panel per environment, ``histories = {env: {model name: history}}``: each model's loss."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(histories), figsize=(5.5 * len(histories), 3.6), squeeze=False)
    for ax, (env, hs) in zip(axes[0], histories.items()):
        for name, hist in hs.items():
            plot_history(hist, ax=ax, label=name)
        ax.set_title(f"{title}, {env}")
    return fig


def learning_curves(rows: list[dict], last_view: int = 4):
    """Held-out IoU against training wall-clock time: one row of panels per environment, view 1 on the
    left and the last view on the right, a line per model with a marker per check. ``rows``:
    :func:`garnet_lib.tables.learning_curve_rows` (``env, model, seconds, iou_view1, iou_last``)."""
    from .tables import label

    plt = _plt()
    envs = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = plt.subplots(max(1, len(envs)), 2, figsize=(10, 3.4 * max(1, len(envs))), squeeze=False,
                             sharey="row")
    for row, env in zip(axes, envs):
        models = list(dict.fromkeys(r["model"] for r in rows if r["env"] == env))
        for ax, key, view in ((row[0], "iou_view1", 1), (row[1], "iou_last", last_view)):
            for model in models:
                pts = sorted((r["seconds"], r[key]) for r in rows if r["env"] == env and r["model"] == model)
                ax.plot([p[0] / 60 for p in pts], [p[1] for p in pts], marker="o", ms=3, label=label(model))
            ax.set(xlabel="training wall-clock time (min, as recorded)", ylabel=f"val IoU after view {view}",
                   title=f"{env}: after view {view}")
            ax.grid(alpha=0.3)
        row[1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def iou_per_view_figure(per_view: dict, threshold: float, size=(5.0, 3.6)):
    """One panel per environment, ``per_view = {env: {label: (T,) IoU}}``, on a shared y axis."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(per_view), figsize=(size[0] * len(per_view), size[1]), sharey=True,
                             squeeze=False)
    for ax, (env, curves) in zip(axes[0], per_view.items()):
        iou_curves(curves, title=f"{env}: IoU after t views (p >= {threshold})", ax=ax)
    return fig


# ---------------------------------------------------------------------------------------------
# Data sets (notebook 01)
# ---------------------------------------------------------------------------------------------

def plot_category_counts(arrays: dict, ax=None):
    """Objects per category for ``{(env, split): summary}`` (:func:`garnet_lib.data.split_summary`)."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3))
    keys = list(arrays)
    width = 0.8 / len(keys)
    for k, key in enumerate(keys):
        counts = [int((arrays[key]["categories"] == ci).sum()) for ci in range(len(CATEGORIES))]
        ax.bar(np.arange(len(CATEGORIES)) + k * width, counts, width, label="/".join(key))
    ax.set_xticks(np.arange(len(CATEGORIES)) + 0.4 - width / 2, CATEGORIES, rotation=30, fontsize=8)
    ax.set(ylabel="objects", title="objects per category and split")
    ax.legend(fontsize=7)
    return ax


def dataset_figure(arrays: dict, n_images: int = 8):
    """Objects per category, ground-truth occupancy per split, and a strip of first views, for
    ``{(env, split): summary}`` (:func:`garnet_lib.data.split_summary`)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
    plot_category_counts(arrays, ax=axes[0])
    occ_frac = {f"{e}/{s}": a["occupied_fraction"] for (e, s), a in arrays.items()}
    axes[1].boxplot(list(occ_frac.values()), tick_labels=list(occ_frac.keys()))
    axes[1].set(ylabel="occupied fraction of the grid", title="ground-truth occupancy")
    key = ("multi", "train") if ("multi", "train") in arrays else next(iter(arrays))
    first = arrays[key]["first_views"][:n_images]
    axes[2].imshow(np.concatenate(list(first), axis=1))
    axes[2].axis("off")
    axes[2].set_title(f"{key[0]}/{key[1]}, view 0")
    return fig


def ground_truth_frames(labels: dict):
    """Ground-truth voxels in several frames, ``labels = {title: (S, S, S) instance labels}``
    (:func:`garnet_lib.voxels.voxelize_frames`)."""
    plt = _plt()
    fig = plt.figure(figsize=(4 * len(labels), 4))
    for k, (title, lab) in enumerate(labels.items()):
        voxel_image(lab, ax=fig.add_subplot(1, len(labels), k + 1, projection="3d"),
                    title=f"{title}: {int((lab > 0).sum())} voxels")
    return fig


def visibility_figure(vis: dict):
    """Surface coverage along walks per environment, and the inter-object occlusion histogram
    (``vis`` as :func:`garnet_lib.data.visibility_study` returns)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for env, r in vis.items():
        axes[0].plot(range(1, len(r["coverage"]) + 1), 100 * r["coverage"], marker="o", label=env)
    axes[0].set(xlabel="views along a random walk", ylabel="% of surface seen", title="surface coverage")
    axes[0].legend()
    if "multi" in vis:
        hidden = 100 * (vis["multi"]["visible_alone"] - vis["multi"]["visible"])
        axes[1].hist(hidden.ravel(), bins=25)
    axes[1].set(xlabel="% of an object's surface hidden by the other object", ylabel="(object, view) pairs",
                title="two-object scenes: inter-object occlusion")
    return fig


def occlusion_figure(study: dict, sphere: ViewSphere, threshold: float = 20.0):
    """How much the clutter hides a room's object of interest (``study`` as
    :func:`garnet_lib.rooms.occlusion_study` returns): the histogram over (room, view) pairs, and the
    mean hidden share per view of the sphere (3 elevations x 18 azimuths)."""
    plt = _plt()
    hidden = 100 * (study["visible_alone"] - study["visible"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), gridspec_kw={"width_ratios": [1, 1.4]})
    axes[0].hist(hidden.ravel(), bins=25)
    axes[0].axvline(threshold, color="k", ls="--", lw=0.8)
    axes[0].set(xlabel="% of the object of interest's surface hidden by the clutter", ylabel="(room, view) pairs",
                title="rooms: occlusion by clutter")
    per_view = hidden.mean(0).reshape(sphere.n_elev, sphere.n_azim)
    im = axes[1].imshow(per_view, aspect="auto", cmap="viridis", origin="lower")
    axes[1].set(xlabel="azimuth index", ylabel="elevation", yticks=range(sphere.n_elev),
                yticklabels=[f"{e:g}°" for e in sphere.elevations], title="mean % hidden, per view")
    fig.colorbar(im, ax=axes[1], fraction=0.04)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------
# Learnt depth (notebook 03)
# ---------------------------------------------------------------------------------------------

def learnt_depth_figure(batch: dict, pred: dict, rows=(0, 1)):
    """For the first view of sequences ``rows`` of ``batch``: RGB, true and learnt depth (same
    colour scale), the learnt mask and the depth error on the true foreground. ``pred``:
    :func:`garnet_lib.evaluation.first_view_depth` of the depthnet on ``batch``."""
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 5, figsize=(10, 2.1 * len(rows)), squeeze=False)
    for r, b in enumerate(rows):
        gt_d = batch["depth"][b, 0, 0].numpy()
        fg = batch["mask"][b, 0, 0].numpy() > 0.5
        pd, pm = pred["depth"][b], pred["mask"][b]
        lo, hi = (gt_d[fg].min(), gt_d[fg].max()) if fg.any() else (None, None)
        panels = [(pred["rgb"][b], None, "RGB"), (np.where(fg, gt_d, np.nan), "viridis", "true depth"),
                  (np.where(pm >= 0.5, pd, np.nan), "viridis", "learnt depth"), (pm, "gray", "learnt mask"),
                  (np.where(fg, np.abs(pd - gt_d), np.nan), "magma", "|depth error|")]
        for ax, (img, cmap, title) in zip(axes[r], panels):
            kw = {"vmin": lo, "vmax": hi} if title in ("true depth", "learnt depth") else {}
            im = ax.imshow(img, cmap=cmap, **kw)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        fig.colorbar(im, ax=axes[r, -1], fraction=0.046)
    return fig


# ---------------------------------------------------------------------------------------------
# Notebook 06: egomotion noise
# ---------------------------------------------------------------------------------------------

NOISE_CURVE_LABELS = {"grnn": "ours, trained without noise", "grnn_noise": "ours, trained with noise", "lsm": "LSM"}


def noise_curves_figure(rows: list[dict], paper: dict | None = None, size=(9.5, 3.6)):
    """IoU after the last view against the noise sigma (degrees), one panel per noise kind.

    ``rows``: :func:`garnet_lib.noise_study.degradation_rows` (``model``, ``mode``, ``sigma``,
    ``iou``, ``iou_lo``, ``iou_hi``): a line per model with its 95% interval shaded. ``paper``:
    ``{model key: {mode: (sigma, IoU)}}`` points of the paper's Table 5, drawn as crosses.
    """
    plt = _plt()
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    fig, axes = plt.subplots(1, len(modes), figsize=size, sharey=True, squeeze=False)
    colors = {}
    for ax, mode in zip(axes[0], modes):
        for k in dict.fromkeys(r["model"] for r in rows):
            rs = sorted((r for r in rows if r["model"] == k and r["mode"] == mode), key=lambda r: r["sigma"])
            s = np.array([r["sigma"] for r in rs])
            line, = ax.plot(s, [r["iou"] for r in rs], marker="o", ms=3, label=NOISE_CURVE_LABELS.get(k, k),
                            color=colors.get(k))
            colors[k] = line.get_color()
            ax.fill_between(s, [r["iou_lo"] for r in rs], [r["iou_hi"] for r in rs], alpha=0.2, color=colors[k])
            for sig, v in (paper or {}).get(k, {}).get(mode, []):
                ax.plot([sig], [v], marker="x", ms=8, color=colors[k], ls="none")
        ax.set_title(f"{mode} noise")
        ax.set_xlabel("noise sigma on elevation and azimuth (degrees)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("IoU after the last view")
    if paper:
        axes[0, 0].plot([], [], marker="x", ls="none", color="0.3", label="paper (Table 5)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def noise_reconstruction_figure(recon: dict, threshold: float, size: float = 1.9):
    """One sequence reconstructed under growing noise: its input views, then for each noise kind
    a row of the prediction after the last view at each sigma, and the ground truth.

    ``recon``: :func:`garnet_lib.noise_study.reconstructions_under_noise` (``batch`` with B = 1,
    ``probs`` ``{mode: {sigma: (T, S, S, S)}}`` in the first view's frame).
    """
    plt = _plt()
    batch, probs = recon["batch"], recon["probs"]
    T = batch["rgb"].shape[1]
    modes = list(probs)
    sigmas = list(probs[modes[0]])
    ncols = max(T, len(sigmas) + 1)
    nrows = 1 + len(modes)
    fig = plt.figure(figsize=(ncols * size, nrows * size))
    for t in range(T):
        ax = fig.add_subplot(nrows, ncols, t + 1)
        ax.imshow(batch["rgb"][0, t].permute(1, 2, 0).numpy())
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_title(f"input view {t + 1}", fontsize=8)
    for r, mode in enumerate(modes):
        for c, s in enumerate(sigmas):
            ax = fig.add_subplot(nrows, ncols, (r + 1) * ncols + c + 1, projection="3d")
            occ = probs[mode][s][-1].float().numpy() >= threshold
            voxel_image(occ.astype(np.uint8), ax=ax, title=f"{mode}, σ {s:g}°",
                        colors=np.array([[0, 0, 0], [0.55, 0.6, 0.75]]))
        ax = fig.add_subplot(nrows, ncols, (r + 1) * ncols + len(sigmas) + 1, projection="3d")
        voxel_image(batch["instance_grid"][0].numpy(), ax=ax, title="ground truth")
    fig.subplots_adjust(wspace=0.02, hspace=0.15)
    return fig


# ---------------------------------------------------------------------------------------------
# Notebook 04: segmentation, classification, amodal 2D
# ---------------------------------------------------------------------------------------------

def segment_colors(n: int = 10) -> np.ndarray:
    """``(n + 1, 3)`` colors: 0 grey (unused: empty voxels are not drawn), then matplotlib's tab10."""
    import matplotlib

    tab = np.array(matplotlib.colormaps["tab10"].colors)[:, :3]
    return np.concatenate([[[0.85, 0.85, 0.85]], tab[np.arange(n) % len(tab)]])


def segmentation_figure(batch: dict, segs: list[dict], items, class_names, size: float = 1.9):
    """The paper's segmentation figure: per sequence ``b`` of ``items``, its input views, then after
    the last view the segments (k known) coloured by segment and by predicted class, and the
    ground truth coloured by object and by class. ``segs``: :func:`garnet_lib.segmentation.segment_batch`."""
    from .config import multi_class_index

    plt = _plt()
    T = batch["rgb"].shape[1]
    ncols = T + 4
    fig = plt.figure(figsize=(ncols * size, len(items) * size * 1.05))
    seg_c = segment_colors()
    cls_c = np.concatenate([[[0.85, 0.85, 0.85]], segment_colors()[6:6 + len(class_names)]])
    for r, b in enumerate(items):
        for t in range(T):
            ax = fig.add_subplot(len(items), ncols, r * ncols + t + 1)
            ax.imshow(batch["rgb"][b, t].permute(1, 2, 0).numpy())
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"view {t + 1}", fontsize=8)
        known, classes = segs[b]["known"][-1], segs[b]["classes_known"][-1]
        gt = batch["instance_grid"][b].numpy()
        truth = multi_class_index(batch["object_categories"][b].numpy())
        by_class = np.where(known > 0, classes[known] + 1, 0)
        gt_class = np.where(gt > 0, np.concatenate([[-1], truth])[gt] + 1, 0)
        names = lambda cl: ", ".join(class_names[c] for c in cl if c >= 0)  # noqa: E731
        panels = [(known, seg_c, f"segments ({T} views)"), (by_class, cls_c, "predicted: " + names(classes[1:])),
                  (gt, seg_c, "ground truth objects"), (gt_class, cls_c, "true: " + names(truth[:int(gt.max())]))]
        for j, (lab, colors, title) in enumerate(panels):
            ax = fig.add_subplot(len(items), ncols, r * ncols + T + j + 1, projection="3d")
            voxel_image(lab, ax=ax, title=title, colors=colors)
    fig.subplots_adjust(wspace=0.02, hspace=0.15)
    return fig


def oversegmentation_figure(segs: list[dict], items, threshold: float, size: float = 2.2):
    """The paper's Figure 5: for each sequence, the oversegmentation (k = 8) after the last view and
    the result of merging it at ``threshold``."""
    plt = _plt()
    fig = plt.figure(figsize=(2 * len(items) * size, size * 1.1))
    colors = segment_colors()
    for c, b in enumerate(items):
        over, merged = segs[b]["over"][-1], segs[b]["merged"][-1]
        for j, (lab, title) in enumerate([(over, f"k-means, k = {int(over.max())}"),
                                          (merged, f"merged at R >= {threshold:g}: {int(merged.max())}")]):
            ax = fig.add_subplot(1, 2 * len(items), 2 * c + j + 1, projection="3d")
            voxel_image(lab, ax=ax, title=title, colors=colors)
    fig.subplots_adjust(wspace=0.02)
    return fig


def table4_figure(results: dict, paper: dict, rows: dict):
    """Our Table 4 rows against the number of views (with 95% intervals), the paper's dashed.
    ``rows``: ``{result key: (label, paper key or None)}`` (:data:`garnet_lib.tables.TABLE4_ROWS`)."""
    from .metrics import bootstrap_ci

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    colors = segment_colors()
    for j, (key, (lab, pk)) in enumerate(rows.items()):
        ci = bootstrap_ci(results[key], results["scene"])
        x = np.arange(1, len(ci["mean"]) + 1)
        ax.plot(x, ci["mean"], marker="o", color=colors[j + 1], label=lab)
        ax.fill_between(x, ci["lo"], ci["hi"], color=colors[j + 1], alpha=0.2)
        if pk is not None and pk in paper:
            ax.plot(x, paper[pk][: len(x)], ls="--", color=colors[j + 1], alpha=0.8)
    ax.set_xlabel("number of views")
    ax.set_xticks(x)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title("Table 4: ours (solid, 95% band) and the paper (dashed)", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return fig


def merge_threshold_figure(results: dict, threshold: float, val_results: dict | None = None):
    """Segmentation IoU and number of segments found after the last view against the merge
    threshold, on the test sequences (and the held-out ones, dashed, when given); the threshold used
    in red."""
    plt = _plt()
    th = results["sweep_thresholds"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8.0, 3.0))
    a.plot(th, results["sweep_seg_iou"][:, -1].mean(0), marker="o", label="test")
    if val_results is not None:
        a.plot(val_results["sweep_thresholds"], val_results["sweep_seg_iou"][:, -1].mean(0), marker="s", ls="--",
               label="held-out (val)")
        b.plot(val_results["sweep_thresholds"], val_results["sweep_n_found"][:, -1].mean(0), marker="s", ls="--",
               label="held-out (val)")
    a.legend(fontsize=7)
    a.set_ylabel("segmentation IoU, last view")
    b.plot(th, results["sweep_n_found"][:, -1].mean(0), marker="o", label="test")
    b.axhline(results["n_objects"].mean(), color="k", ls=":", label="true number")
    b.set_ylabel("segments found (mean)")
    b.legend(fontsize=7)
    for ax in (a, b):
        ax.axvline(threshold, color="r", ls="--", lw=0.8)
        ax.set_xlabel("merge threshold on R")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def amodal_figure(examples: list[dict], size: float = 2.4):
    """Amodal masks and boxes on heavily occluded views. Each example: ``rgb (H, W, 3)``, ``pred``
    and ``true`` amodal masks ``(H, W)`` bool, ``title``. Predicted mask tinted, its box solid, the
    true amodal box dashed, the true amodal outline thin."""
    from matplotlib.patches import Rectangle

    from .segmentation import mask_box

    plt = _plt()
    fig, axes = plt.subplots(1, len(examples), figsize=(len(examples) * size, size * 1.15), squeeze=False)
    for ax, ex in zip(axes[0], examples):
        img = np.asarray(ex["rgb"], dtype=np.float64).copy()
        tint = np.array([0.95, 0.2, 0.2])
        img[ex["pred"]] = 0.55 * img[ex["pred"]] + 0.45 * tint
        ax.imshow(img, interpolation="nearest")
        ax.contour(ex["true"].astype(float), levels=[0.5], colors=["yellow"], linewidths=0.8)
        for m, style in ((ex["pred"], "-"), (ex["true"], "--")):
            box = mask_box(m)
            if box is not None:
                ax.add_patch(Rectangle((box[0] - 0.5, box[1] - 0.5), box[2] - box[0], box[3] - box[1], fill=False,
                                       ls=style, lw=1.2, color="red" if style == "-" else "yellow"))
        ax.set_title(ex["title"], fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------
# Notebook 05: active view selection
# ---------------------------------------------------------------------------------------------

POLICY_STYLE = {"random": ("0.55", "--"), "oneway": ("tab:brown", "--"), "open-loop": ("tab:olive", "--"),
                "greedy": ("tab:green", "-."), "oracle-100": ("tab:purple", ":"), "oracle": ("k", ":"),
                "active": ("tab:red", "-"), "tree": ("tab:blue", "-")}
#: A category gets its own panel of :func:`policy_iou_curves` only with at least this many test scenes.
MIN_CATEGORY_SCENES = 10


def _episode_groups(res: dict) -> dict:
    """``{panel title: episode mask}``: all episodes of the environment, then one panel per category
    with at least :data:`MIN_CATEGORY_SCENES` test scenes (single objects; two-object scenes are one
    category)."""
    from .policy import category_of

    cats = np.array(category_of(res["categories"]))
    groups = {"all episodes": np.ones(len(cats), bool)}
    for c in dict.fromkeys(cats):
        m = cats == c
        if len(set(np.asarray(res["scene"])[m])) >= MIN_CATEGORY_SCENES and not m.all():
            groups[c] = m
    return groups


def policy_iou_curves(results: dict, size=(3.2, 2.8)):
    """Mean IoU after each view per policy, one panel per group (two-object scenes, each single-object
    category). ``results`` ``{env: evaluate_test(...)}``; the active policy's line is the mean over
    seeds with the seeds' range shaded."""
    plt = _plt()
    panels = [(env, title, m) for env, res in results.items() for title, m in _episode_groups(res).items()]
    fig, axes = plt.subplots(1, len(panels), figsize=(size[0] * len(panels), size[1]), squeeze=False)
    for ax, (env, title, m) in zip(axes[0], panels):
        res = results[env]
        T = res["iou"]["random"].shape[1]
        x = np.arange(1, T + 1)
        for key, (color, ls) in POLICY_STYLE.items():
            if key in ("active", "tree"):
                if not res.get(key):
                    continue
                per = np.stack([res["iou"][k][m].mean(0) for k in res[key]])
                ax.fill_between(x, per.min(0), per.max(0), color=color, alpha=0.2, lw=0)
                ax.plot(x, per.mean(0), color=color, ls=ls, marker="o", label=f"{key} ({len(per)} seeds)")
            elif key in res["iou"]:
                ax.plot(x, res["iou"][key][m].mean(0), color=color, ls=ls, marker=".", label=key)
        ax.set_title(f"{env}, {title} ({int(m.sum())} episodes)", fontsize=9)
        ax.set_xlabel("views")
        ax.set_xticks(x)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("IoU")
    axes[0, -1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def reward_curves(histories: dict, smooth: int = 10, size=(4.6, 3.2)):
    """Mean episode return (sum of IoU gains, top) and the policy's entropy (bottom) against training
    episodes, per environment: the mean over seeds (moving average of ``smooth`` updates) with the
    seeds' range shaded.
    ``histories`` ``{env: {seed: history}}``."""
    plt = _plt()
    fig, axes = plt.subplots(2, len(histories), figsize=(size[0] * len(histories), 2 * size[1]), squeeze=False)
    for col, (env, hs) in enumerate(histories.items()):
        x = np.asarray(next(iter(hs.values()))["episodes"])
        for ax, key, ylabel, color in ((axes[0, col], "return", "return (IoU gain over 3 moves)", "tab:red"),
                                       (axes[1, col], "entropy", "policy entropy (nats)", "tab:blue")):
            curves = np.stack([_smooth(h[key], smooth) for h in hs.values()])
            ax.fill_between(x, curves.min(0), curves.max(0), color=color, alpha=0.2, lw=0, label="range over seeds")
            ax.plot(x, curves.mean(0), color=color, label=f"mean of {len(curves)} seeds")
            ax.set_title(f"{env}: REINFORCE training, {key}", fontsize=9)
            ax.set_xlabel("episodes")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def tree_policy_curves(histories: dict, size=(4.6, 3.2)):
    """The tree policy's training (:func:`garnet_lib.policy.fit_tree_policy`), per environment: the
    val trees' mean final IoU of its arg-max paths at each check (a line per seed; the kept check
    marked) and the expected final IoU under its probabilities on the training batch.
    ``histories`` ``{env: {seed: history}}``."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(histories), figsize=(size[0] * len(histories), size[1]), squeeze=False)
    for ax, (env, hs) in zip(axes[0], histories.items()):
        for k, (seed, h) in enumerate(hs.items()):
            color = f"C{k}"
            ax.plot(h["check_step"], h["val_iou"], color=color, marker=".", label=f"seed {seed}: val, arg-max")
            ax.plot(h["check_step"], h["train_value"], color=color, ls=":", label=f"seed {seed}: train, expected")
            if "best_step" in h:
                i = h["check_step"].index(h["best_step"])
                ax.plot([h["best_step"]], [h["val_iou"][i]], color=color, marker="*", ms=10)
        ax.set(xlabel="updates", ylabel="final IoU", title=f"{env}: tree policy")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def trajectories_figure(res: dict, dataset, episodes, policies=("oneway", "active_seed0"), size: float = 1.15):
    """Trajectories on the view sphere (azimuth across, elevation up; the grid of the 3 x 18 views)
    and the views each policy saw, for the test ``episodes`` (indices into ``res``)."""
    plt = _plt()
    sphere = dataset.sphere
    T = res["views"][policies[0]].shape[1]
    ncols = 4 + len(policies) * T
    fig = plt.figure(figsize=(ncols * size, len(episodes) * size * 1.15))
    gs = fig.add_gridspec(len(episodes), ncols)
    colors = ["tab:brown", "tab:red", "tab:blue", "tab:green"]
    for r, i in enumerate(episodes):
        ax = fig.add_subplot(gs[r, :4])
        ea = np.array([sphere.view_coords(v) for v in range(sphere.n_views)])
        ax.scatter(ea[:, 1], ea[:, 0], s=6, c="0.8")
        for k, name in enumerate(policies):
            e, a = np.array([sphere.view_coords(v) for v in res["views"][name][i]]).T
            # unwrap azimuth so a step across 0/360 is drawn as one step
            a = a.astype(float)
            for t in range(1, len(a)):
                d = (a[t] - a[t - 1] + sphere.n_azim / 2) % sphere.n_azim - sphere.n_azim / 2
                a[t] = a[t - 1] + d
            off = (k - (len(policies) - 1) / 2) * 0.08
            ax.plot(a, e + off, "-o", color=colors[k % 4], ms=3, lw=1.2,
                    label=f"{name}: IoU {res['iou'][name][i, 0]:.2f}→{res['iou'][name][i, -1]:.2f}")
            ax.plot(a[0], e[0] + off, "s", color="k", ms=4)
        ax.set_yticks(range(sphere.n_elev), [f"{x:.0f}°" for x in sphere.elevations], fontsize=6)
        ax.set_xlabel("azimuth step (20°)", fontsize=6)
        ax.tick_params(labelsize=6)
        ax.set_ylim(-0.5, sphere.n_elev - 0.5)
        ax.legend(fontsize=5, loc="upper left", bbox_to_anchor=(0, -0.35), frameon=False)
        ax.set_title(f"scene {res['scene'][i]}, first view {res['first_view'][i]}", fontsize=7)
        for k, name in enumerate(policies):
            for t, v in enumerate(res["views"][name][i]):
                axi = fig.add_subplot(gs[r, 4 + k * T + t])
                axi.imshow(dataset.a["rgb"][res["scene"][i], v])
                axi.set_xticks([])
                axi.set_yticks([])
                for sp in axi.spines.values():
                    sp.set_color(colors[k % 4])
                    sp.set_linewidth(2)
                axi.set_title(f"{name.split('_')[0]} {t + 1}: {res['iou'][name][i, t]:.2f}", fontsize=6)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------
# Notebook 07: results at a glance
# ---------------------------------------------------------------------------------------------

def show_saved(names) -> list[str]:
    """Show figures other notebooks saved under :func:`garnet_lib.utils.figures_dir` inline (the very
    files, not redrawn); returns the names that are missing (their notebook has not run)."""
    from IPython.display import Image, display

    from .utils import figures_dir

    missing = []
    for name in names:
        path = figures_dir() / name
        if path.exists():
            display(Image(filename=str(path)))
        else:
            missing.append(name)
    return missing
