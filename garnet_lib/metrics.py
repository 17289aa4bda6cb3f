"""Occupancy IoU, evaluation over a test set, and the paper's Table 1 layout.

Conventions
-----------
- One fixed threshold for every table: a voxel is predicted occupied when ``p >= threshold``
  (``TrainConfig.iou_threshold = 0.4``, as 3D-R2N2). Boolean predictions are taken as they are.
  Targets are occupied where ``target > 0.5``.
- IoU of an empty prediction against an empty target is defined as 1 (perfect agreement).
- Per-category averages count a scene once for *each* of its object categories (a two-object
  scene "mug+bowl" counts toward both "mug" and "bowl").
- The area under the IoU-per-view curve is the mean of the per-view IoUs over views 1..T (the
  trapezoid rule would weigh the first and last view half; the plain mean is what is reported).

Results of :func:`evaluate` are plain dicts of numpy arrays (no pandas), saved as CSV by
:func:`save_results_csv`.
"""
from __future__ import annotations

import csv
import io
import math
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .config import CATEGORIES
from .utils import atomic_path, autocast

DEFAULT_THRESHOLD = 0.4

#: model name -> the paper's row label in Table 1 (``carving`` has no paper row).
METHOD_LABELS = {
    "lstm": "1D-LSTM",
    "lsm": "LSM",
    "lsm_depth": "LSM+gt depth",
    "grnn": "ours+gt depth",
    "grnn_learnt_depth": "ours+learnt depth",
    "carving": "space carving (no learning)",
}
#: environment -> the ``setting`` column of ``paper_tables.csv``.
ENV_SETTINGS = {"single": "single_object", "multi": "multi_object"}


# ---------------------------------------------------------------------------------------------
# IoU
# ---------------------------------------------------------------------------------------------

def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    return torch.as_tensor(np.asarray(x))


def binarize(pred, threshold: float = DEFAULT_THRESHOLD) -> torch.Tensor:
    """Boolean occupancy: ``pred`` as is if boolean, else ``pred >= threshold``."""
    p = _as_tensor(pred)
    if p.dtype == torch.bool:
        return p
    return p.float() >= threshold


def iou(pred, target, threshold: float = DEFAULT_THRESHOLD) -> torch.Tensor:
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


def per_view_iou(pred, target, threshold: float = DEFAULT_THRESHOLD) -> torch.Tensor:
    """``pred`` ``(B, T, 1, S, S, S)`` after each view vs ``target`` ``(B, 1, S, S, S)``: ``(B, T)``."""
    p = _as_tensor(pred)
    t = _as_tensor(target)
    if p.dim() != t.dim() + 1:
        raise ValueError(f"per-view prediction {tuple(p.shape)} must have one more dim than target {tuple(t.shape)}")
    B, T = p.shape[:2]
    t = t.unsqueeze(1).expand(B, T, *t.shape[1:])
    return iou(p.reshape(B * T, *p.shape[2:]), t.reshape(B * T, *t.shape[2:]), threshold).reshape(B, T)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------

def predict_probs(model, batch: dict) -> torch.Tensor:
    """Occupancy probabilities ``(B, T, 1, S, S, S)`` from a model or a callable.

    A callable may return a dict with ``occupancy_probs`` or ``occupancy_logits``, or a tensor of
    probabilities (e.g. :func:`garnet_lib.carving.carve_sequence`).
    """
    out = model(batch)
    if isinstance(out, dict):
        if "occupancy_probs" in out:
            return out["occupancy_probs"].float()
        return torch.sigmoid(out["occupancy_logits"].float())
    return out.float()


def _frame_of(model, frame: str | None) -> str:
    if frame is None:
        m = getattr(model, "module", model)
        frame = getattr(m, "output_frame", "reference")
    if frame not in ("reference", "world"):
        raise ValueError(f"frame must be 'reference' or 'world', got {frame!r}")
    return frame


def category_names(cat_idx) -> list[str]:
    """Category names of one scene's ``object_categories`` (``-1`` entries skipped)."""
    return [CATEGORIES[int(c)] for c in np.asarray(cat_idx).ravel() if int(c) >= 0]


