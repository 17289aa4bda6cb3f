"""Reports: every table the notebooks write, as CSV and Markdown, with the paper's numbers beside ours.

- :func:`write_table`: rows of dicts -> ``<name>.csv`` (full precision) and ``<name>.md``
  (formatted), both written atomically (temporary file, then rename);
- :func:`table1_rows`: the paper's Table 1 layout (ours beside the paper's, ``paper_tables.csv``);
- :func:`tuning_table`, :func:`per_category_table`, :func:`depth_quality_table`: the other
  tables of notebook 03;
- :class:`RunCost`: each notebook's wall time and peak memory, recorded by the run itself in
  ``figures/run_costs.csv`` (one row per notebook, profile and cache state).

The paper's numbers ship as package data (``garnet_lib/data_files/paper_tables.csv``).
"""
from __future__ import annotations

import csv
import io
import math
import os
import resource
import time
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path

import numpy as np

from .metrics import BOOTSTRAP, area_under_curve, bootstrap_ci, mean_per_view, per_category, verdict
from .utils import atomic_path

BOOTSTRAP_NOTE = f"{BOOTSTRAP['n_boot']} resamples, seed {BOOTSTRAP['seed']}"

#: model name -> the paper's row label in Table 1 (``carving`` has no paper row).
METHOD_LABELS = {
    "lstm": "1D-LSTM",
    "lsm": "LSM",
    "lsm_depth": "LSM+gt depth",
    "grnn": "ours+gt depth",
    "grnn_learnt_depth": "ours+learnt depth",
    "carving": "space carving (no learning)",
    "lsm@world": "LSM, scored in its world grid",
    "lsm_depth@world": "LSM+gt depth, scored in its world grid",
}
#: environment -> the ``setting`` column of ``paper_tables.csv``.
ENV_SETTINGS = {"single": "single_object", "multi": "multi_object"}


def label(method: str) -> str:
    """The paper's row label of a model name (the name itself when the paper has none)."""
    return METHOD_LABELS.get(method, method)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def fmt(x, digits: int = 2) -> str:
    """A number for a Markdown cell: ``-`` for None/NaN, ints as they are, floats with ``digits``."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else ""
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{digits}f}"
    return str(x)


def markdown_table(rows: list[dict], columns: list[str], headers: list[str] | None = None,
                   digits: int | dict = 2, title: str | None = None) -> str:
    """A Markdown table of ``rows`` (dicts) over ``columns``; ``digits`` per column or for all."""
    headers = headers or columns
    if len(headers) != len(columns):
        raise ValueError(f"{len(headers)} headers for {len(columns)} columns")
    dg = (lambda c: digits.get(c, 2)) if isinstance(digits, dict) else (lambda c: digits)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c), dg(c)) for c in columns) + " |")
    return ((f"{title}\n\n" if title else "") + "\n".join(lines)) + "\n"


def write_table(rows: list[dict], columns: list[str], out_dir, name: str, headers: list[str] | None = None,
                digits: int | dict = 2, title: str | None = None) -> tuple[Path, Path]:
    """Write ``<out_dir>/<name>.csv`` (full precision, NaN as empty) and ``<name>.md``, atomically.

    Returns the two paths. A column missing from a row is written empty.
    """
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None or (isinstance(r.get(k), float) and math.isnan(r[k])) else r[k])
                    for k in columns})
    csv_path, md_path = out_dir / f"{name}.csv", out_dir / f"{name}.md"
    with atomic_path(csv_path, suffix=".csv") as tmp:
        tmp.write_text(buf.getvalue())
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(markdown_table(rows, columns, headers, digits, title))
    return csv_path, md_path


# ---------------------------------------------------------------------------------------------
# The paper's numbers and Table 1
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


def paper_per_view(table: str, path=None, n_views: int = 4) -> dict:
    """``{(setting, method): ((n_views,) values, (n_views,) stds)}`` of the per-view rows of one of
    the paper's tables (``paper_tables.csv``'s ``table`` column); views it lacks are NaN."""
    out: dict = {}
    for r in load_paper_tables(path):
        if r["table"] == table and r["view"] is not None:
            vals, stds = out.setdefault((r["setting"], r["method"]), (np.full(n_views, np.nan), np.full(n_views, np.nan)))
            vals[r["view"] - 1], stds[r["view"] - 1] = r["value"], r["std"]
    return out


def paper_table1(path=None) -> dict:
    """``{env: {paper method label: (4,) IoU}}`` of Table 1 (``T1_iou_random_views``)."""
    out: dict = {}
    inv = {v: k for k, v in ENV_SETTINGS.items()}
    for (setting, method), (vals, _) in paper_per_view("T1_iou_random_views", path).items():
        out.setdefault(inv[setting], {})[method] = vals
    return out


def table1_rows(results: dict, out_dir=None, name: str = "table1", n_views: int = 4,
                paper_csv=None, include_paper: bool = True) -> list[dict]:
    """Table 1 of the paper with our numbers beside the paper's.

    ``results`` is ``{env: {method: evaluate-results or (T,) per-view IoU}}`` with ``env`` in
    ``single``/``multi`` and ``method`` a model name (``grnn``, ``lsm``, ... , ``carving``) or a
    free label. Rows: one per (method, source) with ``source`` ``paper`` or ``ours``, in the
    paper's row order, then methods the paper does not have. Columns ``single_view_1..4``,
    ``single_auc``, ``multi_view_1..4``, ``multi_auc`` (AUC: mean over views; for the paper rows
    it is computed from the paper's per-view numbers). Missing entries are NaN (``-`` in Markdown).
    Our rows computed from evaluate-results also carry 95% bootstrap intervals over test scenes
    (:func:`garnet_lib.metrics.bootstrap_ci`) as ``<column>_lo`` and ``<column>_hi``.
    If ``out_dir`` is given, writes ``<name>.csv`` and ``<name>.md`` there.
    """
    paper = paper_table1(paper_csv) if include_paper else {}
    envs = ("single", "multi")
    ours: dict = {}
    intervals: dict = {}
    for env, methods in results.items():
        if env not in envs:
            raise ValueError(f"unknown environment {env!r}; allowed: {envs}")
        for method, res in methods.items():
            label = METHOD_LABELS.get(method, method)
            pv = mean_per_view(res) if isinstance(res, dict) else np.asarray(res, dtype=np.float64)
            ours.setdefault(label, {})[env] = pv
            if isinstance(res, dict) and "scene" in res:
                iou = np.asarray(res["iou"], dtype=np.float64)
                ci_view = bootstrap_ci(iou, res["scene"])
                ci_auc = bootstrap_ci(iou.mean(axis=1), res["scene"])
                intervals.setdefault(label, {})[env] = (ci_view, ci_auc)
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
                ci = intervals.get(label, {}).get(env) if source == "ours" else None
                for t in range(n_views):
                    for side in ("lo", "hi"):
                        row[f"{env}_view_{t + 1}_{side}"] = float(ci[0][side][t]) if ci and t < len(pv) else math.nan
                for side in ("lo", "hi"):
                    row[f"{env}_auc_{side}"] = float(ci[1][side]) if ci else math.nan
            rows.append(row)
    if out_dir is not None:
        write_table1(rows, out_dir, name, n_views)
    return rows


def table1_columns(n_views: int = 4) -> tuple[list[str], list[str]]:
    """Column keys and Markdown headers of :func:`table1_rows`."""
    cols = ["method", "source"] + [f"single_view_{t + 1}" for t in range(n_views)] + ["single_auc"] \
        + [f"multi_view_{t + 1}" for t in range(n_views)] + ["multi_auc"]
    head = ["method", "source"] + [f"single view-{t + 1}" for t in range(n_views)] + ["single AUC"] \
        + [f"multi view-{t + 1}" for t in range(n_views)] + ["multi AUC"]
    return cols, head


def with_intervals(row: dict, columns) -> dict:
    """A copy of ``row`` whose ``columns`` that have an interval (finite ``<c>_lo`` and ``<c>_hi``)
    read ``0.68 [0.66, 0.70]`` (for Markdown; the CSV keeps the three numbers)."""
    d = dict(row)
    for c in columns:
        lo, hi = row.get(f"{c}_lo"), row.get(f"{c}_hi")
        if c in row and lo is not None and hi is not None and not (math.isnan(lo) or math.isnan(hi)):
            d[c] = f"{fmt(row[c])} [{fmt(lo)}, {fmt(hi)}]"
    return d


def write_table1(rows: list[dict], out_dir, name: str = "table1", n_views: int = 4) -> tuple[Path, Path]:
    """Write Table-1 rows as ``<name>.csv`` (full precision, intervals as ``*_lo``/``*_hi``
    columns) and ``<name>.md`` (2 decimals; a number with an interval reads ``0.68 [0.66, 0.70]``)."""
    cols, head = table1_columns(n_views)
    ci_cols = [f"{c}_{side}" for c in cols[2:] for side in ("lo", "hi")]
    csv_path, md_path = write_table(rows, cols + ci_cols, out_dir, name)
    shown = [with_intervals(r, cols[2:]) for r in rows]
    note = ("Mean IoU over the test sequences; in brackets, 95% bootstrap intervals over test scenes "
            f"({BOOTSTRAP_NOTE}).")
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(markdown_table(shown, cols, head) + "\n" + note + "\n")
    return csv_path, md_path

# ---------------------------------------------------------------------------------------------
# Notebook 03's other tables
# ---------------------------------------------------------------------------------------------

def tuning_table(tuning: dict, out_dir=None, name: str = "03_tuning") -> str:
    """The baselines' tuning (:func:`garnet_lib.experiments.tune`) as Markdown (and files if ``out_dir``)."""
    rows = []
    for r in tuning["rows"]:
        rows.append({"model": label(r["model"]),
                     "setting": ", ".join(f"{k} {v:g}" for k, v in r["setting"].items()),
                     "iterations": int(r["iterations"]),
                     "iou": " / ".join(f"{x:.2f}" for x in r["iou"]),
                     "auc": r["auc"],
                     "chosen": "**yes**" if r["setting"] == tuning["best"][r["model"]] else ""})
    cols = ["model", "setting", "iterations", "iou", "auc", "chosen"]
    heads = ["model", "setting", "iterations", "IoU view 1 / 2 / 3 / 4", "mean", "chosen"]
    title = (f"Tuning on `{tuning['env']}`: {tuning['n_fit']} fitting scenes, {tuning['n_val']} held-out scenes")
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits={"auc": 3}, title=title)
    return markdown_table(rows, cols, heads, digits={"auc": 3}, title=title)


