"""What ``make reproduce`` will cost on this machine, estimated before it starts (``make estimate``).

The recorded run (``figures/run_costs.csv``: each notebook's wall time from empty caches, with
checkpoints cached and with every evaluation cached too, on the CPU kind its ``cpu`` column names)
says how long each notebook took *there*. This module measures a few things *here*, on the
profile's real sizes, and rescales:

- **Training** (:func:`measure_training`): a few real iterations of every model of notebook 03
  (batches collated from freshly generated scenes, :func:`garnet_lib.train.training_step` in the
  precision the workbook picks here). A training of ``n`` recorded iterations then costs ``n`` times
  the measured seconds per iteration; the runs and their iteration counts are read from
  ``03_training.csv`` and ``03_tuning.csv``.
- **Data** (:func:`measure_data`): :meth:`SplitCache.generate` of two small splits per environment
  (12 and 40 scenes, the same workers; fewer are all start-up), fitted as ``start-up + n x per
  scene``; every split of the
  profile then costs that.
- **Everything else** (evaluations, the baselines' held-out checks, the other notebooks' trainings,
  which are of the same networks): the recorded seconds times ``r``, this machine's seconds per
  iteration of ours over the recorded ones. The part of a run with every evaluation cached (figures,
  tables, loading) is taken as it was recorded (ratio 1).

So ``empty = results + (cached - results) x r + trainings and data here + the rest of (empty -
cached) x r``. An estimate, not a measurement. ``--save PATH`` (``make estimate SAVE=PATH``) also
writes its rows (:func:`write_estimate`, :data:`ESTIMATE_COLUMNS`): the README then sets a saved
estimate beside the run it was made for (``figures/estimate.csv``, saved before the committed run
started; :func:`garnet_lib.readme.render`).
"""
from __future__ import annotations

import argparse
import csv
import re
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .config import ENVIRONMENTS, ROOMS, get_profile, room_config
from .data import SplitCache, ViewSequenceDataset, collate
from .models import build_model
from .runcost import (LONGER_NOTEBOOKS, SEGMENTS_CSV, host_cpu_ticks, host_speed_tflops, recorded_runs,
                      sitting_runs, steal_percent)
from .tables import METHOD_LABELS, write_table
from .train import to_channels_last, training_step
from .utils import bf16_supported, code_commit, cpu_kind, figures_dir, seed_everything

#: The models notebook 03 trains, by their label in ``03_training.csv`` / ``03_tuning.csv``.
TRAINED = {**{METHOD_LABELS[m]: m for m in ("grnn", "grnn_learnt_depth", "lstm", "lsm", "lsm_depth")},
           "depthnet": "depthnet"}
#: The columns of a saved estimate (:func:`write_estimate`): per notebook the estimated seconds of
#: each kind of run, then what it was made from (``basis_cpu``: the recorded run's CPU kinds;
#: ``basis_until``: when the last of the notebook's recorded rows finished; ``basis_ours_s_it``: ours' recorded seconds per iteration there) and where (``cpu``, ``host``,
#: ``ours_s_it``: ours' seconds per iteration measured here), when (UTC) and at which commit, then the
#: estimates in minutes (0.1, as the README shows them). After the notebooks, a ``total`` row (the sums
#: of :func:`estimate_totals`), written since 2026-12-24: an estimate saved before has neither.
ESTIMATE_COLUMNS = ["notebook", "profile", "empty_s", "cached_s", "results_s", "basis_cpu", "basis_until",
                    "basis_ours_s_it", "cpu", "ours_s_it", "host", "estimated_utc", "commit",
                    "empty_min", "cached_min", "results_min"]
#: The scene counts of the two small splits whose generation is timed (start-up and per scene).
PROBE_SCENES = (12, 40)


@dataclass
class Measured:
    """What was measured here: ``iteration_s`` (model -> seconds per training iteration, loading
    included), ``data`` (environment -> ``(start_up_s, per_scene_s)``), ``seconds`` (what measuring
    took), ``cpu`` (:func:`garnet_lib.utils.cpu_kind`) and ``host`` (the host's speed gauge and
    steal time meanwhile: a shared host that is slow now makes every estimate high)."""

    iteration_s: dict
    data: dict
    seconds: float
    cpu: str
    host: str = ""  # the host speed gauge and steal while measuring (reports.RunCost's), as text


