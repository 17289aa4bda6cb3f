"""Evaluation drivers: run a model (or any callable) over a data set and score it.

:func:`evaluate` scores occupancy IoU after each view of every test sequence (against the ground
truth of the model's ``output_frame``); :func:`depth_quality` scores a depthnet's depth and mask, and
:func:`learnt_input_ablation` what its errors cost a learnt-depth model;
:func:`reference_frame_probs` gives any model's probabilities in the first view's frame (LSM's
world-grid output resampled, :func:`world_to_reference`); :func:`threshold_sweep` scores every
threshold of :data:`THRESHOLD_GRID` in one pass, :func:`best_threshold` picks a model's own on the
val split. The IoU maths is :mod:`garnet_lib.metrics`.
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch

from .camera import Grid, rotation_world_to_camera_torch
from .data import collate
from .evalcache import memoize
from .metrics import category_names, per_view_iou
from .progress import progress_bar
from .unproject import rotate_to_reference
from .utils import autocast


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


def device_of(model, device=None) -> torch.device:
    """``device``, or that of the model's first parameter (CPU for a callable or no parameters)."""
    if device is None:
        p = next(model.parameters(), None) if isinstance(model, torch.nn.Module) else None
        device = p.device if p is not None else torch.device("cpu")
    return torch.device(device)


@contextmanager
def inference(model):
    """No gradients, and an ``nn.Module`` in eval mode (put back in train mode afterwards if it was)."""
    was_training = isinstance(model, torch.nn.Module) and model.training
    if isinstance(model, torch.nn.Module):
        model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        if was_training:
            model.train()


def dataset_batches(dataset, n: int, batch_size: int, device: torch.device, progress: bool = False, desc: str = ""):
    """Collated batches of the first ``n`` items of ``dataset`` on ``device``: ``(count, batch)``."""
    for s0 in progress_bar(range(0, n, batch_size), desc=desc, disable=not progress):
        items = [dataset[i] for i in range(s0, min(n, s0 + batch_size))]
        yield len(items), {k: v.to(device) for k, v in collate(items).items()}


#: The autocast mode evaluation runs in by default: the one training uses (``TrainConfig.amp``'s
#: default; bf16 where the CPU supports it, fp32 elsewhere). Measured on the cpu profile's cached
#: ``grnn`` (240 test sequences per environment): bf16 moves the mean IoU per view by at most 0.0006
#: (0.0056 on one sequence) against fp32 and makes the evaluation 1.7x faster.
EVAL_AMP = "auto"


@memoize("score", skip=("progress",))
def _score(model, dataset, threshold: float, targets: dict, batch_size: int = 4, device=None, amp: str = EVAL_AMP,
           progress: bool = False, max_items: int | None = None) -> dict:
    """One pass of ``model`` over ``dataset``, its probabilities scored once per target.

    ``targets``: ``{label: (ground-truth key, transform)}``, ``transform(probs, batch) -> probs``
    (``None``: as predicted). The options are :func:`evaluate`'s. Returns ``{label: evaluate-dict}``.
    Cached on disk by :func:`garnet_lib.evalcache.memoize` (every caller of it is).
    """
    device = device_of(model, device)
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    ious = {label: [] for label in targets}
    scenes, views, cats = [], [], []
    with inference(model):
        for _, batch in dataset_batches(dataset, n, batch_size, device, progress, desc="evaluate"):
            with autocast(device, amp):
                probs = predict_probs(model, batch)
            for label, (key, transform) in targets.items():
                p = probs if transform is None else transform(probs, batch)
                ious[label].append(per_view_iou(p.float(), batch[key], threshold).numpy())
            scenes.append(batch["scene"].cpu().numpy())
            views.append(batch["views"].cpu().numpy())
            cats.append(batch["object_categories"].cpu().numpy())
    categories = np.concatenate(cats)
    names = ["+".join(category_names(c)) for c in categories]
    common = {"scene": np.concatenate(scenes), "item": np.arange(n), "views": np.concatenate(views),
              "categories": categories, "threshold": float(threshold)}
    return {label: {"iou": np.concatenate(ious[label]).astype(np.float64), **common, "category": list(names),
                    "frame": "world" if key == "occupancy_world" else "reference"}
            for label, (key, _) in targets.items()}


