"""The paper's claims: each defined once (:data:`CLAIMS`), decided by one rule, read back by notebook 08.

A :class:`Claim` is a sentence of the paper's text, the table whose numbers it is about, the
comparisons it makes and the margin it asks for. A :class:`Comparison` says "term ``a`` is larger
than term ``b``"; a :class:`Term` names one per-sequence series (a model, a metric, a constant
floor) of one setting (an environment, a test condition) after one view.

**The rule** (:func:`decide`). For each comparison, the difference ``a - b`` is taken per test
sequence (both terms must have been scored on the same sequences: the paired design), and its
mean gets a 95% bootstrap interval over test scenes (:func:`garnet_lib.metrics.bootstrap_ci`,
scenes drawn with replacement, all of a scene's sequences together). The verdict is
:func:`garnet_lib.metrics.verdict` of that interval: ``holds`` above 0, ``reversed`` below 0,
``not resolved`` when it contains 0. A claim with a ``margin`` (e.g. "by a wide margin") holds
only where the interval lies above the margin; above 0 but not above it reads
``holds, not by <margin>``.

**Where claims are decided.** The notebook that writes a table decides that table's claims from
its per-sequence results (:func:`claims_table`: ``<table>_claims.csv`` and ``.md`` under the
figures folder, one CSV row per comparison). Notebook 08 reads those files (:func:`read_claims`)
and summarises each claim (:func:`summary_table`): it never decides a claim again, so one claim
has one verdict wherever it is shown.

The series a notebook hands to :func:`decide` are ``{setting: {series key: Series}}``; the keys
the claims use are the model names of :data:`garnet_lib.tables.METHOD_LABELS` (tables 1-3, 5),
the result keys of :data:`garnet_lib.tables.TABLE4_ROWS` and ``majority`` (table 4).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .metrics import bootstrap_ci, verdict
from . import tables
from .tables import markdown_table, write_table
from .utils import atomic_path

#: The tables claims are about, and the notebook that writes (and decides) each.
TABLE_SOURCES = {"table1": "03_recurrent_training", "table2": "07_room_scenes", "table3": "05_policy_learning",
                 "table4": "04_segmentation_clustering", "table5": "06_noise_ablations"}
#: A gap the paper calls "wide" (IoU units).
WIDE_MARGIN = 0.10
#: The columns of every ``<table>_claims.csv``.
CLAIM_COLUMNS = ["key", "claim", "setting", "comparison", "view", "paper", "mean", "lo", "hi", "verdict", "note"]


@dataclass(frozen=True)
class Series:
    """Per-sequence values of one series: ``values`` ``(N, T)`` (e.g. IoU after each of ``T``
    views), ``scene`` ``(N,)`` each sequence's test scene, ``item`` ``(N,)`` each sequence's id
    (``None`` when the source has none; then pairing is checked on ``scene`` alone), ``runs``
    ``(N,)`` the training run (seed) of each row, or ``None``: given, the intervals resample the runs
    as well as the scenes (:func:`garnet_lib.metrics.bootstrap_ci`)."""

    values: np.ndarray
    scene: np.ndarray
    item: np.ndarray | None = None
    runs: np.ndarray | None = None

    @classmethod
    def of(cls, result: dict, key: str = "iou") -> "Series":
        """From an evaluation result dict (``{key: (N, T), "scene": (N,), "item": (N,)}``)."""
        item = result.get("item")
        return cls(np.asarray(result[key], dtype=np.float64), np.asarray(result["scene"]),
                   None if item is None else np.asarray(item))

    @classmethod
    def constant(cls, value: float, like: "Series") -> "Series":
        """A floor (e.g. the majority-class accuracy) as a series on ``like``'s sequences."""
        return cls(np.full_like(like.values, float(value)), like.scene, like.item, like.runs)


