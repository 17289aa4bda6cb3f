"""The agreement of two runs' tables across CPU kinds (garnet_lib.crosskind), on small hand-made tables."""
import csv

import pytest

from garnet_lib import crosskind, readme
from garnet_lib.crosskind import MixedKinds, agreement, cell_rows, claim_rows, run_kind, snapshot
from garnet_lib.runcost import RUN_COST_COLUMNS
from garnet_lib.tables import read_table

TABLE1_HEAD = ["method", "source", "view_1", "view_1_lo", "view_1_hi", "auc", "auc_lo", "auc_hi", "threshold"]


def _write(path, header, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _run_costs(folder, kind, commit="abc", finished="2026-12-24 10:00", extra=(), wall_s="1"):
    rows = []
    for nb in sorted(set(crosskind.TABLE_SOURCES.values())):
        r = {c: "" for c in RUN_COST_COLUMNS}
        r.update(notebook=nb, profile="cpu", caches="empty", wall_s=wall_s, peak_rss_mb="1", peak_child_rss_mb="1",
                 cpu=kind, finished_utc=finished, commit=commit)
        rows.append([r[c] for c in RUN_COST_COLUMNS])
    _write(folder / "run_costs.csv", RUN_COST_COLUMNS, rows + [list(e) for e in extra])


def _tables(folder, lstm, ours, verdict="holds", claim=(0.2, 0.1, 0.3)):
    """table1 with a paper row (no interval) and two of ours; every other table and claims file
    with one row, so a snapshot finds them all."""
    _write(folder / "table1.csv", TABLE1_HEAD,
           [["1D-LSTM", "paper", 0.5, "", "", 0.5, "", "", ""], ["1D-LSTM", "ours", *lstm, 0.4],
            ["ours+gt depth", "ours", *ours, 0.5]])
    head = ["key", "claim", "setting", "comparison", "view", "paper", "mean", "lo", "hi", "verdict", "note"]
    for t in crosskind.TABLES:
        _write(folder / f"{t}_claims.csv", head, [["k", "a claim", "single", "a - b", 1, 0.1, *claim, verdict, ""]])
        if t != "table1":
            _write(folder / f"{t}.csv", ["test", "x", "x_lo", "x_hi"], [["t", 0.5, 0.4, 0.6]])


def test_cells_overlap_and_within_as_counted_by_hand():
    this = [{"method": "A", "source": "ours", "v": 0.50, "v_lo": 0.45, "v_hi": 0.55, "thr": 0.4},
            {"method": "A", "source": "paper", "v": 0.70, "v_lo": float("nan"), "v_hi": float("nan"), "thr": float("nan")},
            {"method": "B", "source": "ours", "v": 0.30, "v_lo": 0.28, "v_hi": 0.32, "thr": 0.5},
            {"method": "C", "source": "ours", "v": 0.9, "v_lo": 0.8, "v_hi": 1.0, "thr": 0.5}]
    other = [{"method": "A", "source": "ours", "v": 0.56, "v_lo": 0.53, "v_hi": 0.60, "thr": 0.3},
             {"method": "A", "source": "paper", "v": 0.70, "v_lo": float("nan"), "v_hi": float("nan"), "thr": float("nan")},
             {"method": "B", "source": "ours", "v": 0.40, "v_lo": 0.35, "v_hi": 0.45, "thr": 0.5}]
    rows = cell_rows(this, other, "t", "AVX2", "AVX512+bf16")
    # the paper row has no interval, C is in one run only: two numbers compared
    assert [(r["row"], r["column"]) for r in rows] == [("A · ours", "v"), ("B · ours", "v")]
    a, b = rows
    # A: [0.45, 0.55] and [0.53, 0.60] share [0.53, 0.55]; 0.50 is below 0.53, so not within
    assert a["overlap"] and not a["within"] and a["difference"] == pytest.approx(-0.06)
    # B: [0.28, 0.32] and [0.35, 0.45] are apart
    assert not b["overlap"] and not b["within"] and b["difference"] == pytest.approx(-0.10)
    same = cell_rows(this[:1], [dict(this[0], v=0.51)], "t", "x", "y")[0]
    assert same["overlap"] and same["within"]


def test_claims_compare_verdicts_and_intervals():
    base = {"key": "k", "setting": "single", "comparison": "a - b", "view": 1.0}
    this = [dict(base, mean=0.2, lo=0.1, hi=0.3, verdict="holds"),
            dict(base, setting="multi", mean=0.05, lo=-0.05, hi=0.15, verdict="not resolved")]
    other = [dict(base, mean=0.25, lo=0.2, hi=0.3, verdict="holds"),
             dict(base, setting="multi", mean=0.3, lo=0.2, hi=0.4, verdict="holds")]
    rows = claim_rows(this, other, "table1", "AVX2", "AVX512+bf16")
    assert [(r["setting"], r["same_verdict"], r["overlap"]) for r in rows] == [("single", True, True),
                                                                               ("multi", False, False)]


def test_rows_that_cannot_be_told_apart_are_refused():
    r = {"method": "A", "v": 0.5, "v_lo": 0.4, "v_hi": 0.6}
    with pytest.raises(ValueError, match="same method"):
        cell_rows([r], [r, dict(r)], "t", "x", "y")


def test_run_kind_is_the_latest_run_of_each_tables_notebook(tmp_path):
    late = {c: "" for c in RUN_COST_COLUMNS}
    late.update(notebook="05_policy_learning", profile="cpu", caches="cached", wall_s="1", peak_rss_mb="1",
                peak_child_rss_mb="1", cpu="AVX2", finished_utc="2026-12-25 10:00", commit="def")
    _run_costs(tmp_path, "AVX512+bf16", extra=[[late[c] for c in RUN_COST_COLUMNS]])
    from garnet_lib.runcost import read_run_costs
    runs = read_run_costs(tmp_path / "run_costs.csv")
    with pytest.raises(MixedKinds, match="05_policy_learning AVX2"):
        run_kind(runs)
    assert run_kind(runs, tables=("table1", "table4")) == ("AVX512+bf16", ["abc"])
    with pytest.raises(ValueError, match="no smoke run of 03_recurrent_training"):
        run_kind(runs, profile="smoke")


def test_snapshot_then_agreement_end_to_end(tmp_path):
    bf16, avx2 = tmp_path / "bf16", tmp_path / "avx2"
    longer = {c: "" for c in RUN_COST_COLUMNS}  # notebook 09 is no part of make reproduce: not in the costs
    longer.update(notebook="09_longer_training", profile="cpu", caches="empty", wall_s="6000", peak_rss_mb="1",
                  peak_child_rss_mb="1", cpu="AVX512+bf16", finished_utc="2026-12-24 10:00", commit="c1")
    _run_costs(bf16, "AVX512+bf16", commit="c1", wall_s="60", extra=[[longer[c] for c in RUN_COST_COLUMNS]])
    _tables(bf16, lstm=(0.40, 0.35, 0.45, 0.40, 0.36, 0.44), ours=(0.70, 0.68, 0.72, 0.71, 0.69, 0.73))
    _run_costs(avx2, "AVX2", commit="c2")
    # the LSTM moves within its interval, ours out of it on view 1 (intervals apart) and its AUC's
    # intervals still overlap; the claim turns from "holds" to "not resolved"
    _tables(avx2, lstm=(0.41, 0.36, 0.46, 0.41, 0.37, 0.45), ours=(0.60, 0.58, 0.62, 0.68, 0.66, 0.70),
            verdict="not resolved", claim=(0.05, -0.05, 0.15))
    assert agreement(avx2).startswith("No snapshot")
    (bf16 / "run_segments.csv").write_text("notebook,profile,started_utc,ended_utc,wall_s,wall_min,ended\n")
    dest = snapshot(bf16)
    assert dest == bf16 / "kinds" / "AVX512+bf16"
    assert sorted(p.name for p in dest.iterdir()) == sorted(crosskind.TABLE_FILES + ("run_costs.csv", "run_segments.csv"))
    (avx2 / "kinds").mkdir()
    dest.rename(avx2 / "kinds" / dest.name)
    snapshot(avx2)  # this run's own kind: kept, and skipped by the comparison
    text = agreement(avx2, out_dir=avx2)
    assert "| table1 | AVX2 | AVX512+bf16 | c1 |" in text
    summary = {r["table"]: r for r in read_table(avx2, "cross_kind")}
    t1 = summary["table1"]
    # 4 numbers: lstm view_1 and auc (overlap, within), ours view_1 (apart), ours auc (overlap only)
    assert (t1["numbers"], t1["overlap"], t1["within"]) == (4, 3, 2)
    assert t1["largest_difference"] == pytest.approx(-0.10) and t1["largest_at"] == "ours+gt depth · ours, view_1"
    assert (t1["comparisons"], t1["same_verdict"]) == (1, 0)
    assert t1["verdicts_differ"] == "k (single, view 1): holds -> not resolved"
    assert summary["table2"]["numbers"] == 1 and summary["table2"]["within"] == 1
    cells = read_table(avx2, "cross_kind_cells")
    assert len(cells) == 4 + 4 and {r["other_kind"] for r in cells} == {"AVX512+bf16"}

    # the README's two blocks: the summary row, and what the snapshot's run cost (5 notebooks x 60 s)
    fig = readme.Figures(avx2)
    assert "| table1 | AVX2 | AVX512+bf16 (`c1`) | 4 | 3 | 2 | -0.10 (ours+gt depth · ours, view_1) | 0 of 1 |" \
        in "\n".join(readme._cross_kind(fig))
    costs = " ".join(readme._snapshot_costs(fig))
    assert "**The run on `AVX512+bf16`**" in costs and "at commit `c1`" in costs
    assert "from empty caches 5.0 min (5 notebooks" in costs
    (row,) = read_table(avx2, "cross_kind_costs")  # the table the README quotes, summed independently here
    assert row["empty_min"] == pytest.approx(5 * 60 / 60) and row["empty_count"] == 5
    assert row["run_costs"] == "kinds/AVX512+bf16/run_costs.csv" and row["commits"] == "c1"
    _run_costs(avx2, "AVX512+bf16")  # now this run is on the bf16 snapshot's kind: only the AVX2 one is listed
    agreement(avx2, out_dir=avx2)
    costs = " ".join(readme._snapshot_costs(readme.Figures(avx2)))
    assert "**The run on `AVX2`**" in costs and "AVX512+bf16" not in costs

def test_snapshot_needs_every_table(tmp_path):
    _run_costs(tmp_path, "AVX2")
    _tables(tmp_path, lstm=(0.4, 0.3, 0.5, 0.4, 0.3, 0.5), ours=(0.7, 0.6, 0.8, 0.7, 0.6, 0.8))
    (tmp_path / "table3_claims.csv").unlink()
    with pytest.raises(FileNotFoundError, match="table3_claims.csv"):
        snapshot(tmp_path)
    assert not (tmp_path / "kinds").exists()

