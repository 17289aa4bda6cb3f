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
cached) x r``. An estimate, not a measurement: the README and notebook 08 put it beside measured
runs.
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
from .runcost import host_cpu_ticks, host_speed_tflops, read_run_costs, steal_percent
from .tables import METHOD_LABELS
from .train import to_channels_last, training_step
from .utils import bf16_supported, cpu_kind, figures_dir, seed_everything

#: The models notebook 03 trains, by their label in ``03_training.csv`` / ``03_tuning.csv``.
TRAINED = {**{METHOD_LABELS[m]: m for m in ("grnn", "grnn_learnt_depth", "lstm", "lsm", "lsm_depth")},
           "depthnet": "depthnet"}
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
    recorded ``{caches: wall_s}`` and CPU kind), following the module docstring."""
    figures = Path(figures or figures_dir())
    rows = [r for r in read_run_costs(figures / "run_costs.csv") if r["profile"] == profile.name]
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
                trained_s = _seconds_in(details, r"trainings ran \((\d+(?:\.\d+)?) s\)") or \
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
                    "recorded_cpu": sorted({v.get("cpu") or "unrecorded" for v in rec.values()})})
    return out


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
    # a notebook without its own estimate of a kind (no such recorded run) counts with the next
    # kind that has one: its cached run for the empty column, its empty run for the cached ones
    order = {"empty_s": ("empty_s", "cached_s"), "cached_s": ("cached_s", "empty_s"),
             "results_s": ("results_s", "cached_s", "empty_s")}
    tot = {k: 0.0 for k in order}
    for r in rows:
        rec = r["recorded"]
        for k, keys in order.items():
            tot[k] += next((r[x] for x in keys if r[x] is not None), 0.0)
        lines.append(f"  {r['notebook']:<30}{m(r['empty_s']):>11}{m(r['cached_s']):>12}{m(r['results_s']):>11}   "
                     f"{m(rec.get('empty'))} / {m(rec.get('cached', rec.get('none')))} / "
                     f"{m(rec.get('results', rec.get('none')))} on {', '.join(r['recorded_cpu'])}")
    lines.append(f"  {'total':<30}{m(tot['empty_s']):>11}{m(tot['cached_s']):>12}{m(tot['results_s']):>11}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m garnet_lib.estimate", description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--repeats", type=int, default=4, help="timed training iterations per model (after one warm-up)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    profile = get_profile(args.profile)
    measured = measure(profile, repeats=args.repeats)
    rows = estimate(profile, measured)
    print(format_estimate(profile, measured, rows, recorded_iteration_s(figures_dir())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