def evaluate(model, dataset, batch_size: int = 4, threshold: float = DEFAULT_THRESHOLD,
             device=None, frame: str | None = None, amp: str = "off", progress: bool = False,
             max_items: int | None = None) -> dict:
    """Per-sequence, per-view IoU of ``model`` over ``dataset`` (a :class:`ViewSequenceDataset`).

    ``model`` is an ``nn.Module`` (put in eval mode) or any callable ``batch -> out`` (see
    :func:`predict_probs`). ``frame`` (default: ``model.output_frame`` or ``"reference"``) picks the
    ground truth: ``batch["occupancy"]`` (first-view frame) or ``batch["occupancy_world"]``.
    Evaluation runs in fp32 unless ``amp`` says otherwise.

    Returns a dict: ``iou`` (N, T) float64, ``scene`` (N,), ``item`` (N,) dataset indices,
    ``views`` (N, T), ``categories`` (N, 2) category indices (-1: none), ``category`` list of
    names joined by ``+``, and ``threshold``, ``frame``.
    """
    from .data import collate
    from tqdm.auto import tqdm

    frame = _frame_of(model, frame)
    if device is None:
        p = next(model.parameters(), None) if isinstance(model, torch.nn.Module) else None
        device = p.device if p is not None else torch.device("cpu")
    device = torch.device(device)
    was_training = isinstance(model, torch.nn.Module) and model.training
    if isinstance(model, torch.nn.Module):
        model.eval()
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    ious, scenes, views, cats = [], [], [], []
    key = "occupancy" if frame == "reference" else "occupancy_world"
    try:
        with torch.no_grad():
            for s0 in tqdm(range(0, n, batch_size), desc="evaluate", disable=not progress):
                items = [dataset[i] for i in range(s0, min(n, s0 + batch_size))]
                batch = {k: v.to(device) for k, v in collate(items).items()}
                with autocast(device, amp):
                    probs = predict_probs(model, batch)
                ious.append(per_view_iou(probs.float(), batch[key], threshold).numpy())
                scenes.append(batch["scene"].cpu().numpy())
                views.append(batch["views"].cpu().numpy())
                cats.append(batch["object_categories"].cpu().numpy())
    finally:
        if was_training:
            model.train()
    categories = np.concatenate(cats)
    return {
        "iou": np.concatenate(ious).astype(np.float64),
        "scene": np.concatenate(scenes),
        "item": np.arange(n),
        "views": np.concatenate(views),
        "categories": categories,
        "category": ["+".join(category_names(c)) for c in categories],
        "threshold": float(threshold),
        "frame": frame,
    }


def mean_per_view(results) -> np.ndarray:
    """Mean IoU per view ``(T,)`` of :func:`evaluate` results (or an ``(N, T)`` array)."""
    a = np.asarray(results["iou"] if isinstance(results, dict) else results, dtype=np.float64)
    return a.mean(axis=0)


def area_under_curve(per_view) -> float:
    """Area under the IoU-per-view curve: the mean over views 1..T."""
    return float(np.mean(np.asarray(per_view, dtype=np.float64)))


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


def summary_rows(results: dict, method: str = "") -> list[dict]:
    """Rows ``{method, category, n, view_1..T, auc}``: ``all`` first, then each category."""
    rows = []
    groups = [("all", results["iou"].mean(axis=0), len(results["iou"]))]
    counts = count_per_category(results)
    groups += [(c, v, counts[c]) for c, v in per_category(results).items()]
    for name, pv, n in groups:
        row = {"method": method, "category": name, "n": n}
        row.update({f"view_{t + 1}": float(x) for t, x in enumerate(pv)})
        row["auc"] = area_under_curve(pv)
        rows.append(row)
    return rows


def save_results_csv(results: dict, path) -> Path:
    """One row per evaluated sequence: item, scene, category, views, iou per view, auc."""
    path = Path(path)
    T = results["iou"].shape[1]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["item", "scene", "category", "views"] + [f"iou_view_{t + 1}" for t in range(T)] + ["auc"])
    for i in range(len(results["iou"])):
        w.writerow([int(results["item"][i]), int(results["scene"][i]), results["category"][i],
                    " ".join(str(int(v)) for v in results["views"][i])]
                   + [f"{x:.6f}" for x in results["iou"][i]] + [f"{results['iou'][i].mean():.6f}"])
    with atomic_path(path, suffix=".csv") as tmp:
        tmp.write_text(buf.getvalue())
    return path


# ---------------------------------------------------------------------------------------------
# Table 1
# ---------------------------------------------------------------------------------------------

def paper_tables_path() -> Path:
    """The paper's numbers, shipped as package data (``garnet_lib/data_files/paper_tables.csv``)."""
    return Path(str(resources.files("garnet_lib") / "data_files" / "paper_tables.csv"))


