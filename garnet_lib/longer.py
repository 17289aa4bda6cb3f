"""Notebook 09: what more training changes in Table 1 (issue 30's study, not part of ``make reproduce``).

Notebook 03 gives every model about the same wall-clock budget: ours a fixed count, each baseline at
most a cap (:func:`garnet_lib.experiments.baseline_budget`). Two of Table 1's readings may be budget,
not method: whether LSM overtakes ours after the first view, and how much each method gains from view 1
to the last. Here ours, LSM and LSM + depth train on one environment (single objects by default)
until their held-out IoU plateaus (:func:`garnet_lib.experiments.train_until_plateau`, the rule of
notebook 03 with a longer chunk) or for :data:`FACTOR` times notebook 03's length, whichever comes
first, each with notebook 03's setting (ours its recipe, a baseline the setting notebook 03's tuning
chose, :func:`garnet_lib.experiments.tune`, read back from its records).

The runs live in a folder of their own (:func:`run_dir`, under the run store's root), so they never
touch notebook 03's runs, which stop earlier under a shorter chunk. They train round-robin, one
chunk of each unfinished model in turn (:func:`train`), and a time budget (``seconds``) stops after
the chunk that crosses it: every check is on disk, so the next execution goes on from there and
several shorter executions complete the study.

Frames and units: IoU in the first view's frame, as Table 1 (:func:`garnet_lib.evaluation.evaluate_reference`);
times are training seconds as recorded step by step in each run's history.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .camera import Grid
from .checkpoints import checkpoint_dir, checkpoints_root, resolve_profile, run_config
from .claims import Claim, decide, per_view, rule, series_of
from .evaluation import evaluate_reference
from .experiments import (TUNING_GRID, baseline_budget, kept_threshold, plateau_model, plateau_next, plateau_record,
                          train_until_plateau, tune)
from .metrics import bootstrap_ci
from .tables import METHOD_LABELS, markdown_table, write_table

#: The models of the study (ours, LSM, LSM + depth), and how many times notebook 03's length each may train.
MODELS = ("grnn", "lsm", "lsm_depth")
FACTOR = 8
#: The checks come every ``ours' iterations // CHUNK_DIVISOR`` iterations (375 on the cpu profile).
CHUNK_DIVISOR = 2
#: The folder of the study's runs under the run store's root.
STUDY = "longer"
#: The two budgets of the study's tables: notebook 03's runs, and this study's.
BUDGETS = ("notebook 03", "longer")


def plan(profile) -> dict:
    """``{model: {"cap": iterations, "chunk": iterations, "notebook03_cap": iterations}}``: each model
    may train :data:`FACTOR` times its notebook 03 length (ours' fixed count, a baseline's cap), its
    held-out IoU checked every ``ours' iterations // CHUNK_DIVISOR``."""
    it = int(profile.train.iterations)
    caps, _ = baseline_budget(it)
    short = {"grnn": it, **caps}
    chunk = max(1, it // CHUNK_DIVISOR)
    return {m: {"cap": max(chunk, FACTOR * short[m]), "chunk": chunk, "notebook03_cap": short[m]} for m in MODELS}


def settings(profile, env: str, seed: int = 0, progress: bool = True) -> dict:
    """``{model: train overrides}``: ours none (its recipe), each baseline notebook 03's tuned setting
    on ``env`` (read back from notebook 03's records; tuned there first when it has not run)."""
    out = {"grnn": {}}
    for m in MODELS:
        if m != "grnn":
            out[m] = tune(profile, env, {m: TUNING_GRID[m]}, seed=seed, progress=progress)["best"][m]
    return out


def run_dir(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None) -> Path:
    """The folder of the study's run of ``name``: ``<checkpoints root>/longer/<the run's own folder name>``."""
    prof = resolve_profile(profile, {"train": dict(overrides)} if overrides else None)
    return checkpoints_root() / STUDY / checkpoint_dir(run_config(name, prof, env, seed)).name


def train(profile, env: str, val_set, seed: int = 0, seconds: float | None = None, over: dict | None = None,
          progress: bool = True) -> dict:
    """Train the study's runs round-robin, a chunk at a time, until each stops (plateau or cap) or
    ``seconds`` of this call's wall time are spent (``None``: no limit; the chunk that crosses it
    finishes). ``over``: :func:`settings`. Returns ``{model: {"model", "history", "finished", "record",
    "seconds"}}``: the kept model of a finished run, and the run at its last check otherwise (``None``
    before its first); ``seconds``, the wall time this call spent training and checking it."""
    from .train import train_model

    over = settings(profile, env, seed, progress) if over is None else over
    p = plan(profile)
    t0 = time.perf_counter()
    done: dict = {}
    spent = {m: 0.0 for m in MODELS}
    while True:
        pending = [m for m in MODELS if m not in done]
        if not pending:
            break
        for m in pending:
            o, d = over[m] or None, run_dir(m, profile, env, seed, over[m] or None)
            rec = plateau_record(m, profile, env, seed, o, run_dir=d)
            if rec and rec["stopped_at"] is not None:
                model, hist = plateau_model(m, profile, env, seed, o, progress, run_dir=d)
                done[m] = {"model": model, "history": hist, "finished": True, "record": rec, "seconds": spent[m]}
                continue
            if seconds is not None and time.perf_counter() - t0 >= seconds:
                last = max(rec["val_iou"]) if rec and rec["val_iou"] else None
                model, hist = (train_model(m, profile, env, seed=seed, iterations=last, overrides={"train": o} if o else None,
                                           progress=False, ckpt_dir=d) if last else (None, None))
                if hist is not None:
                    hist.setdefault("meta", {})["plateau"] = rec
                done[m] = {"model": model, "history": hist, "finished": False, "record": rec, "seconds": spent[m]}
                continue
            nxt = plateau_next(rec["val_iou"] if rec else {}, p[m]["chunk"], p[m]["cap"])
            t1 = time.perf_counter()
            train_until_plateau(m, profile, env, val_set, max_iterations=p[m]["cap"], chunk=p[m]["chunk"], seed=seed,
                                overrides=o, progress=progress, until=nxt, run_dir=d)
            spent[m] += time.perf_counter() - t1
    return {m: done[m] for m in MODELS}


def notebook03_models(profile, env: str, seed: int = 0, over: dict | None = None) -> dict:
    """``{model: (model, history)}`` of notebook 03's runs as its rule kept them (``None`` where
    notebook 03 has not finished that run)."""
    over = settings(profile, env, seed, progress=False) if over is None else over
    return {m: plateau_model(m, profile, env, seed, over[m] or None) for m in MODELS}


def evaluate(runs: dict, test, grid: Grid, batch_size: int, progress: bool = True) -> dict:
    """``{budget: {model: evaluate-result}}`` on ``test``, each model at its own val threshold
    (:func:`garnet_lib.experiments.kept_threshold`); ``runs``: ``{budget: {model: (model, history) or None}}``."""
    out = {}
    for b, models in runs.items():
        out[b] = {}
        for m, mh in models.items():
            if mh is None or mh[0] is None:
                continue
            th = kept_threshold(mh[1]["meta"]["plateau"])
            out[b][m] = evaluate_reference(mh[0], test, th, grid=grid, batch_size=batch_size, progress=progress)
    return out


def summary_rows(results: dict, histories: dict) -> list[dict]:
    """One row per (model, budget): iterations trained, the kept iteration, its val threshold, why it
    stopped, training seconds, test IoU after each view (with 95% intervals over scenes) and the gain
    from view 1 to the last. ``histories``: ``{budget: {model: history}}``."""
    rows = []
    for m in MODELS:
        for b in BUDGETS:
            res, h = results.get(b, {}).get(m), histories.get(b, {}).get(m)
            if res is None or h is None:
                continue
            rec = h["meta"]["plateau"]
            ci = bootstrap_ci(res["iou"], res["scene"])
            gain = bootstrap_ci(res["iou"][:, -1] - res["iou"][:, 0], res["scene"])
            row = {"model": METHOD_LABELS.get(m, m), "budget": b, "iterations": len(h["seconds"]),
                   "kept": rec["best_at"], "threshold": kept_threshold(rec), "seconds": float(sum(h["seconds"])),
                   "reason": rec["reason"] or "not finished: execute again to go on"}
            for v in range(res["iou"].shape[1]):
                row[f"view_{v + 1}"], row[f"view_{v + 1}_lo"], row[f"view_{v + 1}_hi"] = (
                    float(ci["mean"][v]), float(ci["lo"][v]), float(ci["hi"][v]))
            row.update(gain=float(gain["mean"]), gain_lo=float(gain["lo"]), gain_hi=float(gain["hi"]))
            rows.append(row)
    return rows


def questions(results: dict, env: str) -> list[dict]:
    """The study's two questions, decided on paired test sequences (the rows of
    :func:`garnet_lib.claims.decide`): does LSM (and LSM + depth) overtake ours after view 1 with
    longer training, and does each method's gain from view 1 to the last grow with it (the gain of
    the longer run minus notebook 03's)."""
    longer = results.get("longer", {})
    rows = []
    overtake = Claim("longer_lsm_view1", "with longer training, LSM outperforms ours after view 1", "longer",
                     per_view(env, "lsm", "grnn", (1,)) + per_view(env, "lsm_depth", "grnn", (1,)))
    rows += decide(overtake, series_of({env: longer}), METHOD_LABELS)
    for m in MODELS:
        a, b = longer.get(m), results.get("notebook 03", {}).get(m)
        if a is None or b is None:
            continue
        if not np.array_equal(a["scene"], b["scene"]):
            raise ValueError(f"{m}: the two budgets were not scored on the same test sequences")
        diff = (a["iou"][:, -1] - a["iou"][:, 0]) - (b["iou"][:, -1] - b["iou"][:, 0])
        ci = bootstrap_ci(diff, a["scene"])
        rows.append({"key": "longer_gain", "claim": "the gain from view 1 to the last grows with longer training",
                     "setting": env, "comparison": f"{METHOD_LABELS.get(m, m)}: gain longer − gain notebook 03",
                     "view": f"1 to {a['iou'].shape[1]}", "paper": float("nan"), "mean": ci["mean"], "lo": ci["lo"],
                     "hi": ci["hi"], "verdict": rule(ci["lo"], ci["hi"]), "note": ""})
    return rows


def summary_table(rows: list[dict], n_views: int, out_dir=None, name: str = "09_longer_training") -> str:
    """:func:`summary_rows` as Markdown (and ``<name>.csv``/``.md``, intervals included, if ``out_dir``)."""
    views = [f"view_{v}" for v in range(1, n_views + 1)]
    cols = ["model", "budget", "iterations", "kept", "threshold", "seconds", *views, "gain", "reason"]
    heads = ["model", "budget", "iterations", "model kept", "val threshold", "training s",
             *[f"test IoU view {v}" for v in range(1, n_views + 1)], "gain view 1 to last", "stopped because"]
    digits = {"threshold": 1, "seconds": 0, "gain": 3, **{v: 3 for v in views}}
    if out_dir is not None:
        extra = [f"{c}_{e}" for c in views + ["gain"] for e in ("lo", "hi")]
        write_table(rows, cols + extra, out_dir, name, heads + extra, digits=digits)
    return markdown_table(rows, cols, heads, digits=digits)
