"""3D instance segmentation and classification in the memory (Sec. 3.2, Table 4), and amodal 2D.

From a model's outputs for one sequence after view ``t`` -- occupancy probabilities
``(S, S, S)``, embeddings ``(E, S/2, S/2, S/2)`` and class logits ``(C, S/2, S/2, S/2)``, all in
the first view's memory frame (:mod:`garnet_lib.camera`) -- the paper's procedure is:

1. **Occupied voxels**: voxels with predicted occupancy ``>= OCCUPIED`` (0.5) are kept, the rest
   discarded. Embeddings and logits are brought to the occupancy's resolution ``S`` by nearest
   upsampling (each half-resolution cell covers its 2^3 voxels), so that segments are scored on
   the same grid as occupancy.
2. **k-means** (scikit-learn) on the kept voxels' embeddings with ``k`` the number of objects
   (:func:`cluster_voxels`), or, when the number is unknown, an oversegmentation with
   ``k = OVERSEGMENT_K`` (8) followed by merging (:func:`merge_sequence`).
3. **Merging.** The paper merges "clusters whose ratio of the number of adjacent voxels to the
   volume of the larger of the two clusters, R, is the largest" until ``R < 1.5``, without
   defining adjacency. Here: two voxels are adjacent when they are 26-neighbours (they share a
   face, an edge or a corner), and ``R(a, b) = (number of adjacent voxel pairs (u, v), u in a,
   v in b) / max(|a|, |b|)``. A flat interface between two halves of one blob contributes about
   9 pairs per interface voxel, so two halves of a blob of side ``n`` have ``R`` near ``18 / n``
   (large), while two objects separated by free space have ``R = 0`` and two objects touching at a
   small contact a small ``R``. The pair of largest ``R`` is merged while ``R >= threshold``
   (``MERGE_THRESHOLD`` = 1.5, the paper's number; notebook 04 shows how the results depend on it).
4. **Matching** (:func:`match_segments`): the optimal one-to-one assignment between predicted
   segments and ground-truth objects maximizing the total IoU (scipy's ``linear_sum_assignment``);
   a scene's score is the mean IoU over its ground-truth objects (an unmatched object scores 0),
   then the mean over scenes. An empty prediction scores 0, never NaN.
5. **Classification** (:func:`segment_classes`): each segment takes the arg-max of its voxels'
   averaged class logits; a ground-truth object is classified correctly when its matched segment's
   class is its class (an unmatched object counts as wrong).

Amodal 2D (:func:`project_segments`): each segment's voxels are cast into an input view as cubes
(exact ray-box intersection with Open3D's ``RaycastingScene``): the *amodal* mask of a segment is
every pixel whose ray crosses one of its voxels, hidden parts included; the *visible* map is the
segment whose voxel a ray meets first.
"""
from __future__ import annotations

import numpy as np
import torch

from .camera import Grid, ViewSphere, pixel_ray_directions, relative_rotation_torch
from .config import multi_class_index
from .evalcache import memoize
from .metrics import per_view_iou
from .utils import import_open3d

#: Voxels whose predicted occupancy is below this are discarded before clustering (the paper's 0.5).
OCCUPIED = 0.5
#: k of the oversegmentation when the number of objects is unknown (the paper's Figure 5).
OVERSEGMENT_K = 8
#: Merge while the largest adjacency ratio R is at least this (the paper: "stop merging when R < 1.5").
MERGE_THRESHOLD = 1.5
#: scikit-learn KMeans settings: restarts and seed (fixed: a rerun gives the same segments).
KMEANS = {"n_init": 4, "seed": 0}
#: The 13 offsets that, with their negatives, make the 26-neighbourhood.
_HALF_NEIGHBOURHOOD = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)]


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _check_grid(x: np.ndarray, name: str, dims: int = 3) -> None:
    if x.ndim != dims or len(set(x.shape[-3:])) != 1:
        raise ValueError(f"{name} must be a cubic {'(S, S, S)' if dims == 3 else '(C, S, S, S)'} grid, got {x.shape}")


def upsample_to(x, size: int) -> np.ndarray:
    """``(C, s, s, s)`` half-resolution features -> ``(C, S, S, S)`` by nearest upsampling
    (``S`` a multiple of ``s``): voxel ``[k, j, i]`` takes cell ``[k // f, j // f, i // f]``."""
    x = _np(x)
    _check_grid(x, "features", dims=4)
    s = x.shape[-1]
    if size % s:
        raise ValueError(f"cannot upsample a {s}^3 grid to {size}^3: {size} is not a multiple of {s}")
    f = size // s
    return x.repeat(f, axis=1).repeat(f, axis=2).repeat(f, axis=3)


