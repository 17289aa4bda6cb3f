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


def held_out_score(model, val_set, batch_size: int = 4, grid: Grid | None = None) -> dict:
    """What :func:`train_until_plateau` measures: ``{"iou": mean IoU after the last view, "threshold":
    the threshold of :data:`garnet_lib.evaluation.THRESHOLD_GRID` that gives it, "iou_view1": mean
    IoU after view 1 at that threshold}`` on ``val_set`` (the learning curves of notebook 03); with
    ``grid``, in the first view's frame for every model, as Table 1 scores them (a world-grid
    model's probabilities resampled there)."""
    sweep = threshold_sweep(model, val_set, batch_size=batch_size, grid=grid)
    th = best_threshold(sweep)
    k = list(sweep["thresholds"]).index(th)
    return {"iou": float(sweep["iou"][k, :, -1].mean()), "threshold": th,
            "iou_view1": float(sweep["iou"][k, :, 0].mean())}


#: How long each baseline of Table 1 may train under the rule, as fractions ``(numerator,
#: denominator)`` of ours' fixed count (``profile.train.iterations``): ``cap``, the most iterations,
#: and ``chunk``, how often its held-out IoU is measured (at the cap too). A chunk of at most a
#: sixth of the cap leaves the rule (patience 2) room to stop a run at half its cap. The caps give
#: each baseline at least ours' wall-clock time, from the per-iteration costs notebook 03's trainings
#: recorded on the cpu profile, in bf16 on an AMX machine (data loading included;
#: ``figures/03_training.md``): the 1D-LSTM's iteration costs 0.43-0.46 of ours', so 8/3 of ours'
#: iterations (1.16-1.23 times ours' time); LSM's and LSM + depth's cost 1.27-1.57 times ours', so as
#: many iterations as ours. ``tests/benchmarks/bench_models.py`` prints the same ratios for the model
#: step alone, on a synthetic batch without data loading. In fp32 on an AVX2 machine the ratios
#: differ (the 1D-LSTM's step is a smaller share there: its cap then buys less than ours' time).
BASELINE_BUDGET = {"lstm": {"cap": (8, 3), "chunk": (1, 3)},
                   "lsm": {"cap": (1, 1), "chunk": (1, 6)},
                   "lsm_depth": {"cap": (1, 1), "chunk": (1, 6)}}
#: How often ours' held-out IoU is measured along its fixed count, as a fraction of it (for the
#: learning curves; it never stops ours: :func:`train_with_checks`).
OURS_CHECKS = (1, 6)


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