def measure_data(profile, envs=ENVIRONMENTS + (ROOMS,), workers: int = 2, root=None,
                 scenes: tuple = PROBE_SCENES) -> tuple[dict, dict]:
    """Time :meth:`SplitCache.generate` of ``scenes`` (two counts) scenes of each environment's test
    split at ``profile``'s sizes, in a temporary folder (under ``root`` if given). Returns ``(fits,
    arrays)``: ``{env: (start_up_s, per_scene_s)}`` and the arrays of the larger ``single`` split
    (for :func:`measure_training`)."""
    fits, arrays = {}, None
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        # untimed: the first scene of a process pays one-time costs (imports, Open3D's start-up)
        warm = replace(profile.data, n_test={**profile.data.n_test, "single": 1})
        SplitCache(Path(tmp) / "warm-up", warm, "single", "test", seed=0).generate(workers=1, progress=False)
        for env in envs:
            times = []
            for n in scenes:
                rc = room_config(profile.name) if env == ROOMS else None
                if rc is not None:
                    rc = replace(rc, n_test=n)
                    cfg = profile.data
                else:
                    cfg = replace(profile.data, n_test={**profile.data.n_test, env: n}, shard_size=max(scenes))
                split = SplitCache(Path(tmp) / f"{env}-{n}", cfg, env, "test", seed=0, room_cfg=rc)
                t0 = time.perf_counter()
                split.generate(workers=workers, progress=False)
                times.append(time.perf_counter() - t0)
                if env == "single" and n == max(scenes):
                    arrays = {k: np.array(v) for k, v in split.load(progress=False).items()}
            (n0, n1), (t0_, t1) = scenes, times
            per = max((t1 - t0_) / (n1 - n0), 0.0)
            fits[env] = (max(t0_ - per * n0, 0.0), per)
    return fits, arrays


def measure_training(profile, arrays: dict, models=tuple(TRAINED.values()), repeats: int = 4) -> dict:
    """Seconds per training iteration of each model here: the median of ``repeats`` iterations
    after one warm-up, each iteration collating ``profile.train.batch_size`` sequences of
    ``arrays`` and running :func:`garnet_lib.train.training_step` as :func:`train_model` does
    (``channels_last`` and ``amp`` of the profile's training config)."""
    tcfg = profile.train
    data = ViewSequenceDataset(arrays, profile.data, seq_len=profile.data.seq_len, walks_per_scene=2, seed=0)
    rng = np.random.default_rng(0)
    out = {}
    for name in models:
        seed_everything(0)
        net = build_model(name, profile)
        if tcfg.channels_last:
            to_channels_last(net)
        net.train()
        opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=tcfg.lr)
        times = []
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            batch = collate([data[int(i)] for i in rng.integers(len(data), size=tcfg.batch_size)])
            training_step(net, net, batch, opt, tcfg, torch.device("cpu"), where=f"estimate {name}")
            if k:  # the first creates oneDNN's primitives
                times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times))
        del net, opt
    return out


def measure(profile, repeats: int = 4, progress: bool = True) -> Measured:
    t0, gauge0, ticks0 = time.perf_counter(), host_speed_tflops(), host_cpu_ticks()
    if progress:
        print(f"measuring data generation ({', '.join(ENVIRONMENTS + (ROOMS,))}: {' and '.join(map(str, PROBE_SCENES))} scenes)...",
              flush=True)
    fits, arrays = measure_data(profile)
    if progress:
        print(f"measuring {repeats} training iterations of {', '.join(TRAINED.values())} "
              f"({'bf16' if bf16_supported('cpu') and profile.train.amp != 'off' else 'fp32'})...", flush=True)
    its = measure_training(profile, arrays, repeats=repeats)
    steal = steal_percent(ticks0, host_cpu_ticks())
    host = f"host speed gauge {(gauge0 + host_speed_tflops()) / 2 * 1e3:.0f} GFLOP/s" + \
        ("" if steal is None else f", steal {steal:.0f}%")
    return Measured(its, fits, time.perf_counter() - t0, cpu_kind(), host)


