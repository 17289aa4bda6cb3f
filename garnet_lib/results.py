"""Notebook 07: the paper's claims checked on the tables the other notebooks wrote.

Every table a notebook writes is a CSV under ``figures/`` (:mod:`garnet_lib.reports`), with our
numbers, their 95% bootstrap intervals over test scenes (columns ``<x>_lo``/``<x>_hi``) and the
paper's numbers. This module reads those files back (:func:`load_tables`) and checks each claim of
the paper's text (:data:`CLAIMS`) on them (:func:`check_claims`): nothing is typed by hand, so a
rerun of any notebook changes the verdicts with the numbers.

Verdicts, on the intervals of the rows compared:

- ``holds``: every comparison the claim makes goes its way with non-overlapping 95% intervals (a
  conservative test: the paired differences of the notebooks' own claims tables, e.g.
  ``table1_claims.md``, resolve smaller gaps);
- ``reversed``: every comparison goes the other way, intervals apart;
- ``not resolved``: every interval overlaps (the means' direction is in the evidence column);
- ``partly: k of n hold, ...``: the comparisons disagree (the evidence column says which is which);
- ``not run``: a table the claim needs is missing (its notebook has not been executed).

A comparison is a pair ``(a, b)`` of ``(mean, lo, hi)`` read from a table, claimed ``a > b``. Table 3
has no intervals over scenes in its own CSV (the active policy's spread is over seeds); its claims
are read from notebook 05's paired verdicts, ``table3_claims.csv``.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

#: The tables the claims read, by file stem under ``figures/``, and the notebook that writes each.
TABLE_SOURCES = {"table1": "03_recurrent_training", "table2": "07_room_scenes",
                 "table3": "05_policy_learning", "table3_claims": "05_policy_learning",
                 "table4": "04_segmentation_clustering",
                 "table5": "06_noise_ablations"}
#: A gap the claims call "wide" (IoU units).
WIDE_MARGIN = 0.10


class MissingTable(LookupError):
    """A claim needs a table (or a row) that no notebook has written."""


def _num(x):
    if x is None or x == "":
        return math.nan
    try:
        return float(x)
    except ValueError:
        return x


def load_tables(folder) -> dict:
    """``{stem: [row dicts]}`` of every ``table*.csv`` in ``folder`` (numbers as floats, empty as NaN)."""
    out = {}
    for path in sorted(Path(folder).glob("table*.csv")):
        with open(path, newline="") as f:
            out[path.stem] = [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return out


def _row(tables: dict, table: str, **match) -> dict:
    if table not in tables:
        raise MissingTable(f"{table}.csv (written by {TABLE_SOURCES.get(table, '?')})")
    for r in tables[table]:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    raise MissingTable(f"no row {match} in {table}.csv")


def _value(row: dict, col: str) -> tuple[float, float, float]:
    """``(mean, lo, hi)`` of column ``col`` of a row (lo = hi = mean when it has no interval)."""
    m = float(row[col])
    lo, hi = row.get(col + "_lo", math.nan), row.get(col + "_hi", math.nan)
    lo = m if not isinstance(lo, float) or math.isnan(lo) else float(lo)
    hi = m if not isinstance(hi, float) or math.isnan(hi) else float(hi)
    return m, lo, hi


def compare(a: tuple, b: tuple) -> str:
    """``holds`` if ``a``'s interval is above ``b``'s, ``reversed`` if below, else ``overlap``."""
    if a[1] > b[2]:
        return "holds"
    if a[2] < b[1]:
        return "reversed"
    return "overlap"


def verdict(outcomes: list[str]) -> str:
    """Combine the outcomes of a claim's comparisons (see the module docstring)."""
    kinds = set(outcomes)
    if kinds == {"holds"}:
        return "holds"
    if kinds == {"reversed"}:
        return "reversed"
    if kinds == {"overlap"}:
        return "not resolved"
    n = len(outcomes)
    parts = [f"{outcomes.count(k)} of {n} {word}" for k, word in
             (("holds", "hold"), ("reversed", "reversed"), ("overlap", "not resolved")) if k in kinds]
    return "partly: " + ", ".join(parts)


@dataclass(frozen=True)
class Claim:
    """A claim of the paper's text and how to check it: ``pairs(tables) -> [(label, a, b)]``, each
    ``a``/``b`` a ``(mean, lo, hi)`` claimed ``a > b``; ``margin``: the least gap ``a - b`` the claim
    asks for (e.g. "by a wide margin"), checked on the means."""

    text: str
    tables: tuple
    pairs: Callable
    margin: float = 0.0


