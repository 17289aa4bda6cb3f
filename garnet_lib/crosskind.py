"""The paper's tables from runs on two CPU kinds, side by side: do they agree within their intervals?

On the same CPU kind the same seed gives the same bytes. Across kinds it cannot: trainings round
differently (bf16 where the CPU has it, fp32 on AVX2 alone, :func:`garnet_lib.utils.cpu_kind`) and
Open3D's ray casting differs in the last bits, so checkpoints differ and so do the numbers. What a
reader may expect instead is agreement within the tables' 95% bootstrap intervals (over test
scenes), and the same verdict for each of the paper's claims. This module measures it.

- :func:`snapshot`: a copy of the tables a run wrote (:data:`TABLE_FILES`: ``table1.csv`` ...
  ``table5.csv`` and their ``<table>_claims.csv``), of its ``run_costs.csv`` and, where present, of
  its sittings' log and its estimate (:data:`OPTIONAL_FILES`), under
  ``figures/`` :data:`KINDS_DIR` ``/<cpu kind>/``, taken before the figures folder is given over to a
  run on another kind. The kind is read from ``run_costs.csv`` (:func:`run_kind`), never assumed.
- :func:`cell_rows`: every number that has an interval in both runs' copy of a table (columns ``c``
  with ``c_lo`` and ``c_hi``; rows matched on their text cells), with both intervals, the difference
  and whether the intervals ``overlap`` and each mean lies ``within`` the other's interval.
- :func:`claim_rows`: every comparison of ``<table>_claims.csv`` in both runs, with both verdicts.
- :func:`agreement`: both for every snapshot of another kind, written as ``cross_kind_cells.csv``,
  ``cross_kind_claims.csv`` and the per-table summary ``cross_kind.csv``/``.md`` (read by notebook 08
  and the README), and what each of those runs cost (:func:`snapshot_cost_rows`,
  ``cross_kind_costs.csv``/``.md``, read by the README).

Layer: after the tables, claims and run records it reads (:mod:`garnet_lib.tables`,
:mod:`garnet_lib.runcost`), before :mod:`garnet_lib.readme`.
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

from .claims import TABLE_SOURCES
from .runcost import COST_KINDS, LONGER_NOTEBOOKS, cost_rows, read_run_costs, recorded_runs
from .tables import markdown_table, read_table, write_table
from .utils import figures_dir

#: Where snapshots of other kinds' runs live, under the figures folder.
KINDS_DIR = "kinds"
#: The tables compared (each with its ``<table>_claims``), in the paper's order.
TABLES = tuple(sorted(TABLE_SOURCES))
#: The files a snapshot copies, besides ``run_costs.csv``.
TABLE_FILES = tuple(f"{t}{s}.csv" for t in TABLES for s in ("", "_claims"))
#: What a snapshot also keeps where the run wrote it: the log of its sittings (which
#: :func:`garnet_lib.runcost.recorded_runs` reads beside its ``run_costs.csv``) and the estimate made
#: for it, with the comparison of the two.
OPTIONAL_FILES = ("run_segments.csv", "estimate.csv", "estimate.md", "estimate_vs_run.csv", "estimate_vs_run.md")
#: The columns that identify one comparison of a claims file.
CLAIM_KEY = ("key", "setting", "comparison", "view")

CELL_COLUMNS = ["table", "row", "column", "this_kind", "this", "this_lo", "this_hi", "other_kind", "other",
                "other_lo", "other_hi", "difference", "overlap", "within"]
CLAIM_ROW_COLUMNS = ["table", "key", "setting", "comparison", "view", "this_kind", "this_verdict", "this",
                     "this_lo", "this_hi", "other_kind", "other_verdict", "other", "other_lo", "other_hi",
                     "same_verdict", "overlap"]
SUMMARY_COLUMNS = ["table", "this_kind", "other_kind", "other_commits", "numbers", "overlap", "within",
                   "largest_difference", "largest_at", "comparisons", "same_verdict", "verdicts_differ"]


class MixedKinds(ValueError):
    """The tables of a figures folder come from runs on more than one CPU kind."""


def run_kind(run_costs: list[dict], profile: str = "cpu", tables=TABLES) -> tuple[str, list[str]]:
    """The CPU kind of the runs that wrote ``tables`` (each table's notebook, :data:`TABLE_SOURCES`:
    its latest ``run_costs.csv`` row of ``profile``), and their commits (sorted, distinct).

    Raises :class:`MixedKinds` naming each notebook's kind when they differ, and ``ValueError``
    when a table's notebook has no recorded run."""
    kinds, commits = {}, set()
    for t in tables:
        nb = TABLE_SOURCES[t]
        rows = [r for r in run_costs if r["notebook"] == nb and r["profile"] == profile]
        if not rows:
            raise ValueError(f"run_costs.csv has no {profile} run of {nb}, which writes {t}")
        latest = max(rows, key=lambda r: r["finished_utc"])
        kinds[nb] = latest["cpu"]
        commits.add(latest.get("commit") or "unrecorded")
    if len(set(kinds.values())) != 1:
        raise MixedKinds("the tables come from runs on different CPU kinds: "
                         + ", ".join(f"{nb} {k}" for nb, k in sorted(kinds.items())))
    return next(iter(kinds.values())), sorted(commits)


