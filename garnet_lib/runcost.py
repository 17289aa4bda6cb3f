"""What a notebook run cost: wall time, peak memory, CPU time, the host's steal and speed, per run.

- :class:`RunCost`: each notebook's wall time and peak memory, recorded by the run itself in
  ``figures/run_costs.csv`` (one row per notebook, profile and cache state), with the CPU seconds,
  the host's steal time (:func:`steal_percent` from ``/proc/stat``) and a host speed gauge
  (:func:`host_speed_tflops`) taken at its start and its end;
- :meth:`RunCost.finish_trainings`: the bookkeeping of the trainings a notebook ran or reused;
- :func:`cost_rows` / :func:`costs_table`: notebook 08's summary, each notebook's last run of each
  cache state side by side.
"""
from __future__ import annotations

import csv
import io
import os
import resource
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .tables import markdown_table, write_table
from .utils import atomic_path

RUN_COST_COLUMNS = ["notebook", "profile", "caches", "wall_s", "peak_rss_mb", "peak_child_rss_mb", "cores",
                    "cpu_s", "steal_pct", "host_tflops", "cpu", "finished_utc", "details", "commit"]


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
    and used by ``"auto"``), since a wall time means little without it. ``commit``: the code's
    commit (:func:`garnet_lib.utils.code_commit`, ``+dirty`` with uncommitted changes; empty in rows
    written before the column existed).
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
        from .utils import code_commit, cpu_kind, figures_dir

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
               "details": details, "commit": code_commit()}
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

    def finish_runs(self, ran, owned: int, what: str = "trainings", details: str = "", out_dir=None) -> dict:
        """Record a run that owns ``owned`` cached steps (trainings, data sets) and computed those of
        ``ran`` (each one's seconds; see :func:`ran_seconds`), reusing the others. Its details read
        ``"<len(ran)> of <owned> <what> ran (<seconds> s), <details>; <evaluation cache summary>"`` and
        its cache state is :func:`cache_state` of the counts and of :func:`garnet_lib.evalcache.stats`."""
        from . import evalcache

        ran = [float(s) for s in ran]
        text = f"{len(ran)} of {owned} {what} ran ({sum(ran):.0f} s)" + (f", {details}" if details else "")
        return self.finish(details=text + "; " + evalcache.summary(), out_dir=out_dir,
                           caches=cache_state(len(ran), owned, evalcache.stats()))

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


def ran_seconds(histories) -> list[float]:
    """The training seconds of each history (:func:`garnet_lib.train.train_model`,
    :func:`garnet_lib.policy.train_policy`) that trained in this run, i.e. was not read back from its
    finished checkpoint (``meta["reused"]``)."""
    return [float(sum(h["seconds"])) for h in histories if not h.get("meta", {}).get("reused")]


def read_run_costs(path=None) -> list[dict]:
    """The rows of ``run_costs.csv`` (``[]`` if absent); ``caches`` is ``unrecorded`` in rows written
    before that column existed, and a column a row predates (``cpu_s``, ``steal_pct``,
    ``host_tflops``, ``cpu``, ``commit``) is ``""``."""
    from .utils import figures_dir

    path = Path(path or figures_dir() / "run_costs.csv")
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{**{c: "" for c in RUN_COST_COLUMNS}, **{k: v for k, v in r.items() if v is not None},
                 "caches": r.get("caches") or "unrecorded"} for r in csv.DictReader(f)]


#: The log of a run over several sittings, beside ``run_costs.csv`` (``tools/sittings.py segments``).
SEGMENTS_CSV = "run_segments.csv"
#: How far a ``partial`` row's ``finished_utc`` (to the minute) may lie from the end its sittings
#: logged (to the second, after papermill has written the notebook) for the two to be one run.
SITTING_MATCH_S = 180


def sitting_runs(segments: list[dict], min_sittings: int = 2) -> list[dict]:
    """Each run of a notebook that ``tools/sittings.py`` split over at least ``min_sittings``
    sittings (default: more than one), from the rows of ``run_segments.csv`` in log order
    (``notebook``, ``profile``, ``started_utc``, ``ended_utc``, ``wall_s``, ``ended``):
    ``notebook``, ``profile``, ``sittings`` (how many), ``wall_s`` (their sum), ``started_utc`` (the
    first's start), ``ended_utc`` (the end of the one that finished). A run still going (cut off, no
    finished sitting after it) is left out, and so are sittings that a failed one ends (that run did
    not finish). The one place where sittings are summed: :func:`with_sittings` and
    :func:`garnet_lib.estimate.compare_to_run` both read them from here."""
    out, open_ = [], {}
    for r in segments:
        key = (r["notebook"], r["profile"])
        open_.setdefault(key, []).append(r)
        if r["ended"] == "finished":
            segs = open_.pop(key)
            if len(segs) >= min_sittings:
                out.append({"notebook": key[0], "profile": key[1], "sittings": len(segs),
                            "wall_s": round(sum(float(x["wall_s"]) for x in segs), 1),
                            "started_utc": segs[0]["started_utc"], "ended_utc": segs[-1]["ended_utc"]})
        elif r["ended"] == "failed":
            open_.pop(key)
    return out


