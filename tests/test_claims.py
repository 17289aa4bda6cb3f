"""Claims: one definition each, one rule (the paired, scene-matched bootstrap), one verdict wherever shown.

The verdicts are checked against hand-made per-sequence results whose differences are known, and
the path notebook 08 takes (read the claims CSVs back, summarise) against the path the deciding
notebook takes (decide, write).
"""
import csv

import numpy as np
import pytest

from garnet_lib import claims, runcost
from garnet_lib.claims import CLAIMS, Claim, Comparison, Series, Term
from garnet_lib.metrics import bootstrap_ci
from garnet_lib.policy import table3_claims


def _result(iou, scene):
    return {"iou": np.asarray(iou, dtype=np.float64), "scene": np.asarray(scene), "item": np.arange(len(scene)),
            "views": np.zeros((len(scene), 4))}


def _table1(rng, gap=0.3, noise=0.02, n_scenes=30):
    scene = np.repeat(np.arange(n_scenes), 2)
    base = rng.random((len(scene), 4)) * 0.4 + np.array([0.3, 0.35, 0.38, 0.40])
    jit = (lambda: rng.normal(0, noise, base.shape))
    models = {"grnn": base, "grnn_learnt_depth": base - 0.05 + jit(), "lstm": base - gap + jit(),
              "lsm": base - 0.2 + jit(), "lsm_depth": base - 0.1 + jit()}
    return {env: {m: _result(v, scene) for m, v in models.items()} for env in ("single", "multi")}


def test_every_claim_is_defined_once_on_a_known_table():
    keys = [c.key for c in CLAIMS]
    texts = [(c.table, c.text) for c in CLAIMS]
    assert len(set(keys)) == len(keys) and len(set(texts)) == len(texts)
    assert {c.table for c in CLAIMS} == set(claims.TABLE_SOURCES)
    with pytest.raises(ValueError, match="unknown table"):
        claims.claims_of("table9")


def test_decide_is_the_paired_bootstrap_of_the_difference():
    rng = np.random.default_rng(0)
    scene = np.repeat(np.arange(20), 3)
    a = rng.random((60, 4))
    b = a - 0.01 + rng.normal(0, 0.002, a.shape)  # a small, consistent gap: only pairing resolves it
    claim = Claim("k", "a beats b", "table1", claims.per_view("single", "a", "b", (2,)))
    (row,) = claims.decide(claim, {"single": {"a": Series(a, scene), "b": Series(b, scene)}})
    ref = bootstrap_ci(a[:, 1] - b[:, 1], scene)  # the naive computation, by hand
    assert (row["mean"], row["lo"], row["hi"]) == (ref["mean"], ref["lo"], ref["hi"])
    assert row["verdict"] == "holds"
    # the unpaired intervals of the two means overlap: comparing them would not resolve this claim
    ia, ib = bootstrap_ci(a[:, 1], scene), bootstrap_ci(b[:, 1], scene)
    assert ia["lo"] < ib["hi"]
    flipped = Claim("k", "b beats a", "table1", claims.per_view("single", "b", "a", (2,)))
    assert claims.decide(flipped, {"single": {"a": Series(a, scene), "b": Series(b, scene)}})[0]["verdict"] == "reversed"


def test_a_margin_and_unpaired_series():
    rng = np.random.default_rng(1)
    scene = np.repeat(np.arange(20), 2)
    a = rng.random((40, 4))
    b = a - 0.05
    claim = Claim("k", "a beats b widely", "table1", claims.per_view("single", "a", "b", (1,)), margin=0.1)
    series = {"single": {"a": Series(a, scene), "b": Series(b, scene)}}
    assert claims.decide(claim, series)[0]["verdict"] == "holds, not by 0.10"
    wide = {"single": {"a": Series(a, scene), "b": Series(a - 0.2, scene)}}
    assert claims.decide(claim, wide)[0]["verdict"] == "holds"
    shuffled = {"single": {"a": Series(a, scene), "b": Series(b, scene, np.arange(40)[::-1])},
                }
    shuffled["single"]["a"] = Series(a, scene, np.arange(40))
    with pytest.raises(ValueError, match="same test sequences"):
        claims.decide(claim, shuffled)
    assert claims.decide(claim, {"single": {"a": Series(a, scene)}}) == []  # a missing series is skipped


def test_growth_and_terms_of_other_settings_and_views():
    scene = np.arange(30)
    v = np.tile(np.array([0.5, 0.6, 0.6, 0.7]), (30, 1)) + np.linspace(0, 0.01, 30)[:, None]
    rows = claims.decide(Claim("g", "grows", "table1", claims.growth("single", "m", ((1, 2), (2, 3)))),
                         {"single": {"m": Series(v, scene)}})
    assert [r["verdict"] for r in rows] == ["holds", "not resolved"]
    assert rows[0]["comparison"] == "m: view 2 − view 1" and rows[0]["mean"] == pytest.approx(0.1)
    other = Claim("o", "exact above noisy", "table5", (Comparison("noisy", Term("m", -1, "exact"), Term("m", -1)),))
    (row,) = claims.decide(other, {"exact": {"m": Series(v, scene)}, "noisy": {"m": Series(v - 0.05, scene)}})
    assert row["comparison"] == "m: exact − noisy" and row["view"] == "4" and row["verdict"] == "holds"