def _kind_folder(kind: str) -> str:
    """A folder name for ``kind`` (``AVX512+bf16``, ``AVX2 restricted`` -> ``AVX2_restricted``)."""
    return kind.replace(" ", "_").replace("/", "_")


def snapshot(figures=None, profile: str = "cpu") -> Path:
    """Copy :data:`TABLE_FILES` and ``run_costs.csv`` of ``figures`` (default: the figures folder),
    and those of :data:`OPTIONAL_FILES` it has, to ``<figures>/kinds/<kind>/``, the kind being :func:`run_kind`'s; an earlier snapshot of that
    kind is replaced whole (written beside it, then renamed). Returns the folder.

    Raises ``FileNotFoundError`` naming a missing table, :class:`MixedKinds` for mixed runs."""
    figures = Path(figures) if figures is not None else figures_dir()
    missing = [f for f in TABLE_FILES if not (figures / f).exists()]
    if missing:
        raise FileNotFoundError(f"{figures} lacks {', '.join(missing)}: a snapshot needs every table "
                                "(run `make reproduce` first)")
    kind, _ = run_kind(read_run_costs(figures / "run_costs.csv"), profile)
    dest = figures / KINDS_DIR / _kind_folder(kind)
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in TABLE_FILES + ("run_costs.csv",) + tuple(f for f in OPTIONAL_FILES if (figures / f).exists()):
        shutil.copyfile(figures / f, tmp / f)
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    return dest


def _is_number(x) -> bool:
    return isinstance(x, float) and not math.isnan(x)


def _text_columns(rows: list[dict]) -> list[str]:
    """The columns whose cells are text in every row (empty cells aside): a row's identity."""
    cols = list(rows[0]) if rows else []
    return [c for c in cols if all(isinstance(r[c], str) or not _is_number(r[c]) for r in rows)
            and any(isinstance(r[c], str) for r in rows)]


def _interval_columns(rows: list[dict]) -> list[str]:
    cols = list(rows[0]) if rows else []
    return [c for c in cols if f"{c}_lo" in cols and f"{c}_hi" in cols]


def _overlap(alo, ahi, blo, bhi) -> bool:
    return max(alo, blo) <= min(ahi, bhi)


def _text(x) -> str:
    """A key cell as text: a whole number without its ``.0`` (``view`` 1.0 -> ``1``)."""
    return str(int(x)) if _is_number(x) and float(x).is_integer() else str(x)


def _index(rows: list[dict], keys, table: str) -> dict:
    """``{cells of keys: row}``; raises ``ValueError`` when two rows share their cells (they could
    not be told apart)."""
    index = {}
    for r in rows:
        key = tuple(_text(r[c]) for c in keys)
        if key in index:
            raise ValueError(f"{table}: two rows have the same {', '.join(keys)} ({' · '.join(key)}), "
                             "so the runs' rows cannot be matched")
        index[key] = r
    return index