def _utc(stamp: str) -> datetime | None:
    """A UTC stamp of ``run_costs.csv`` (to the minute) or of ``run_segments.csv`` (to the second);
    ``None`` for a cell that is neither (empty: a hand-written row)."""
    for fmt, n in (("%Y-%m-%d %H:%M:%S", 19), ("%Y-%m-%d %H:%M", 16)):
        try:
            return datetime.strptime((stamp or "")[:n], fmt)
        except ValueError:
            continue
    return None


def _near(a: str, b: str, seconds: float) -> bool:
    ta, tb = _utc(a), _utc(b)
    return ta is not None and tb is not None and abs((ta - tb).total_seconds()) <= seconds


def with_sittings(run_costs: list[dict], segments: list[dict]) -> list[dict]:
    """``run_costs`` rows (:func:`read_run_costs`) as the runs they stand for: a notebook's ``partial``
    row that is the last sitting of a run split over several (:func:`sitting_runs`; its
    ``finished_utc`` within :data:`SITTING_MATCH_S` of that run's end) becomes that run from empty
    caches, which the earlier sittings filled: ``caches`` ``empty``, ``wall_s`` the sittings' sum,
    ``sittings`` their number (an extra key), ``details`` saying so. Its memory, CPU time, steal and
    host gauge stay the last sitting's: the earlier sittings recorded none. An older ``empty`` row of
    the notebook and profile gives way to it (one row per kind, as in the file); a newer one stays,
    and the sittings' row stays ``partial``. The file itself is never rewritten."""
    runs = sitting_runs(segments)
    out = [dict(r) for r in run_costs]
    for p in [r for r in out if r["caches"] == "partial"]:
        hit = [s for s in runs if (s["notebook"], s["profile"]) == (p["notebook"], p["profile"])
               and _near(s["ended_utc"], p["finished_utc"], SITTING_MATCH_S)]
        if not hit:
            continue
        s = hit[-1]
        older = [r for r in out if (r["notebook"], r["profile"], r["caches"]) == (p["notebook"], p["profile"], "empty")]
        if any(r["finished_utc"] > p["finished_utc"] for r in older):
            continue
        out = [r for r in out if r not in older]
        p.update(caches="empty", wall_s=str(s["wall_s"]), sittings=s["sittings"],
                 details=f"{s['sittings']} sittings from {s['started_utc'][:16]} to {s['ended_utc'][:16]} UTC summed "
                         f"({SEGMENTS_CSV}); memory, CPU time, steal and gauge are the last sitting's, whose "
                         f"own record reads: " + (p["details"] or "-"))
    return out


def recorded_runs(path=None) -> list[dict]:
    """:func:`read_run_costs` of ``path`` (default the figures folder's ``run_costs.csv``) through
    :func:`with_sittings` of the :data:`SEGMENTS_CSV` beside it, where there is one: the runs that the
    costs tables, the estimate and the README count. (A notebook's own record, :meth:`RunCost.finish`,
    reads and writes the file as it is.)"""
    from .utils import figures_dir

    path = Path(path or figures_dir() / "run_costs.csv")
    rows = read_run_costs(path)
    seg = path.parent / SEGMENTS_CSV
    if not seg.exists():
        return rows
    with open(seg, newline="") as f:
        return with_sittings(rows, list(csv.DictReader(f)))


#: The notebooks that ``make longer`` executes and ``make reproduce`` does not (the Makefile's
#: ``LONGER``): their recorded runs are kept out of a total of ``make reproduce``.
LONGER_NOTEBOOKS = ("09_longer_training",)
#: The kinds of run :func:`cost_rows` sets side by side (:data:`CACHE_STATES`).
COST_KINDS = ("empty", "cached", "results")