def per_category_table(results: dict, env: str, out_dir=None, name: str | None = None) -> str:
    """IoU after each view per category and method, ``results = {method: evaluate-results}``."""
    per = {k: per_category(v) for k, v in results.items()}
    cats = sorted({c for p in per.values() for c in p})
    rows = [{"method": label(k), **{c: " / ".join(f"{x:.2f}" for x in p[c]) if c in p else None for c in cats}}
            for k, p in per.items()]
    title = f"**{env}** (IoU after views 1 / 2 / 3 / 4)"
    if out_dir is not None:
        write_table(rows, ["method"] + cats, out_dir, name or f"table1_per_category_{env}", title=title)
    return markdown_table(rows, ["method"] + cats, title=title)


def depth_quality_table(quality: dict, out_dir=None, name: str = "03_depth_quality") -> str:
    """``{stage: metrics dict of garnet_lib.evaluation.depth_quality}`` as Markdown (and files)."""
    rows = [dict(q, stage=k) for k, q in quality.items()]
    cols = ["stage", "depth_abs_error", "depth_rel_error", "mask_iou", "n_views"]
    heads = ["depthnet", "depth error (world units)", "relative depth error", "mask IoU", "views"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=3)
    return markdown_table(rows, cols, heads, digits=3)


def learnt_input_table(ablation: dict, reference: dict | None = None, out_dir=None,
                       name: str = "03_learnt_inputs") -> str:
    """:func:`garnet_lib.evaluation.learnt_input_ablation` as Markdown (and files): mean IoU after
    each view and over the views per input variant; ``reference``: an ``evaluate`` result of the
    model trained on true depth, as a last row."""
    rows = []
    named = [(f"ours + learnt depth, {v} depth and mask" if v == "predicted" else f"ours + learnt depth, {v}", r)
             for v, r in ablation.items()]
    if reference is not None:
        named.append(("ours + gt depth (trained on true depth)", reference))
    T = 0
    for label, r in named:
        m = mean_per_view(r)
        T = len(m)
        rows.append({"inputs": label, **{f"view-{t + 1}": float(v) for t, v in enumerate(m)},
                     "mean": area_under_curve(m)})
    cols = ["inputs"] + [f"view-{t + 1}" for t in range(T)] + ["mean"]
    heads = ["what is unprojected"] + [f"IoU view {t + 1}" for t in range(T)] + ["mean"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=3)
    return markdown_table(rows, cols, heads, digits=3)


# ---------------------------------------------------------------------------------------------
# What a notebook run cost
# ---------------------------------------------------------------------------------------------

RUN_COST_COLUMNS = ["notebook", "profile", "caches", "wall_s", "peak_rss_mb", "peak_child_rss_mb", "cores",
                    "cpu_s", "steal_pct", "host_tflops", "cpu", "finished_utc", "details"]

#: What a notebook run found in the caches it owns (data sets, checkpoints): ``empty`` (it computed
#: every one), ``cached`` (it reused every one and computed its evaluations), ``results`` (it reused
#: every one and every evaluation result too, :mod:`garnet_lib.evalcache`), ``partial`` (some of
#: each), ``none`` (it owns no cache, so every kind of run costs the same). ``run_costs.csv`` keeps
#: the last run of each kind.
CACHE_STATES = ("empty", "cached", "results", "partial", "none")


def cache_state(computed: int, total: int, evaluations: dict | None = None) -> str:
    """The :data:`CACHE_STATES` entry of a run that computed ``computed`` of the ``total`` cached
    steps it owns (and reused the rest). ``evaluations``: the run's
    :func:`garnet_lib.evalcache.stats`; a run that reused every step is ``results`` when it also
    read back at least one evaluation and computed none (``misses`` and ``uncached`` both 0)."""
    computed, total = int(computed), int(total)
    if not 0 <= computed <= total:
        raise ValueError(f"cache_state needs 0 <= computed <= total, got {computed} of {total}")
    if total == 0:
        return "none"
    if computed == 0 and evaluations and evaluations.get("hits", 0) > 0 \
            and evaluations.get("misses", 0) == 0 and evaluations.get("uncached", 0) == 0:
        return "results"
    return "empty" if computed == total else "cached" if computed == 0 else "partial"