def evaluate(model, dataset, threshold: float, batch_size: int = 4,
             device=None, frame: str | None = None, amp: str = EVAL_AMP, progress: bool = False,
             max_items: int | None = None) -> dict:
    """Per-sequence, per-view IoU of ``model`` over ``dataset`` (a :class:`ViewSequenceDataset`).

    ``model`` is an ``nn.Module`` (put in eval mode) or any callable ``batch -> out`` (see
    :func:`predict_probs`). ``frame`` (default: ``model.output_frame`` or ``"reference"``) picks the
    ground truth: ``batch["occupancy"]`` (first-view frame) or ``batch["occupancy_world"]``.
    ``amp``: the autocast mode of the forward pass (:data:`EVAL_AMP`, as in training; ``"off"``: fp32).
    A model that must stay in fp32 switches autocast off itself (space carving, GRNN's unprojection).
    Probabilities are scored in fp32.

    Returns a dict: ``iou`` (N, T) float64, ``scene`` (N,), ``item`` (N,) dataset indices,
    ``views`` (N, T), ``categories`` (N, 2) category indices (-1: none), ``category`` list of
    names joined by ``+``, and ``threshold``, ``frame``.
    """
    frame = _frame_of(model, frame)
    key = "occupancy" if frame == "reference" else "occupancy_world"
    return _score(model, dataset, threshold, {frame: (key, None)}, batch_size=batch_size, device=device, amp=amp,
                  progress=progress, max_items=max_items)[frame]


#: The occupancy thresholds a model's own threshold is chosen from on the val split (:func:`threshold_sweep`).
THRESHOLD_GRID = tuple(round(0.1 * k, 1) for k in range(1, 10))


def threshold_sweep(model, dataset, thresholds=THRESHOLD_GRID, batch_size: int = 4, device=None,
                    amp: str = EVAL_AMP, max_items: int | None = None, grid: Grid | None = None) -> dict:
    """Per-sequence, per-view IoU of ``model`` over ``dataset`` at each of ``thresholds``, in one
    pass: ``{"iou": (K, N, T) float64 (threshold, sequence, view), "thresholds": (K,), "scene": (N,)}``.
    Scored against the ground truth of the model's frame, as :func:`evaluate`; with ``grid``, in the
    first view's frame for every model, as :func:`evaluate_reference` (a world-grid model's
    probabilities resampled there)."""
    frame = _frame_of(model, None)
    resample = grid is not None and frame == "world"
    key = "occupancy" if frame == "reference" or resample else "occupancy_world"
    device = device_of(model, device)
    n = len(dataset) if max_items is None else min(len(dataset), int(max_items))
    ious, scenes = [[] for _ in thresholds], []
    with inference(model):
        for _, batch in dataset_batches(dataset, n, batch_size, device):
            with autocast(device, amp):
                probs = predict_probs(model, batch).float()
            if resample:
                probs = world_to_reference(probs, batch["angles"], grid)
            for k, th in enumerate(thresholds):
                ious[k].append(per_view_iou(probs, batch[key], float(th)).numpy())
            scenes.append(batch["scene"].cpu().numpy())
    return {"iou": np.stack([np.concatenate(x) for x in ious]).astype(np.float64),
            "thresholds": np.asarray(thresholds, dtype=np.float64), "scene": np.concatenate(scenes)}


def best_threshold(sweep: dict, view: int = -1) -> float:
    """The threshold of :func:`threshold_sweep` with the highest mean IoU after ``view`` (1-based;
    ``-1``: the last); the lower one on a tie."""
    t = sweep["iou"].shape[2] - 1 if view == -1 else view - 1
    means = sweep["iou"][:, :, t].mean(axis=1)
    return float(sweep["thresholds"][int(np.argmax(means))])