def _t1(tables, method, env, view):
    return _value(_row(tables, "table1", method=method, source="ours"), f"{env}_view_{view}")


def _pairs_lstm(tables):
    return [(f"view {v}", _t1(tables, "ours+gt depth", "multi", v), _t1(tables, "1D-LSTM", "multi", v))
            for v in range(1, 5)]


def _pairs_lsm_first(tables):
    out = [("view 1: LSM over ours", _t1(tables, "LSM", "single", 1), _t1(tables, "ours+gt depth", "single", 1))]
    out += [(f"view {v}: ours over LSM", _t1(tables, "ours+gt depth", "single", v), _t1(tables, "LSM", "single", v))
            for v in range(2, 5)]
    return out


def _pairs_grows(tables):
    out = []
    for env in ("single", "multi"):
        for v in range(1, 4):
            out.append((f"{env}: view {v + 1} over {v}", _t1(tables, "ours+gt depth", env, v + 1),
                        _t1(tables, "ours+gt depth", env, v)))
    return out


def _pairs_learnt(tables):
    out = [(f"view {v}: gt over learnt depth", _t1(tables, "ours+gt depth", "multi", v),
            _t1(tables, "ours+learnt depth", "multi", v)) for v in range(1, 5)]
    out += [(f"view {v}: learnt depth over LSM", _t1(tables, "ours+learnt depth", "multi", v),
             _t1(tables, "LSM", "multi", v)) for v in range(1, 5)]
    return out


def _t4(tables, metric_prefix, view):
    for r in tables.get("table4", []):
        if r["source"] == "ours" and str(r["metric"]).startswith(metric_prefix):
            return _value(r, f"view_{view}")
    raise MissingTable(f"no row {metric_prefix!r} in table4.csv (written by {TABLE_SOURCES['table4']})")


def _pairs_seg(tables):
    if "table4" not in tables:
        raise MissingTable(f"table4.csv (written by {TABLE_SOURCES['table4']})")
    out = [("segmentation IoU, view 4 over view 1", _t4(tables, "3D segmentation IoU, k known", 4),
            _t4(tables, "3D segmentation IoU, k known", 1)),
           ("classification, view 4 over view 1", _t4(tables, "classification accuracy, k known", 4),
            _t4(tables, "classification accuracy, k known", 1)),
           ("classification, view 4 over the majority class", _t4(tables, "classification accuracy, k known", 4),
            _t4(tables, "majority-class accuracy", 4))]
    return out


def _t5(tables, test, col):
    r = _row(tables, "table5", test=test)
    return _value(r, col)


def _pairs_noise(tables):
    exact, ind, acc = "groundtruth egomotion", "independent egomotion noise", "accumulating egomotion noise"
    out = [(f"trained without noise: exact over {k.split()[0]}", _t5(tables, exact, "grnn"), _t5(tables, k, "grnn"))
           for k in (ind, acc)]
    out += [(f"{k.split()[0]} noise: trained with over without", _t5(tables, k, "grnn_noise"), _t5(tables, k, "grnn"))
            for k in (ind, acc)]
    return out


def _pairs_table3(tables):
    """Table 3's claims as notebook 05 checked them (``table3_claims.csv``: per setting and claim, the
    paired IoU difference with its 95% interval over test scenes and its verdict). Returns
    ``(label, outcome, gap)`` triples: the outcome is that verdict (``not resolved`` as ``overlap``)."""
    if "table3_claims" not in tables:
        raise MissingTable(f"table3_claims.csv (written by {TABLE_SOURCES['table3']})")
    wanted = ("active > random", "active > oneway", "active < oracle (exhaustive)",
              "active below 1-step greedy at view 2", "active above 1-step greedy by the last view")
    out = []
    for r in tables["table3_claims"]:
        if r["claim"] not in wanted:
            continue
        gap = float(str(r["here"]).split()[0])
        outcome = {"holds": "holds", "reversed": "reversed"}.get(r["verdict"], "overlap")
        out.append((f"{r['setting']}: {r['claim']} (view {int(r['view'])})", outcome, gap))
    missing = set(wanted) - {r["claim"] for r in tables["table3_claims"]}
    if missing:
        raise MissingTable(f"claims {sorted(missing)} in table3_claims.csv")
    return out


def _pairs_rooms(tables):
    if "table2" not in tables:
        raise MissingTable(f"table2.csv (written by {TABLE_SOURCES['table2']})")
    return [(f"view {v}", _value(_row(tables, "table2", method="ours", source="ours"), f"view_{v}"),
             _value(_row(tables, "table2", method="1D-LSTM", source="ours"), f"view_{v}")) for v in range(1, 5)]