def _read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def recorded_trainings(figures: Path) -> list[dict]:
    """Notebook 03's recorded trainings: ``{"model", "iterations", "seconds"}`` (``seconds`` is
    ``None`` for the tuning runs that were not chosen, which stopped at the tuning point: their times
    are recorded only in the notebook's total; a chosen one is the start of its run in
    ``03_training.csv``)."""
    runs = [{"model": TRAINED[r["model"]], "iterations": int(r["iterations"]), "seconds": float(r["seconds"])}
            for r in _read_csv(figures / "03_training.csv") if r["model"] in TRAINED]
    runs += [{"model": TRAINED[r["model"]], "iterations": int(r["iterations"]), "seconds": None}
             for r in _read_csv(figures / "03_tuning.csv") if r["model"] in TRAINED and not r.get("chosen")]
    return runs


def recorded_iteration_s(figures: Path) -> float:
    """Ours' recorded seconds per training iteration (``03_training.csv``, both environments)."""
    ours = [r for r in recorded_trainings(figures) if r["model"] == "grnn" and r["seconds"]]
    if not ours:
        raise FileNotFoundError(f"no recorded training of ours in {figures / '03_training.csv'}")
    return sum(r["seconds"] for r in ours) / sum(r["iterations"] for r in ours)


def _seconds_in(details: str, pattern: str) -> float | None:
    m = re.search(pattern, details or "")
    return float(m.group(1)) if m else None


def estimate(profile, measured: Measured, figures=None) -> list[dict]:
    """One row per recorded notebook: ``notebook``, ``empty_s``, ``cached_s``, ``results_s`` (this
    machine's estimates; ``None`` where the recorded run lacks that kind) and ``recorded`` (the
    recorded ``{caches: wall_s}``, ``recorded_cpu``: its CPU kinds and ``recorded_until``: the
    latest ``finished_utc`` of its rows), following the module docstring."""
    figures = Path(figures or figures_dir())
    rows = [r for r in recorded_runs(figures / "run_costs.csv") if r["profile"] == profile.name]
    if not rows:
        raise FileNotFoundError(f"no recorded {profile.name} run in {figures / 'run_costs.csv'}: run "
                                f"`make reproduce PROFILE={profile.name}` once (an estimate rescales a recorded run)")
    runs = recorded_trainings(figures)
    ratio = measured.iteration_s["grnn"] / recorded_iteration_s(figures)
    by_nb: dict = {}
    for r in rows:
        by_nb.setdefault(r["notebook"], {})[r["caches"]] = r
    out = []
    for nb in sorted(by_nb):
        rec = by_nb[nb]
        wall = {k: float(v["wall_s"]) for k, v in rec.items()}
        warm = wall.get("results", wall.get("cached", wall.get("none")))
        cached = wall.get("cached", warm)
        # a notebook recorded from empty caches only: everything it did is rescaled as its empty run
        cached_here = None if warm is None else warm + (cached - warm) * ratio
        cached0, cached_here0 = cached or 0.0, cached_here or 0.0
        empty_here = None
        if "empty" in wall:
            extra = wall["empty"] - cached0
            details = rec["empty"].get("details", "")
            if nb.startswith("01_"):  # data generation: every split of the profile, measured here
                here = sum(measured.data[env][0] + measured.data[env][1] * int(getattr(profile.data, f"n_{s}")[env])
                           for env in ENVIRONMENTS for s in ("train", "test", "val"))
                empty_here = cached_here0 + here
            elif nb.startswith("03_"):  # every recorded training, at this machine's seconds per iteration
                # a run over several sittings (runcost.with_sittings): its details give the last sitting's
                # trainings only, so the recorded trainings' own seconds stand for them
                trained_s = (None if rec["empty"].get("sittings") else
                             _seconds_in(details, r"trainings ran \((\d+(?:\.\d+)?) s\)")) or \
                    sum(r["seconds"] or 0.0 for r in runs)
                here = sum(r["iterations"] * measured.iteration_s[r["model"]] for r in runs)
                empty_here = cached_here0 + here + max(extra - trained_s, 0.0) * ratio
            elif nb.startswith("07_") and ROOMS in measured.data:  # the rooms' data, then the rest
                rc = room_config(profile.name)
                data_here = sum(measured.data[ROOMS][0] + measured.data[ROOMS][1] * getattr(rc, f"n_{s}")
                                for s in ("train", "test", "val"))
                trained = sum(float(x) for x in re.findall(r"(\d+(?:\.\d+)?) s", details))
                empty_here = cached_here0 + data_here + trained * ratio
            else:
                empty_here = cached_here0 + extra * ratio
        out.append({"notebook": nb, "empty_s": empty_here, "cached_s": cached_here, "results_s": warm,
                    "recorded": {k: v for k, v in wall.items()},
                    "recorded_cpu": sorted({v.get("cpu") or "unrecorded" for v in rec.values()}),
                    "recorded_until": max(v.get("finished_utc") or "" for v in rec.values())})
    return out