def test_table1_claims_on_known_gaps(tmp_path):
    res = _table1(np.random.default_rng(2))
    md = claims.table1_claims(res, out_dir=tmp_path)
    got = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    assert got["ours beats the 1D-LSTM by a wide margin on two-object scenes at every view"] == "holds"
    assert got["LSM outperforms ours on the first input view"] == "reversed"
    assert got["after more views, ours outperforms all alternatives"] == "holds"
    assert got["learnt depth gives lower IoU than true depth at each view"] == "holds"
    assert got["the proposed architecture (with learnt depth) outperforms LSM"] == "holds"
    assert got["active > random"] == "not run"
    assert "ours+gt depth − 1D-LSTM" in md and "1: " in md
    narrow = _table1(np.random.default_rng(2), gap=0.05)
    claims.table1_claims(narrow, out_dir=tmp_path)
    got = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    assert got["ours beats the 1D-LSTM by a wide margin on two-object scenes at every view"] == "holds, not by 0.10"


def test_one_claim_gets_the_same_verdict_from_its_notebook_and_from_notebook_08(tmp_path):
    """Notebook 05's path (decide on the per-sequence results, write table3_claims.csv) and notebook
    08's (read it back, summarise) give one verdict per claim."""
    rng = np.random.default_rng(3)
    scene = np.repeat(np.arange(24), 3)
    base = rng.random((72, 4)) * 0.5
    res = {}
    for env in ("single", "multi"):
        iou = {"random": base, "oneway": base + 0.001 * rng.normal(size=base.shape), "greedy": base + 0.02,
               "oracle": base + 0.1, "oracle-100": base + 0.05}
        for s in range(3):
            iou[f"active-{s}"] = base + 0.01 + rng.normal(0, 0.003, base.shape)
        res[env] = {"iou": iou, "active": [f"active-{s}" for s in range(3)], "scene": scene}
    md = table3_claims(res, out_dir=tmp_path)
    with open(tmp_path / "table3_claims.csv", newline="") as f:
        written = list(csv.DictReader(f))
    summary = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    for c in claims.claims_of("table3"):
        own = [r["verdict"] for r in written if r["key"] == c.key]
        assert len(own) == 2 and summary[c.text] == claims.combine(own)
    assert summary["active > random"] == "holds" and summary["active above 1-step greedy by the last view"] == "reversed"
    assert "3/3 seeds agree" in md
    assert (tmp_path / "table3_claims.md").read_text() == md


def test_combine_and_a_missing_table(tmp_path):
    assert claims.combine(["holds", "holds"]) == "holds"
    assert claims.combine(["holds", "not resolved", "reversed"]) == \
        "partly: 1 of 3 holds, 1 of 3 not resolved, 1 of 3 reversed"
    rows = claims.summary_rows(claims.read_claims(tmp_path))
    assert {r["verdict"] for r in rows} == {"not run"}
    assert "written by 03_recurrent_training" in rows[0]["evidence"]
    md = claims.summary_table(tmp_path, out_dir=tmp_path)
    assert (tmp_path / "results_claims.csv").exists() and "not run" in md


def test_table4_claims_against_the_majority_floor(tmp_path):
    rng = np.random.default_rng(4)
    n = 40
    scene = np.arange(n)
    grow = np.linspace(0.5, 0.6, 4) + rng.normal(0, 0.01, (n, 4))
    res = {"scene": scene, "occupancy_iou": grow, "seg_iou_known": grow, "accuracy_known": grow + 0.2}
    md = claims.table4_claims(res, {"accuracy": 0.3}, out_dir=tmp_path)
    got = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    assert got["occupancy IoU increases with more views"] == "holds"
    assert got["classification is far above always guessing the commonest category"] == "holds"
    assert "majority class (0.30)" in md
    claims.table4_claims(res, {"accuracy": 0.95}, out_dir=tmp_path)
    got = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    assert got["classification is far above always guessing the commonest category"] == "reversed"


