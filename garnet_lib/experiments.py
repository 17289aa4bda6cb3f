"""The experiments of the notebooks as functions: train, evaluate and collect results.

Notebook 03 calls :func:`run_reconstruction` once per environment; it trains (or reuses the cached
checkpoint of) every model, evaluates each on the same fixed test sequences, and returns results
that :func:`garnet_lib.tables.table1_rows` turns into the paper's Table 1.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .camera import Grid
from .data import ViewSequenceDataset, collate, get_split
from .checkpoints import BEST_FILE, PLATEAU_FILE  # the plateau run's files, named by the run store
from .evaluation import (best_threshold, evaluate, evaluate_reference, reference_frame_probs,  # noqa: F401
                         threshold_sweep, world_to_reference)

#: Test sequences: their own seed, so that every model sees the very same walks.
TEST_WALK_SEED = 1000


def test_dataset(profile, env: str, seed: int = 0, walks_per_scene: int = 2, arrays=None) -> ViewSequenceDataset:
    """Fixed random adjacent-view test sequences of ``env`` (``walks_per_scene`` per test scene)."""
    arrays = arrays if arrays is not None else get_split(profile, env, "test", seed=seed).load()
    return ViewSequenceDataset(arrays, profile.data, seq_len=profile.data.seq_len,
                               walks_per_scene=walks_per_scene, seed=TEST_WALK_SEED + seed)


#: The key suffix of a result scored at the profile's fixed threshold (:func:`run_reconstruction`).
FIXED = "@fixed"
#: Walks per val scene of :func:`val_dataset` (160 held-out sequences on the cpu profile's 40 scenes).
VAL_WALKS = 4


def val_dataset(profile, env: str, seed: int = 0, walks_per_scene: int = VAL_WALKS) -> ViewSequenceDataset:
    """Fixed walks on the held-out ``val`` scenes of ``env``: the sequences that decide when a
    baseline stops (:func:`train_until_plateau`) and each model's threshold; never trained on,
    never tested on."""
    arrays = get_split(profile, env, "val", seed=seed).load(progress=False)
    return ViewSequenceDataset(arrays, profile.data, seq_len=profile.data.seq_len,
                               walks_per_scene=walks_per_scene, seed=TEST_WALK_SEED + 700 + seed)


#: The stopping rule of :func:`train_until_plateau`: the held-out score (:func:`held_out_score`: IoU
#: after the last view, at the model's best threshold on the val split) is measured every ``chunk``
#: iterations and at the cap; a check *improves* when it beats the best score before it by more than
#: ``tolerance`` (relative). Training stops after ``patience`` checks in a row that do not improve,
#: or at the cap ``max_iterations``; the model returned is the best one measured.
PLATEAU_RULE = {"chunk": 250, "tolerance": 0.01, "patience": 2}


def held_out_score(model, val_set, batch_size: int = 4) -> dict:
    """What :func:`train_until_plateau` measures: ``{"iou": mean IoU after the last view, "threshold":
    the threshold of :data:`garnet_lib.evaluation.THRESHOLD_GRID` that gives it}`` on ``val_set``."""
    sweep = threshold_sweep(model, val_set, batch_size=batch_size)
    th = best_threshold(sweep)
    k = list(sweep["thresholds"]).index(th)
    return {"iou": float(sweep["iou"][k, :, -1].mean()), "threshold": th}


#: How long each baseline of Table 1 may train under the rule, as fractions ``(numerator,
#: denominator)`` of ours' fixed count (``profile.train.iterations``): ``cap``, the most iterations,
#: and ``chunk``, how often its held-out loss is measured (at the cap too). The caps give
#: each baseline at least ours' wall-clock time, from the per-iteration costs notebook 03's trainings
#: recorded on the cpu profile, in bf16 on an AMX machine (data loading included;
#: ``figures/03_training.md``): the 1D-LSTM's iteration costs 0.43-0.46 of ours', so 8/3 of ours'
#: iterations (1.16-1.23 times ours' time); LSM's and LSM + depth's cost 1.27-1.57 times ours', so as
#: many iterations as ours. ``tests/benchmarks/bench_models.py`` prints the same ratios for the model
#: step alone, on a synthetic batch without data loading. In fp32 on an AVX2 machine the ratios
#: differ (the 1D-LSTM's step is a smaller share there: its cap then buys less than ours' time).
BASELINE_BUDGET = {"lstm": {"cap": (8, 3), "chunk": (2, 3)},
                   "lsm": {"cap": (1, 1), "chunk": (1, 3)},
                   "lsm_depth": {"cap": (1, 1), "chunk": (1, 3)}}


def baseline_budget(iterations: int) -> tuple[dict, dict]:
    """``(caps, chunks)``, each ``{baseline: iterations}``, of :data:`BASELINE_BUDGET` for ours'
    ``iterations`` (>= 1), the arguments ``plateau`` and ``plateau_chunk`` of
    :func:`run_reconstruction`; a chunk is at least 1 iteration, a cap at least one chunk."""
    iterations = int(iterations)
    if iterations < 1:
        raise ValueError(f"baseline_budget needs ours' iterations >= 1, got {iterations}")
    caps, chunks = {}, {}
    for name, b in BASELINE_BUDGET.items():
        chunks[name] = max(1, iterations * b["chunk"][0] // b["chunk"][1])
        caps[name] = max(chunks[name], iterations * b["cap"][0] // b["cap"][1])
    return caps, chunks


def plateau_grid(chunk: int, max_iterations: int) -> list[int]:
    """The iterations where the rule measures the held-out loss: ``chunk``, ``2 chunk``, ... and the
    cap ``max_iterations`` (measured too when it is not a multiple of ``chunk``)."""
    return list(range(chunk, max_iterations, chunk)) + [max_iterations] if max_iterations >= chunk else []


def plateau_next(val_loss: dict, chunk: int, max_iterations: int) -> int | None:
    """The first iteration of :func:`plateau_grid` with no held-out measurement in ``val_loss``;
    ``None`` when every one is measured."""
    return next((it for it in plateau_grid(chunk, max_iterations) if it not in val_loss), None)


def plateau_stop(scores: dict, chunk: int, tolerance: float, max_iterations: int,
                 patience: int = PLATEAU_RULE["patience"]) -> tuple[int | None, int | None, str]:
    """Where the rule of :data:`PLATEAU_RULE` stops, given ``{iteration: held-out score}`` (higher is
    better), and which iteration it keeps.

    Returns ``(stop, best, reason)``: ``stop`` the iteration training ends at (``None`` while it must
    train on), ``best`` the measured iteration of the highest score so far (the earlier on a tie)."""
    best_it, best, since = None, None, 0
    for it in plateau_grid(chunk, max_iterations):
        if it not in scores:
            return None, best_it, ""
        score = scores[it]
        if best is None or score > best * (1.0 + tolerance):
            since = 0
        else:
            since += 1
        if best is None or score > best:
            best_it, best = it, score
        if since >= patience:
            return it, best_it, (f"held-out IoU did not improve by {tolerance:.0%} in {patience} checks; the best, "
                                 f"{best:.4f} at {best_it}, is kept")
    still = " (held-out IoU still improving)" if since == 0 else ""
    return max_iterations, best_it, (f"cap of {max_iterations} iterations reached{still}; the best, {best:.4f} at "
                                     f"{best_it}, is kept")


def plateau_path(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None,
                 file: str = PLATEAU_FILE) -> Path:
    """A file of :func:`train_until_plateau`'s run in its checkpoint folder
    (:func:`garnet_lib.checkpoints.run_file`): the held-out record ``plateau.json``, or the best
    model ``best.pt`` (``file=BEST_FILE``). ``overrides``: ``{train field: value}``, as given to it."""
    from .checkpoints import resolve_profile, run_config, run_file

    prof = resolve_profile(profile, {"train": dict(overrides)} if overrides else None)
    return run_file(run_config(name, prof, env, seed), file)


def plateau_record(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None) -> dict | None:
    """The held-out record :func:`train_until_plateau` wrote for this run (``plateau.json`` beside its
    checkpoint): ``{"val_iou": {iteration (int): IoU}, "val_threshold": {iteration: threshold},
    "stopped_at": int | None, "best_at": int | None, "reason": str, "rule": {...}}``; ``None`` when
    there is none, it cannot be read, or it was written under another measure (a record of held-out
    losses). ``overrides``: ``{train field: value}``, as given to :func:`train_until_plateau`."""
    path = plateau_path(name, profile, env, seed, overrides)
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
        for key, cast in (("val_iou", float), ("val_threshold", float)):
            record[key] = {int(k): cast(v) for k, v in record[key].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return record


def plateau_model(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None,
                  progress: bool = False):
    """The model :func:`train_until_plateau` kept for this run (its best checkpoint) and the run's
    history, or ``None`` when the rule has not finished this run (no record that says where it
    stopped). Raises ``FileNotFoundError`` when the record is there but its best model is not."""
    from .checkpoints import read_state
    from .train import train_model

    record = plateau_record(name, profile, env, seed, overrides)
    if not record or record.get("stopped_at") is None:
        return None
    model, history = train_model(name, profile, env=env, seed=seed, iterations=record["stopped_at"],
                                 progress=progress, overrides={"train": dict(overrides)} if overrides else None)
    best_path = plateau_path(name, profile, env, seed, overrides, BEST_FILE)
    best = read_state(best_path, required={"model", "iteration", "hash"}, what="best model")
    if best is None or best["iteration"] != record["best_at"] or best["hash"] != history["meta"].get("hash"):
        raise FileNotFoundError(f"{name}/{env}: the held-out record says the best model is at iteration "
                                f"{record['best_at']}, but {best_path} does not hold it; rerun with retrain=True")
    model.load_state_dict(best["model"])
    history.setdefault("meta", {}).update(plateau=record, best_at=record["best_at"])
    return model.eval(), history


def train_until_plateau(name: str, profile, env: str, val_set: ViewSequenceDataset, max_iterations: int,
                        chunk: int | None = None, tolerance: float | None = None, seed: int = 0,
                        overrides: dict | None = None, retrain: bool = False, progress: bool = True,
                        patience: int | None = None):
    """Train ``name`` until its held-out IoU stops improving (:data:`PLATEAU_RULE`), at most
    ``max_iterations``, and return the best model measured.

    The run is the ordinary cached run of :func:`garnet_lib.train.train_model`, continued chunk by
    chunk on purpose: each chunk asks for the next point of the rule's grid (:func:`plateau_grid`)
    with ``extend=True``, which continues the stored shorter run exactly (the same bytes as one
    straight run). After each chunk :func:`held_out_score` on ``val_set`` (:func:`val_dataset`) is
    written to ``plateau.json`` beside the checkpoint (atomically), with the rule; a check that is the
    best so far also writes the model to ``best.pt`` there. A rerun reads where it stopped and an
    interrupted one resumes. A learning-rate schedule spans ``max_iterations``, not a chunk.

    A record written under another rule is continued while this rule's next point is still ahead of
    the stored run; when the run is past a point this rule needs (another chunk, a lower cap), the
    run store refuses to cut it: :class:`garnet_lib.checkpoints.RunLengthError`, naming the rule, the
    record and the ways on (``retrain=True``, another ``$GARNET_CACHE``), and nothing is written.
    ``overrides``: ``{train field: value}``. Returns ``(best model, history)``: the history of the
    whole run (to the stop); ``history["meta"]["plateau"]`` holds ``val_iou``, ``val_threshold``,
    ``stopped_at``, ``best_at``, ``reason`` and the rule, ``history["meta"]["best_at"]`` the kept
    iteration.
    """
    from .checkpoints import RunLengthError, resolve_profile, save_json, save_state
    from .train import train_model

    chunk = int(chunk or PLATEAU_RULE["chunk"])
    tolerance = float(PLATEAU_RULE["tolerance"] if tolerance is None else tolerance)
    patience = int(PLATEAU_RULE["patience"] if patience is None else patience)
    max_iterations = int(max_iterations)
    if chunk < 1 or max_iterations < chunk or not 0 <= tolerance < 1 or patience < 1:
        raise ValueError(f"train_until_plateau needs chunk >= 1, max_iterations >= chunk, 0 <= tolerance < 1 and "
                         f"patience >= 1; got chunk {chunk}, max_iterations {max_iterations}, tolerance "
                         f"{tolerance}, patience {patience}")
    over = {"train": dict(overrides)} if overrides else None
    prof = resolve_profile(profile, over)
    if prof.train.lr_schedule != "constant" and prof.train.lr_horizon == 0:  # the curve spans the cap, not a chunk
        overrides = dict(overrides or {}, lr_horizon=max_iterations)
        over = {"train": dict(overrides)}
        prof = resolve_profile(profile, over)
    record_path = plateau_path(name, profile, env, seed, overrides)
    best_path = plateau_path(name, profile, env, seed, overrides, BEST_FILE)
    record = None if retrain else plateau_record(name, profile, env, seed, overrides)
    scores = dict(record["val_iou"]) if record else {}  # none, or unreadable: measured again
    thresholds = dict(record["val_threshold"]) if record else {}
    stop, best_at, _ = plateau_stop(scores, chunk, tolerance, max_iterations, patience)
    first = True
    while True:
        target = stop or plateau_next(scores, chunk, max_iterations)
        try:
            model, history = train_model(name, profile, env=env, seed=seed, iterations=target, extend=True,
                                         retrain=retrain and first, progress=progress, overrides=over)
        except RunLengthError as e:
            raise RunLengthError(
                f"{name}/{env}: the held-out rule (every {chunk} iterations, at most {max_iterations}) needs the run "
                f"at iteration {target}; its record {record_path.name} has measurements at {sorted(scores)}. "
                f"{e}") from e
        first = False
        if target not in scores:
            measured = held_out_score(model, val_set, prof.train.batch_size)
            scores[target], thresholds[target] = measured["iou"], measured["threshold"]
            if best_at is None or measured["iou"] > scores[best_at]:
                save_state(best_path, {"model": model.state_dict(), "iteration": int(target),
                                       "hash": history["meta"]["hash"], "score": measured})
        stop, best_at, reason = plateau_stop(scores, chunk, tolerance, max_iterations, patience)
        record = {"val_iou": {str(k): v for k, v in sorted(scores.items())},
                  "val_threshold": {str(k): v for k, v in sorted(thresholds.items())}, "stopped_at": stop,
                  "best_at": best_at, "reason": reason, "measure": "IoU after the last view at the best val threshold",
                  "rule": {"chunk": chunk, "tolerance": tolerance, "patience": patience,
                           "max_iterations": max_iterations}}
        save_json(record_path, record, indent=1)
        if stop is not None and stop == target:
            return plateau_model(name, profile, env, seed, overrides, progress)


#: What the 3D part of ours + learnt depth starts from (``learnt_depth_init`` of :func:`run_reconstruction`).
LEARNT_DEPTH_INITS = ("ours", "depthnet")


def run_reconstruction(profile, env: str, models, seed: int = 0, iterations: dict | int | None = None,
                       retrain: bool = False, eval_walks: int = 2, progress: bool = True,
                       extra_methods: dict | None = None, train_overrides: dict | None = None,
                       pretrain_depth: int | None = None, plateau: dict | None = None,
                       plateau_chunk: dict | None = None, learnt_depth_init: str = "ours") -> dict:
    """Train (or reuse) and evaluate every model of ``models`` on ``env``.

    ``iterations``: one count for all models, or ``{name: count}`` (missing names: the profile's).
    ``extra_methods``: ``{label: callable batch -> probs}`` evaluated too (e.g. space carving).
    ``train_overrides``: ``{name: {train field: value}}``, e.g. the settings :func:`tune` chose.
    ``pretrain_depth``: for ``grnn_learnt_depth``, first pretrain the depthnet alone for this many
    iterations (model ``depthnet``, batches of ``2 x batch_size`` sequences), then start from that
    depthnet and from the trained ``grnn`` (which must come earlier in ``models``) and fine-tune
    end to end for ``iterations["grnn_learnt_depth"]``. ``None``/0: train it from scratch.
    ``learnt_depth_init`` (with ``pretrain_depth``): what the 3D part of ``grnn_learnt_depth``
    starts from, ``"ours"`` (the trained ``grnn``, as above) or ``"depthnet"`` (nothing: only the
    pretrained depthnet initializes it, so the 3D part learns on predicted depth from the start).
    ``plateau``: ``{name: max_iterations}`` of the models trained until their held-out loss stops
    improving (:func:`train_until_plateau`, on :func:`val_dataset`) instead of for a fixed count;
    ``plateau_chunk``: ``{name: iterations between held-out measurements}`` (default the rule's).
    A model whose output frame is the world grid (LSM) is scored in the first view's frame, its
    probabilities resampled there (:func:`reference_frame_probs`), against the same ground truth as
    every other model; its own world-grid score is kept as ``results[name + "@world"]``.
    Every model (and extra method) is scored at its own occupancy threshold, the one of
    :data:`garnet_lib.evaluation.THRESHOLD_GRID` with the best mean IoU after the last view on the
    val split (:func:`val_dataset`), and also at the profile's fixed ``train.iou_threshold``
    (``results[name + FIXED]``).
    Returns ``{"results": {name: evaluate-dict}, "histories": {name: history}, "models": {name: model},
    "seconds": {name: wall seconds of training (0 when reused)}, "thresholds": {name: chosen
    threshold}, "test": ViewSequenceDataset}``.
    """
    from .train import train_model

    if learnt_depth_init not in LEARNT_DEPTH_INITS:
        raise ValueError(f"learnt_depth_init must be one of {LEARNT_DEPTH_INITS}, got {learnt_depth_init!r}")
    test = test_dataset(profile, env, seed=seed, walks_per_scene=eval_walks)
    out = {"results": {}, "histories": {}, "models": {}, "seconds": {}, "thresholds": {}, "test": test}
    overrides = train_overrides or {}
    fixed = profile.train.iou_threshold
    grid = Grid.from_config(profile.data)
    val_set = None
    for name in models:
        n_it = iterations.get(name) if isinstance(iterations, dict) else iterations
        init_from = None
        t0 = time.perf_counter()
        if name == "grnn_learnt_depth" and pretrain_depth:
            if learnt_depth_init == "ours" and "grnn" not in out["histories"]:
                raise ValueError("pretrain_depth: list 'grnn' before 'grnn_learnt_depth' in models "
                                 "(the fine-tuning starts from the trained grnn)")
            dn_over = {"batch_size": 2 * profile.train.batch_size, **overrides.get("depthnet", {})}
            dn_model, dn_hist = train_model("depthnet", profile, env=env, seed=seed,
                                            iterations=int(pretrain_depth), retrain=retrain, progress=progress,
                                            overrides={"train": dn_over})
            out["histories"]["depthnet"] = dn_hist
            out["models"]["depthnet"] = dn_model
            out["seconds"]["depthnet"] = 0.0 if dn_hist.get("meta", {}).get("reused") else time.perf_counter() - t0
            t0 = time.perf_counter()
            init_from = ([out["histories"]["grnn"]["meta"]["checkpoint"]] if learnt_depth_init == "ours" else []) \
                + [dn_hist["meta"]["checkpoint"]]
        over = overrides.get(name)
        if plateau and name in plateau:
            if val_set is None:
                val_set = val_dataset(profile, env, seed=seed)
            model, history = train_until_plateau(name, profile, env, val_set, max_iterations=plateau[name],
                                                 chunk=(plateau_chunk or {}).get(name), seed=seed, overrides=over,
                                                 retrain=retrain, progress=progress)
        else:
            model, history = train_model(name, profile, env=env, seed=seed, iterations=n_it, retrain=retrain,
                                         progress=progress, overrides={"train": over} if over else None,
                                         init_from=init_from)
        out["seconds"][name] = 0.0 if history.get("meta", {}).get("reused") else time.perf_counter() - t0
        model.eval()
        if val_set is None:
            val_set = val_dataset(profile, env, seed=seed)
        chosen = best_threshold(threshold_sweep(model, val_set, batch_size=profile.train.batch_size, grid=grid))
        out["thresholds"][name] = chosen
        score = dict(batch_size=profile.train.batch_size, progress=progress, device=next(model.parameters()).device)
        out["results"][name], world = evaluate_reference(model, test, chosen, grid=grid, also_world=True, **score)
        if world is not None:  # LSM: its own world-grid score too, from the same forward pass
            out["results"][name + "@world"] = world
        out["results"][name + FIXED] = evaluate_reference(model, test, fixed, grid=grid, **score)
        out["histories"][name] = history
        out["models"][name] = model
    for label, fn in (extra_methods or {}).items():
        if val_set is None:
            val_set = val_dataset(profile, env, seed=seed)
        chosen = best_threshold(threshold_sweep(fn, val_set, batch_size=profile.train.batch_size))
        out["thresholds"][label] = chosen
        for key, th in ((label, chosen), (label + FIXED, fixed)):
            out["results"][key] = evaluate(fn, test, batch_size=profile.train.batch_size, threshold=th,
                                           frame="reference")
    return out


def holdout(arrays: dict, fraction: float = 0.2) -> tuple[dict, dict]:
    """Split training arrays into ``(fit, validation)``: the last ``fraction`` of the scenes validate.

    Tuning never looks at the test split: settings are chosen on scenes held out of training.
    """
    n = len(arrays["rgb"])
    n_val = int(round(n * float(fraction)))
    if not 0 < n_val < n:
        raise ValueError(f"holdout fraction {fraction} of {n} scenes leaves no fit or no validation scenes")
    return {k: v[: n - n_val] for k, v in arrays.items()}, {k: v[n - n_val:] for k, v in arrays.items()}


#: The grid :func:`tune` searches per baseline: the occupancy loss's positive weight (occupied
#: voxels are a few percent of the grid) and, for the 1D-LSTM, its own learning rate.
TUNING_GRID = {
    "lstm": [{"pos_weight": pw, "lr": lr} for pw in (2.0, 8.0) for lr in (1e-3, 2e-4)],
    "lsm": [{"pos_weight": pw} for pw in (2.0, 5.0)],
    "lsm_depth": [{"pos_weight": pw} for pw in (2.0, 5.0)],
}


def tune(profile, env: str, grid: dict | None = None, iterations: dict | int | None = None, seed: int = 0,
         fraction: float = 0.2, val_walks: int = 1, progress: bool = True) -> dict:
    """A fair, cached hyper-parameter search for the baselines on held-out training scenes.

    Each setting of ``grid`` (``{model: [train overrides, ...]}``, default :data:`TUNING_GRID`) is
    trained for ``iterations`` (one count or ``{model: count}``; default a third of the profile's,
    four times that for the 1D-LSTM, whose step is about 4x cheaper)
    on the first ``1 - fraction`` of the training scenes and scored by its mean IoU over views 1-4
    on the held-out rest (:func:`holdout`). Runs are ordinary cached checkpoints (their data
    identity is the subset's digest), so a rerun only evaluates.

    Returns ``{"rows": [{model, setting, iterations, iou (per view), auc, seconds (this call's
    training, 0 when reused), train_seconds (as recorded in the checkpoint)}], "best": {model:
    overrides}, "n_fit", "n_val"}``;
    ties keep the earlier setting (the profile's default comes first in the default grid).
    """
    from .metrics import area_under_curve
    from .train import train_model

    grid = TUNING_GRID if grid is None else grid
    fit, val = holdout(get_split(profile, env, "train", seed=0).load(progress=False), fraction)
    val_set = ViewSequenceDataset(val, profile.data, seq_len=profile.data.seq_len, walks_per_scene=val_walks,
                                  seed=TEST_WALK_SEED + 500 + seed)
    rows, best = [], {}
    for name, settings in grid.items():
        default_it = max(1, profile.train.iterations // 3) * (4 if name == "lstm" else 1)
        n_it = iterations.get(name, default_it) if isinstance(iterations, dict) else (iterations or default_it)
        scored = []
        for setting in settings:
            t0 = time.perf_counter()
            model, hist = train_model(name, profile, env=env, seed=seed, iterations=int(n_it), arrays=fit,
                                      progress=progress, overrides={"train": dict(setting)})
            secs = 0.0 if hist.get("meta", {}).get("reused") else time.perf_counter() - t0
            res = evaluate(model, val_set, batch_size=profile.train.batch_size,
                           threshold=profile.train.iou_threshold, progress=False)
            pv = res["iou"].mean(axis=0)
            auc = area_under_curve(pv)
            rows.append({"model": name, "setting": dict(setting), "iterations": int(n_it),
                         "iou": [float(x) for x in pv], "auc": float(auc), "seconds": secs,
                         "train_seconds": float(sum(hist["seconds"]))})
            scored.append((auc, setting))
        best[name] = dict(max(scored, key=lambda t: t[0])[1]) if scored else {}
    return {"rows": rows, "best": best, "env": env, "n_fit": len(fit["rgb"]), "n_val": len(val["rgb"])}


def example_batch(test: ViewSequenceDataset, items) -> dict:
    return collate([test[int(i)] for i in items])


def export_mesh(prob: np.ndarray, path, threshold: float, extent: float = 1.0) -> Path:
    """Marching cubes of a ``(S, S, S)`` probability grid (index ``[k, j, i]`` = (z, y, x) of the
    memory frame) at ``threshold``, written as a PLY mesh in memory-frame coordinates (relative to
    the grid center, the reference camera's axes: x right, y down, z away from the camera)."""
    import trimesh
    from skimage.measure import marching_cubes

    from .utils import atomic_path

    prob = np.asarray(prob, dtype=np.float32)
    if prob.ndim != 3 or len(set(prob.shape)) != 1:
        raise ValueError(f"prob must be a cubic (S, S, S) grid, got shape {prob.shape}")
    if not (prob >= threshold).any():
        raise ValueError(f"no voxel reaches the threshold {threshold}: nothing to export")
    S = prob.shape[0]
    padded = np.pad(prob, 1)  # close the surface at the grid's border
    verts, faces, _, _ = marching_cubes(padded, level=threshold)
    verts = verts - 1.0  # undo the padding: index coordinates (k, j, i)
    xyz = (verts[:, ::-1] + 0.5) * (extent / S) - extent / 2.0
    mesh = trimesh.Trimesh(vertices=xyz, faces=faces, process=False)
    if mesh.volume < 0:  # keep outward normals whatever the axis permutation did
        mesh.invert()
    path = Path(path)
    with atomic_path(path, suffix=".ply") as tmp:
        mesh.export(tmp, file_type="ply")
    return path


def run_segmentation(profile, seed: int = 0, iterations: int | None = None, retrain: bool = False,
                     eval_walks: int = 2, amodal_items: int | None = None, progress: bool = True,
                     merge_threshold: float | None = None, lr: float | None = None) -> dict:
    """Notebook 04: train (or reuse) the segmentation model and score Table 4 on two-object scenes.

    The model ``grnn_seg`` starts from notebook 03's trained ``grnn`` on ``multi`` (``init_from``:
    the same cached run, trained here first if it is missing) and is fine-tuned for ``iterations``
    (default: the profile's ``train.iterations``) at learning rate ``lr`` (default the profile's)
    with occupancy + contrastive embedding + classification losses.

    The merge threshold of the unknown-k segmentation is ``merge_threshold``, or, with ``None``,
    the one of :func:`garnet_lib.segmentation.default_thresholds` that gives the best mean
    segmentation IoU after the last view on the held-out ``val`` scenes (:func:`val_dataset`):
    chosen without the test set. The model is then scored on the fixed test sequences of
    :func:`test_dataset` (:func:`garnet_lib.segmentation.evaluate_segmentation`, with the threshold
    sweep), and the amodal masks of the first ``amodal_items`` test sequences (default all)
    (:func:`garnet_lib.segmentation.evaluate_amodal`).

    Returns ``{"model", "history", "init_history", "test", "results", "val_results" (None when the
    threshold was given), "merge_threshold", "amodal", "majority", "seconds": {"train", "evaluate"}}``;
    ``majority`` is the floor of :func:`garnet_lib.segmentation.majority_class_accuracy` (the
    commonest class of the training objects).
    """
    from . import segmentation as seg
    from .camera import ViewSphere
    from .config import multi_class_index
    from .data import load_split_keys
    from .train import train_model

    t0 = time.perf_counter()
    _, base = train_model("grnn", profile, env="multi", seed=seed, progress=progress)
    over = {"train": {"lr": float(lr)}} if lr is not None else None
    model, history = train_model("grnn_seg", profile, env="multi", seed=seed, iterations=iterations, retrain=retrain,
                                 progress=progress, init_from=[base["meta"]["checkpoint"]], overrides=over)
    t_train = 0.0 if history.get("meta", {}).get("reused") else time.perf_counter() - t0
    prof = model.profile
    t1 = time.perf_counter()
    score = dict(occupancy_threshold=prof.train.iou_threshold, batch_size=prof.train.batch_size, progress=progress)
    val_results = None
    if merge_threshold is None:
        val_results = seg.evaluate_segmentation(model, val_dataset(prof, "multi", seed=seed), **score)
        th = val_results["sweep_thresholds"]
        merge_threshold = float(th[int(np.argmax(val_results["sweep_seg_iou"][:, -1].mean(0)))])
    test = test_dataset(prof, "multi", seed=seed, walks_per_scene=eval_walks)
    results = seg.evaluate_segmentation(model, test, merge_threshold=merge_threshold, **score)
    amodal = seg.evaluate_amodal(model, test, ViewSphere.from_config(prof.data), Grid.from_config(prof.data),
                                 prof.train.batch_size, max_items=amodal_items, progress=progress)
    train_classes = multi_class_index(load_split_keys(get_split(prof, "multi", "train", seed=seed),
                                                      ["categories"])["categories"].astype(np.int64))
    majority = seg.majority_class_accuracy(train_classes, results["object_classes"])
    return {"model": model.eval(), "history": history, "init_history": base, "test": test, "results": results,
            "val_results": val_results, "merge_threshold": float(merge_threshold), "amodal": amodal,
            "majority": majority, "seconds": {"train": t_train, "evaluate": time.perf_counter() - t1}}


def run_rooms(profile, seed: int = 0, iterations: int | None = None, lstm_iterations: int | None = None,
              init_env: str = "multi", eval_walks: int = 2, retrain: bool = False, progress: bool = True) -> dict:
    """Notebook 07: Table 2, ours and the 1D-LSTM on the room sub-scenes (:mod:`garnet_lib.rooms`).

    Both models start from their runs on ``init_env`` (notebook 03's two-object models) and are
    fine-tuned on the rooms' training split, on random walks of distinct nearby views:

    - ours (``grnn``) from notebook 03's run (trained here first if it is missing), for
      ``iterations`` (default 2/5 of the profile's ``train.iterations``), with its own recipe;
    - the 1D-LSTM from notebook 03's finished run (:func:`garnet_lib.checkpoints.find_runs`, the
      newest if there are several), with that run's learning rate and positive weight (notebook 03's
      tuning), for ``lstm_iterations`` (default 4x ours': its step is about 4x cheaper, so it gets
      about ours' wall-clock time, the rule of notebook 03).

    Both are scored on the same fixed test sequences of the rooms (:func:`test_dataset`), in the
    first view's frame. Raises ``FileNotFoundError`` when no finished 1D-LSTM run on ``init_env``
    exists (run notebook 03 first).
    Returns ``{"results": {name: evaluate-dict}, "histories", "models", "test", "lstm_recipe",
    "init": {name: checkpoint}, "seconds": {name: wall seconds of training, 0 when reused}}``.
    """
    from .checkpoints import find_runs, resolve_profile
    from .config import ROOMS
    from .train import train_model

    prof = resolve_profile(profile)
    it = int(iterations if iterations is not None else max(1, 2 * prof.train.iterations // 5))
    lstm_it = int(lstm_iterations if lstm_iterations is not None else 4 * it)
    test = test_dataset(prof, ROOMS, seed=seed, walks_per_scene=eval_walks)
    _, base = train_model("grnn", prof, env=init_env, seed=seed, progress=progress)
    lstm_runs = find_runs("lstm", prof, init_env, seed)
    if not lstm_runs:
        raise FileNotFoundError(f"no finished 1D-LSTM run on {init_env!r} for profile {prof.name!r}: execute "
                                f"notebook 03 first (its 1D-LSTM is the starting point of the rooms' one)")
    lstm_cfg, lstm_path = lstm_runs[0]
    recipe = {k: lstm_cfg["profile"]["train"][k] for k in ("lr", "pos_weight")}
    init = {"grnn": base["meta"]["checkpoint"], "lstm": str(lstm_path)}
    plan = {"grnn": (it, None), "lstm": (lstm_it, {"train": recipe})}
    out = {"results": {}, "histories": {}, "models": {}, "seconds": {}, "test": test, "lstm_recipe": recipe,
           "init": init}
    grid = Grid.from_config(prof.data)
    for name, (n_it, over) in plan.items():
        t0 = time.perf_counter()
        model, history = train_model(name, prof, env=ROOMS, seed=seed, iterations=n_it, retrain=retrain,
                                     progress=progress, overrides=over, init_from=[init[name]])
        out["seconds"][name] = 0.0 if history.get("meta", {}).get("reused") else time.perf_counter() - t0
        out["results"][name] = evaluate_reference(model.eval(), test, grid=grid, threshold=prof.train.iou_threshold,
                                                  batch_size=prof.train.batch_size, progress=progress)
        out["histories"][name] = history
        out["models"][name] = model
    return out