#: A notebook without its own estimate of a kind (no such recorded run) counts with the next kind
#: that has one: its cached run for the empty column, its empty run for the cached ones.
FALLBACK = {"empty_s": ("empty_s", "cached_s"), "cached_s": ("cached_s", "empty_s"),
            "results_s": ("results_s", "cached_s", "empty_s")}
#: The ``notebook`` of a saved estimate's last row, the sums over its notebooks.
TOTAL = "total"


def estimate_totals(rows: list[dict]) -> dict:
    """``{empty_s, cached_s, results_s}``: the sums of :func:`estimate`'s ``rows`` over the notebooks
    of ``make reproduce`` (not :data:`garnet_lib.runcost.LONGER_NOTEBOOKS`), each notebook without
    an estimate of a kind counted with the next kind that has one (:data:`FALLBACK`)."""
    rows = [r for r in rows if r["notebook"] not in LONGER_NOTEBOOKS]
    return {k: sum(next((r[x] for x in keys if r[x] is not None), 0.0) for r in rows) for k, keys in FALLBACK.items()}


def format_estimate(profile, measured: Measured, rows: list[dict], recorded_it: float | None = None) -> str:
    """The table ``make estimate`` prints (minutes)."""
    def m(x):
        return "-" if x is None else f"{x / 60:.1f}"

    lines = [f"make reproduce PROFILE={profile.name} on this machine ({measured.cpu}), estimated in "
             f"{measured.seconds:.0f} s" + (f" ({measured.host})" if measured.host else "") + ":",
             "  measured here, s per training iteration (loading included): "
             + ", ".join(f"{k} {v:.2f}" for k, v in measured.iteration_s.items()),
             "  data generation, start-up + per scene: "
             + ", ".join(f"{k} {a:.1f} + {b:.2f} s" for k, (a, b) in measured.data.items())]
    if recorded_it:
        lines.append(f"  recorded ours {recorded_it:.3f} s/it, here {measured.iteration_s['grnn']:.3f}: "
                     f"other work scaled by {measured.iteration_s['grnn'] / recorded_it:.2f}")
    lines.append(f"  {'notebook':<30}{'from empty':>11}{'ckpt cached':>12}{'all cached':>11}   recorded (min: "
                 "empty / cached / results) on")
    tot = estimate_totals(rows)
    for r in rows:
        rec = r["recorded"]
        lines.append(f"  {r['notebook']:<30}{m(r['empty_s']):>11}{m(r['cached_s']):>12}{m(r['results_s']):>11}   "
                     f"{m(rec.get('empty'))} / {m(rec.get('cached', rec.get('none')))} / "
                     f"{m(rec.get('results', rec.get('none')))} on {', '.join(r['recorded_cpu'])}")
    lines.append(f"  {'total (make reproduce)':<30}{m(tot['empty_s']):>11}{m(tot['cached_s']):>12}{m(tot['results_s']):>11}")
    return "\n".join(lines)


