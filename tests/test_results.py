"""The results notebook's verdicts, checked against hand-made tables written as the notebooks write them."""
import csv

import pytest

from garnet_lib import results


def _write(folder, name, rows):
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(folder / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)


def _t1_row(method, single, multi, half=0.01):
    r = {"method": method, "source": "ours"}
    for env, vals in (("single", single), ("multi", multi)):
        for v, x in enumerate(vals, 1):
            r[f"{env}_view_{v}"], r[f"{env}_view_{v}_lo"], r[f"{env}_view_{v}_hi"] = x, x - half, x + half
    return r


def table1(tmp_path, lsm_first=0.70):
    rows = [_t1_row("ours+gt depth", [0.60, 0.70, 0.75, 0.80], [0.50, 0.60, 0.65, 0.70]),
            _t1_row("ours+learnt depth", [0.50] * 4, [0.45, 0.55, 0.60, 0.65]),
            _t1_row("1D-LSTM", [0.40] * 4, [0.20, 0.30, 0.35, 0.45]),
            _t1_row("LSM", [lsm_first, 0.60, 0.62, 0.64], [0.30, 0.35, 0.40, 0.45]),
            {"method": "LSM", "source": "paper", "single_view_1": 0.99}]
    _write(tmp_path, "table1", rows)


def by_claim(rows):
    return {r["claim"][:30]: r for r in rows}


def test_table1_claims_follow_the_numbers(tmp_path):
    table1(tmp_path)
    got = by_claim(results.check_claims(results.load_tables(tmp_path)))
    # ours - LSTM on multi: 0.30, 0.30, 0.30, 0.25 >= 0.10 with intervals apart
    assert got["ours beats the 1D-LSTM by a wi"]["verdict"] == "holds"
    # LSM 0.70 > ours 0.60 at view 1, ours above from view 2
    assert got["LSM is better on the first vie"]["verdict"] == "holds"
    assert got["our IoU grows with every view"]["verdict"] == "holds"
    assert got["learned depth is slightly belo"]["verdict"] == "holds"
    assert got["the active policy beats random"]["verdict"] == "not run"
    assert "table3_claims.csv" in got["the active policy beats random"]["evidence"]


def test_a_reversed_first_view_and_a_narrow_margin_are_reported(tmp_path):
    table1(tmp_path, lsm_first=0.40)  # ours above LSM at view 1 as well: the first comparison reverses
    got = by_claim(results.check_claims(results.load_tables(tmp_path)))
    assert got["LSM is better on the first vie"]["verdict"] == "partly: 3 of 4 hold, 1 of 4 reversed"
    assert "view 1: LSM over ours: -0.20 (reversed)" in got["LSM is better on the first vie"]["evidence"]
    rows = [_t1_row("ours+gt depth", [0.6] * 4, [0.50, 0.60, 0.65, 0.70]),
            _t1_row("1D-LSTM", [0.4] * 4, [0.45, 0.55, 0.60, 0.65], half=0.001)]
    _write(tmp_path, "table1", rows)
    got = by_claim(results.check_claims(results.load_tables(tmp_path)))
    assert got["ours beats the 1D-LSTM by a wi"]["verdict"] == "holds, but not by 0.10 everywhere"
    assert got["learned depth is slightly belo"]["verdict"] == "not run"  # a missing row, not a crash


def test_overlapping_intervals_are_not_resolved():
    a, b = (0.52, 0.45, 0.60), (0.50, 0.44, 0.58)
    assert results.compare(a, b) == "overlap"
    assert results.compare((0.7, 0.65, 0.75), b) == "holds"
    assert results.compare(b, (0.7, 0.65, 0.75)) == "reversed"
    assert results.verdict(["overlap", "overlap"]) == "not resolved"
    assert results.verdict(["holds", "overlap", "reversed"]) == "partly: 1 of 3 hold, 1 of 3 reversed, 1 of 3 not resolved"


def test_tables_4_and_5_and_3(tmp_path):
    t4 = []
    for metric, vals in (("3D segmentation IoU, k known", [0.5, 0.55, 0.58, 0.60]),
                         ("classification accuracy, k known", [0.6, 0.7, 0.8, 0.9]),
                         ("majority-class accuracy (always the commonest training class)", [0.3] * 4)):
        r = {"metric": metric, "source": "ours"}
        for v, x in enumerate(vals, 1):
            r[f"view_{v}"], r[f"view_{v}_lo"], r[f"view_{v}_hi"] = x, x - 0.02, x + 0.02
        t4.append(r)
    _write(tmp_path, "table4", t4)
    t5 = [{"test": test, "grnn": g, "grnn_lo": g - 0.01, "grnn_hi": g + 0.01, "grnn_noise": n,
           "grnn_noise_lo": n - 0.01, "grnn_noise_hi": n + 0.01}
          for test, g, n in (("groundtruth egomotion", 0.7, 0.69), ("independent egomotion noise", 0.6, 0.65),
                             ("accumulating egomotion noise", 0.5, 0.6))]
    _write(tmp_path, "table5", t5)
    t3 = [{"setting": st, "claim": c, "view": v, "here": f"{g:+.3f} [{g - 0.01:+.3f}, {g + 0.01:+.3f}]", "seeds": "3/3",
           "verdict": "holds"}
          for st in ("single_object", "multi_object")
          for c, v, g in (("active > random", 4, 0.05), ("active > oneway", 4, 0.04),
                          ("active < oracle (exhaustive)", 4, 0.03), ("active < oracle (100 walks)", 4, 0.01),
                          ("active below 1-step greedy at view 2", 2, 0.02),
                          ("active above 1-step greedy by the last view", 4, 0.01))]
    _write(tmp_path, "table3_claims", t3)
    got = by_claim(results.check_claims(results.load_tables(tmp_path)))
    assert got["segmentation IoU and classific"]["verdict"] == "holds"
    assert got["egomotion noise degrades IoU, "]["verdict"] == "holds"
    assert got["the active policy beats random"]["verdict"] == "holds"
    assert got["the active policy beats random"]["evidence"].count("(holds)") == 10  # the 100-walk oracle is not asked
    assert got["ours beats the 1D-LSTM on the "]["verdict"] == "not run"
    t3[0]["verdict"], t3[1]["verdict"] = "reversed", "not resolved"
    _write(tmp_path, "table3_claims", t3)
    got = by_claim(results.check_claims(results.load_tables(tmp_path)))
    assert got["the active policy beats random"]["verdict"] == "partly: 8 of 10 hold, 1 of 10 reversed, 1 of 10 not resolved"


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
    out = results.cost_rows([r for r in rows if r["profile"] == "cpu"])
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
    md = results.costs_table(rows, "cpu", out_dir=tmp_path)
    assert "| total |" in md and "from empty: 2 of 3 notebooks recorded" in md and "| 03_c | - |" in md
    assert "evaluations cached too (min)" in md and "evaluations cached too: 3 of 3" in md
    assert "host steal (%)" in md and "host speed (TFLOP/s)" in md and "| 01_a | 10.0 | 2.0 | 38 | 0.71 |" in md
    assert (tmp_path / "results_costs.csv").exists()