def test_costs_table_totals(tmp_path):
    def row(nb, profile, caches, wall, rss, child, when, details="", steal="", gauge=""):
        return {"notebook": nb, "profile": profile, "caches": caches, "wall_s": str(wall), "peak_rss_mb": str(rss),
                "peak_child_rss_mb": str(child), "finished_utc": when, "details": details, "steal_pct": steal,
                "host_tflops": gauge}
    rows = [row("02_b", "cpu", "none", 120, 1024, 10, "2026-01-01 00:05", steal="4.0", gauge="2.25"),
            row("01_a", "cpu", "empty", 600, 512, 2048, "2026-01-01 00:01", steal="38.5", gauge="0.71"),
            row("01_a", "cpu", "cached", 60, 512, 10, "2026-01-01 00:02", "reused"),
            row("01_a", "cpu", "partial", 300, 512, 10, "2026-01-01 00:00"),
            row("03_c", "cpu", "cached", 30, 3072, 10, "2026-01-01 00:03"),
            row("03_c", "cpu", "results", 6, 1024, 10, "2026-01-01 00:04"),
            row("01_a", "smoke", "empty", 6, 1, 1, "z")]
    out = runcost.cost_rows([r for r in rows if r["profile"] == "cpu"])
    assert [r["notebook"] for r in out] == ["01_a", "02_b", "03_c", "total"]
    a, b, c, total = out
    assert (a["empty_min"], a["cached_min"]) == (pytest.approx(10.0), pytest.approx(1.0))
    assert a["empty_gb"] == pytest.approx(2.0) and a["last"] == "cached, 2026-01-01 00:02: reused"
    assert b["empty_min"] == b["cached_min"] == pytest.approx(2.0)  # owns no cache: both kinds
    assert c["empty_min"] is None and c["cached_min"] == pytest.approx(0.5)
    assert total["empty_min"] == pytest.approx(12.0) and total["empty_count"] == 2
    assert total["cached_min"] == pytest.approx(3.5) and total["cached_count"] == 3
    assert total["cached_gb"] == pytest.approx(3.0)
    # evaluations cached too: 03_c's own run; 01_a never recorded one, so its cached run stands in
    assert (a["results_min"], b["results_min"], c["results_min"]) == (pytest.approx(1.0), pytest.approx(2.0),
                                                                      pytest.approx(0.1))
    assert total["results_min"] == pytest.approx(3.1) and total["results_count"] == 3
    # steal: per run where recorded, the total the largest of the runs it adds up
    assert (a["empty_steal"], a["cached_steal"], b["cached_steal"], c["cached_steal"]) == (38.5, None, 4.0, None)
    assert (total["empty_steal"], total["cached_steal"]) == (38.5, 4.0)
    # the host speed gauge: per run where recorded, the total the slowest host of the runs it adds up
    assert (a["empty_tflops"], a["cached_tflops"], b["cached_tflops"]) == (0.71, None, 2.25)
    assert (total["empty_tflops"], total["cached_tflops"]) == (0.71, 2.25)
    md = runcost.costs_table(rows, "cpu", out_dir=tmp_path)
    assert "| total |" in md and "from empty: 2 of 3 notebooks recorded" in md and "| 03_c | - |" in md
    assert "evaluations cached too (min)" in md and "evaluations cached too: 3 of 3" in md
    assert "host steal (%)" in md and "host speed (TFLOP/s)" in md and "| 01_a | 10.0 | 2.0 | 38 | 0.71 |" in md
    assert (tmp_path / "results_costs.csv").exists()


def test_an_older_claims_file_asks_for_its_notebook(tmp_path):
    (tmp_path / "table2_claims.csv").write_text("claim,env,comparison,paper,here,verdict\nx,rooms,a − b,-,+0.3,holds\n")
    rows = {r["claim"]: r for r in claims.summary_rows(claims.read_claims(tmp_path))}
    r = rows["ours beats the 1D-LSTM on the room sub-scenes"]
    assert r["verdict"] == "not run" and "rerun 07_room_scenes" in r["evidence"]


def test_the_eight_claims_hold_every_claim_once_and_sit_beside_an_earlier_run(tmp_path):
    """C1 to C8 (claims.CLAIM_GROUPS) cover CLAIMS exactly; the change table reads an earlier run's
    summary and sets this run's combined verdicts (table 1's claims decided on known gaps) beside it."""
    keys = [k for _, _, ks in claims.CLAIM_GROUPS for k in ks]
    assert sorted(keys) == sorted(c.key for c in CLAIMS) and [g for g, _, _ in claims.CLAIM_GROUPS] == \
        [f"C{i}" for i in range(1, 9)]
    claims.table1_claims(_table1(np.random.default_rng(2)), out_dir=tmp_path)
    (tmp_path / "before").mkdir()
    with open(tmp_path / claims.BEFORE_CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["claim", "table", "verdict", "evidence", "commit"])
        w.writeheader()
        w.writerow({"claim": claims.CLAIM_GROUPS[0][1], "table": "table1", "verdict": "not resolved",
                    "evidence": "view 1: +0.01", "commit": "abc1234"})
    md = claims.change_table(tmp_path, out_dir=tmp_path)
    with open(tmp_path / "results_changes.csv", newline="") as f:
        rows = {r["id"]: r for r in csv.DictReader(f)}
    assert list(rows) == [f"C{i}" for i in range(1, 9)]
    c1 = rows["C1"]
    assert (c1["before"], c1["after"], c1["before_commit"]) == ("not resolved", "holds", "abc1234")
    assert c1["evidence"].count("multi, ") == 4 and "[+" in c1["evidence"]   # four views, with intervals
    assert rows["C2"]["after"].startswith("partly") and rows["C2"]["before"] == "-"   # LSM first reversed, later holds
    assert rows["C5"]["after"] == "not run" and rows["C5"]["paper"] == "-"
    assert "| C1 |" in md and "not resolved" in md
    bad = tmp_path / "bad.csv"
    bad.write_text("claim,verdict\nx,holds\n")
    with pytest.raises(ValueError, match="commit"):
        claims.change_table(tmp_path, before_path=bad)