# ---------------------------------------------------------------------------------------------
# Clustering
# ---------------------------------------------------------------------------------------------

def kmeans(points: np.ndarray, k: int, seed: int | None = None) -> np.ndarray:
    """Cluster ``(N, E)`` points into ``k`` clusters: ``(N,)`` labels in ``0..k-1`` (scikit-learn
    ``KMeans``, ``KMEANS["n_init"]`` restarts, seeded). ``ValueError`` if ``k`` exceeds ``N``."""
    from sklearn.cluster import KMeans

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2:
        raise ValueError(f"kmeans expects points (N, E), got {points.shape}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if k > len(points):
        raise ValueError(f"k = {k} clusters asked for, but there are only {len(points)} points (voxels) to cluster")
    seed = KMEANS["seed"] if seed is None else int(seed)
    km = KMeans(n_clusters=int(k), n_init=KMEANS["n_init"], random_state=seed)
    return km.fit_predict(points).astype(np.int64)


def cluster_voxels(embeddings, occupied, k: int, seed: int | None = None) -> np.ndarray:
    """k-means segments of the occupied voxels.

    Args:
        embeddings: ``(E, S, S, S)`` per-voxel embeddings (see :func:`upsample_to`);
        occupied: ``(S, S, S)`` bool, the voxels to cluster; k: the number of clusters.
    Returns:
        ``(S, S, S)`` int64 labels: 0 for discarded voxels, ``1..m`` the clusters, ``m <= k`` (fewer
        when the embeddings have fewer than ``k`` distinct values), numbered in C order of first
        appearance; all zeros when no voxel is occupied (an empty prediction). ``ValueError`` when ``k`` exceeds the number of
        occupied voxels or the shapes disagree.
    """
    emb, occ = _np(embeddings), _np(occupied).astype(bool)
    _check_grid(occ, "occupied")
    if emb.ndim != 4 or emb.shape[1:] != occ.shape:
        raise ValueError(f"embeddings must be (E, S, S, S) matching occupied {occ.shape}, got {emb.shape}")
    out = np.zeros(occ.shape, dtype=np.int64)
    n = int(occ.sum())
    if n == 0:
        return out
    out[occ] = kmeans(emb[:, occ].T, k, seed) + 1
    return relabel(out)


def relabel(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered ``1..m`` in order of first appearance in C order (0 stays 0)."""
    labels = np.asarray(labels)
    ids = [int(v) for v in dict.fromkeys(labels.ravel().tolist()) if v > 0]
    lut = np.zeros(int(labels.max(initial=0)) + 1, dtype=np.int64)
    lut[ids] = np.arange(1, len(ids) + 1)
    return lut[labels]


def adjacency(labels: np.ndarray) -> np.ndarray:
    """``(n + 1, n + 1)`` symmetric counts of adjacent voxel pairs between labels (``n = max``).

    ``A[a, b]`` (a != b, both > 0) is the number of unordered pairs of 26-neighbouring voxels
    ``(u, v)`` with ``u`` in ``a`` and ``v`` in ``b``; row and column 0 (empty space) and the
    diagonal are 0."""
    lab = np.asarray(labels, dtype=np.int64)
    _check_grid(lab, "labels")
    n = int(lab.max(initial=0))
    A = np.zeros((n + 1, n + 1), dtype=np.int64)
    S = lab.shape[0]
    for d in _HALF_NEIGHBOURHOOD:
        src = tuple(slice(max(0, -o), S - max(0, o)) for o in d)
        dst = tuple(slice(max(0, o), S - max(0, -o)) for o in d)
        a, b = lab[src].ravel(), lab[dst].ravel()
        keep = (a > 0) & (b > 0) & (a != b)
        np.add.at(A, (a[keep], b[keep]), 1)
    return A + A.T


def merge_sequence(labels: np.ndarray) -> list[tuple[int, int, float]]:
    """The greedy merges of the oversegmentation ``labels`` ``(S, S, S)``, all the way down.

    At each step the pair ``(a, b)`` of largest ratio ``R = A[a, b] / max(|a|, |b|)``
    (:func:`adjacency`; see the module docstring) is merged (``b`` into ``a``, ``a < b``), as long as
    some pair is adjacent. Returns ``[(a, b, R), ...]`` in order; the labels refer to the original
    segments (``a`` keeps its number). The sequence does not depend on the stopping threshold, so
    :func:`apply_merges` replays it for any threshold."""
    lab = np.asarray(labels, dtype=np.int64)
    A = adjacency(lab).astype(np.float64)
    vol = np.bincount(lab.ravel(), minlength=A.shape[0]).astype(np.float64)
    alive = [i for i in range(1, A.shape[0]) if vol[i] > 0]
    steps = []
    while len(alive) > 1:
        best = None
        for i, a in enumerate(alive):
            for b in alive[i + 1:]:
                if A[a, b] > 0:
                    r = A[a, b] / max(vol[a], vol[b])
                    if best is None or r > best[2]:
                        best = (a, b, float(r))
        if best is None:
            break
        a, b, _ = best
        steps.append(best)
        A[a, :] += A[b, :]
        A[:, a] += A[:, b]
        A[a, a] = 0.0
        A[b, :] = 0.0
        A[:, b] = 0.0
        vol[a] += vol[b]
        vol[b] = 0.0
        alive.remove(b)
    return steps


def apply_merges(labels: np.ndarray, steps, threshold: float = MERGE_THRESHOLD) -> np.ndarray:
    """Replay :func:`merge_sequence`'s ``steps`` while their ratio is ``>= threshold`` (the paper:
    stop merging when ``R < threshold``); returns the merged labels renumbered ``1..m``."""
    if not np.isfinite(threshold) or threshold < 0:
        raise ValueError(f"merge threshold must be a finite number >= 0, got {threshold!r}")
    lab = np.asarray(labels, dtype=np.int64)
    lut = np.arange(int(lab.max(initial=0)) + 1)
    for a, b, r in steps:
        if r < threshold:
            break
        lut[lut == b] = lut[a]
    return relabel(lut[lab])


def merge_clusters(labels: np.ndarray, threshold: float = MERGE_THRESHOLD) -> np.ndarray:
    """Merge an oversegmentation until no adjacent pair has ``R >= threshold`` (see the module
    docstring): ``(S, S, S)`` int labels in, merged labels ``1..m`` out."""
    return apply_merges(labels, merge_sequence(labels), threshold)


def oversegment(embeddings, occupancy, k: int = OVERSEGMENT_K, seed: int | None = None) -> np.ndarray:
    """k-means with ``k`` clusters (default :data:`OVERSEGMENT_K`) on the voxels of ``occupancy``
    ``(S, S, S)`` at or above :data:`OCCUPIED`, embeddings ``(E, s, s, s)`` upsampled to ``S``.
    With fewer occupied voxels than ``k``, every voxel is its own segment. ``(S, S, S)`` labels."""
    occ = _np(occupancy) >= OCCUPIED
    _check_grid(occ, "occupancy")
    emb = upsample_to(embeddings, occ.shape[0])
    return cluster_voxels(emb, occ, min(int(k), max(1, int(occ.sum()))), seed)


def segment(embeddings, occupancy, n_objects: int | None = None, k: int = OVERSEGMENT_K,
            threshold: float = MERGE_THRESHOLD, seed: int | None = None) -> np.ndarray:
    """The paper's segmentation of one scene: ``(S, S, S)`` labels, 0 empty, ``1..m`` segments.

    Args:
        embeddings: ``(E, s, s, s)`` (any ``s`` dividing ``S``; upsampled to ``S``);
        occupancy: ``(S, S, S)`` predicted probabilities (voxels below :data:`OCCUPIED` are discarded);
        n_objects: k of k-means when known; ``None``: :func:`oversegment` with ``k`` and
            :func:`merge_clusters` at ``threshold``.
    """
    if n_objects is not None:
        if isinstance(n_objects, bool) or not isinstance(n_objects, (int, np.integer)) or n_objects < 1:
            raise ValueError(f"n_objects must be a positive integer or None (unknown), got {n_objects!r}")
        return oversegment(embeddings, occupancy, int(n_objects), seed)
    return merge_clusters(oversegment(embeddings, occupancy, k, seed), threshold)


# ---------------------------------------------------------------------------------------------
# Matching, classification
# ---------------------------------------------------------------------------------------------

def iou_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``(n_gt, n_pred)`` IoU of every ground-truth object ``1..n_gt`` with every segment ``1..n_pred``."""
    p, g = np.asarray(pred, dtype=np.int64), np.asarray(gt, dtype=np.int64)
    if p.shape != g.shape:
        raise ValueError(f"prediction and ground truth must have the same shape, got {p.shape} and {g.shape}")
    if (p < 0).any() or (g < 0).any():
        raise ValueError("labels must be >= 0 (0: empty)")
    n_p, n_g = int(p.max(initial=0)), int(g.max(initial=0))
    inter = np.zeros((n_g + 1, n_p + 1))
    np.add.at(inter, (g.ravel(), p.ravel()), 1)
    inter = inter[1:, 1:]
    size_g = np.bincount(g.ravel(), minlength=n_g + 1)[1:].astype(np.float64)
    size_p = np.bincount(p.ravel(), minlength=n_p + 1)[1:].astype(np.float64)
    union = size_g[:, None] + size_p[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def match_segments(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Optimal one-to-one matching of segments to ground-truth objects (maximum total IoU).

    Returns ``iou`` ``(n_gt,)`` per object (0 for an object left unmatched, e.g. when there are
    fewer segments than objects), ``mean`` (their mean; 0 for an empty prediction), ``segment_of``
    ``(n_gt,)`` the matched segment of each object (0: none) and ``matrix`` (:func:`iou_matrix`).
    ``ValueError`` when the ground truth has no object."""
    from scipy.optimize import linear_sum_assignment

    M = iou_matrix(pred, gt)
    n_g, n_p = M.shape
    if n_g == 0:
        raise ValueError("the ground truth has no object to match")
    iou, seg = np.zeros(n_g), np.zeros(n_g, dtype=np.int64)
    if n_p:
        rows, cols = linear_sum_assignment(M, maximize=True)
        iou[rows] = M[rows, cols]
        seg[rows] = cols + 1
    return {"iou": iou, "mean": float(iou.mean()), "segment_of": seg, "matrix": M}


def segment_classes(class_logits, labels: np.ndarray) -> np.ndarray:
    """``(m + 1,)`` class of each segment ``1..m`` (entry 0 is -1): the arg-max of the mean of its
    voxels' logits. ``class_logits``: ``(C, s, s, s)`` (upsampled to the labels' ``S``)."""
    lab = np.asarray(labels, dtype=np.int64)
    _check_grid(lab, "labels")
    logits = upsample_to(class_logits, lab.shape[0]).reshape(_np(class_logits).shape[0], -1)
    m = int(lab.max(initial=0))
    out = -np.ones(m + 1, dtype=np.int64)
    flat = lab.ravel()
    for s in range(1, m + 1):
        sel = flat == s
        if sel.any():
            out[s] = int(logits[:, sel].mean(axis=1).argmax())
    return out


def object_predictions(match: dict, classes_of_segments: np.ndarray) -> np.ndarray:
    """``(n_gt,)`` predicted class of each ground-truth object: its matched segment's class, -1 if none."""
    seg = match["segment_of"]
    return np.where(seg > 0, classes_of_segments[np.clip(seg, 0, len(classes_of_segments) - 1)], -1)


# ---------------------------------------------------------------------------------------------
# The Table 4 evaluation
# ---------------------------------------------------------------------------------------------

def default_thresholds() -> np.ndarray:
    """The merge thresholds of the sensitivity sweep: 0 (merge every adjacent pair) to 4."""
    return np.round(np.concatenate([np.arange(0.0, 1.0, 0.25), np.arange(1.0, 4.01, 0.5)]), 2)


@memoize("segmentation", skip=("progress",))
def evaluate_segmentation(model, dataset, occupancy_threshold: float, batch_size: int = 4, device=None,
                          merge_thresholds=None, max_items: int | None = None, progress: bool = False,
                          seed: int | None = None, merge_threshold: float = MERGE_THRESHOLD) -> dict:
    """Segmentation, classification and occupancy of ``model`` after each view of every sequence.

    ``model``: a segmentation model (``grnn_seg``: ``embeddings``, ``class_logits`` and
    ``occupancy_logits`` out) evaluated in fp32 on ``dataset`` (two-object test sequences).
    ``occupancy_threshold``: the IoU threshold of occupancy (the profile's, as Table 1);
    segmentation discards voxels below :data:`OCCUPIED`.

    Returns (``N`` sequences, ``T`` views, ``K`` thresholds): ``occupancy_iou (N, T)``,
    ``seg_iou_known``/``seg_iou_estimated (N, T)`` (k = number of objects / oversegment-and-merge at
    ``merge_threshold``), ``accuracy_known``/``accuracy_estimated (N, T)`` (share of a scene's
    objects classified right), ``n_found (N, T)`` (segments after merging), ``sweep_thresholds (K,)``,
    ``sweep_seg_iou``/``sweep_n_found (N, T, K)``, ``n_objects (N,)``, ``object_classes (N, n)``,
    ``scene (N,)``.
    """
    from .evaluation import dataset_batches, device_of, inference

    device = device_of(model, device)
    thresholds = np.asarray(default_thresholds() if merge_thresholds is None else merge_thresholds, dtype=np.float64)
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    keys = ("occupancy_iou", "seg_iou_known", "seg_iou_estimated", "accuracy_known", "accuracy_estimated",
            "n_found", "sweep_seg_iou", "sweep_n_found")
    res = {k: [] for k in keys}
    scenes, n_objects, classes_all = [], [], []
    with inference(model):
        for count, batch in dataset_batches(dataset, n, batch_size, device, progress, desc="segment"):
            out = model(batch)
            probs = torch.sigmoid(out["occupancy_logits"].float())
            res["occupancy_iou"].append(per_view_iou(probs, batch["occupancy"], occupancy_threshold).numpy())
            emb, logits = _np(out["embeddings"].float()), _np(out["class_logits"].float())
            gts, cls = _np(batch["instance_grid"]), multi_class_index(_np(batch["object_categories"]))
            for b in range(count):
                row = {k: [] for k in keys if k != "occupancy_iou"}
                n_obj = int(gts[b].max())
                for t in range(probs.shape[1]):
                    occ = _np(probs[b, t, 0])
                    truth = cls[b][:n_obj]
                    known = segment(emb[b, t], occ, n_objects=n_obj, seed=seed)
                    m_known = match_segments(known, gts[b])
                    pred_known = object_predictions(m_known, segment_classes(logits[b, t], known))
                    over = oversegment(emb[b, t], occ, OVERSEGMENT_K, seed)
                    steps = merge_sequence(over)
                    merged = apply_merges(over, steps, merge_threshold)
                    m_est = match_segments(merged, gts[b])
                    pred_est = object_predictions(m_est, segment_classes(logits[b, t], merged))
                    row["seg_iou_known"].append(m_known["mean"])
                    row["accuracy_known"].append(float((pred_known == truth).mean()))
                    row["seg_iou_estimated"].append(m_est["mean"])
                    row["accuracy_estimated"].append(float((pred_est == truth).mean()))
                    row["n_found"].append(int(merged.max(initial=0)))
                    sweep = [apply_merges(over, steps, th) for th in thresholds]
                    row["sweep_seg_iou"].append([match_segments(s, gts[b])["mean"] for s in sweep])
                    row["sweep_n_found"].append([int(s.max(initial=0)) for s in sweep])
                for k, v in row.items():
                    res[k].append(np.asarray(v))
                n_objects.append(n_obj)
                classes_all.append(cls[b])
            scenes.append(_np(batch["scene"]))
    out = {k: (np.concatenate(v) if k == "occupancy_iou" else np.stack(v)).astype(np.float64) for k, v in res.items()}
    out.update(sweep_thresholds=thresholds, n_objects=np.asarray(n_objects), object_classes=np.stack(classes_all),
               scene=np.concatenate(scenes), occupancy_threshold=float(occupancy_threshold),
               merge_threshold=float(merge_threshold))
    return out


def segment_batch(model, batch: dict, seed: int | None = None, threshold: float = MERGE_THRESHOLD) -> list[dict]:
    """The segmentations of every sequence of one ``batch`` after each view, for figures.

    Per sequence ``b``: ``known``, ``over``, ``merged`` ``(T, S, S, S)`` labels (k known; the
    oversegmentation with :data:`OVERSEGMENT_K`; merged at ``threshold``), ``classes_known`` and
    ``classes_merged`` (per view, each segment's class, :func:`segment_classes`), ``match_known``
    (per view, :func:`match_segments`) and ``occupancy`` ``(T, S, S, S)`` probabilities."""
    from .evaluation import inference

    with inference(model):
        out = model(batch)
    probs = _np(torch.sigmoid(out["occupancy_logits"].float()))[:, :, 0]
    emb, logits = _np(out["embeddings"].float()), _np(out["class_logits"].float())
    res = []
    for b in range(probs.shape[0]):
        gt = _np(batch["instance_grid"][b])
        n_obj = int(gt.max())
        r = {k: [] for k in ("known", "over", "merged", "classes_known", "classes_merged", "match_known")}
        for t in range(probs.shape[1]):
            known = segment(emb[b, t], probs[b, t], n_objects=n_obj, seed=seed)
            over = oversegment(emb[b, t], probs[b, t], OVERSEGMENT_K, seed)
            merged = merge_clusters(over, threshold)
            r["known"].append(known)
            r["over"].append(over)
            r["merged"].append(merged)
            r["classes_known"].append(segment_classes(logits[b, t], known))
            r["classes_merged"].append(segment_classes(logits[b, t], merged))
            r["match_known"].append(match_segments(known, gt))
        for k in ("known", "over", "merged"):
            r[k] = np.stack(r[k])
        r["occupancy"] = probs[b]
        res.append(r)
    return res


def majority_class_accuracy(train_classes, test_classes) -> dict:
    """The floor of classification: always guess the most common class of the *training* objects.

    ``*_classes``: arrays of class indices (``-1`` entries ignored). Returns ``class`` (the guess)
    and ``accuracy`` on the test objects."""
    tr, te = np.asarray(train_classes).ravel(), np.asarray(test_classes).ravel()
    tr, te = tr[tr >= 0], te[te >= 0]
    if not len(tr) or not len(te):
        raise ValueError("majority_class_accuracy needs at least one training and one test object")
    guess = int(np.bincount(tr).argmax())
    return {"class": guess, "accuracy": float((te == guess).mean())}


# ---------------------------------------------------------------------------------------------
# Amodal 2D from 3D
# ---------------------------------------------------------------------------------------------

def voxel_box_mesh(mask: np.ndarray, grid: Grid, radius: float, R_rel: np.ndarray | None = None):
    """The surface of the voxels of ``mask`` ``(S, S, S)`` (reference frame) as triangles, in the
    frame of a camera whose rotation from the reference camera is ``R_rel`` (``X_cur - t = R_rel
    (X_ref - t)``, ``t = (0, 0, radius)``; identity: the reference camera itself).

    Only faces between a voxel of the mask and one outside it are kept (the closed boundary of
    the union of cubes). Returns ``vertices (V, 3)`` float32 and ``triangles (F, 3)`` uint32."""
    m = np.asarray(mask, dtype=bool)
    _check_grid(m, "mask")
    S, E = m.shape[0], grid.extent
    pad = np.pad(m, 1)
    quads = []
    # for each axis (0: z/k, 1: y/j, 2: x/i) and side, the exposed faces
    for axis in range(3):
        for side in (0, 1):
            shift = np.roll(pad, -1 if side else 1, axis=axis)[1:-1, 1:-1, 1:-1]
            idx = np.argwhere(m & ~shift)  # (n, 3) as (k, j, i)
            if not len(idx):
                continue
            base = idx.astype(np.float64)
            base[:, axis] += side
            others = [a for a in range(3) if a != axis]
            corners = []
            for da, db in ((0, 0), (1, 0), (1, 1), (0, 1)):
                c = base.copy()
                c[:, others[0]] += da
                c[:, others[1]] += db
                corners.append(c)
            quads.append(np.stack(corners, axis=1))  # (n, 4, 3) in (k, j, i) index units
    if not quads:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    q = np.concatenate(quads)
    kji = q.reshape(-1, 3)
    xyz = np.stack([kji[:, 2], kji[:, 1], kji[:, 0]], axis=1) * (E / S) - E / 2.0  # relative to the grid center
    if R_rel is not None:
        xyz = xyz @ np.asarray(R_rel, dtype=np.float64).T
    xyz[:, 2] += radius
    n = len(q)
    base = np.arange(n)[:, None] * 4
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return xyz.astype(np.float32), tris.astype(np.uint32)


def _pixel_rays(image_size: int, fov_deg: float) -> np.ndarray:
    """``(H, W, 6)`` float32 rays from the camera's origin through the pixel centers (camera frame)."""
    rays = np.zeros((image_size, image_size, 6), np.float32)
    rays[..., 3:] = pixel_ray_directions(image_size, fov_deg)
    return rays


def project_segments(labels, ref_angles, cur_angles, sphere: ViewSphere, grid: Grid, image_size: int) -> dict:
    """Cast the segments of ``labels`` ``(S, S, S)`` (reference frame; 0 empty, ``1..m``) into the view
    at ``cur_angles`` ``(2,)`` degrees of a sequence whose first view is at ``ref_angles``.

    Returns ``amodal (m, H, W)`` bool (pixel ``(v, u)`` whose ray through its center crosses a voxel
    of segment ``s``) and ``visible (H, W)`` int64 (the segment whose voxel the ray meets first, 0:
    none). Exact ray-cube intersection (Open3D ``RaycastingScene``)."""
    o3d = import_open3d()
    lab = np.asarray(_np(labels), dtype=np.int64)
    R = _np(relative_rotation_torch(torch.as_tensor(ref_angles, dtype=torch.float64).float(),
                                    torch.as_tensor(cur_angles, dtype=torch.float64).float())).astype(np.float64)
    rays = o3d.core.Tensor(_pixel_rays(image_size, sphere.fov_deg))
    m = int(lab.max(initial=0))
    amodal = np.zeros((m, image_size, image_size), dtype=bool)
    everything = o3d.t.geometry.RaycastingScene()
    seg_of_geometry = {}  # geometry id -> segment
    for s in range(1, m + 1):
        v, t = voxel_box_mesh(lab == s, grid, sphere.radius, R)
        if not len(t):
            continue
        one = o3d.t.geometry.RaycastingScene()
        one.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))
        amodal[s - 1] = np.isfinite(one.cast_rays(rays)["t_hit"].numpy())
        seg_of_geometry[int(everything.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t)))] = s
    visible = np.zeros((image_size, image_size), dtype=np.int64)
    if seg_of_geometry:
        hit = everything.cast_rays(rays)
        ok = np.isfinite(hit["t_hit"].numpy())
        lut = np.zeros(max(seg_of_geometry) + 1, dtype=np.int64)
        lut[list(seg_of_geometry)] = list(seg_of_geometry.values())
        visible[ok] = lut[hit["geometry_ids"].numpy().astype(np.int64)[ok]]
    return {"amodal": amodal, "visible": visible}