def view_sensitivity(model, batch: dict, threshold: float, grid: Grid | None = None) -> dict:
    """How much a model's prediction depends on the views after the first (the 1D-LSTM question).

    On one batch of sequences (``B``, ``T`` views), with probabilities ``p_t`` after view ``t``
    (in the first view's frame when ``grid`` is given, :func:`reference_frame_probs`):

    - ``change``: ``(T,)`` mean ``|p_t - p_1|`` over voxels and sequences (0 for ``t = 1``);
    - ``flipped``: ``(T,)`` fraction of voxels whose thresholded prediction differs from view 1's;
    - ``later_views``: mean ``|p_T - p'_T|``, ``p'`` the prediction for the sequence that shows view 1
      ``T`` times (its images *and* pose): what views 2..T add to the final prediction;
    - ``occupied``: ``(T,)`` fraction of voxels predicted occupied after each view.
    """
    def probs(b):
        return reference_frame_probs(model, b, grid) if grid is not None else predict_probs(model, b)

    rep = dict(batch)  # the sequence that shows view 1 T times
    for k in ("rgb", "depth", "mask", "angles", "views"):
        if k in batch:
            rep[k] = batch[k][:, :1].expand_as(batch[k]).contiguous()
    with inference(model):
        p = probs(batch)[:, :, 0].float()
        p_rep = probs(rep)[:, :, 0].float()
    T = p.shape[1]
    occ = p >= threshold
    return {"change": [float((p[:, t] - p[:, 0]).abs().mean()) for t in range(T)],
            "flipped": [float((occ[:, t] != occ[:, 0]).float().mean()) for t in range(T)],
            "later_views": float((p[:, -1] - p_rep[:, -1]).abs().mean()),
            "occupied": [float(occ[:, t].float().mean()) for t in range(T)]}


@memoize("depth_quality")
def depth_quality(depthnet, dataset, batch_size: int = 8, max_items: int | None = None, threshold: float = 0.5) -> dict:
    """How good a :class:`~garnet_lib.models.DepthNet`'s predictions are on the views of ``dataset``.

    Over every view of every sequence (``batch["rgb"]``, ``batch["depth"]``, ``batch["mask"]``):

    - ``depth_abs_error``: mean |predicted z-depth - true z-depth| over the true foreground pixels
      (world units; the grid is 1 unit wide), and ``depth_rel_error`` the mean of that over depth;
    - ``mask_iou``: IoU of the predicted mask (probability >= ``threshold``) with the true mask;
    - ``n_views``: how many views were scored.
    """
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


#: What :func:`learnt_input_ablation` feeds the unprojection of a learnt-depth model: its own
#: predictions, or the true mask, or the true depth on the true foreground, or both.
LEARNT_INPUT_VARIANTS = ("predicted", "true mask", "true depth", "true both")


def first_view_depth(depthnet, batch: dict) -> dict:
    """The depthnet on the first view of each sequence of ``batch`` (CPU, no gradients, fp32):
    ``{"rgb": (B, H, W, 3) float, "depth": (B, H, W) depth in world units (1 / the predicted inverse
    depth), "mask": (B, H, W) foreground probability}``."""
    with torch.no_grad():
        rgb = batch["rgb"][:, 0].float()
        pred = depthnet(rgb)
    return {"rgb": rgb.permute(0, 2, 3, 1).numpy(), "depth": (1.0 / pred["inv_depth"][:, 0]).numpy(),
            "mask": torch.sigmoid(pred["mask_logits"][:, 0]).numpy()}


@contextmanager
def true_inputs(model, depth: bool, mask: bool):
    """Within the block, ``model`` (a GRNN with a depthnet, ``grnn_learnt_depth``) unprojects the
    batch's true ``mask`` (if ``mask``) and the batch's true ``depth`` on the true foreground pixels
    (if ``depth``; its predicted depth elsewhere) instead of its depthnet's; restored on exit."""
    m = getattr(model, "module", model)
    if getattr(m, "depthnet", None) is None or not hasattr(m, "depth_and_mask"):
        raise ValueError(f"true_inputs needs a model with a depthnet (grnn_learnt_depth), got {type(m).__name__}")
    own, shadowed = m.depth_and_mask, m.__dict__.get("depth_and_mask")

    def substituted(batch):
        d, k, extra = own(batch)
        fg = batch["mask"].float() > 0.5
        if depth:
            d = torch.where(fg, batch["depth"].float(), d)
        if mask:
            k = batch["mask"].float()
        return d, k, extra

    m.depth_and_mask = substituted
    try:
        yield model
    finally:
        if shadowed is None:
            del m.depth_and_mask  # the class's method is seen again
        else:
            m.depth_and_mask = shadowed