def _max_rss_mb(who) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # Linux: kilobytes


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children, all threads."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def host_cpu_ticks(path="/proc/stat") -> list[int] | None:
    """The machine's aggregate CPU counters (the ``cpu`` line of ``/proc/stat``: user, nice,
    system, idle, iowait, irq, softirq, steal, ...; in clock ticks), or ``None`` where there is no
    such file (not Linux)."""
    try:
        with open(path) as f:
            first = f.readline().split()
    except OSError:
        return None
    if not first or first[0] != "cpu" or len(first) < 9:
        return None
    return [int(x) for x in first[1:]]


def steal_percent(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of the machine's CPU time between two :func:`host_cpu_ticks` readings that the
    hypervisor gave to someone else (*steal*, the 8th counter), in percent of all its CPU time
    (guest counters excluded: the kernel counts them in user time already). ``None`` when a reading
    is missing or no time passed. A virtual machine whose host is oversubscribed shows it here, and
    a wall time measured at a high steal says more about the host than about the work (the README
    gives measured examples)."""
    if before is None or after is None:
        return None
    delta = [b - a for a, b in zip(before[:8], after[:8])]
    total = sum(delta)
    if total <= 0:
        return None
    return 100.0 * delta[7] / total


def gauge_workload():
    """The :func:`host_speed_tflops` workload: ``(conv, x, flops, bf16)``, the conv3d, its input
    ``(4, 32, 32, 32, 32)``, the FLOPs of one forward (2 x multiply-adds: 2 B C_out D H W C_in 27)
    and whether it runs in bf16 + channels_last_3d."""
    import torch
    from torch import nn

    from .utils import bf16_supported

    bf16 = bf16_supported("cpu")
    gen = torch.Generator().manual_seed(0)
    conv = nn.Conv3d(32, 32, 3, padding=1)
    x = torch.randn(4, 32, 32, 32, 32, generator=gen)
    if bf16:
        conv = conv.to(memory_format=torch.channels_last_3d)
        x = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
    return conv, x, 2 * 4 * 32 * 32 ** 3 * 32 * 27, bf16


def host_speed_tflops(repeats: int = 15) -> float:
    """How fast this machine runs the workbook's main kernel right now: the TFLOP/s of one 3x3x3
    conv3d 32 -> 32 at 32^3, batch 4, forward, in bf16 + channels_last_3d where the CPU has bf16
    (fp32 elsewhere), the median of ``repeats`` calls after one warm-up (a few hundredths of a
    second in all). ``tests/benchmarks/bench_models.py`` and ``make estimate`` print it too.

    Why: a virtual machine on a shared host can run several times slower than usual without any
    *steal* time showing (:func:`steal_percent`), and a training step's time scales about inversely
    with the gauge (the README gives the measurements). So a recorded wall time can be read against
    the gauge recorded with it (:class:`RunCost`'s ``host_tflops``). The gauge is in the workbook's
    precision, so its values are comparable between runs of one CPU kind only
    (:func:`garnet_lib.utils.cpu_kind`)."""
    import torch

    conv, x, flops, bf16 = gauge_workload()
    times = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for k in range(int(repeats) + 1):
            t0 = time.perf_counter()
            conv(x)
            if k:  # the first call creates oneDNN's primitive
                times.append(time.perf_counter() - t0)
    return flops / float(np.median(times)) / 1e12


class RunCost:
    """Wall time and peak resident memory of one notebook run.

    ``cost = RunCost("03_recurrent_training", PROFILE)`` in a notebook's first cells, then
    ``cost.finish(details=..., caches=...)`` in its last: the row ``(notebook, profile, caches)`` of
    ``figures/run_costs.csv`` is replaced (written atomically), so the last run from empty caches and
    the last with caches reused are kept side by side (:data:`CACHE_STATES`; rows written before the
    column existed read as ``unrecorded``). ``peak_rss_mb`` is the kernel's
    own peak (``getrusage``: the whole process lifetime, so start it in a fresh kernel), and
    ``peak_child_rss_mb`` the largest peak of its finished child processes (data workers).
    ``cpu_s``: the CPU seconds the kernel and those children used; ``steal_pct``: the machine's
    steal time over the run (:func:`steal_percent`; empty where not measurable), and ``host_tflops``
    the mean of :func:`host_speed_tflops` at the start and at the end of the run: together they tell
    a run on a throttled host from a slow notebook. ``cpu``: the CPU path the run computed on
    (:func:`garnet_lib.utils.cpu_kind`: ATen's capability, ``+bf16`` where bf16 autocast was native
    and used by ``"auto"``), since a wall time means little without it.
    """

    def __init__(self, notebook: str, profile: str):
        if not notebook or not isinstance(notebook, str):
            raise ValueError(f"notebook must be a non-empty name, got {notebook!r}")
        self.notebook, self.profile = notebook, str(profile)
        self.gauge0 = host_speed_tflops()
        self.t0 = time.perf_counter()
        self.cpu0, self.ticks0 = _cpu_seconds(), host_cpu_ticks()

    def finish(self, details: str = "", out_dir=None, caches: str = "none") -> dict:
        """Record the run; returns its row. ``caches``: one of :data:`CACHE_STATES` (see
        :func:`cache_state`). ``out_dir`` defaults to :func:`garnet_lib.utils.figures_dir`."""
        from .utils import cpu_kind, figures_dir

        if caches not in CACHE_STATES:
            raise ValueError(f"caches must be one of {', '.join(CACHE_STATES)}; got {caches!r}")
        steal = steal_percent(self.ticks0, host_cpu_ticks())
        wall = time.perf_counter() - self.t0
        gauge = (self.gauge0 + host_speed_tflops()) / 2
        row = {"notebook": self.notebook, "profile": self.profile, "caches": caches,
               "wall_s": round(wall, 1),
               "peak_rss_mb": round(_max_rss_mb(resource.RUSAGE_SELF), 1),
               "peak_child_rss_mb": round(_max_rss_mb(resource.RUSAGE_CHILDREN), 1),
               "cores": os.cpu_count(), "cpu_s": round(_cpu_seconds() - self.cpu0, 1),
               "steal_pct": "" if steal is None else round(steal, 1), "host_tflops": round(gauge, 2),
               "cpu": cpu_kind(),
               "finished_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
               "details": details}
        path = Path(out_dir or figures_dir()) / "run_costs.csv"
        rows = read_run_costs(path)
        key = ("notebook", "profile", "caches")
        rows = [r for r in rows if tuple(r[k] for k in key) != tuple(row[k] for k in key)] + [row]
        rows.sort(key=lambda r: (r["profile"], r["notebook"], r["caches"]))
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=RUN_COST_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        with atomic_path(path, suffix=".csv") as tmp:
            tmp.write_text(buf.getvalue())
        self.row = row
        return row

    def __str__(self) -> str:
        r = getattr(self, "row", None)
        if r is None:
            return f"{self.notebook} ({self.profile}): {time.perf_counter() - self.t0:.0f} s so far"
        steal = f", host steal {r['steal_pct']:.0f}% of the CPU time" if r["steal_pct"] != "" else ""
        steal += f", host speed gauge {r['host_tflops']:.2f} TFLOP/s" if r.get("host_tflops", "") != "" else ""
        return (f"{r['notebook']} ({r['profile']}, caches {r['caches']}): {r['wall_s']:.0f} s wall time{steal}, "
                f"peak memory {r['peak_rss_mb']:.0f} MB "
                f"(kernel), {r['peak_child_rss_mb']:.0f} MB (largest worker); recorded in run_costs.csv"
                + (f"; {r['details']}" if r["details"] else ""))


def read_run_costs(path=None) -> list[dict]:
    """The rows of ``run_costs.csv`` (``[]`` if absent); ``caches`` is ``unrecorded`` in rows written
    before that column existed, and a column a row predates (``cpu_s``, ``steal_pct``,
    ``host_tflops``, ``cpu``) is ``""``."""
    from .utils import figures_dir

    path = Path(path or figures_dir() / "run_costs.csv")
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{**{c: "" for c in RUN_COST_COLUMNS}, **{k: v for k, v in r.items() if v is not None},
                 "caches": r.get("caches") or "unrecorded"} for r in csv.DictReader(f)]


# ---------------------------------------------------------------------------------------------
# The paper's Table 1 claims, checked on our numbers
# ---------------------------------------------------------------------------------------------

#: The claims the paper's text makes about Table 1 (Section 4.1 and the multi-object paragraph),
#: each as comparisons ``(env, a, b, views)``: "``a`` scores higher than ``b`` after each of
#: ``views``" (model names of :data:`METHOD_LABELS`; views 1-based).
TABLE1_CLAIMS = [
    ("LSM outperforms ours on the first input view",
     [("single", "lsm", "grnn", (1,)), ("multi", "lsm", "grnn", (1,))]),
    ("after more views, ours outperforms all alternatives",
     [(env, "grnn", b, (2, 3, 4)) for env in ("single", "multi") for b in ("lstm", "lsm", "lsm_depth")]),
    ("the proposed architecture (with learnt depth) outperforms LSM",
     [("multi", "grnn_learnt_depth", "lsm", (1, 2, 3, 4))]),
    ("learnt depth gives lower IoU than true depth at each view",
     [("multi", "grnn", "grnn_learnt_depth", (1, 2, 3, 4))]),
    ("depth input always helps (LSM + depth above LSM)",
     [(env, "lsm_depth", "lsm", (1, 2, 3, 4)) for env in ("single", "multi")]),
]


def paired_claim_row(claim: str, env: str, a: tuple, b: tuple, views, paper_a=None, paper_b=None) -> dict:
    """One row of a claims table: ``a = (label, evaluate-results)`` better than ``b`` at ``views``?

    The per-view IoU difference ``a - b``, paired over the same test sequences, with its 95%
    bootstrap interval over test scenes; a view *holds* when the interval lies above 0, is *reversed*
    below, *not resolved* otherwise (:func:`garnet_lib.metrics.verdict`). ``paper_a``/``paper_b``:
    the paper's per-view numbers of the two rows, shown beside. Raises ``ValueError`` when the two
    were not scored on the same sequences.
    """
    (la, ra), (lb, rb) = a, b
    if not np.array_equal(ra["item"], rb["item"]) or not np.array_equal(ra["views"], rb["views"]):
        raise ValueError(f"{la} and {lb} on {env} were not scored on the same test sequences")
    diff = np.asarray(ra["iou"], dtype=np.float64) - np.asarray(rb["iou"], dtype=np.float64)
    ci = bootstrap_ci(diff, ra["scene"])
    verdicts, here, there = [], [], []
    for v in views:
        lo, hi = ci["lo"][v - 1], ci["hi"][v - 1]
        verdicts.append(verdict(lo, hi))
        here.append(f"{v}: {ci['mean'][v - 1]:+.2f} [{lo:+.2f}, {hi:+.2f}]")
        if paper_a is not None and paper_b is not None:
            there.append(f"{v}: {paper_a[v - 1] - paper_b[v - 1]:+.2f}")
    kinds = list(dict.fromkeys(verdicts))
    summary = kinds[0] if len(kinds) == 1 else "; ".join(
        f"{k} at view {', '.join(str(v) for v, x in zip(views, verdicts) if x == k)}" for k in kinds)
    return {"claim": claim, "env": env, "comparison": f"{la} − {lb}", "paper": "; ".join(there) or "-",
            "here": "; ".join(here), "verdict": summary}


def _claims_markdown(rows: list[dict], out_dir, name: str) -> str:
    cols = ["claim", "env", "comparison", "paper", "here", "verdict"]
    heads = ["claim (the paper's text)", "env", "IoU difference", "paper, per view", "here, per view [95% interval]",
             "here"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def table1_claims(results: dict, out_dir=None, name: str = "table1_claims", paper_csv=None) -> str:
    """Check :data:`TABLE1_CLAIMS` on our results: a Markdown table (and files if ``out_dir``).

    ``results``: ``{env: {model: evaluate-results}}`` whose models were scored on the *same* test
    sequences (so differences are paired per sequence). For each comparison and view, the mean
    IoU difference ``a - b`` with its 95% bootstrap interval over test scenes
    (:func:`garnet_lib.metrics.bootstrap_ci`); a view *holds* when the interval lies above 0,
    is *reversed* when it lies below, and is *not resolved* otherwise. Comparisons whose models
    are missing are skipped.
    """
    paper = paper_table1(paper_csv)
    rows = []
    for claim, comparisons in TABLE1_CLAIMS:
        for env, a, b, views in comparisons:
            ra, rb = results.get(env, {}).get(a), results.get(env, {}).get(b)
            if ra is None or rb is None:
                continue
            pa, pb = paper.get(env, {}).get(label(a)), paper.get(env, {}).get(label(b))
            rows.append(paired_claim_row(claim, env, (label(a), ra), (label(b), rb), views, pa, pb))
    return _claims_markdown(rows, out_dir, name)


def training_table(histories: dict, out_dir=None, name: str = "03_training") -> str:
    """How long each model trained and why it stopped, for ``{env: {model: history}}``.

    Columns: iterations, training seconds (as recorded step by step in the checkpoint), those seconds
    over ours' (``grnn``'s in the same environment; ``-`` without it), the rule (a fixed count, or
    until the held-out loss stopped improving: ``history["meta"]["plateau"]`` of
    :func:`garnet_lib.experiments.train_until_plateau`), the held-out losses measured, and the
    reason it stopped. Markdown returned; ``<name>.csv``/``.md`` written if ``out_dir``.
    """
    rows = []
    for env, hs in histories.items():
        ours = float(sum(hs["grnn"]["seconds"])) if "grnn" in hs else 0.0
        for model, h in hs.items():
            pl = h.get("meta", {}).get("plateau")
            seconds = float(sum(h["seconds"]))
            rows.append({"env": env, "model": label(model), "iterations": len(h["seconds"]),
                         "seconds": seconds, "vs_ours": f"{seconds / ours:.2f}x" if ours > 0 else "-",
                         "rule": (f"until the held-out loss stops improving (checked every {pl['rule']['chunk']}, "
                                  f"at most {pl['rule']['max_iterations']})") if pl else "fixed count",
                         "val_loss": ", ".join(f"{k}: {v:.4f}" for k, v in pl["val_loss"].items()) if pl else "-",
                         "reason": pl["reason"] if pl else "-"})
    cols = ["env", "model", "iterations", "seconds", "vs_ours", "rule", "val_loss", "reason"]
    heads = ["env", "model", "iterations", "training s", "time / ours'", "how long", "held-out loss at iteration",
             "stopped because"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits={"seconds": 0})
    return markdown_table(rows, cols, heads, digits={"seconds": 0})


def view_sensitivity_table(sens: dict, out_dir=None, name: str = "03_view_sensitivity") -> str:
    """``{(env, model): garnet_lib.evaluation.view_sensitivity(...)}`` as Markdown (files if ``out_dir``)."""
    rows = []
    for (env, model), s in sens.items():
        rows.append({"env": env, "model": label(model),
                     "change": " / ".join(f"{x:.4f}" for x in s["change"][1:]),
                     "flipped": " / ".join(f"{100 * x:.2f}%" for x in s["flipped"][1:]),
                     "later": s["later_views"]})
    cols = ["env", "model", "change", "flipped", "later"]
    heads = ["env", "model", "mean abs change of p from view 1, after views 2 / 3 / 4",
             "voxels flipped from view 1's prediction", "what views 2-4 add at view 4: mean abs(p - p_repeat)"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits={"later": 4})
    return markdown_table(rows, cols, heads, digits={"later": 4})


# ---------------------------------------------------------------------------------------------
# Table 5: egomotion noise
# ---------------------------------------------------------------------------------------------

#: Model keys of notebook 06 -> row / column labels.
NOISE_MODEL_LABELS = {"grnn": "trained without noise", "grnn_noise": "trained with noise", "lsm": "LSM"}


def paper_table5(path=None) -> dict:
    """``{column: {row: IoU}}`` of the paper's Table 5 (``T5_egomotion_noise``, chair): columns
    ``trained without noise`` / ``trained with noise``, rows ``groundtruth egomotion``,
    ``independent egomotion noise``, ``accumulating egomotion noise``."""
    out: dict = {}
    for r in load_paper_tables(path):
        if r["table"] == "T5_egomotion_noise":
            column, row = (s.strip() for s in r["method"].split("/", 1))
            out.setdefault(column, {})[row] = r["value"]
    return out


def table5_rows(table5: dict, out_dir=None, name: str = "table5", paper_csv=None) -> list[dict]:
    """The paper's Table 5 with our numbers beside the paper's.

    ``table5``: ``{model key: {row label: evaluate-results}}``
    (:func:`garnet_lib.noise_study.table5_results`; keys of :data:`NOISE_MODEL_LABELS`). One row per
    test condition, in the paper's order; columns per model: ours after the last view (``<key>``,
    with the 95% interval over test scenes ``<key>_lo``/``<key>_hi``, :func:`bootstrap_ci`), the
    mean over views (``<key>_auc``), and the paper's number (``<key>_paper``, NaN where the paper
    has none). Writes ``<name>.csv`` (full precision) and ``<name>.md`` if ``out_dir``.
    """
    paper = paper_table5(paper_csv)
    keys = list(table5)
    conditions = list(dict.fromkeys(c for k in keys for c in table5[k]))
    rows, n = [], None
    for cond in conditions:
        row = {"test": cond}
        for k in keys:
            res = table5[k].get(cond)
            if res is None:
                continue
            iou = np.asarray(res["iou"], dtype=np.float64)
            n = len(iou)
            ci = bootstrap_ci(iou[:, -1], res["scene"])
            row.update({k: ci["mean"], f"{k}_lo": ci["lo"], f"{k}_hi": ci["hi"], f"{k}_auc": float(iou.mean()),
                        f"{k}_paper": paper.get(NOISE_MODEL_LABELS.get(k, k), {}).get(cond, math.nan)})
        rows.append(row)
    if out_dir is not None:
        write_table5(rows, keys, out_dir, name, n)
    return rows


def table5_markdown(rows: list[dict], keys, n_sequences: int | None = None) -> str:
    """Table-5 rows (:func:`table5_rows`) as Markdown: per model, ours ``0.62 [0.60, 0.65]`` after
    the last view, then the paper's number where it has one."""
    cols, heads = ["test"], ["test egomotion"]
    for k in keys:
        cols.append(k)
        heads.append(f"{NOISE_MODEL_LABELS.get(k, k)}: ours")
        if any(not math.isnan(r.get(f"{k}_paper", math.nan)) for r in rows):
            cols.append(f"{k}_paper")
            heads.append(f"{NOISE_MODEL_LABELS.get(k, k)}: paper")
    shown = [with_intervals(r, keys) for r in rows]
    note = ("IoU after the last view, chair test sequences" + (f" ({n_sequences})" if n_sequences else "")
            + f"; in brackets, 95% bootstrap intervals over test scenes ({BOOTSTRAP_NOTE}). The noise is "
            "normal, zero mean, on elevation and azimuth, zero at the first view.")
    return markdown_table(shown, cols, heads) + "\n" + note + "\n"