def cell_rows(this: list[dict], other: list[dict], table: str, this_kind: str, other_kind: str) -> list[dict]:
    """One row per number with an interval in both ``this`` and ``other`` (a table's rows, as
    :func:`garnet_lib.tables.read_table` reads them): rows matched on their text cells (``row``, the
    cells joined by `` · ``), numbers ``c`` having ``c_lo`` and ``c_hi`` (rows without an interval,
    e.g. the paper's, are left out). ``difference``: this minus other; ``overlap``: the two
    intervals share a point; ``within``: each mean lies inside the other's interval."""
    keys = [c for c in _text_columns(this) if c in _text_columns(other)]
    index = _index(other, keys, table)
    _index(this, keys, table)
    cols = [c for c in _interval_columns(this) if c in _interval_columns(other)]
    out = []
    for r in this:
        key = tuple(_text(r[c]) for c in keys)
        o = index.get(key)
        if o is None:
            continue
        for c in cols:
            vals = [r[c], r[f"{c}_lo"], r[f"{c}_hi"], o[c], o[f"{c}_lo"], o[f"{c}_hi"]]
            if not all(_is_number(v) for v in vals):
                continue
            m, lo, hi, om, olo, ohi = vals
            out.append({"table": table, "row": " · ".join(key), "column": c, "this_kind": this_kind,
                        "this": m, "this_lo": lo, "this_hi": hi, "other_kind": other_kind, "other": om,
                        "other_lo": olo, "other_hi": ohi, "difference": m - om,
                        "overlap": _overlap(lo, hi, olo, ohi), "within": olo <= m <= ohi and lo <= om <= hi})
    return out


def claim_rows(this: list[dict], other: list[dict], table: str, this_kind: str, other_kind: str) -> list[dict]:
    """One row per comparison (:data:`CLAIM_KEY`) of a ``<table>_claims.csv`` in both runs: both
    verdicts and intervals of the mean paired difference, ``same_verdict`` and ``overlap``."""
    index = _index(other, CLAIM_KEY, f"{table}_claims")
    _index(this, CLAIM_KEY, f"{table}_claims")
    out = []
    for r in this:
        key = tuple(_text(r[c]) for c in CLAIM_KEY)
        o = index.get(key)
        if o is None:
            continue
        out.append({"table": table, **dict(zip(CLAIM_KEY, key)), "this_kind": this_kind,
                    "this_verdict": r["verdict"], "this": r["mean"], "this_lo": r["lo"], "this_hi": r["hi"],
                    "other_kind": other_kind, "other_verdict": o["verdict"], "other": o["mean"],
                    "other_lo": o["lo"], "other_hi": o["hi"], "same_verdict": r["verdict"] == o["verdict"],
                    "overlap": _overlap(r["lo"], r["hi"], o["lo"], o["hi"])})
    return out


def summary_rows(cells: list[dict], claims: list[dict], commits: dict, tables=TABLES) -> list[dict]:
    """Per table and pair of kinds: how many numbers were compared, how many intervals overlap and
    how many means lie within the other's interval, the largest difference (and where), and the
    claims' comparisons with the same verdict (``verdicts_differ`` names the others).
    ``commits``: ``{other kind: [commits]}``, shown beside."""
    out = []
    pairs = dict.fromkeys((r["this_kind"], r["other_kind"]) for r in cells + claims)
    for this_kind, other_kind in pairs:
        for t in tables:
            cs = [r for r in cells if r["table"] == t and r["other_kind"] == other_kind]
            ks = [r for r in claims if r["table"] == t and r["other_kind"] == other_kind]
            if not cs and not ks:
                continue
            big = max(cs, key=lambda r: abs(r["difference"])) if cs else None
            differ = [f"{r['key']} ({r['setting']}, view {r['view']}): {r['other_verdict']} -> {r['this_verdict']}"
                      for r in ks if not r["same_verdict"]]
            out.append({"table": t, "this_kind": this_kind, "other_kind": other_kind,
                        "other_commits": " ".join(commits.get(other_kind, [])), "numbers": len(cs),
                        "overlap": sum(r["overlap"] for r in cs), "within": sum(r["within"] for r in cs),
                        "largest_difference": big["difference"] if big else math.nan,
                        "largest_at": f"{big['row']}, {big['column']}" if big else "-",
                        "comparisons": len(ks), "same_verdict": sum(r["same_verdict"] for r in ks),
                        "verdicts_differ": "; ".join(differ) or "-"})
    return out


def snapshots(figures) -> list[Path]:
    """The snapshot folders under ``<figures>/kinds/``, sorted."""
    root = Path(figures) / KINDS_DIR
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.endswith(".tmp")) if root.exists() else []


#: The columns of ``cross_kind_costs.csv`` (:func:`snapshot_cost_rows`).
COST_COLUMNS = ["kind", "commits", "run_costs"] + [f"{k}_{c}" for k in COST_KINDS for c in ("min", "count", "gb")]