def kind_row(rows: list[dict], kind: str) -> dict | None:
    """The one of a notebook's ``run_costs.csv`` ``rows`` that stands for ``kind`` (one of
    :data:`COST_KINDS`): its latest run of that kind or of ``none`` (a notebook that owns no cache
    fills every kind); for ``results``, its latest ``cached`` run where it never recorded one.
    ``None`` when there is none."""
    hit = [r for r in rows if r.get("caches") in (kind, "none")]
    if kind == "results" and not hit:
        hit = [r for r in rows if r.get("caches") == "cached"]
    return max(hit, key=lambda r: r["finished_utc"]) if hit else None


def cost_rows(run_costs: list[dict], order=None) -> list[dict]:
    """One row per notebook of one profile's ``run_costs.csv`` rows
    (:func:`read_run_costs`), in notebook order, and a total row.

    Columns: ``empty_min``/``empty_gb``/``empty_steal`` (its last run from empty caches),
    ``cached_min``/``cached_gb``/``cached_steal`` (its last run with every checkpoint and data set
    reused, evaluations computed), ``results_min``/... (its last run that reused its evaluation
    results too, :mod:`garnet_lib.evalcache`; a notebook that never recorded one, e.g. because it
    evaluates nothing, has its ``cached`` run there), minutes, GB, the host's steal time in percent
    and ``*_tflops``, the host speed gauge recorded with the run
    (:func:`host_speed_tflops`; ``None`` for a row recorded without them); a
    notebook that owns no cache (``none``) fills every kind; a kind never recorded is ``None``.
    ``last``: the cache state, time and details of its latest run of any kind. The total sums each
    column over the notebooks that have it (``*_count`` says how many); its steal is the largest,
    and its gauge the smallest (the slowest host), of the runs it adds up.
    """
    by_nb = {}
    for r in run_costs:
        by_nb.setdefault(r["notebook"], []).append(r)
    names = sorted(by_nb) if order is None else [n for n in order if n in by_nb]
    out = []
    for n in names:
        rows = by_nb[n]
        row = {"notebook": n, "profile": rows[0]["profile"]}
        for kind in COST_KINDS:
            r = kind_row(rows, kind)
            row[kind + "_min"] = float(r["wall_s"]) / 60.0 if r else None
            row[kind + "_gb"] = max(float(r["peak_rss_mb"]), float(r["peak_child_rss_mb"])) / 1024.0 if r else None
            row[kind + "_steal"] = float(r["steal_pct"]) if r and r.get("steal_pct") not in (None, "") else None
            row[kind + "_tflops"] = float(r["host_tflops"]) if r and r.get("host_tflops") not in (None, "") else None
        latest = max(rows, key=lambda r: r["finished_utc"])
        row["last"] = f"{latest.get('caches', 'unrecorded')}, {latest['finished_utc']}" + \
            (f": {latest['details']}" if latest.get("details") else "")
        out.append(row)
    if out:
        total = {"notebook": "total", "profile": out[0]["profile"], "last": ""}
        for kind in COST_KINDS:
            have = [r for r in out if r[kind + "_min"] is not None]
            total[kind + "_count"] = len(have)
            total[kind + "_min"] = sum(r[kind + "_min"] for r in have) if have else None
            total[kind + "_gb"] = max(r[kind + "_gb"] for r in have) if have else None
            steals = [r[kind + "_steal"] for r in have if r[kind + "_steal"] is not None]
            total[kind + "_steal"] = max(steals) if steals else None
            gauges = [r[kind + "_tflops"] for r in have if r[kind + "_tflops"] is not None]
            total[kind + "_tflops"] = min(gauges) if gauges else None
        total["last"] = (f"from empty: {total['empty_count']} of {len(out)} notebooks recorded; "
                         f"checkpoints cached: {total['cached_count']} of {len(out)}; "
                         f"evaluations cached too: {total['results_count']} of {len(out)}")
        out.append(total)
    return out


def costs_table(run_costs: list[dict], profile: str, order=None, out_dir=None, name: str = "results_costs") -> str:
    """:func:`cost_rows` of ``profile`` as Markdown (files in ``out_dir`` when given)."""
    rows = cost_rows([r for r in run_costs if r["profile"] == profile], order)
    cols = ["notebook"] + [f"{k}_{c}" for k in COST_KINDS for c in ("min", "gb", "steal", "tflops")] + ["last"]
    host = ["host steal (%)", "host speed (TFLOP/s)"]
    heads = ["notebook", "from empty caches (min)", "peak (GB)", *host, "checkpoints cached (min)",
             "peak (GB)", *host, "evaluations cached too (min)", "peak (GB)", *host,
             "latest run: caches, finished (UTC), what ran"]
    digits = {c: (0 if c.endswith("_steal") else 2 if c.endswith("_tflops") else 1) for c in cols}
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=digits)
    return markdown_table(rows, cols, heads, digits=digits)
