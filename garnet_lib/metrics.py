"""Metrics: pure functions of tensors and arrays (IoU, per-view and per-category means, shells).

Conventions
-----------
- One fixed threshold for every table, the profile's ``TrainConfig.iou_threshold`` (0.4, as
  3D-R2N2): a voxel is predicted occupied when ``p >= threshold``. Every function takes the
  threshold as an argument; none has a default of its own. Boolean predictions are taken as they
  are. Targets are occupied where ``target > 0.5``.
- IoU of an empty prediction against an empty target is defined as 1 (perfect agreement).
- Per-category averages count a scene once for *each* of its object categories (a two-object
  scene "mug+bowl" counts toward both "mug" and "bowl").
- The area under the IoU-per-view curve is the mean of the per-view IoUs over views 1..T (the
  trapezoid rule would weigh the first and last view half; the plain mean is what is reported).
- Error bars are 95% percentile intervals of a seeded bootstrap over *test scenes*
  (:func:`bootstrap_ci`): a scene's sequences are resampled together, so two walks of one scene
  do not count as independent evidence.

Evaluation over data sets is :mod:`garnet_lib.evaluation`; tables and files are
:mod:`garnet_lib.tables`.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .config import CATEGORIES


# ---------------------------------------------------------------------------------------------
# IoU
# ---------------------------------------------------------------------------------------------

def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    return torch.as_tensor(np.asarray(x))


def binarize(pred, threshold: float) -> torch.Tensor:
    """Boolean occupancy: ``pred`` as is if boolean, else ``pred >= threshold``."""
    p = _as_tensor(pred)
    if p.dtype == torch.bool:
        return p
    return p.float() >= threshold


def iou(pred, target, threshold: float) -> torch.Tensor:
    """Batched IoU: ``pred`` and ``target`` are ``(B, ...)``; returns ``(B,)`` float64.

    ``pred`` holds probabilities (occupied where ``p >= threshold``) or booleans; ``target`` is
    occupied where ``> 0.5`` (or boolean). IoU of empty vs empty is 1.
    """
    p = binarize(pred, threshold)
    t = _as_tensor(target)
    t = t if t.dtype == torch.bool else t.float() > 0.5
    if p.shape != t.shape:
        raise ValueError(f"prediction shape {tuple(p.shape)} != target shape {tuple(t.shape)}")
    p = p.reshape(p.shape[0], -1)
    t = t.reshape(t.shape[0], -1).to(p.device)
    inter = (p & t).sum(1).double()
    union = (p | t).sum(1).double()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union)).cpu()


def per_view_iou(pred, target, threshold: float) -> torch.Tensor:
    """``pred`` ``(B, T, 1, S, S, S)`` after each view vs ``target`` ``(B, 1, S, S, S)``: ``(B, T)``."""
    p = _as_tensor(pred)
    t = _as_tensor(target)
    if p.dim() != t.dim() + 1:
        raise ValueError(f"per-view prediction {tuple(p.shape)} must have one more dim than target {tuple(t.shape)}")
    B, T = p.shape[:2]
    t = t.unsqueeze(1).expand(B, T, *t.shape[1:])
    return iou(p.reshape(B * T, *p.shape[2:]), t.reshape(B * T, *t.shape[2:]), threshold).reshape(B, T)


# ---------------------------------------------------------------------------------------------
# Aggregates of per-sequence results ({"iou": (N, T), "categories": (N, 2), ...})
# ---------------------------------------------------------------------------------------------

def category_names(cat_idx) -> list[str]:
    """Category names of one scene's ``object_categories`` (``-1`` entries skipped)."""
    return [CATEGORIES[int(c)] for c in np.asarray(cat_idx).ravel() if int(c) >= 0]


def mean_per_view(results) -> np.ndarray:
    """Mean IoU per view ``(T,)`` of :func:`evaluate` results (or an ``(N, T)`` array)."""
    a = np.asarray(results["iou"] if isinstance(results, dict) else results, dtype=np.float64)
    return a.mean(axis=0)


def area_under_curve(per_view) -> float:
    """Area under the IoU-per-view curve: the mean over views 1..T."""
    return float(np.mean(np.asarray(per_view, dtype=np.float64)))


#: The bootstrap of every error bar: resamples and seed (fixed, so a rerun gives the same bytes).
BOOTSTRAP = {"n_boot": 2000, "seed": 0, "level": 0.95}


def bootstrap_means(values, scene, n_boot: int | None = None, seed: int | None = None, runs=None) -> np.ndarray:
    """The resampled means ``(n_boot, T)`` of :func:`bootstrap_ci` (``values (N, T)``), for a
    statistic of the means (e.g. Table 3's ratio of means, :func:`garnet_lib.policy.percent_increase`)."""
    n_boot = int(BOOTSTRAP["n_boot"] if n_boot is None else n_boot)
    seed = int(BOOTSTRAP["seed"] if seed is None else seed)
    v = np.asarray(values, dtype=np.float64)
    scene = np.asarray(scene)
    if v.ndim != 2 or scene.shape != (v.shape[0],) or v.shape[0] == 0:
        raise ValueError(f"bootstrap_ci needs values (N, T) or (N,) and scene (N,) with N >= 1; got "
                         f"{v.shape} and {scene.shape}")
    if n_boot < 1:
        raise ValueError(f"bootstrap_ci needs n_boot >= 1, got {n_boot}")
    ids, inv = np.unique(scene, return_inverse=True)
    rng = np.random.default_rng(seed)
    draws = rng.integers(len(ids), size=(n_boot, len(ids)))
    mult = np.stack([np.bincount(d, minlength=len(ids)) for d in draws]).astype(np.float64)  # (B, n_scenes)
    if runs is None:
        sums = np.zeros((len(ids), v.shape[1]))
        np.add.at(sums, inv, v)
        counts = np.bincount(inv, minlength=len(ids)).astype(np.float64)
        return (mult @ sums) / (mult @ counts)[:, None]
    run = np.asarray(runs)  # the runs are drawn after the scenes, independently
    if run.shape != scene.shape:
        raise ValueError(f"bootstrap_ci: runs must be (N,) like scene, got {run.shape} and {scene.shape}")
    rids, rinv = np.unique(run, return_inverse=True)
    sums = np.zeros((len(ids), len(rids), v.shape[1]))
    np.add.at(sums, (inv, rinv), v)
    counts = np.zeros((len(ids), len(rids)))
    np.add.at(counts, (inv, rinv), 1.0)
    rdraws = rng.integers(len(rids), size=(n_boot, len(rids)))
    rmult = np.stack([np.bincount(d, minlength=len(rids)) for d in rdraws]).astype(np.float64)
    weight = np.einsum("bs,br,sr->b", mult, rmult, counts)
    return np.einsum("bs,br,srt->bt", mult, rmult, sums) / weight[:, None]