def snapshot_cost_rows(figures, this_kind: str, profile: str = "cpu") -> list[dict]:
    """What the run of each snapshot of a kind other than ``this_kind`` cost, one row per snapshot:
    ``kind``, ``commits`` (its tables', space-separated), ``run_costs`` (the file read, relative to
    ``figures``), and per kind of run (:data:`garnet_lib.runcost.COST_KINDS`) the total of
    :func:`garnet_lib.runcost.cost_rows` over its notebooks of ``make reproduce`` (not
    :data:`garnet_lib.runcost.LONGER_NOTEBOOKS`): ``*_min`` (minutes), ``*_count`` (notebooks) and
    ``*_gb`` (the largest peak, GB of 1024 MB); empty where that kind was never recorded."""
    figures = Path(figures)
    out = []
    for snap in snapshots(figures):
        runs = recorded_runs(snap / "run_costs.csv")
        kind, commits = run_kind(runs, profile)
        if kind == this_kind:
            continue
        mine = [r for r in runs if r["profile"] == profile and r["notebook"] not in LONGER_NOTEBOOKS]
        total = cost_rows(mine, sorted({r["notebook"] for r in mine}))[-1]
        out.append({"kind": kind, "commits": " ".join(commits), "run_costs": str((snap / "run_costs.csv").relative_to(figures)),
                    **{f"{k}_{c}": total.get(f"{k}_{c}") for k in COST_KINDS for c in ("min", "count", "gb")}})
    return out


def agreement(figures=None, out_dir=None, profile: str = "cpu", name: str = "cross_kind") -> str:
    """This run's tables (``figures``, default the figures folder) against every snapshot of a run
    on another CPU kind under ``<figures>/kinds/``: Markdown of :func:`summary_rows`, and with
    ``out_dir`` the files ``<name>.csv``/``.md`` (summary), ``<name>_cells.csv`` and
    ``<name>_claims.csv`` (written only where there is something to compare). A sentence instead of
    a table when there is no snapshot of another kind, or when this run's own kinds are mixed."""
    figures = Path(figures) if figures is not None else figures_dir()
    run_costs = figures / "run_costs.csv"
    if not run_costs.exists():
        return "No run recorded in this figures folder (`run_costs.csv`), so nothing to compare.\n"
    try:
        this_kind, _ = run_kind(read_run_costs(run_costs), profile)
    except (MixedKinds, ValueError) as e:
        return f"Not compared: {e}.\n"
    cells, claims, commits = [], [], {}
    for snap in snapshots(figures):
        other_kind, other_commits = run_kind(read_run_costs(snap / "run_costs.csv"), profile)
        if other_kind == this_kind:
            continue
        commits[other_kind] = other_commits
        for t in TABLES:
            cells += cell_rows(read_table(figures, t), read_table(snap, t), t, this_kind, other_kind)
            claims += claim_rows(read_table(figures, f"{t}_claims"), read_table(snap, f"{t}_claims"), t,
                                 this_kind, other_kind)
    if not cells and not claims:
        return f"No snapshot of a run on a CPU kind other than this run's ({this_kind}) under {KINDS_DIR}/.\n"
    rows = summary_rows(cells, claims, commits)
    heads = ["table", "this run", "other run", "other run's commits", "numbers compared", "intervals overlap",
             "each mean within the other's interval", "largest difference (this - other)", "where",
             "claim comparisons", "same verdict", "verdicts that differ (other -> this)"]
    if out_dir is not None:
        write_table(rows, SUMMARY_COLUMNS, out_dir, name, heads)
        write_table(cells, CELL_COLUMNS, out_dir, f"{name}_cells")
        write_table(claims, CLAIM_ROW_COLUMNS, out_dir, f"{name}_claims")
        write_table(snapshot_cost_rows(figures, this_kind, profile), COST_COLUMNS, out_dir, f"{name}_costs", digits=1)
    return markdown_table(rows, SUMMARY_COLUMNS, heads)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m garnet_lib.crosskind", description=__doc__.split("\n")[0])
    p.add_argument("command", choices=["snapshot", "compare"],
                   help="snapshot: copy this figures folder's tables under kinds/<cpu kind>/; "
                        "compare: print (and write) the agreement with every other kind's snapshot")
    p.add_argument("--figures", default=None, help="the figures folder (default: $GARNET_FIGURES or figures/)")
    p.add_argument("--profile", default="cpu")
    a = p.parse_args(argv)
    if a.command == "snapshot":
        print(f"snapshot written to {snapshot(a.figures, a.profile)}")
    else:
        print(agreement(a.figures, out_dir=a.figures or figures_dir(), profile=a.profile))
    return 0


if __name__ == "__main__":
    sys.exit(main())