def ours_checks(iterations: int) -> int:
    """Iterations between the held-out checks of ours' fixed count of ``iterations`` (:data:`OURS_CHECKS`)."""
    return max(1, int(iterations) * OURS_CHECKS[0] // OURS_CHECKS[1])


def plateau_grid(chunk: int, max_iterations: int) -> list[int]:
    """The iterations where the rule measures the held-out score: ``chunk``, ``2 chunk``, ... and the
    cap ``max_iterations`` (measured too when it is not a multiple of ``chunk``)."""
    return list(range(chunk, max_iterations, chunk)) + [max_iterations] if max_iterations >= chunk else []


def plateau_next(val_loss: dict, chunk: int, max_iterations: int) -> int | None:
    """The first iteration of :func:`plateau_grid` with no held-out measurement in ``val_loss``;
    ``None`` when every one is measured."""
    return next((it for it in plateau_grid(chunk, max_iterations) if it not in val_loss), None)


def plateau_stop(scores: dict, chunk: int, tolerance: float, max_iterations: int,
                 patience: int | None = PLATEAU_RULE["patience"]) -> tuple[int | None, int | None, str]:
    """Where the rule of :data:`PLATEAU_RULE` stops, given ``{iteration: held-out score}`` (higher is
    better), and which iteration it keeps.

    Returns ``(stop, best, reason)``: ``stop`` the iteration training ends at (``None`` while it must
    train on), ``best`` the measured iteration of the highest score so far (the earlier on a tie).
    ``patience=None``: a fixed count, never stopped early; the last model is kept (``best`` is the cap
    once it is measured)."""
    best_it, best, since = None, None, 0
    for it in plateau_grid(chunk, max_iterations):
        if it not in scores:
            return None, (best_it if patience is not None else None), ""
        score = scores[it]
        if best is None or score > best * (1.0 + tolerance):
            since = 0
        else:
            since += 1
        if best is None or score > best:
            best_it, best = it, score
        if patience is not None and since >= patience:
            return it, best_it, (f"held-out IoU did not improve by {tolerance:.0%} in {patience} checks; the best, "
                                 f"{best:.4f} at {best_it}, is kept")
    still = " (held-out IoU still improving)" if since == 0 else ""
    if patience is None:
        return max_iterations, max_iterations, (f"fixed count of {max_iterations} iterations{still}; the last is kept "
                                                f"(held-out IoU {scores[max_iterations]:.4f}; the best, {best:.4f} at "
                                                f"{best_it})")
    return max_iterations, best_it, (f"cap of {max_iterations} iterations reached{still}; the best, {best:.4f} at "
                                     f"{best_it}, is kept")


def plateau_path(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None,
                 file: str = PLATEAU_FILE, run_dir=None) -> Path:
    """A file of :func:`train_until_plateau`'s run in its checkpoint folder
    (:func:`garnet_lib.checkpoints.run_file`, or ``run_dir`` when given): the held-out record
    ``plateau.json``, or the best model ``best.pt`` (``file=BEST_FILE``). ``overrides``: ``{train
    field: value}``, as given to it."""
    from .checkpoints import resolve_profile, run_config, run_file

    if run_dir is not None:
        return Path(run_dir) / file
    prof = resolve_profile(profile, {"train": dict(overrides)} if overrides else None)
    return run_file(run_config(name, prof, env, seed), file)


#: The per-iteration maps of a held-out record, and their types.
RECORD_SERIES = {"val_iou": float, "val_threshold": float, "val_iou_view1": float, "seconds": float}


def plateau_record(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None,
                   run_dir=None) -> dict | None:
    """The held-out record :func:`train_until_plateau` wrote for this run (``plateau.json`` beside its
    checkpoint): ``{"val_iou": {iteration (int): IoU after the last view}, "val_threshold": {iteration:
    threshold}, "val_iou_view1": {iteration: IoU after view 1}, "seconds": {iteration: training seconds
    to it}, "stopped_at": int | None, "best_at": int | None, "keep": "best" | "last", "reason": str,
    "rule": {...}}``; ``None`` when there is none, it cannot be read, or it was written under another
    measure (a record of held-out losses, or without the learning-curve series). ``overrides``:
    ``{train field: value}``, as given to :func:`train_until_plateau`."""
    path = plateau_path(name, profile, env, seed, overrides, run_dir=run_dir)
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
        for key, cast in RECORD_SERIES.items():
            record[key] = {int(k): cast(v) for k, v in record[key].items()}
        if record.get("keep") not in ("best", "last"):
            return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return record


def kept_threshold(record: dict) -> float:
    """The val-chosen threshold of a held-out record's kept check (:func:`plateau_record`: its best,
    or its last for a fixed count): the threshold its model is scored at on test."""
    at = record["best_at"] if record.get("best_at") is not None else max(record["val_iou"])
    return float(record["val_threshold"][at])


def plateau_model(name: str, profile, env: str, seed: int = 0, overrides: dict | None = None,
                  progress: bool = False, init_from=None, run_dir=None):
    """The model :func:`train_until_plateau` kept for this run (its best checkpoint, or its last for a
    fixed count, :func:`train_with_checks`) and the run's history, or ``None`` when the rule has not
    finished this run (no record that says where it stopped). Raises ``FileNotFoundError`` when the
    record is there but its best model is not."""
    from .checkpoints import read_state
    from .train import train_model

    record = plateau_record(name, profile, env, seed, overrides, run_dir)
    if not record or record.get("stopped_at") is None:
        return None
    model, history = train_model(name, profile, env=env, seed=seed, iterations=record["stopped_at"],
                                 progress=progress, overrides={"train": dict(overrides)} if overrides else None,
                                 init_from=init_from, ckpt_dir=run_dir)
    if record["keep"] == "best":
        best_path = plateau_path(name, profile, env, seed, overrides, BEST_FILE, run_dir)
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
                        patience: int | None = None, until: int | None = None, stop: bool = True,
                        init_from=None, run_dir=None):
    """Train ``name`` until its held-out IoU stops improving (:data:`PLATEAU_RULE`), at most
    ``max_iterations``, and return the best model measured.

    The run is the ordinary cached run of :func:`garnet_lib.train.train_model`, continued chunk by
    chunk on purpose: each chunk asks for the next point of the rule's grid (:func:`plateau_grid`)
    with ``extend=True``, which continues the stored shorter run exactly (the same bytes as one
    straight run). After each chunk :func:`held_out_score` on ``val_set`` (:func:`val_dataset`) is
    written to ``plateau.json`` beside the checkpoint (atomically), with the rule and the training
    seconds to that point; a check that is the best so far also writes the model to ``best.pt``
    there. A rerun reads where it stopped and an interrupted one resumes. A learning-rate schedule
    spans ``max_iterations``, not a chunk.

    ``stop=False``: a fixed count of ``max_iterations`` with the same checks (:func:`train_with_checks`):
    never stopped early, the last model kept. ``until`` (a point of the grid): train and measure only
    up to it, then return the run there (the tuning of :func:`tune`); a later call with the same rule
    goes on from the record. ``init_from``: as :func:`garnet_lib.train.train_model`'s. ``run_dir``: the
    run's folder instead of the run store's (a study that must not share notebook 03's runs).

    A record written under another rule is continued while this rule's next point is still ahead of
    the stored run; when the run is past a point this rule needs (another chunk, a lower cap), the
    run store refuses to cut it: :class:`garnet_lib.checkpoints.RunLengthError`, naming the rule, the
    record and the ways on (``retrain=True``, another ``$GARNET_CACHE``), and nothing is written.
    ``overrides``: ``{train field: value}``. Returns ``(kept model, history)``: the history of the
    whole run (to the stop); ``history["meta"]["plateau"]`` holds the record (:func:`plateau_record`),
    ``history["meta"]["best_at"]`` the kept iteration.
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
    if until is not None and int(until) not in plateau_grid(chunk, max_iterations):
        raise ValueError(f"until must be a point of the rule's grid {plateau_grid(chunk, max_iterations)}, got {until}")
    rule_patience = patience if stop else None
    over = {"train": dict(overrides)} if overrides else None
    prof = resolve_profile(profile, over)
    if prof.train.lr_schedule != "constant" and prof.train.lr_horizon == 0:  # the curve spans the cap, not a chunk
        overrides = dict(overrides or {}, lr_horizon=max_iterations)
        over = {"train": dict(overrides)}
        prof = resolve_profile(profile, over)
    record_path = plateau_path(name, profile, env, seed, overrides, run_dir=run_dir)
    best_path = plateau_path(name, profile, env, seed, overrides, BEST_FILE, run_dir)
    record = None if retrain else plateau_record(name, profile, env, seed, overrides, run_dir)
    series = {k: dict(record[k]) if record else {} for k in RECORD_SERIES}  # none, or unreadable: measured again
    scores = series["val_iou"]
    halt, best_at, _ = plateau_stop(scores, chunk, tolerance, max_iterations, rule_patience)
    first, trained = True, False  # trained: some chunk of this call trained (the run is not read back)
    while True:
        target = halt or plateau_next(scores, chunk, max_iterations)
        if until is not None and (halt is None or halt > int(until)):
            target = min(target, int(until))
        try:
            model, history = train_model(name, profile, env=env, seed=seed, iterations=target, extend=True,
                                         retrain=retrain and first, progress=progress, overrides=over,
                                         init_from=init_from, ckpt_dir=run_dir)
        except RunLengthError as e:
            raise RunLengthError(
                f"{name}/{env}: the held-out rule (every {chunk} iterations, at most {max_iterations}) needs the run "
                f"at iteration {target}; its record {record_path.name} has measurements at {sorted(scores)}. "
                f"{e}") from e
        first = False
        trained = trained or not history.get("meta", {}).get("reused")
        if target not in scores:
            measured = held_out_score(model, val_set, prof.train.batch_size, Grid.from_config(prof.data))
            series["val_iou"][target], series["val_threshold"][target] = measured["iou"], measured["threshold"]
            series["val_iou_view1"][target] = measured["iou_view1"]
            series["seconds"][target] = float(sum(history["seconds"]))
            if stop and (best_at is None or measured["iou"] > scores[best_at]):
                save_state(best_path, {"model": model.state_dict(), "iteration": int(target),
                                       "hash": history["meta"]["hash"], "score": measured})
        halt, best_at, reason = plateau_stop(scores, chunk, tolerance, max_iterations, rule_patience)
        record = {**{k: {str(i): v for i, v in sorted(series[k].items())} for k in RECORD_SERIES},
                  "stopped_at": halt, "best_at": best_at, "keep": "best" if stop else "last", "reason": reason,
                  "measure": "IoU after the last view at the best val threshold",
                  "rule": {"chunk": chunk, "tolerance": tolerance, "patience": rule_patience,
                           "max_iterations": max_iterations}}
        save_json(record_path, record, indent=1)
        if halt is not None and halt == target:
            # the kept model is read back from the run store, which marks it reused; a run that trained
            # in this call is not (its seconds count as this run's training, runcost.ran_seconds)
            model, history = plateau_model(name, profile, env, seed, overrides, progress, init_from, run_dir)
            history["meta"]["reused"] = history["meta"].get("reused", False) and not trained
            return model, history
        if until is not None and target == int(until):
            history.setdefault("meta", {}).update(plateau=plateau_record(name, profile, env, seed, overrides, run_dir))
            return model.eval(), history


def train_with_checks(name: str, profile, env: str, val_set: ViewSequenceDataset, iterations: int,
                      chunk: int | None = None, **kw):
    """A fixed count of ``iterations`` (ours' recipe), its held-out IoU measured every ``chunk``
    (default :func:`ours_checks`) for the learning curves: :func:`train_until_plateau` with
    ``stop=False``. The run is the plain cached run of that length (the same bytes as
    :func:`garnet_lib.train.train_model`'s, which the later notebooks reuse); the last model is
    returned, with the record in ``history["meta"]["plateau"]``."""
    return train_until_plateau(name, profile, env, val_set, max_iterations=iterations,
                               chunk=chunk or ours_checks(iterations), stop=False, **kw)


#: What the 3D part of ours + learnt depth starts from (``learnt_depth_init`` of :func:`run_reconstruction`).
LEARNT_DEPTH_INITS = ("ours", "depthnet")


def run_reconstruction(profile, env: str, models, seed: int = 0, iterations: dict | int | None = None,
                       retrain: bool = False, eval_walks: int = 2, progress: bool = True,
                       extra_methods: dict | None = None, train_overrides: dict | None = None,
                       pretrain_depth: int | None = None, plateau: dict | None = None,
                       plateau_chunk: dict | None = None, learnt_depth_init: str = "ours",
                       tuning: dict | None = None, checks: bool = True) -> dict:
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
    ``plateau``: ``{name: max_iterations}`` of the models trained until their held-out IoU stops
    improving (:func:`train_until_plateau`, on :func:`val_dataset`) instead of for a fixed count;
    ``plateau_chunk``: ``{name: iterations between held-out measurements}`` (default the rule's).
    ``tuning``: ``{name: [train overrides, ...]}`` (e.g. :data:`TUNING_GRID`) of the ``plateau``
    models whose setting :func:`tune` chooses first on ``env``'s val split; the winner's run goes on
    under the rule (its entry of ``train_overrides`` is applied on top). ``checks``: the models of a
    fixed count (ours) get the same held-out checks, every :func:`ours_checks` iterations, for the
    learning curves, without being stopped (:func:`train_with_checks`; the same run).
    A model whose output frame is the world grid (LSM) is scored in the first view's frame, its
    probabilities resampled there (:func:`reference_frame_probs`), against the same ground truth as
    every other model; its own world-grid score is kept as ``results[name + "@world"]``.
    Every model (and extra method) is scored at its own occupancy threshold, the one of
    :data:`garnet_lib.evaluation.THRESHOLD_GRID` with the best mean IoU after the last view on the
    val split (:func:`val_dataset`), and also at the profile's fixed ``train.iou_threshold``
    (``results[name + FIXED]``).
    Returns ``{"results": {name: evaluate-dict}, "histories": {name: history}, "models": {name: model},
    "seconds": {name: wall seconds of training (0 when reused)}, "thresholds": {name: chosen
    threshold}, "tuning": {"rows": [...], "best": {name: setting}} (of :func:`tune`), "test":
    ViewSequenceDataset}``.
    """
    from .train import train_model

    if learnt_depth_init not in LEARNT_DEPTH_INITS:
        raise ValueError(f"learnt_depth_init must be one of {LEARNT_DEPTH_INITS}, got {learnt_depth_init!r}")
    test = test_dataset(profile, env, seed=seed, walks_per_scene=eval_walks)
    out = {"results": {}, "histories": {}, "models": {}, "seconds": {}, "thresholds": {}, "test": test,
           "tuning": {"rows": [], "best": {}}}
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
        if val_set is None and (plateau and name in plateau or checks):
            val_set = val_dataset(profile, env, seed=seed)
        if plateau and name in plateau:
            chunk = (plateau_chunk or {}).get(name) or PLATEAU_RULE["chunk"]
            tuned = name in (tuning or {})
            if tuned:
                found = tune(profile, env, {name: tuning[name]}, seed=seed, val_set=val_set, caps=plateau,
                             chunks={name: chunk}, retrain=retrain, progress=progress)
                out["tuning"]["rows"] += found["rows"]
                out["tuning"]["best"][name] = found["best"][name]
                over = {**found["best"][name], **(over or {})} or None
                t0 = time.perf_counter()
            model, history = train_until_plateau(name, profile, env, val_set, max_iterations=plateau[name],
                                                 chunk=chunk, seed=seed, overrides=over,
                                                 retrain=retrain and not tuned, progress=progress)
        elif checks and (n_it is None or n_it > 0):  # 0 iterations: the initialized model, nothing to check
            model, history = train_with_checks(name, profile, env, val_set,
                                               iterations=n_it if n_it is not None else profile.train.iterations,
                                               seed=seed, overrides=over, retrain=retrain, progress=progress,
                                               init_from=init_from)
        else:
            model, history = train_model(name, profile, env=env, seed=seed, iterations=n_it, retrain=retrain,
                                         progress=progress, overrides={"train": over} if over else None,
                                         init_from=init_from)
        out["seconds"][name] = 0.0 if history.get("meta", {}).get("reused") else time.perf_counter() - t0
        model.eval()
        record = history.get("meta", {}).get("plateau")
        if record:  # the kept check's sweep on val_set: the same model, the same frame
            chosen = kept_threshold(record)
        else:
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


#: The grid :func:`tune` searches per baseline: the occupancy loss's positive weight (occupied
#: voxels are a few percent of the grid) and, for the 1D-LSTM, its own learning rate. The default of
#: the profile comes first (ties keep the earlier setting).
TUNING_GRID = {
    "lstm": [{"pos_weight": pw, "lr": lr} for pw in (2.0, 8.0) for lr in (1e-3, 2e-4)],
    "lsm": [{"pos_weight": pw} for pw in (2.0, 5.0)],
    "lsm_depth": [{"pos_weight": pw} for pw in (2.0, 5.0)],
}
#: What part of its cap a tuning run trains, at least (:func:`tuning_point`).
TUNING_FRACTION = (1, 3)


def tuning_point(cap: int, chunk: int) -> int:
    """Where :func:`tune` compares the settings: the first point of the rule's grid
    (:func:`plateau_grid`) at or past :data:`TUNING_FRACTION` of ``cap``."""
    num, den = TUNING_FRACTION
    least = -(-int(cap) * num // den)
    return next(it for it in plateau_grid(int(chunk), int(cap)) if it >= least)


def _tuning_row(env: str, name: str, setting: dict, point: int, record: dict, seconds: float) -> dict:
    """One row of :func:`tune`: the best held-out check up to ``point`` of a setting's record."""
    checks = [it for it in record["val_iou"] if it <= point]
    at = max(checks, key=lambda it: (record["val_iou"][it], -it))
    return {"env": env, "model": name, "setting": dict(setting), "iterations": int(point), "at": int(at),
            "iou": float(record["val_iou"][at]), "iou_view1": float(record["val_iou_view1"][at]),
            "threshold": float(record["val_threshold"][at]), "seconds": float(seconds),
            "train_seconds": float(record["seconds"][point])}


def _choose(rows: list[dict]) -> dict:
    """``{model: setting}``: each model's setting with the best held-out IoU (the earlier on a tie)."""
    best = {}
    for r in rows:
        if r["model"] not in best or r["iou"] > best[r["model"]]["iou"]:
            best[r["model"]] = r
    return {m: dict(r["setting"]) for m, r in best.items()}


def tune(profile, env: str, grid: dict | None = None, seed: int = 0, val_set: ViewSequenceDataset | None = None,
         caps: dict | None = None, chunks: dict | None = None, retrain: bool = False, progress: bool = True) -> dict:
    """The baselines' settings, chosen on ``env``'s own val split by the first part of their runs.

    Each setting of ``grid`` (``{model: [train overrides, ...]}``, default :data:`TUNING_GRID`) starts
    the very run it would train in full: :func:`train_until_plateau` under notebook 03's rule (``caps``
    and ``chunks``, default :func:`baseline_budget` of ours' count), stopped at :func:`tuning_point`
    (at least a third of the cap). Its score is its best held-out IoU (after the last view, at its
    best threshold on the val split, :func:`val_dataset`) up to that point, so the positive weight is
    judged with the threshold it would be scored at. The winner's run then goes on from there in
    :func:`run_reconstruction` (nothing is trained twice); the others stop at the tuning point. The
    test split is never looked at. Runs and records are cached: a rerun reads the records back.

    Returns ``{"rows": [{env, model, setting, iterations (the tuning point), at (the best check),
    iou, iou_view1, threshold, seconds (this call's training, 0 when reused), train_seconds (as
    recorded, to the tuning point)}], "best": {model: overrides}, "env"}``.
    """
    grid = TUNING_GRID if grid is None else grid
    if caps is None or chunks is None:
        default_caps, default_chunks = baseline_budget(profile.train.iterations)
        caps, chunks = caps or default_caps, chunks or default_chunks
    rows = []
    for name, settings in grid.items():
        if name not in caps or name not in chunks:
            raise ValueError(f"tune: no cap or chunk for {name!r} (caps {caps}, chunks {chunks})")
        point = tuning_point(caps[name], chunks[name])
        for setting in settings:
            over = dict(setting) or None
            record = None if retrain else plateau_record(name, profile, env, seed, over)
            t0 = time.perf_counter()
            if record is None or point not in record["val_iou"]:
                if val_set is None:
                    val_set = val_dataset(profile, env, seed=seed)
                _, hist = train_until_plateau(name, profile, env, val_set, max_iterations=caps[name],
                                              chunk=chunks[name], seed=seed, overrides=over, retrain=retrain,
                                              progress=progress, until=point)
                record = hist["meta"]["plateau"]
                secs = 0.0 if hist["meta"].get("reused") else time.perf_counter() - t0
            else:
                secs = 0.0
            rows.append(_tuning_row(env, name, setting, point, record, secs))
    return {"rows": rows, "best": _choose(rows), "env": env}


def tuned_setting(name: str, profile, env: str, seed: int = 0, grid: dict | None = None) -> dict | None:
    """The setting :func:`tune` chose for baseline ``name`` on ``env`` (notebook 03's), read back from
    the held-out records of its runs without training; ``None`` when a record is missing (run
    notebook 03, or :func:`tune`, first)."""
    settings = (TUNING_GRID if grid is None else grid)[name]
    caps, chunks = baseline_budget(profile.train.iterations)
    point = tuning_point(caps[name], chunks[name])
    rows = []
    for setting in settings:
        record = plateau_record(name, profile, env, seed, dict(setting) or None)
        if record is None or point not in record["val_iou"]:
            return None
        rows.append(_tuning_row(env, name, setting, point, record, 0.0))
    return _choose(rows)[name]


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
    - the 1D-LSTM from the last checkpoint of notebook 03's run on ``init_env`` (the one its held-out
      rule finished), with the setting notebook 03's tuning chose there (:func:`tuned_setting`: its
      learning rate and positive weight), for ``lstm_iterations`` (default 4x ours': its step is
      about 4x cheaper, so it gets about ours' wall-clock time, the rule of notebook 03).

    Both are scored on the same fixed test sequences of the rooms (:func:`test_dataset`), in the
    first view's frame, each at its own threshold chosen on the rooms' val split (the best mean IoU
    after the last view, as Table 1's), and at the profile's fixed one (``results[name + FIXED]``). Raises ``FileNotFoundError`` when notebook 03's 1D-LSTM on
    ``init_env`` is not tuned and finished (run notebook 03 first).
    Returns ``{"results": {name: evaluate-dict}, "histories", "models", "test", "lstm_recipe",
    "init": {name: checkpoint}, "thresholds": {name: chosen threshold}, "seconds": {name: wall seconds
    of training, 0 when reused}}``.
    """
    from .checkpoints import resolve_profile
    from .config import ROOMS
    from .train import train_model

    prof = resolve_profile(profile)
    it = int(iterations if iterations is not None else max(1, 2 * prof.train.iterations // 5))
    lstm_it = int(lstm_iterations if lstm_iterations is not None else 4 * it)
    test = test_dataset(prof, ROOMS, seed=seed, walks_per_scene=eval_walks)
    _, base = train_model("grnn", prof, env=init_env, seed=seed, progress=progress)
    setting = tuned_setting("lstm", prof, init_env, seed)
    kept = plateau_model("lstm", prof, init_env, seed, setting or None) if setting is not None else None
    if kept is None:
        raise FileNotFoundError(f"notebook 03's 1D-LSTM on {init_env!r} (profile {prof.name!r}) is not tuned and "
                                f"finished: execute notebook 03 first (its 1D-LSTM is the starting point of the rooms' one)")
    recipe = {k: getattr(resolve_profile(prof, {"train": setting} if setting else None).train, k)
              for k in ("lr", "pos_weight")}
    init = {"grnn": base["meta"]["checkpoint"], "lstm": kept[1]["meta"]["checkpoint"]}
    plan = {"grnn": (it, None), "lstm": (lstm_it, {"train": recipe})}
    out = {"results": {}, "histories": {}, "models": {}, "seconds": {}, "test": test, "lstm_recipe": recipe,
           "init": init, "thresholds": {}}
    val = val_dataset(prof, ROOMS, seed=seed)
    grid = Grid.from_config(prof.data)
    for name, (n_it, over) in plan.items():
        t0 = time.perf_counter()
        model, history = train_model(name, prof, env=ROOMS, seed=seed, iterations=n_it, retrain=retrain,
                                     progress=progress, overrides=over, init_from=[init[name]])
        out["seconds"][name] = 0.0 if history.get("meta", {}).get("reused") else time.perf_counter() - t0
        chosen = best_threshold(threshold_sweep(model.eval(), val, batch_size=prof.train.batch_size, grid=grid))
        out["thresholds"][name] = chosen
        for key, th in ((name, chosen), (name + FIXED, prof.train.iou_threshold)):
            out["results"][key] = evaluate_reference(model, test, grid=grid, threshold=th,
                                                     batch_size=prof.train.batch_size, progress=progress)
        out["histories"][name] = history
        out["models"][name] = model
    return out