@dataclass(frozen=True)
class Term:
    """One side of a comparison: series ``series`` after view ``view`` (1-based; ``-1``: the last
    view) of ``setting`` (``None``: the comparison's own setting)."""

    series: str
    view: int
    setting: str | None = None


@dataclass(frozen=True)
class Comparison:
    """``a > b`` in ``setting``."""

    setting: str
    a: Term
    b: Term


@dataclass(frozen=True)
class Claim:
    """A claim of the paper's text: ``key`` (a short id), ``text``, the ``table`` it is about (a key
    of :data:`TABLE_SOURCES`), its ``comparisons`` and the ``margin`` each difference must clear."""

    key: str
    text: str
    table: str
    comparisons: tuple
    margin: float = 0.0


def per_view(setting: str, a: str, b: str, views) -> tuple:
    """``a > b`` after each of ``views``, in ``setting``."""
    return tuple(Comparison(setting, Term(a, v), Term(b, v)) for v in views)


def growth(setting: str, series: str, steps) -> tuple:
    """``series`` after view ``w`` above itself after view ``v``, for each ``(v, w)`` of ``steps``."""
    return tuple(Comparison(setting, Term(series, w), Term(series, v)) for v, w in steps)


_ENVS = ("single", "multi")
_EXACT, _INDEPENDENT, _ACCUMULATING = ("groundtruth egomotion", "independent egomotion noise",
                                       "accumulating egomotion noise")

#: Every claim of the paper's text the workbook checks, in the paper's order of tables.
CLAIMS = (
    Claim("lsm_first_view", "LSM outperforms ours on the first input view", "table1",
          per_view("single", "lsm", "grnn", (1,)) + per_view("multi", "lsm", "grnn", (1,))),
    Claim("ours_after_more_views", "after more views, ours outperforms all alternatives", "table1",
          sum((per_view(env, "grnn", b, (2, 3, 4)) for env in _ENVS for b in ("lstm", "lsm", "lsm_depth")), ())),
    Claim("lstm_wide_margin", "ours beats the 1D-LSTM by a wide margin on two-object scenes at every view", "table1",
          per_view("multi", "grnn", "lstm", (1, 2, 3, 4)), WIDE_MARGIN),
    Claim("grows_with_views", "our IoU grows with every view", "table1",
          sum((growth(env, "grnn", ((1, 2), (2, 3), (3, 4))) for env in _ENVS), ())),
    Claim("learnt_depth_above_lsm", "the proposed architecture (with learnt depth) outperforms LSM", "table1",
          per_view("multi", "grnn_learnt_depth", "lsm", (1, 2, 3, 4))),
    Claim("learnt_below_true_depth", "learnt depth gives lower IoU than true depth at each view", "table1",
          per_view("multi", "grnn", "grnn_learnt_depth", (1, 2, 3, 4))),
    Claim("depth_helps_lsm", "depth input always helps (LSM + depth above LSM)", "table1",
          sum((per_view(env, "lsm_depth", "lsm", (1, 2, 3, 4)) for env in _ENVS), ())),
    Claim("rooms_lstm", "ours beats the 1D-LSTM on the room sub-scenes", "table2",
          per_view("rooms", "grnn", "lstm", (1, 2, 3, 4))),
    Claim("active_random", "active > random", "table3",
          tuple(Comparison(env, Term("active", -1), Term("random", -1)) for env in _ENVS)),
    Claim("active_oneway", "active > oneway", "table3",
          tuple(Comparison(env, Term("active", -1), Term("oneway", -1)) for env in _ENVS)),
    Claim("active_oracle", "active < oracle (exhaustive)", "table3",
          tuple(Comparison(env, Term("oracle", -1), Term("active", -1)) for env in _ENVS)),
    Claim("active_oracle_100", "active < oracle (100 walks)", "table3",
          tuple(Comparison(env, Term("oracle-100", -1), Term("active", -1)) for env in _ENVS)),
    Claim("greedy_view_2", "active below 1-step greedy at view 2", "table3",
          tuple(Comparison(env, Term("greedy", 2), Term("active", 2)) for env in _ENVS)),
    Claim("active_over_greedy", "active above 1-step greedy by the last view", "table3",
          tuple(Comparison(env, Term("active", -1), Term("greedy", -1)) for env in _ENVS)),
    Claim("occupancy_grows", "occupancy IoU increases with more views", "table4",
          (Comparison("multi", Term("occupancy_iou", -1), Term("occupancy_iou", 1)),)),
    Claim("segmentation_grows", "segmentation IoU increases with more views", "table4",
          (Comparison("multi", Term("seg_iou_known", -1), Term("seg_iou_known", 1)),)),
    Claim("classification_grows", "classification accuracy increases with more views", "table4",
          (Comparison("multi", Term("accuracy_known", -1), Term("accuracy_known", 1)),)),
    Claim("above_majority", "classification is far above always guessing the commonest category", "table4",
          (Comparison("multi", Term("accuracy_known", -1), Term("majority", -1)),)),
    Claim("noise_degrades", "noise degrades IoU (trained without noise)", "table5",
          tuple(Comparison(k, Term("grnn", -1, _EXACT), Term("grnn", -1)) for k in (_INDEPENDENT, _ACCUMULATING))),
    Claim("noise_graceful", "... gracefully: the noisy later views still add (trained without noise)", "table5",
          tuple(Comparison(k, Term("grnn", -1), Term("grnn", 1)) for k in (_INDEPENDENT, _ACCUMULATING))),
    Claim("noise_training", "training with noise makes it more resistant", "table5",
          tuple(Comparison(k, Term("grnn_noise", -1), Term("grnn", -1)) for k in (_INDEPENDENT, _ACCUMULATING))),
)