def mask_box(mask: np.ndarray):
    """Tight box ``(u0, v0, u1, v1)`` (pixel edges, ``u1``/``v1`` exclusive) of a bool ``(H, W)`` mask; None if empty."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)


def box_iou(a, b) -> float:
    """IoU of two boxes ``(u0, v0, u1, v1)``; 0 when either is None (an empty prediction scores 0)."""
    if a is None or b is None:
        return 0.0
    iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks; 0 when both are empty."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"masks must have the same shape, got {a.shape} and {b.shape}")
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 0.0


AMODAL_COLUMNS = ("item", "scene", "view", "object", "occlusion", "amodal_mask_iou", "amodal_box_iou",
                  "visible_mask_iou", "visible_box_iou")


@memoize("amodal", skip=("progress",))
def evaluate_amodal(model, dataset, sphere: ViewSphere, grid: Grid, batch_size: int = 4, device=None,
                    max_items: int | None = None, progress: bool = False, seed: int | None = None) -> dict:
    """Amodal boxes and masks of the 3D segments (k known, after the last view) in every input view.

    For object ``o`` in view ``t`` of a sequence: the *predicted amodal* mask is its matched
    segment cast into the view (:func:`project_segments`), the *true amodal* mask the ground-truth
    voxels of ``o`` cast the same way; the *predicted visible* mask is where the segment is met
    first, the *true visible* mask the rendered instance mask. ``occlusion`` is the share of the
    true amodal mask not visible in the rendering. Returns ``{column: (R,) array}`` for the
    :data:`AMODAL_COLUMNS`, one row per (sequence, view, object).
    """
    from .evaluation import dataset_batches, device_of, inference

    device = device_of(model, device)
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    rows = {k: [] for k in AMODAL_COLUMNS}
    s0 = 0
    with inference(model):
        for count, batch in dataset_batches(dataset, n, batch_size, device, progress, desc="amodal"):
            out = model(batch)
            probs = _np(torch.sigmoid(out["occupancy_logits"].float()))
            emb = _np(out["embeddings"].float())
            for b in range(count):
                gt = _np(batch["instance_grid"][b])
                n_obj = int(gt.max())
                pred = segment(emb[b, -1], probs[b, -1, 0], n_objects=n_obj, seed=seed)
                seg_of = match_segments(pred, gt)["segment_of"]
                angles = _np(batch["angles"][b])
                H = batch["rgb"].shape[-1]
                for t in range(len(angles)):
                    p = project_segments(pred, angles[0], angles[t], sphere, grid, H)
                    g = project_segments(gt, angles[0], angles[t], sphere, grid, H)
                    rendered = _np(batch["instance"][b, t, 0])
                    for o in range(1, n_obj + 1):
                        true_amodal, true_visible = g["amodal"][o - 1], rendered == o
                        if not true_amodal.any():
                            continue
                        s = int(seg_of[o - 1])
                        pa = p["amodal"][s - 1] if s > 0 else np.zeros_like(true_amodal)
                        pv = (p["visible"] == s) if s > 0 else np.zeros_like(true_amodal)
                        occl = 1.0 - (true_visible & true_amodal).sum() / true_amodal.sum()
                        vals = (s0 + b, int(batch["scene"][b]), t, o, float(occl),
                                mask_iou(pa, true_amodal), box_iou(mask_box(pa), mask_box(true_amodal)),
                                mask_iou(pv, true_visible), box_iou(mask_box(pv), mask_box(true_visible)))
                        for k, v in zip(AMODAL_COLUMNS, vals):
                            rows[k].append(v)
            s0 += count
    return {k: np.asarray(v) for k, v in rows.items()}


def amodal_examples(batch: dict, segs: list[dict], sphere: ViewSphere, grid: Grid, items) -> list[dict]:
    """For each sequence ``b`` of ``items``: the (view, object) where the object is most hidden in
    the rendering, with its predicted amodal mask (its matched segment after the last view, k known,
    cast into that view) and its true amodal mask (its ground-truth voxels cast the same way).
    ``segs``: :func:`segment_batch`. Returns dicts ``rgb (H, W, 3)``, ``pred``, ``true (H, W)``
    bool, ``visible`` (the rendered mask), ``occlusion``, ``mask_iou``, ``box_iou``, ``title``."""
    out = []
    for b in items:
        gt = _np(batch["instance_grid"][b])
        angles, H = _np(batch["angles"][b]), batch["rgb"].shape[-1]
        pred, seg_of = segs[b]["known"][-1], segs[b]["match_known"][-1]["segment_of"]
        best = None
        for t in range(len(angles)):
            g = project_segments(gt, angles[0], angles[t], sphere, grid, H)
            rendered = _np(batch["instance"][b, t, 0])
            for o in range(1, int(gt.max()) + 1):
                true = g["amodal"][o - 1]
                if not true.any():
                    continue
                occl = 1.0 - ((rendered == o) & true).sum() / true.sum()
                if best is None or occl > best[0]:
                    best = (occl, t, o, true, rendered == o)
        if best is None:
            continue
        occl, t, o, true, vis = best
        s = int(seg_of[o - 1])
        p = project_segments(pred, angles[0], angles[t], sphere, grid, H)["amodal"]
        pm = p[s - 1] if s > 0 else np.zeros_like(true)
        mi, bi = mask_iou(pm, true), box_iou(mask_box(pm), mask_box(true))
        out.append({"rgb": _np(batch["rgb"][b, t]).transpose(1, 2, 0), "pred": pm, "true": true, "visible": vis,
                    "occlusion": float(occl), "mask_iou": mi, "box_iou": bi,
                    "title": f"view {t + 1}, object {o}: {100 * occl:.0f}% hidden\nmask IoU {mi:.2f}, box IoU {bi:.2f}"})
    return out


def most_occluded(amodal: dict) -> np.ndarray:
    """Bool ``(R,)``: for each (sequence, object), its row of the view where it is most occluded."""
    keep = np.zeros(len(amodal["item"]), dtype=bool)
    key = {}
    for r, (i, o, occ) in enumerate(zip(amodal["item"], amodal["object"], amodal["occlusion"])):
        if (i, o) not in key or occ > amodal["occlusion"][key[i, o]]:
            key[i, o] = r
    keep[list(key.values())] = True
    return keep


__all__ = ["OCCUPIED", "OVERSEGMENT_K", "MERGE_THRESHOLD", "KMEANS", "upsample_to", "kmeans", "cluster_voxels",
           "relabel", "adjacency", "merge_sequence", "apply_merges", "merge_clusters", "oversegment", "segment", "iou_matrix",
           "match_segments", "segment_classes", "object_predictions", "evaluate_segmentation", "segment_batch",
           "majority_class_accuracy", "voxel_box_mesh", "project_segments", "mask_box", "box_iou", "mask_iou",
           "evaluate_amodal", "amodal_examples", "most_occluded", "default_thresholds", "AMODAL_COLUMNS"]