def write_table5(rows: list[dict], keys, out_dir, name: str = "table5", n_sequences: int | None = None):
    """``<name>.csv`` (every column of :func:`table5_rows`) and ``<name>.md`` (:func:`table5_markdown`)."""
    cols = ["test"] + [f"{k}{s}" for k in keys for s in ("", "_lo", "_hi", "_auc", "_paper")]
    csv_path, md_path = write_table(rows, cols, out_dir, name)
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(table5_markdown(rows, keys, n_sequences))
    return csv_path, md_path


def table5_claims_table(claims: list[dict], out_dir=None, name: str = "table5_claims") -> str:
    """:func:`garnet_lib.noise_study.table5_claims` rows as Markdown (files if ``out_dir``)."""
    rows = []
    for c in claims:
        extra = (f"retains {c['retained']:.0%} of the exact-egomotion IoU" if "retained" in c and not math.isnan(c["retained"])
                 else f"recovers {c['recovered']:.0%} of the loss" if "recovered" in c and not math.isnan(c["recovered"])
                 else "")
        rows.append({"claim": c["claim"], "test": c["test"], "comparison": c["comparison"],
                     "paper": "-" if math.isnan(c["paper"]) else f"{c['paper']:+.2f}",
                     "here": f"{c['here']:+.3f} [{c['lo']:+.3f}, {c['hi']:+.3f}]", "extra": extra,
                     "verdict": c["verdict"]})
    cols = ["claim", "test", "comparison", "paper", "here", "extra", "verdict"]
    heads = ["claim (the paper's text)", "test egomotion", "IoU difference, last view", "paper", "here [95% interval]",
             "", "here"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def noise_curve_table(rows: list[dict], out_dir=None, name: str = "06_sigma_curves") -> str:
    """:func:`garnet_lib.noise_study.degradation_rows` as Markdown (and files if ``out_dir``): IoU
    with its interval, the paired drop from sigma 0, the fraction retained and, for models other
    than the reference, how much more they drop than it (> 0: they degrade more)."""
    shown = []
    for r in rows:
        d = {"model": NOISE_MODEL_LABELS.get(r["model"], r["model"]), "mode": r["mode"], "sigma": r["sigma"],
             "iou": f"{r['iou']:.3f} [{r['iou_lo']:.3f}, {r['iou_hi']:.3f}]",
             "drop": f"{r['drop']:+.3f} [{r['drop_lo']:+.3f}, {r['drop_hi']:+.3f}]",
             "retained": "-" if math.isnan(r["retained"]) else f"{r['retained']:.0%}",
             "vs": (f"{r['vs_reference']:+.3f} [{r['vs_reference_lo']:+.3f}, {r['vs_reference_hi']:+.3f}]"
                    if "vs_reference" in r else "-")}
        shown.append(d)
    cols = ["model", "mode", "sigma", "iou", "drop", "retained", "vs"]
    heads = ["model", "noise", "sigma (deg)", "IoU, last view [95%]", "drop from sigma 0 [95%]", "retained",
             "drop minus ours' (trained without noise) [95%]"]
    if out_dir is not None:
        full = ["model", "mode", "sigma", "view", "iou", "iou_lo", "iou_hi", "drop", "drop_lo", "drop_hi", "retained",
                "vs_reference", "vs_reference_lo", "vs_reference_hi"]
        _, md = write_table(rows, full, out_dir, name)
        with atomic_path(md, suffix=".md") as tmp:
            tmp.write_text(markdown_table(shown, cols, heads, digits={"sigma": 1}))
    return markdown_table(shown, cols, heads, digits={"sigma": 1})


# ---------------------------------------------------------------------------------------------
# Table 4: segmentation and classification (notebook 04)
# ---------------------------------------------------------------------------------------------

#: our result key -> (row label, the paper's ``method`` of ``T4_seg_cls`` or None)
TABLE4_ROWS = {
    "occupancy_iou": ("3D voxel occupancy IoU", "3D voxel occupancy IoU"),
    "seg_iou_known": ("3D segmentation IoU, k known", "3D segmentation IoU"),
    "seg_iou_estimated": ("3D segmentation IoU, k estimated (oversegment and merge)", None),
    "accuracy_known": ("classification accuracy, k known", "classification accuracy"),
    "accuracy_estimated": ("classification accuracy, k estimated", None),
}


def paper_table4(path=None) -> dict:
    """``{paper method: (4,) values}`` of Table 4, and ``"majority-class accuracy"``: a float."""
    out = {method: vals for (_, method), (vals, _) in paper_per_view("T4_seg_cls", path).items()}
    out.update({r["method"]: r["value"] for r in load_paper_tables(path) if r["table"] == "T4_seg_cls" and r["view"] is None})
    return out


def _ci_cell(ci: dict, t: int) -> str:
    return f"{ci['mean'][t]:.2f} [{ci['lo'][t]:.2f}, {ci['hi'][t]:.2f}]"


def table4_rows(results: dict, majority: dict, out_dir=None, name: str = "table4", paper_csv=None) -> str:
    """Table 4 beside the paper's: our rows (with 95% bootstrap intervals over test scenes) and the
    paper's, after views 1..T, plus the majority-class floor. ``results``:
    :func:`garnet_lib.segmentation.evaluate_segmentation`; ``majority``:
    :func:`garnet_lib.segmentation.majority_class_accuracy`. Markdown returned (files if ``out_dir``:
    the CSV has ``view_t``, ``view_t_lo``, ``view_t_hi``)."""
    paper = paper_table4(paper_csv)
    T = results["occupancy_iou"].shape[1]
    rows = []
    for key, (lab, paper_key) in TABLE4_ROWS.items():
        if key.endswith("_estimated") and "merge_threshold" in results:
            lab = f"{lab}, R >= {results['merge_threshold']:g}"
        ci = bootstrap_ci(results[key], results["scene"])
        row = {"metric": lab, "source": "ours"}
        for t in range(T):
            row[f"view_{t + 1}"] = float(ci["mean"][t])
            row[f"view_{t + 1}_lo"], row[f"view_{t + 1}_hi"] = float(ci["lo"][t]), float(ci["hi"][t])
            row[f"cell_{t + 1}"] = _ci_cell(ci, t)
        rows.append(row)
        if paper_key is not None and paper_key in paper:
            prow = {"metric": lab, "source": "paper"}
            for t in range(T):
                prow[f"view_{t + 1}"] = prow[f"cell_{t + 1}"] = float(paper[paper_key][t]) if t < 4 else math.nan
            rows.append(prow)
    maj = {"metric": "majority-class accuracy (always the commonest training class)", "source": "ours"}
    pmaj = {"metric": maj["metric"], "source": "paper"}
    for t in range(T):
        maj[f"view_{t + 1}"] = maj[f"cell_{t + 1}"] = majority["accuracy"]
        pmaj[f"view_{t + 1}"] = pmaj[f"cell_{t + 1}"] = paper.get("majority-class accuracy", math.nan)
    rows += [maj, pmaj]
    cols = ["metric", "source"] + [f"cell_{t + 1}" for t in range(T)]
    heads = ["metric", "source"] + [f"view {t + 1}" for t in range(T)]
    note = (f"\n95% bootstrap intervals over test scenes ({BOOTSTRAP_NOTE}); {len(results['scene'])} test sequences "
            f"of {len(np.unique(results['scene']))} scenes.\n")
    if out_dir is not None:
        csv_cols = ["metric", "source"] + [f"view_{t + 1}{s}" for t in range(T) for s in ("", "_lo", "_hi")]
        write_table(rows, csv_cols, out_dir, name)
        md = Path(out_dir) / f"{name}.md"
        with atomic_path(md, suffix=".md") as tmp:
            tmp.write_text(markdown_table(rows, cols, heads) + note)
    return markdown_table(rows, cols, heads) + note


def merge_threshold_table(results: dict, out_dir=None, name: str = "04_merge_threshold", val_results=None) -> str:
    """How the oversegment-and-merge result after the last view depends on the merge threshold, on
    the test sequences: segmentation IoU (with its interval), mean number of segments found, and the
    share of sequences where it equals the true number of objects; with ``val_results``, the
    held-out scenes' segmentation IoU too (what the threshold is chosen on)."""
    th = results["sweep_thresholds"]
    iou, found = results["sweep_seg_iou"][:, -1], results["sweep_n_found"][:, -1]
    ci = bootstrap_ci(iou, results["scene"])
    rows = [{"threshold": float(x), "seg_iou": _ci_cell(ci, k), "seg_iou_mean": float(ci["mean"][k]),
             "found": float(found[:, k].mean()), "exact": float((found[:, k] == results["n_objects"]).mean())}
            for k, x in enumerate(th)]
    cols = ["threshold", "seg_iou", "found", "exact"]
    heads = ["merge threshold on R", "test: segmentation IoU after the last view [95%]", "test: segments found (mean)",
             "test: share with the true number"]
    if val_results is not None:
        if not np.array_equal(val_results["sweep_thresholds"], th):
            raise ValueError("val_results were swept over other thresholds than results")
        for k, r in enumerate(rows):
            r["val_seg_iou"] = float(val_results["sweep_seg_iou"][:, -1, k].mean())
        cols, heads = cols + ["val_seg_iou"], heads + ["held-out (val): segmentation IoU"]
    if out_dir is not None:
        write_table(rows, ["threshold", "seg_iou_mean", "found", "exact"] + cols[4:], out_dir, name)
    return markdown_table(rows, cols, heads)


def amodal_table(amodal: dict, subsets: dict, out_dir=None, name: str = "04_amodal") -> str:
    """Mean amodal and visible mask / box IoU over ``subsets`` ``{label: bool (R,) rows}`` of
    :func:`garnet_lib.segmentation.evaluate_amodal`'s rows, with 95% intervals over scenes."""
    rows = []
    metrics_ = ["amodal_mask_iou", "amodal_box_iou", "visible_mask_iou", "visible_box_iou"]
    for lab, keep in subsets.items():
        keep = np.asarray(keep, dtype=bool)
        if not keep.any():
            continue
        vals = np.stack([amodal[m][keep] for m in metrics_], axis=1)
        ci = bootstrap_ci(vals, amodal["scene"][keep])
        row = {"subset": lab, "n": int(keep.sum()), "occlusion": float(amodal["occlusion"][keep].mean())}
        for j, m in enumerate(metrics_):
            row[m] = _ci_cell(ci, j)
            row[m + "_mean"] = float(ci["mean"][j])
        rows.append(row)
    cols = ["subset", "n", "occlusion"] + metrics_
    heads = ["views", "object-views", "mean occlusion", "amodal mask IoU", "amodal box IoU", "visible mask IoU",
             "visible box IoU"]
    if out_dir is not None:
        write_table(rows, ["subset", "n", "occlusion"] + [m + "_mean" for m in metrics_], out_dir, name)
    return markdown_table(rows, cols, heads)


#: The claims of the paper's text about Table 4: (claim, kind, keys).
TABLE4_CLAIMS = [
    ("occupancy IoU increases with more views", "grows", "occupancy_iou"),
    ("segmentation IoU increases with more views", "grows", "seg_iou_known"),
    ("classification accuracy increases with more views", "grows", "accuracy_known"),
    ("classification is far above always guessing the commonest category", "above_majority", "accuracy_known"),
]


def table4_claims(results: dict, majority: dict, out_dir=None, name: str = "table4_claims") -> str:
    """Check :data:`TABLE4_CLAIMS` on our numbers. *grows*: the paired difference last view minus
    view 1 per sequence; *above_majority*: accuracy after the last view minus the majority-class
    accuracy. Each with its 95% bootstrap interval over scenes: holds (above 0), reversed (below),
    not resolved (contains 0)."""
    paper = paper_table4()
    rows = []
    for claim, kind, key in TABLE4_CLAIMS:
        v = np.asarray(results[key], dtype=np.float64)
        diff = v[:, -1] - v[:, 0] if kind == "grows" else v[:, -1] - majority["accuracy"]
        ci = bootstrap_ci(diff, results["scene"])
        pk = TABLE4_ROWS[key][1]
        if kind == "grows":
            there = f"{paper[pk][3] - paper[pk][0]:+.2f}" if pk in paper else "-"
            what = f"view {v.shape[1]} − view 1"
        else:
            there = (f"{paper[pk][3] - paper['majority-class accuracy']:+.2f}"
                     if pk in paper and "majority-class accuracy" in paper else "-")
            what = f"view {v.shape[1]} − majority class ({majority['accuracy']:.2f})"
        rows.append({"claim": claim, "difference": what, "paper": there,
                     "here": f"{ci['mean']:+.2f} [{ci['lo']:+.2f}, {ci['hi']:+.2f}]",
                     "verdict": verdict(ci["lo"], ci["hi"])})
    cols = ["claim", "difference", "paper", "here", "verdict"]
    heads = ["claim (the paper's text)", "difference", "paper", "here [95% interval]", "here"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


# ---------------------------------------------------------------------------------------------
# Table 3: active view selection
# ---------------------------------------------------------------------------------------------

#: Table 3's rows: our method key -> the paper's label (``None``: a row the paper does not report).
TABLE3_METHODS = {"random": None, "oneway": None, "greedy": "1-step greedy", "active": "active",
                  "oracle-100": "oracle", "oracle": None}
TABLE3_LABELS = {"random": "random (notebook 03's walks)", "oneway": "oneway (best direction on val)",
                 "greedy": "1-step greedy", "active": "active (ours, REINFORCE)",
                 "oracle-100": "oracle, best of 100 walks (the paper's)", "oracle": "oracle, exhaustive"}


def paper_table3(path=None) -> dict:
    """``{env: {paper method: ((4,) percent, (4,) std)}}`` of Table 3 (``T3_pct_iou_increase``)."""
    out: dict = {}
    inv = {v: k for k, v in ENV_SETTINGS.items()}
    for (setting, method), pair in paper_per_view("T3_pct_iou_increase", path).items():
        out.setdefault(inv[setting], {})[method] = pair
    return out


def _table3_method(res: dict, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Percent increase ``(T,)`` and its std over seeds (NaN for a baseline) of a method."""
    from .policy import percent_increase

    if key == "active":
        per_seed = np.stack([percent_increase(res["iou"][k]) for k in res["active"]])
        return per_seed.mean(0), per_seed.std(0, ddof=1) if len(per_seed) > 1 else np.full(per_seed.shape[1], np.nan)
    v = percent_increase(res["iou"][key])
    return v, np.full(len(v), np.nan)


def table3_rows(results: dict, out_dir=None, name: str = "table3", paper_csv=None) -> list[dict]:
    """Table 3 beside the paper's: ``results`` ``{env: evaluate_test(...)}``. Percent increase of the
    mean IoU after views 2..T over the single-view IoU; the active policy as mean ± std (sample std,
    ddof 1) over its seeds. Writes ``<name>.csv`` (numbers) and ``<name>.md``; returns the rows."""
    paper = paper_table3(paper_csv)
    rows, md = [], []
    for env, res in results.items():
        T = next(iter(res["iou"].values())).shape[1]
        for key, pk in TABLE3_METHODS.items():
            if key != "active" and key not in res["iou"]:
                continue
            mean, std = _table3_method(res, key)
            pm, ps = paper.get(env, {}).get(pk, (np.full(4, np.nan), np.full(4, np.nan))) if pk else (
                np.full(4, np.nan), np.full(4, np.nan))
            row = {"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key]}
            cells = {"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key]}
            for t in range(1, T):
                row[f"view{t + 1}"], row[f"view{t + 1}_std"] = float(mean[t]), float(std[t])
                row[f"paper_view{t + 1}"] = float(pm[t]) if t < 4 else math.nan
                row[f"paper_view{t + 1}_std"] = float(ps[t]) if t < 4 else math.nan
                cells[f"v{t + 1}"] = f"{mean[t]:.1f}%" + ("" if math.isnan(std[t]) else f" ± {std[t]:.1f}")
                cells[f"p{t + 1}"] = "-" if t >= 4 or math.isnan(pm[t]) else (
                    f"{pm[t]:.1f}%" + ("" if math.isnan(ps[t]) else f" ± {ps[t]:.1f}"))
            rows.append(row)
            md.append(cells)
    T = max(int(k[4:]) for r in rows for k in r if k.startswith("view") and not k.endswith("std"))
    if out_dir is not None:
        cols = ["setting", "method"] + [f"{p}view{t}{s}" for t in range(2, T + 1) for p in ("", "paper_")
                                        for s in ("", "_std")]
        write_table(rows, cols, out_dir, name)
        mcols = ["setting", "method"] + [f"v{t}" for t in range(2, T + 1)] + [f"p{t}" for t in range(2, T + 1)]
        heads = ["setting", "method"] + [f"view {t} (ours)" for t in range(2, T + 1)] + [
            f"view {t} (paper)" for t in range(2, T + 1)]
        with atomic_path(Path(out_dir) / f"{name}.md", suffix=".md") as tmp:
            tmp.write_text(markdown_table(md, mcols, heads))
    return rows


def table3_markdown(out_dir, name: str = "table3") -> str:
    """The Markdown of a written Table 3."""
    return (Path(out_dir) / f"{name}.md").read_text()


#: The paper's claims about Table 3: (claim, better method, worse method, view (1-based; -1 last)).
TABLE3_CLAIMS = [
    ("active > random", "active", "random", -1),
    ("active > oneway", "active", "oneway", -1),
    ("active < oracle (exhaustive)", "oracle", "active", -1),
    ("active < oracle (100 walks)", "oracle-100", "active", -1),
    ("active below 1-step greedy at view 2", "greedy", "active", 2),
    ("active above 1-step greedy by the last view", "active", "greedy", -1),
]


def table3_claims(results: dict, out_dir=None, name: str = "table3_claims") -> str:
    """Check :data:`TABLE3_CLAIMS` per environment on the paired IoU difference (better minus worse)
    at the claim's view, the active policy averaged over seeds, with its 95% bootstrap interval over
    test scenes (:func:`garnet_lib.metrics.bootstrap_ci`): holds (above 0), reversed (below 0), not
    resolved (contains 0); and on how many seeds the mean difference has the claimed sign."""
    rows = []
    for env, res in results.items():
        act = np.mean([res["iou"][k] for k in res["active"]], axis=0)

        def get(k, seed=None):
            return (res["iou"][seed] if seed else act) if k == "active" else res["iou"][k]

        for claim, hi, lo, view in TABLE3_CLAIMS:
            t = act.shape[1] - 1 if view == -1 else view - 1
            diff = get(hi)[:, t] - get(lo)[:, t]
            ci = bootstrap_ci(diff, res["scene"])
            seeds = sum(float((get(hi, s)[:, t] - get(lo, s)[:, t]).mean()) > 0 for s in res["active"])
            rows.append({"setting": ENV_SETTINGS[env], "claim": claim, "view": t + 1,
                         "here": f"{ci['mean']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]",
                         "seeds": f"{seeds}/{len(res['active'])}", "verdict": verdict(ci["lo"], ci["hi"])})
    cols = ["setting", "claim", "view", "here", "seeds", "verdict"]
    heads = ["setting", "claim", "view", "IoU difference [95% interval over scenes]", "seeds agreeing", "verdict"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def worst_first_view_table(results: dict, out_dir=None, name: str = "05_worst_first_view") -> str:
    """Mean IoU after the last view per method: averaged over all first views, and over each
    scene's worst first view (the one whose final IoU is lowest for that method); active: mean ±
    std over seeds."""
    from .policy import worst_first_view

    rows = []
    for env, res in results.items():
        for key in TABLE3_METHODS:
            keys = res["active"] if key == "active" else [key]
            mean = np.array([res["iou"][k][:, -1].mean() for k in keys])
            worst = np.array([worst_first_view(res["iou"][k], res["scene"])[-1] for k in keys])
            sd = (lambda a: f" ± {a.std(ddof=1):.3f}" if len(a) > 1 else "")
            rows.append({"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key],
                         "mean": f"{mean.mean():.3f}{sd(mean)}", "worst": f"{worst.mean():.3f}{sd(worst)}"})
    cols = ["setting", "method", "mean", "worst"]
    heads = ["setting", "method", "IoU after the last view, mean over first views",
             "IoU after the last view, each scene's worst first view"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def oneway_table(choices: dict, out_dir=None, name: str = "05_oneway_val") -> str:
    """The val-split IoU after the last view of each oneway direction, per environment."""
    from .camera import ACTION_NAMES

    rows = [{"setting": ENV_SETTINGS[env], **{n: float(c["final_iou"][k]) for k, n in enumerate(ACTION_NAMES)},
             "chosen": c["name"]} for env, c in choices.items()]
    cols = ["setting", *ACTION_NAMES, "chosen"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, digits=3)
    return markdown_table(rows, cols, digits=3)


# ---------------------------------------------------------------------------------------------
# Notebook 07: Table 2, the room sub-scenes (the stand-in for SUNCG)
# ---------------------------------------------------------------------------------------------

#: model name -> the paper's row label in Table 2.
TABLE2_LABELS = {"lstm": "1D-LSTM", "grnn": "ours"}
TABLE2_NOTE = ("The paper's rows are SUNCG sub-scenes; ours are the workbook's procedural rooms "
               "(`garnet_lib.rooms`), since SUNCG has been withdrawn: the two are not the same data.")


def paper_table2(path=None) -> dict:
    """``{paper method label: (4,) IoU}`` of Table 2 (``T2_iou_suncg``)."""
    return {method: vals for (_, method), (vals, _) in paper_per_view("T2_iou_suncg", path).items()}


def table2_rows(results: dict, out_dir=None, name: str = "table2", paper_csv=None, n_views: int = 4) -> list[dict]:
    """Table 2 with our numbers beside the paper's: ``results = {model: evaluate-results}`` (``lstm``,
    ``grnn``). Rows ``(method, source)``, source ``paper`` (SUNCG) or ``ours`` (rooms), columns
    ``view_1..view_n`` and ``auc`` with 95% bootstrap intervals over test scenes (``*_lo``/``*_hi``)
    on our rows. Writes ``<name>.csv`` and ``<name>.md`` if ``out_dir``."""
    paper = paper_table2(paper_csv)
    rows = []
    for model, method in TABLE2_LABELS.items():
        if method in paper:
            pv = np.asarray(paper[method], dtype=np.float64)
            row = {"method": method, "source": "paper", **{f"view_{t + 1}": float(pv[t]) for t in range(n_views)},
                   "auc": float(pv[:n_views].mean())}
            rows.append(row)
        res = results.get(model)
        if res is None:
            continue
        iou = np.asarray(res["iou"], dtype=np.float64)
        ci, ci_auc = bootstrap_ci(iou, res["scene"]), bootstrap_ci(iou.mean(axis=1), res["scene"])
        row = {"method": method, "source": "ours"}
        for t in range(n_views):
            row.update({f"view_{t + 1}": float(iou[:, t].mean()), f"view_{t + 1}_lo": float(ci["lo"][t]),
                        f"view_{t + 1}_hi": float(ci["hi"][t])})
        row.update(auc=float(iou[:, :n_views].mean()), auc_lo=float(ci_auc["lo"]), auc_hi=float(ci_auc["hi"]))
        rows.append(row)
    if out_dir is not None:
        cols = ["method", "source"] + [f"view_{t + 1}" for t in range(n_views)] + ["auc"]
        ci_cols = [f"{c}_{side}" for c in cols[2:] for side in ("lo", "hi")]
        _, md_path = write_table(rows, cols + ci_cols, out_dir, name)
        with atomic_path(md_path, suffix=".md") as tmp:
            tmp.write_text(table2_markdown(rows, n_views))
    return rows


def table2_markdown(rows: list[dict], n_views: int = 4) -> str:
    """Markdown of :func:`table2_rows`: a number with an interval reads ``0.32 [0.30, 0.34]``."""
    cols = ["method", "source"] + [f"view_{t + 1}" for t in range(n_views)] + ["auc"]
    heads = ["method", "source"] + [f"view-{t + 1}" for t in range(n_views)] + ["AUC"]
    shown = [dict(with_intervals(r, cols[2:]), source="paper (SUNCG)" if r["source"] == "paper" else "ours (rooms)")
             for r in rows]
    return (markdown_table(shown, cols, heads) + "\nMean IoU over the test sequences; in brackets, 95% bootstrap "
            f"intervals over test scenes ({BOOTSTRAP_NOTE}). {TABLE2_NOTE}\n")


def table2_claims(results: dict, out_dir=None, name: str = "table2_claims", paper_csv=None) -> str:
    """The paper's claim on Table 2, ours better than the 1D-LSTM at every view, checked on the
    paired per-view differences (:func:`paired_claim_row`)."""
    paper = paper_table2(paper_csv)
    rows = []
    if "grnn" in results and "lstm" in results:
        rows.append(paired_claim_row("ours beats the 1D-LSTM on the room sub-scenes", "rooms",
                                     ("ours", results["grnn"]), ("1D-LSTM", results["lstm"]), (1, 2, 3, 4),
                                     paper.get("ours"), paper.get("1D-LSTM")))
    return _claims_markdown(rows, out_dir, name)
