"""Pictures: galleries, contact sheets, view panels, voxel renderings and curves (matplotlib)."""
from __future__ import annotations

import numpy as np

from .camera import ViewSphere

INSTANCE_COLORS = np.array([[0.85, 0.85, 0.85], [0.90, 0.35, 0.20], [0.20, 0.50, 0.90],
                            [0.30, 0.75, 0.35], [0.80, 0.70, 0.20]])


def _plt():
    import matplotlib.pyplot as plt

    return plt


def save(fig, name: str, dpi: int = 110):
    """Save ``fig`` as ``figures/<name>`` (see ``utils.figures_dir``) and return the path."""
    from .utils import figures_dir

    path = figures_dir() / name
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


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


def shape_gallery(categories, n_per: int, seed: int, image_size: int = 96, view: tuple = (30.0, 35.0)):
    """Render ``n_per`` random shapes of each category alone (no table), one row per category."""
    from .render import render_views
    from .scenes import Scene, SceneObject
    from .shapes import make_shape

    sphere = ViewSphere(elevations=(view[0],), azimuth_step=view[1] if 360 % view[1] == 0 else 30.0,
                        radius=2.2, fov_deg=30.0)
    imgs, titles = [], []
    for ci, cat in enumerate(categories):
        rng = np.random.default_rng([seed, ci])
        for k in range(n_per):
            shape = make_shape(cat, rng)
            out = render_views(Scene("single", [SceneObject(shape, cat, 1)]), sphere, image_size, views=[1])
            imgs.append(out["rgb"][0])
            titles.append(cat if k == 0 else "")
    return image_grid(imgs, titles, ncols=n_per, size=1.5)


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


def voxel_image(labels: np.ndarray, ax=None, title: str | None = None, colors=None, elev=25, azim=-60):
    """Draw ``(S, S, S)`` labels (``[k, j, i]`` = (z, y, x) of the grid frame; 0 empty) as cubes.

    Drawn with the grid's ``x`` right, ``y`` down (as the reference camera sees it, y flipped
    to point up on screen) and ``z`` (depth) into the picture.
    """
    plt = _plt()
    if ax is None:
        fig = plt.figure(figsize=(4, 4))
        ax = fig.add_subplot(projection="3d")
    colors = INSTANCE_COLORS if colors is None else colors
    lab = np.asarray(labels)
    # to plot axes (x, depth, up): x = i, depth = k, up = S - 1 - j
    vol = np.transpose(lab, (2, 0, 1))[:, :, ::-1]
    filled = vol > 0
    facecolors = np.zeros(vol.shape + (4,))
    facecolors[..., :3] = colors[vol % len(colors)]
    facecolors[..., 3] = 1.0
    ax.voxels(filled, facecolors=facecolors, edgecolor=(0, 0, 0, 0.15), linewidth=0.2)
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


def reconstruction_figure(batch: dict, preds: dict, items, threshold: float = 0.4, size: float = 1.9):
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