def bootstrap_ci(values, scene, n_boot: int | None = None, seed: int | None = None,
                 level: float | None = None, runs=None) -> dict:
    """Mean and percentile confidence interval of per-sequence values, bootstrapping over scenes
    (and over training runs, given ``runs``).

    Args:
        values: ``(N, T)`` (or ``(N,)``) per-sequence numbers, e.g. IoU after each view.
        scene: ``(N,)`` the scene of each sequence; each draw picks as many scenes as there are,
            with replacement, and takes all of a picked scene's sequences.
        runs: ``(N,)`` the training run (a policy's seed) each row comes from, or ``None``. Given,
            each draw also picks as many runs as there are, with replacement, independently of the
            scenes, and a row counts as often as its scene times as often as its run: the interval
            then holds the spread over seeds as well as over scenes.
        n_boot, seed, level: default :data:`BOOTSTRAP`.
    Returns ``{"mean": (T,), "lo": (T,), "hi": (T,)}`` (scalars for 1-D ``values``): the plain mean
    over sequences and the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the resampled
    means (each draw's mean weighs every drawn sequence equally; :func:`bootstrap_means`).
    """
    level = float(BOOTSTRAP["level"] if level is None else level)
    if not 0 < level < 1:
        raise ValueError(f"bootstrap_ci needs 0 < level < 1 and n_boot >= 1, got {level}, {n_boot}")
    v = np.asarray(values, dtype=np.float64)
    one_d = v.ndim == 1
    v = v[:, None] if one_d else v
    means = bootstrap_means(v, scene, n_boot, seed, runs)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    out = {"mean": v.mean(axis=0), "lo": lo, "hi": hi}
    return {k: float(x[0]) for k, x in out.items()} if one_d else out


def verdict(lo: float, hi: float) -> str:
    """The verdict of a claimed positive difference from its confidence interval ``[lo, hi]``:
    ``holds`` (above 0), ``reversed`` (below 0) or ``not resolved`` (it contains 0). The one rule of
    every claims table."""
    return "holds" if lo > 0 else "reversed" if hi < 0 else "not resolved"


def per_category(results: dict) -> dict:
    """``{category name: (T,) mean IoU}``; a scene counts once for each of its categories."""
    out = {}
    cats = np.asarray(results["categories"])
    for ci, name in enumerate(CATEGORIES):
        sel = np.any(cats == ci, axis=1)
        if sel.any():
            out[name] = results["iou"][sel].mean(axis=0)
    return out


def count_per_category(results: dict) -> dict:
    cats = np.asarray(results["categories"])
    return {name: int(np.any(cats == ci, axis=1).sum()) for ci, name in enumerate(CATEGORIES)
            if np.any(cats == ci)}


# ---------------------------------------------------------------------------------------------
# Surface shells against ground truth (notebook 02)
# ---------------------------------------------------------------------------------------------

def _np(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def dilate(x, r: int = 1) -> np.ndarray:
    """Binary dilation of an ``(S, S, S)`` grid by a ``(2r+1)^3`` cube."""
    t = torch.from_numpy(np.asarray(_np(x) > 0.5, dtype=np.float32))[None, None]
    return F.max_pool3d(t, 2 * r + 1, stride=1, padding=r)[0, 0].numpy() > 0.5


def shell_stats(shells, occupancy) -> dict:
    """Precision and coverage of surface shells ``(T, S, S, S)`` (> 0.5) against a GT occupancy.

    - ``on_gt[t]``: fraction of view ``t``'s shell voxels that are occupied in the GT;
    - ``near_gt[t]``: the same on the GT dilated by one voxel;
    - ``coverage[t]``: fraction of GT voxels in the union of shells ``0..t``;
    - ``coverage_near[t]``: fraction of GT voxels within one voxel of that union.
    """
    sh = _np(shells) > 0.5
    occ = _np(occupancy) > 0.5
    near = dilate(occ)
    frac = lambda m, s: float(m[s].mean()) if s.any() else float("nan")  # noqa: E731
    union = np.zeros_like(occ)
    out = {"on_gt": [], "near_gt": [], "coverage": [], "coverage_near": []}
    for s in sh:
        union |= s
        out["on_gt"].append(frac(occ, s))
        out["near_gt"].append(frac(near, s))
        out["coverage"].append(float((union & occ).sum() / max(occ.sum(), 1)))
        out["coverage_near"].append(float((dilate(union) & occ).sum() / max(occ.sum(), 1)))
    return {k: np.array(v) for k, v in out.items()}