def learnt_input_ablation(model, dataset, threshold: float, grid: Grid, variants=LEARNT_INPUT_VARIANTS,
                          **kwargs) -> dict:
    """What limits a learnt-depth model: ``{variant: evaluate_reference(...) result}`` on
    ``dataset`` for each of :data:`LEARNT_INPUT_VARIANTS` (its own depth and mask, then the true
    mask, the true depth, both), the same network weights throughout. ``kwargs``: as
    :func:`evaluate` (batch size, device, amp, progress). Leave ``"predicted"`` out of ``variants``
    when the model's own score is at hand already (Table 1's)."""
    bad = [v for v in variants if v not in LEARNT_INPUT_VARIANTS]
    if bad:
        raise ValueError(f"unknown variants {bad}; expected some of {LEARNT_INPUT_VARIANTS}")
    out = {}
    for v in variants:  # "predicted": neither substituted
        with true_inputs(model, depth=v in ("true depth", "true both"), mask=v in ("true mask", "true both")):
            out[v] = evaluate_reference(model, dataset, threshold, grid, **kwargs)
    return out


def world_to_reference(volume: torch.Tensor, angles: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Resample world-aligned volumes ``(B, T, C, S, S, S)`` into each sequence's first-view frame.

    ``angles`` (B, T, 2): the first view's (elevation, azimuth) define the reference frame. Used to
    *display* LSM's world-grid predictions beside the others.
    """
    B, T = volume.shape[:2]
    R_ref = rotation_world_to_camera_torch(angles[:, 0, 0], angles[:, 0, 1])  # world -> reference
    R = R_ref.transpose(-1, -2).repeat_interleave(T, 0)  # reference -> world, per (b, t)
    flat = volume.reshape((B * T,) + tuple(volume.shape[2:])).float()
    return rotate_to_reference(flat, R, grid).reshape(volume.shape)


def reference_frame_probs(model, batch: dict, grid: Grid) -> torch.Tensor:
    """Occupancy probabilities ``(B, T, 1, S, S, S)`` in the first view's frame, for any model."""
    with torch.no_grad():
        probs = predict_probs(model, batch)
    if getattr(getattr(model, "module", model), "output_frame", "reference") == "world":
        probs = world_to_reference(probs, batch["angles"], grid)
    return probs


def evaluate_reference(model, dataset, threshold: float, grid: Grid, also_world: bool = False, **kwargs):
    """:func:`evaluate` in the first view's frame, against the same ground truth for every model: a
    world-grid model (``output_frame == "world"``, LSM) is scored on its probabilities resampled
    there (:func:`world_to_reference`); ``kwargs`` are :func:`evaluate`'s options.

    ``also_world``: for a world-grid model, also score its own world-grid prediction against the
    world-aligned voxelization, from the same forward pass; returns ``(reference, world)`` then
    (``world`` is ``None`` for a model that predicts in the first view's frame).
    """
    if getattr(getattr(model, "module", model), "output_frame", "reference") != "world":
        res = evaluate(model, dataset, threshold, **kwargs)
        return (res, None) if also_world else res
    if kwargs.pop("frame", "reference") != "reference":
        raise ValueError("evaluate_reference scores in the first view's frame; use evaluate for another frame")

    def resample(probs, batch):
        return world_to_reference(probs, batch["angles"], grid)

    targets = {"reference": ("occupancy", resample)}
    if also_world:
        targets["world"] = ("occupancy_world", None)
    out = _score(model, dataset, threshold, targets, **kwargs)  # an unknown option is a TypeError, as in evaluate
    return (out["reference"], out["world"]) if also_world else out["reference"]