def claims_of(table: str) -> tuple:
    """The claims about ``table`` (a key of :data:`TABLE_SOURCES`)."""
    if table not in TABLE_SOURCES:
        raise ValueError(f"unknown table {table!r}; expected one of {sorted(TABLE_SOURCES)}")
    return tuple(c for c in CLAIMS if c.table == table)


def rule(lo: float, hi: float, margin: float = 0.0) -> str:
    """The verdict of a claimed difference from its interval ``[lo, hi]`` and the claim's margin."""
    v = verdict(lo, hi)
    if v == "holds" and margin and lo <= margin:
        return f"holds, not by {margin:.2f}"
    return v


def column_at(s: Series, view: int) -> np.ndarray:
    """``(N,)`` the values of ``s`` after ``view`` (1-based; ``-1``: the last)."""
    T = s.values.shape[1]
    t = T - 1 if view == -1 else view - 1
    if not 0 <= t < T:
        raise ValueError(f"view {view} of a series with {T} views")
    return s.values[:, t]


def _view_label(term: Term, s: Series) -> int:
    return s.values.shape[1] if term.view == -1 else term.view


def _paper_value(paper: dict | None, setting: str, key: str, view: int) -> float:
    v = (paper or {}).get(setting, {}).get(key)
    if v is None:
        return math.nan
    if isinstance(v, dict):
        return float(v.get(view, math.nan))
    v = np.asarray(v, dtype=np.float64)
    return float(v[view - 1]) if 1 <= view <= len(v) else math.nan