def load_paper_tables(path=None) -> list[dict]:
    with open(path or paper_tables_path(), newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["value"] = float(r["value"]) if r["value"] != "" else math.nan
        r["std"] = float(r["std"]) if r.get("std") not in (None, "") else math.nan
        r["view"] = int(r["view"]) if r["view"] != "" else None
    return rows


def paper_table1(path=None) -> dict:
    """``{env: {paper method label: (4,) IoU}}`` of Table 1 (``T1_iou_random_views``)."""
    out: dict = {}
    inv = {v: k for k, v in ENV_SETTINGS.items()}
    for r in load_paper_tables(path):
        if r["table"] != "T1_iou_random_views":
            continue
        env = inv[r["setting"]]
        out.setdefault(env, {}).setdefault(r["method"], [math.nan] * 4)[r["view"] - 1] = r["value"]
    return {e: {m: np.array(v) for m, v in d.items()} for e, d in out.items()}


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def table1_rows(results: dict, out_dir=None, name: str = "table1", n_views: int = 4,
                paper_csv=None, include_paper: bool = True) -> list[dict]:
    """Table 1 of the paper with our numbers beside the paper's.

    ``results`` is ``{env: {method: evaluate-results or (T,) per-view IoU}}`` with ``env`` in
    ``single``/``multi`` and ``method`` a model name (``grnn``, ``lsm``, ... , ``carving``) or a
    free label. Rows: one per (method, source) with ``source`` ``paper`` or ``ours``, in the
    paper's row order, then methods the paper does not have. Columns ``single_view_1..4``,
    ``single_auc``, ``multi_view_1..4``, ``multi_auc`` (AUC: mean over views; for the paper rows
    it is computed from the paper's per-view numbers). Missing entries are NaN (``-`` in Markdown).
    If ``out_dir`` is given, writes ``<name>.csv`` and ``<name>.md`` there.
    """
    paper = paper_table1(paper_csv) if include_paper else {}
    envs = ("single", "multi")
    ours: dict = {}
    for env, methods in results.items():
        if env not in envs:
            raise ValueError(f"unknown environment {env!r}; allowed: {envs}")
        for method, res in methods.items():
            label = METHOD_LABELS.get(method, method)
            pv = mean_per_view(res) if isinstance(res, dict) else np.asarray(res, dtype=np.float64)
            ours.setdefault(label, {})[env] = pv
    order = list(dict.fromkeys(list(paper.get("single", {})) + list(paper.get("multi", {}))))
    order += [m for m in ours if m not in order]
    rows = []
    for label in order:
        for source, src in (("paper", paper), ("ours", None)):
            if source == "paper":
                vals = {env: src.get(env, {}).get(label) for env in envs}
            else:
                vals = {env: ours.get(label, {}).get(env) for env in envs}
            if all(v is None for v in vals.values()):
                continue
            row = {"method": label, "source": source}
            for env in envs:
                pv = vals[env]
                pv = np.full(n_views, np.nan) if pv is None else np.asarray(pv, dtype=np.float64)
                for t in range(n_views):
                    row[f"{env}_view_{t + 1}"] = float(pv[t]) if t < len(pv) else math.nan
                row[f"{env}_auc"] = float(np.mean(pv[:n_views])) if len(pv) >= n_views else math.nan
            rows.append(row)
    if out_dir is not None:
        write_table(rows, Path(out_dir), name, n_views)
    return rows


def write_table(rows: list[dict], out_dir: Path, name: str, n_views: int = 4) -> tuple[Path, Path]:
    """Write Table-1 rows as ``<name>.csv`` (full precision) and ``<name>.md`` (2 decimals)."""
    out_dir = Path(out_dir)
    cols = ["method", "source"] + [f"single_view_{t + 1}" for t in range(n_views)] + ["single_auc"] \
        + [f"multi_view_{t + 1}" for t in range(n_views)] + ["multi_auc"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(r[k], float) and math.isnan(r[k]) else r[k]) for k in cols})
    csv_path = out_dir / f"{name}.csv"
    with atomic_path(csv_path, suffix=".csv") as tmp:
        tmp.write_text(buf.getvalue())
    head = ["method", "source"] + [f"single view-{t + 1}" for t in range(n_views)] + ["single AUC"] \
        + [f"multi view-{t + 1}" for t in range(n_views)] + ["multi AUC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["method"], r["source"]] + [_fmt(r[c]) for c in cols[2:]]
        lines.append("| " + " | ".join(cells) + " |")
    md_path = out_dir / f"{name}.md"
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def depth_quality(depthnet, dataset, batch_size: int = 8, max_items: int | None = None, threshold: float = 0.5) -> dict:
    """How good a :class:`~garnet_lib.models.DepthNet`'s predictions are on the views of ``dataset``.

    Over every view of every sequence (``batch["rgb"]``, ``batch["depth"]``, ``batch["mask"]``):

    - ``depth_abs_error``: mean |predicted z-depth - true z-depth| over the true foreground pixels
      (world units; the grid is 1 unit wide), and ``depth_rel_error`` the mean of that over depth;
    - ``mask_iou``: IoU of the predicted mask (probability >= ``threshold``) with the true mask;
    - ``n_views``: how many views were scored.
    """
    from .data import collate

    depthnet.eval()
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    abs_sum = rel_sum = fg_count = inter = union = 0.0
    views = 0
    with torch.no_grad():
        for s0 in range(0, n, batch_size):
            batch = collate([dataset[i] for i in range(s0, min(n, s0 + batch_size))])
            rgb = batch["rgb"].float()
            pred = depthnet(rgb.reshape((-1,) + tuple(rgb.shape[2:])))
            depth = 1.0 / pred["inv_depth"].float()
            mask = torch.sigmoid(pred["mask_logits"].float()) >= threshold
            gt_d = batch["depth"].float().reshape(depth.shape)
            gt_m = batch["mask"].float().reshape(depth.shape) > 0.5
            err = (depth - gt_d).abs()[gt_m]
            abs_sum += float(err.sum())
            rel_sum += float((err / gt_d[gt_m]).sum())
            fg_count += float(gt_m.sum())
            inter += float((mask & gt_m).sum())
            union += float((mask | gt_m).sum())
            views += depth.shape[0]
    return {"depth_abs_error": abs_sum / max(fg_count, 1.0), "depth_rel_error": rel_sum / max(fg_count, 1.0),
            "mask_iou": inter / max(union, 1.0), "n_views": int(views)}