def write_estimate(profile, measured: Measured, rows: list[dict], path, recorded_it: float | None = None) -> Path:
    """Write :func:`estimate`'s ``rows`` to the CSV ``path`` (:data:`ESTIMATE_COLUMNS`, seconds
    rounded to 0.1; an empty cell where the recorded run lacks that kind), atomically, with its
    Markdown twin beside it (:func:`garnet_lib.tables.write_table`). Returns the CSV's path."""
    from datetime import datetime, timezone

    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M")
    kinds = ("empty_s", "cached_s", "results_s")

    def seconds_and_minutes(r):
        return {**{k: "" if r[k] is None else round(r[k], 1) for k in kinds},
                **{k[:-2] + "_min": "" if r[k] is None else round(r[k] / 60, 1) for k in kinds}}

    common = {"profile": profile.name, "basis_ours_s_it": "" if recorded_it is None else round(recorded_it, 4),
              "cpu": measured.cpu, "ours_s_it": round(measured.iteration_s["grnn"], 4), "host": measured.host,
              "estimated_utc": when, "commit": code_commit()}
    out = [{"notebook": r["notebook"], **common, **seconds_and_minutes(r),
            "basis_cpu": " ".join(r["recorded_cpu"]), "basis_until": r["recorded_until"]} for r in rows]
    out.append({"notebook": TOTAL, **common, **seconds_and_minutes(estimate_totals(rows)),
                "basis_cpu": " ".join(sorted({c for r in rows for c in r["recorded_cpu"]})), "basis_until": ""})
    path = Path(path)
    return write_table(out, ESTIMATE_COLUMNS, path.parent, path.stem, digits=4)[0]


#: The columns of :func:`compare_to_run`'s CSV (``estimate_vs_run.csv``).
COMPARISON_COLUMNS = ["notebook", "kind", "estimated_s", "measured_s", "estimated_min", "measured_min", "error_pct",
                      "measured_from"]
#: The kinds of run an estimate predicts, by their column in ``estimate.csv`` (runcost.CACHE_STATES).
KIND_COLUMNS = {"empty": "empty_s", "cached": "cached_s", "results": "results_s"}