def decide(claim: Claim, series: dict, labels: dict | None = None, paper: dict | None = None,
           note: Callable | None = None) -> list[dict]:
    """Decide ``claim`` on ``series`` (``{setting: {key: Series}}``): one row per comparison whose
    two series are present (the others are skipped), with the columns of :data:`CLAIM_COLUMNS`.

    ``labels``: a display name per series key; ``paper``: the paper's numbers ``{setting: {key:
    per-view values (view 1 first) or {view: value}}}``, giving the paper's difference beside ours
    (NaN where it has no number for a term);
    ``note(claim, comparison) -> str`` an extra remark (e.g. how many seeds agree). Raises
    ``ValueError`` when two series of a comparison were not scored on the same sequences.
    """
    labels = labels or {}
    rows = []
    for c in claim.comparisons:
        sa, sb = (series.get(t.setting or c.setting, {}).get(t.series) for t in (c.a, c.b))
        if sa is None or sb is None:
            continue
        if not np.array_equal(sa.scene, sb.scene) or (
                sa.item is not None and sb.item is not None and not np.array_equal(sa.item, sb.item)):
            raise ValueError(f"{claim.key}: {c.a} and {c.b} were not scored on the same test sequences")
        if (sa.runs is None) != (sb.runs is None) or (sa.runs is not None and not np.array_equal(sa.runs, sb.runs)):
            raise ValueError(f"{claim.key}: {c.a} and {c.b} do not carry the same training runs")
        va, vb = _view_label(c.a, sa), _view_label(c.b, sb)
        diff = column_at(sa, c.a.view) - column_at(sb, c.b.view)
        ci = bootstrap_ci(diff, sa.scene, runs=sa.runs)
        name = (lambda t: labels.get(t.series, t.series))
        set_a, set_b = c.a.setting or c.setting, c.b.setting or c.setting
        view = str(va) if va == vb else f"{va} vs {vb}"
        if c.a.series == c.b.series and set_a == set_b:
            comparison = f"{name(c.a)}: view {va} − view {vb}"
        elif c.a.series == c.b.series and va == vb:
            comparison = f"{name(c.a)}: {set_a} − {set_b}"
        elif va == vb:
            comparison = f"{name(c.a)} − {name(c.b)}"
        else:
            comparison = f"{name(c.a)} view {va} − {name(c.b)} view {vb}"
        p = _paper_value(paper, set_a, c.a.series, va) - _paper_value(paper, set_b, c.b.series, vb)
        rows.append({"key": claim.key, "claim": claim.text, "setting": c.setting, "comparison": comparison,
                     "view": view, "paper": p, "mean": ci["mean"], "lo": ci["lo"], "hi": ci["hi"],
                     "verdict": rule(ci["lo"], ci["hi"], claim.margin),
                     "note": note(claim, c) if note is not None else ""})
    return rows


def _signed(x: float, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:+.{digits}f}"