#: The paper's claims, as issue 15 lists them, each checked on the tables.
CLAIMS = [
    Claim("ours beats the 1D-LSTM by a wide margin on two-object scenes at every view", ("table1",), _pairs_lstm,
          WIDE_MARGIN),
    Claim("LSM is better on the first view of single objects, ours from the second view on", ("table1",),
          _pairs_lsm_first),
    Claim("our IoU grows with every view", ("table1",), _pairs_grows),
    Claim("learned depth is slightly below true depth and still above LSM on two-object scenes", ("table1",),
          _pairs_learnt),
    Claim("the active policy beats random and oneway, stays below the oracle, and overtakes 1-step greedy "
          "by the fourth view", ("table3_claims",), _pairs_table3),
    Claim("segmentation IoU and classification accuracy grow with views; classification is far above the "
          "majority class", ("table4",), _pairs_seg),
    Claim("egomotion noise degrades IoU, and training with noise recovers part of it", ("table5",), _pairs_noise),
    Claim("ours beats the 1D-LSTM on the room sub-scenes", ("table2",), _pairs_rooms),
]


def check_claims(tables: dict, claims=None) -> list[dict]:
    """One row per claim: ``claim``, ``table``, ``evidence`` (each comparison: the gap of the means
    and its outcome), ``verdict`` (see the module docstring). A claim with a ``margin`` holds only if
    every gap is at least the margin too (else ``holds, but narrowly`` when the intervals agree)."""
    rows = []
    for c in claims or CLAIMS:
        try:
            pairs = c.pairs(tables)
        except MissingTable as e:
            rows.append({"claim": c.text, "table": ", ".join(c.tables), "evidence": f"missing: {e}",
                         "verdict": "not run"})
            continue
        outcomes, evidence, gaps = [], [], []
        for label, a, b in pairs:
            # (label, a, b): compare the intervals; (label, outcome, gap): a notebook's paired verdict
            o, gap = (a, float(b)) if isinstance(a, str) else (compare(a, b), a[0] - b[0])
            outcomes.append(o)
            gaps.append(gap)
            evidence.append(f"{label}: {gap:+.2f} ({'intervals overlap' if o == 'overlap' else o})")
        v = verdict(outcomes)
        if v == "holds" and c.margin and min(gaps) < c.margin:
            v = f"holds, but not by {c.margin:.2f} everywhere"
        rows.append({"claim": c.text, "table": ", ".join(c.tables), "evidence": "; ".join(evidence), "verdict": v})
    return rows


#: The kinds of run :func:`cost_rows` sets side by side (``garnet_lib.reports.CACHE_STATES``).
COST_KINDS = ("empty", "cached", "results")


def cost_rows(run_costs: list[dict], order=None) -> list[dict]:
    """One row per notebook of one profile's ``run_costs.csv`` rows
    (``garnet_lib.reports.read_run_costs``), in notebook order, and a total row.

    Columns: ``empty_min``/``empty_gb``/``empty_steal`` (its last run from empty caches),
    ``cached_min``/``cached_gb``/``cached_steal`` (its last run with every checkpoint and data set
    reused, evaluations computed), ``results_min``/... (its last run that reused its evaluation
    results too, :mod:`garnet_lib.evalcache`; a notebook that never recorded one, e.g. because it
    evaluates nothing, has its ``cached`` run there), minutes, GB, the host's steal time in percent
    and ``*_tflops``, the host speed gauge recorded with the run
    (:func:`garnet_lib.reports.host_speed_tflops`; ``None`` for a row recorded without them); a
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
            hit = [r for r in rows if r.get("caches") in (kind, "none")]
            if kind == "results" and not hit:
                hit = [r for r in rows if r.get("caches") == "cached"]
            r = max(hit, key=lambda r: r["finished_utc"]) if hit else None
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


def claims_table(tables: dict, out_dir=None, name: str = "results_claims") -> str:
    """:func:`check_claims` as Markdown (and ``<name>.csv``/``.md`` in ``out_dir`` when given)."""
    from .reports import markdown_table, write_table

    rows = check_claims(tables)
    cols = ["claim", "table", "verdict", "evidence"]
    heads = ["the paper's claim", "table", "here", "evidence: gap of the means (our 95% intervals)"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def costs_table(run_costs: list[dict], profile: str, order=None, out_dir=None, name: str = "results_costs") -> str:
    """:func:`cost_rows` of ``profile`` as Markdown (files in ``out_dir`` when given)."""
    from .reports import markdown_table, write_table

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