def compare_to_run(figures=None, estimate_csv: str = "estimate.csv", segments_csv: str = SEGMENTS_CSV) -> list[dict]:
    """A saved estimate (``<figures>/estimate.csv``, :func:`write_estimate`) beside the runs of the
    same profile on the CPU kind it was made on (``run_costs.csv``) that finished after the recorded
    rows it rescaled (its ``basis_until``: so never its own basis): one row per notebook and kind of
    run (``empty``, ``cached``, ``results``; a notebook that owns no cache, ``none``, counts for
    each, and an estimate missing for a kind falls back as :data:`FALLBACK` says, as ``make
    estimate``'s total does), then a ``total`` row per kind over the notebooks that have both numbers.
    ``error_pct`` = 100 (estimated - measured) / measured: positive when the estimate was high;
    ``*_min``: the seconds in minutes (0.1), as the README shows them.

    A notebook that ran from empty caches over several sittings (``tools/sittings.py``: its
    run_costs row then reads ``partial``, and covers its last sitting only) is measured by the sum of
    its sittings' wall seconds in ``<figures>/run_segments.csv`` (the first run after the basis that
    finished, as :func:`garnet_lib.runcost.sitting_runs` sums it). So is a notebook of that run with
    no ``empty`` or ``none`` row at all, from its one sitting (a notebook's own ``none`` row, which
    leaves out the kernel's start, comes first): before 7906e9c, notebook 03 recorded a run from empty as
    ``partial``, counting the trainings that the held-out rule stopped as reused.
    Returns ``[]`` without a saved estimate."""
    figures = Path(figures or figures_dir())
    est = [e for e in _read_csv(figures / estimate_csv) if e["notebook"] != TOTAL]
    if not est:
        return []
    profile, cpu = est[0]["profile"], est[0]["cpu"]
    since = {e["notebook"]: e["basis_until"] for e in est}
    runs = [r for r in recorded_runs(figures / "run_costs.csv")
            if r["profile"] == profile and r["cpu"] == cpu and r["finished_utc"] > since.get(r["notebook"], "~")]
    first_run: dict = {}  # per notebook, the first run from its sittings after the basis that finished
    after = [r for r in _read_csv(figures / segments_csv)
             if r["profile"] == profile and r["started_utc"][:16] > since.get(r["notebook"], "~")]
    for s in sitting_runs(after, min_sittings=1):
        first_run.setdefault(s["notebook"], s)
    out, totals = [], {k: [0.0, 0.0, 0] for k in KIND_COLUMNS}
    for e in est:
        nb = e["notebook"]
        for kind, col in KIND_COLUMNS.items():
            hit = [r for r in runs if r["notebook"] == nb and r["caches"] in (kind, "none")]
            measured, source = None, ""
            if hit:
                last = max(hit, key=lambda r: r["finished_utc"])
                measured, source = float(last["wall_s"]), f"run_costs.csv, {last['caches']}, {last['finished_utc']}"
                if last.get("sittings"):  # a run over several sittings, as runcost.with_sittings sums them
                    source = f"{last['sittings']} sittings summed (run_segments.csv), to {last['finished_utc']}"
            s = first_run.get(nb)
            if kind == "empty" and s and measured is None:  # no row of its own (only ``partial``): its sittings
                measured = s["wall_s"]
                source = (f"{s['sittings']} sittings summed (run_segments.csv), " if s["sittings"] > 1 else
                          "its sitting (run_segments.csv), ") + f"{s['started_utc'][:16]} to {s['ended_utc'][:16]}"
            estimated = next((float(e[c]) for c in FALLBACK[col] if e.get(c) not in (None, "")), None)
            if estimated is None and measured is None:
                continue
            error = None if estimated is None or not measured else 100.0 * (estimated - measured) / measured
            out.append({"notebook": nb, "kind": kind, "estimated_s": estimated, "measured_s": measured,
                        "estimated_min": None if estimated is None else round(estimated / 60, 1),
                        "measured_min": None if measured is None else round(measured / 60, 1),
                        "error_pct": None if error is None else round(error, 1), "measured_from": source})
            if error is not None:
                t = totals[kind]
                t[0], t[1], t[2] = t[0] + estimated, t[1] + measured, t[2] + 1
    for kind, (e_s, m_s, n) in totals.items():
        if n:
            out.append({"notebook": "total", "kind": kind, "estimated_s": round(e_s, 1), "measured_s": round(m_s, 1),
                        "estimated_min": round(e_s / 60, 1), "measured_min": round(m_s / 60, 1),
                        "error_pct": round(100.0 * (e_s - m_s) / m_s, 1), "measured_from": f"the {n} notebooks with both"})
    return out


def write_comparison(figures=None, name: str = "estimate_vs_run") -> Path | None:
    """:func:`compare_to_run` written as ``<figures>/<name>.csv`` and ``.md``
    (:func:`garnet_lib.tables.write_table`); returns the CSV's path, or ``None`` (and nothing
    written) without a saved estimate."""
    figures = Path(figures or figures_dir())
    rows = compare_to_run(figures)
    if not rows:
        return None
    return write_table(rows, COMPARISON_COLUMNS, figures, name, digits=1)[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m garnet_lib.estimate", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--repeats", type=int, default=4, help="timed training iterations per model (after one warm-up)")
    ap.add_argument("--save", type=Path, default=None,
                    help="also write the estimate's rows to this CSV (e.g. figures/estimate.csv, before a run)")
    ap.add_argument("--compare", action="store_true",
                    help="measure nothing: write figures/estimate_vs_run.csv from a saved figures/estimate.csv "
                         "and the runs recorded after it (compare_to_run)")
    args = ap.parse_args(argv)
    if args.compare:
        path = write_comparison()
        print(f"wrote {path}" if path else f"no saved estimate in {figures_dir() / 'estimate.csv'}: nothing to compare")
        return 0
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    profile = get_profile(args.profile)
    measured = measure(profile, repeats=args.repeats)
    rows = estimate(profile, measured)
    recorded_it = recorded_iteration_s(figures_dir())
    print(format_estimate(profile, measured, rows, recorded_it))
    if args.save is not None:
        print(f"saved to {write_estimate(profile, measured, rows, args.save, recorded_it)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