def claims_markdown(rows: list[dict], digits: int = 2) -> str:
    """A claims table as Markdown: one line per claim, setting and comparison, its views joined."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["claim"], r["setting"], r["comparison"]), []).append(r)
    shown = []
    for (claim, setting, comparison), rs in groups.items():
        many = len(rs) > 1
        pre = (lambda r: f"{r['view']}: " if many else "")
        verdicts = list(dict.fromkeys(r["verdict"] for r in rs))
        summary = verdicts[0] if len(verdicts) == 1 else "; ".join(
            f"{v} at view {', '.join(r['view'] for r in rs if r['verdict'] == v)}" for v in verdicts)
        papers = [f"{pre(r)}{_signed(r['paper'], digits)}" for r in rs if not math.isnan(float(r["paper"]))]
        shown.append({"claim": claim, "setting": setting, "comparison": comparison, "paper": "; ".join(papers) or "-",
                      "here": "; ".join(f"{pre(r)}{_signed(r['mean'], digits)} [{_signed(r['lo'], digits)}, "
                                        f"{_signed(r['hi'], digits)}]" for r in rs),
                      "note": "; ".join(dict.fromkeys(r["note"] for r in rs if r["note"])), "verdict": summary})
    cols = ["claim", "setting", "comparison", "paper", "here", "note", "verdict"]
    heads = ["claim (the paper's text)", "setting", "difference", "paper", "here [95% interval over scenes]", "",
             "here"]
    return markdown_table(shown, cols, heads)


def claims_table(table: str, series: dict, out_dir=None, labels: dict | None = None, paper: dict | None = None,
                 note: Callable | None = None, digits: int = 2) -> str:
    """Decide every claim about ``table`` (:func:`decide`) and return the Markdown; with ``out_dir``
    also write ``<table>_claims.csv`` (one row per comparison, full precision) and ``.md``."""
    rows = [r for c in claims_of(table) for r in decide(c, series, labels, paper, note)]
    md = claims_markdown(rows, digits)
    if out_dir is not None:
        _, md_path = write_table(rows, CLAIM_COLUMNS, out_dir, f"{table}_claims")
        with atomic_path(md_path, suffix=".md") as tmp:
            tmp.write_text(md)
    return md


def read_claims(folder) -> dict:
    """``{table: [row dicts]}`` of every ``<table>_claims.csv`` in ``folder`` (numbers as floats);
    ``None`` for a file without the columns of :data:`CLAIM_COLUMNS` (an older workbook's)."""
    out = {}
    for table in TABLE_SOURCES:
        path = Path(folder) / f"{table}_claims.csv"
        if not path.exists():
            continue
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
        if set(CLAIM_COLUMNS) - set(reader.fieldnames or ()):
            out[table] = None  # written by an older workbook, without the columns of CLAIM_COLUMNS
            continue
        for r in rows:
            for k in ("paper", "mean", "lo", "hi"):
                r[k] = float(r[k]) if r[k] != "" else math.nan
        out[table] = rows
    return out


def combine(verdicts: list[str]) -> str:
    """One verdict of a claim from its comparisons' verdicts: the common one when all agree, else
    ``partly: k of n hold, ...``."""
    kinds = list(dict.fromkeys(verdicts))
    if len(kinds) == 1:
        return kinds[0]
    n = len(verdicts)
    return "partly: " + ", ".join(f"{verdicts.count(k)} of {n} {k}" for k in kinds)


def summary_rows(recorded: dict, claims=CLAIMS) -> list[dict]:
    """One row per claim of ``claims`` from the recorded rows (:func:`read_claims`): ``claim``,
    ``table``, ``verdict`` (:func:`combine` of the recorded verdicts, ``not run`` when its table's
    claims were not written) and ``evidence`` (each comparison's mean difference and verdict)."""
    out = []
    for c in claims:
        rows = [r for r in recorded.get(c.table) or [] if r["key"] == c.key]
        if not rows:
            why = (f"missing: {c.table}_claims.csv (written by {TABLE_SOURCES[c.table]})" if c.table not in recorded
                   else f"{c.table}_claims.csv is an older workbook's: rerun {TABLE_SOURCES[c.table]}"
                   if recorded[c.table] is None else "no comparison of it was recorded")
            out.append({"claim": c.text, "table": c.table, "verdict": "not run", "evidence": why})
            continue
        ev = "; ".join(f"{r['setting']}, {r['comparison']}" + (f" (view {r['view']})" if "view" not in r["comparison"]
                                                                else "")
                       + f": {_signed(r['mean'], 2)} ({r['verdict']})" for r in rows)
        out.append({"claim": c.text, "table": c.table, "verdict": combine([r["verdict"] for r in rows]),
                    "evidence": ev})
    return out


def summary_table(folder, out_dir=None, name: str = "results_claims") -> str:
    """Every claim's verdict as its notebook recorded it (Markdown; files if ``out_dir``)."""
    rows = summary_rows(read_claims(folder))
    cols = ["claim", "table", "verdict", "evidence"]
    heads = ["the paper's claim", "table", "here", "evidence: mean paired difference (verdict)"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


# ---------------------------------------------------------------------------------------------
# The paper's eight claims before and after a round of changes
# ---------------------------------------------------------------------------------------------

#: The paper's eight claims as the workbook's summary has always named them (C1 to C8): ``(id, text,
#: keys of CLAIMS that decide it)``. The texts are those of the summary table the earlier runs wrote
#: (``results_claims.csv``), so that a run's summary can be set beside an older one's.
CLAIM_GROUPS = (
    ("C1", "ours beats the 1D-LSTM by a wide margin on two-object scenes at every view", ("lstm_wide_margin",)),
    ("C2", "LSM is better on the first view of single objects, ours from the second view on",
     ("lsm_first_view", "ours_after_more_views")),
    ("C3", "our IoU grows with every view", ("grows_with_views",)),
    ("C4", "learned depth is slightly below true depth and still above LSM on two-object scenes",
     ("learnt_below_true_depth", "learnt_depth_above_lsm", "depth_helps_lsm")),
    ("C5", "the active policy beats random and oneway, stays below the oracle, and overtakes 1-step greedy by the "
           "fourth view", ("active_random", "active_oneway", "active_oracle", "active_oracle_100", "greedy_view_2",
                           "active_over_greedy")),
    ("C6", "segmentation IoU and classification accuracy grow with views; classification is far above the majority "
           "class", ("occupancy_grows", "segmentation_grows", "classification_grows", "above_majority")),
    ("C7", "egomotion noise degrades IoU, and training with noise recovers part of it",
     ("noise_degrades", "noise_graceful", "noise_training")),
    ("C8", "ours beats the 1D-LSTM on the room sub-scenes", ("rooms_lstm",)),
)
#: Where the summary of an earlier run is kept (a copy of the ``results_claims.csv`` that run
#: wrote, with a ``commit`` column: the commit its notebooks were executed at).
BEFORE_CSV = "before/results_claims.csv"


def _check_groups(claims=CLAIMS) -> None:
    keys = [k for _, _, ks in CLAIM_GROUPS for k in ks]
    known = {c.key for c in claims}
    if sorted(keys) != sorted(known) or len(set(keys)) != len(keys):
        raise ValueError(f"CLAIM_GROUPS must hold every claim of CLAIMS once: missing "
                         f"{sorted(known - set(keys))}, unknown or repeated {sorted(k for k in keys if k not in known or keys.count(k) > 1)}")


def read_before(path) -> dict:
    """``{claim text: {"verdict", "evidence", "commit"}}`` of an earlier run's summary (:data:`BEFORE_CSV`)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = {"claim", "verdict", "evidence", "commit"} - set(rows[0] if rows else ())
    if missing:
        raise ValueError(f"{path}: an earlier run's summary needs the columns claim, verdict, evidence and commit; "
                         f"missing {sorted(missing)}")
    return {r["claim"]: {k: r[k] for k in ("verdict", "evidence", "commit")} for r in rows}


def change_rows(recorded: dict, before: dict | None, claims=CLAIMS) -> list[dict]:
    """One row per claim of :data:`CLAIM_GROUPS`: ``id``, ``claim``, ``paper`` (the paper's
    differences, each comparison at its view), ``before`` (the earlier run's verdict, ``before``:
    :func:`read_before`'s, or None), ``after`` (:func:`combine` of this run's recorded verdicts,
    :func:`read_claims`' ``recorded``), ``evidence`` (this run's mean differences with their 95%
    intervals and verdicts, each beside the paper's), ``before_evidence``."""
    _check_groups(claims)
    by_key = {c.key: c for c in claims}
    out = []
    for gid, text, keys in CLAIM_GROUPS:
        rows = [r for k in keys for r in (recorded.get(by_key[k].table) or []) if r["key"] == k]
        paper = "; ".join(f"{r['setting']}, {r['comparison']} (view {r['view']}): {_signed(r['paper'], 2)}"
                          for r in rows if not math.isnan(r["paper"]))
        ev = "; ".join(f"{r['setting']}, {r['comparison']} (view {r['view']}): {_signed(r['mean'], 2)} "
                       f"[{_signed(r['lo'], 2)}, {_signed(r['hi'], 2)}] {r['verdict']}" for r in rows)
        b = (before or {}).get(text)
        out.append({"id": gid, "claim": text, "paper": paper or "-",
                    "before": b["verdict"] if b else "-", "after": combine([r["verdict"] for r in rows]) if rows
                    else "not run", "evidence": ev or "-", "before_evidence": b["evidence"] if b else "-",
                    "before_commit": b["commit"] if b else "-"})
    return out


def change_table(folder, before_path=None, out_dir=None, name: str = "results_changes") -> str:
    """The paper's eight claims (:data:`CLAIM_GROUPS`), this run's verdicts (the claims files of
    ``folder``) beside an earlier run's (``before_path``, default ``folder/`` :data:`BEFORE_CSV`;
    missing: ``-``) and the paper's numbers: Markdown, and ``<name>.csv``/``.md`` with ``out_dir``."""
    path = Path(before_path) if before_path is not None else Path(folder) / BEFORE_CSV
    before = read_before(path) if path.exists() else None
    rows = change_rows(read_claims(folder), before)
    cols = ["id", "claim", "before", "after", "paper", "evidence", "before_evidence", "before_commit"]
    heads = ["", "the paper's claim", "before", "after", "the paper's differences",
             "after: mean paired difference [95% interval] verdict", "before: evidence", "before: commit"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, ["id", "claim", "before", "after"], ["", "the paper's claim", "before", "after"])


# ---------------------------------------------------------------------------------------------
# Each table's results as series (the notebooks' results dicts -> {setting: {key: Series}})
# ---------------------------------------------------------------------------------------------

def series_of(results: dict, key: str = "iou") -> dict:
    """``{setting: {name: Series}}`` of ``{setting: {name: evaluation result}}``."""
    return {s: {name: Series.of(res, key) for name, res in by.items()} for s, by in results.items()}


def _by_model(paper: dict, labels: dict) -> dict:
    """The paper's ``{label: values}`` keyed by our model names instead."""
    return {m: paper[lab] for m, lab in labels.items() if lab in paper}


def table1_claims(results: dict, out_dir=None, paper_csv=None) -> str:
    """Table 1's claims on ``{env: {model: evaluation result}}`` (models scored on the same test
    sequences), with the paper's differences beside."""
    paper = {env: _by_model(p, tables.METHOD_LABELS) for env, p in tables.paper_table1(paper_csv).items()}
    return claims_table("table1", series_of(results), out_dir, tables.METHOD_LABELS, paper)


def table2_claims(results: dict, out_dir=None, paper_csv=None) -> str:
    """Table 2's claim on the room sub-scenes, ``results`` ``{model: evaluation result}``."""
    paper = {"rooms": _by_model(tables.paper_table2(paper_csv), tables.TABLE2_LABELS)}
    return claims_table("table2", series_of({"rooms": results}), out_dir, tables.TABLE2_LABELS, paper)


def table4_claims(results: dict, majority: dict, out_dir=None, paper_csv=None) -> str:
    """Table 4's claims on two-object scenes: ``results`` with the per-sequence ``(N, T)`` arrays of
    :data:`garnet_lib.tables.TABLE4_ROWS` and ``scene``; ``majority`` ``{"accuracy": float}``, the
    floor of always guessing the commonest training category."""
    scene = np.asarray(results["scene"])
    by = {k: Series(np.asarray(results[k], dtype=np.float64), scene) for k in tables.TABLE4_ROWS if k in results}
    by["majority"] = Series.constant(majority["accuracy"], by["accuracy_known"])
    paper = tables.paper_table4(paper_csv)
    p = {k: paper[pk] for k, (_, pk) in tables.TABLE4_ROWS.items() if pk in paper}
    if "majority-class accuracy" in paper:
        p["majority"] = [paper["majority-class accuracy"]] * 4
    labels = {k: lab for k, (lab, _) in tables.TABLE4_ROWS.items()}
    labels["majority"] = f"majority class ({majority['accuracy']:.2f})"
    return claims_table("table4", {"multi": by}, out_dir, labels, {"multi": p})
