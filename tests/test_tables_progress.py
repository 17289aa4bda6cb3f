"""Reports (tables, run costs), notebook progress lines and figure saving."""
import csv
import math
import time

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from tqdm.std import tqdm as std_tqdm  # noqa: E402

from garnet_lib import progress, runcost, tables, viz  # noqa: E402


def test_write_table_csv_full_precision_markdown_formatted(tmp_path):
    rows = [{"method": "ours", "iou": 0.123456, "n": 3}, {"method": "LSM", "iou": math.nan, "n": 4}]
    csv_path, md_path = tables.write_table(rows, ["method", "iou", "n"], tmp_path, "t", title="**T**")
    got = list(csv.DictReader(open(csv_path)))
    assert got == [{"method": "ours", "iou": "0.123456", "n": "3"}, {"method": "LSM", "iou": "", "n": "4"}]
    md = md_path.read_text().splitlines()
    assert md[0] == "**T**" and md[2] == "| method | iou | n |" and md[3] == "|---|---|---|"
    assert md[4] == "| ours | 0.12 | 3 |" and md[5] == "| LSM | - | 4 |"
    assert not list(tmp_path.glob("*.tmp"))  # written through temporary files, renamed


def test_markdown_table_rejects_mismatched_headers():
    with pytest.raises(ValueError, match="2 headers for 1 columns"):
        tables.markdown_table([{"a": 1}], ["a"], headers=["a", "b"])


def test_run_cost_rows_are_replaced_per_notebook_and_profile(tmp_path):
    a = runcost.RunCost("01_x", "smoke")
    row = a.finish(details="first", out_dir=tmp_path)
    assert row["wall_s"] >= 0 and row["peak_rss_mb"] > 10  # this process is larger than 10 MB
    runcost.RunCost("01_x", "smoke").finish(details="second", out_dir=tmp_path)
    runcost.RunCost("01_x", "cpu").finish(out_dir=tmp_path)
    rows = runcost.read_run_costs(tmp_path / "run_costs.csv")
    assert [(r["notebook"], r["profile"], r["details"]) for r in rows] == [("01_x", "cpu", ""), ("01_x", "smoke", "second")]
    assert "recorded in run_costs.csv" in str(a) and "first" in str(a)
    from garnet_lib.utils import cpu_kind

    assert {r["cpu"] for r in rows} == {cpu_kind()} and cpu_kind().startswith(torch.backends.cpu.get_cpu_capability())
    with pytest.raises(ValueError, match="notebook must be a non-empty name"):
        runcost.RunCost("", "cpu")


def test_run_costs_keep_the_last_run_of_each_cache_state(tmp_path):
    for caches, details in [("empty", "first"), ("cached", "second"), ("empty", "third"), ("partial", "fourth")]:
        runcost.RunCost("03_x", "cpu").finish(details=details, out_dir=tmp_path, caches=caches)
    rows = runcost.read_run_costs(tmp_path / "run_costs.csv")
    assert sorted((r["caches"], r["details"]) for r in rows) == [("cached", "second"), ("empty", "third"),
                                                               ("partial", "fourth")]
    with pytest.raises(ValueError, match="caches must be one of empty, cached, results, partial, none"):
        runcost.RunCost("03_x", "cpu").finish(out_dir=tmp_path, caches="warm")
    # a file written before the column existed still reads, its rows marked
    (tmp_path / "old.csv").write_text("notebook,profile,wall_s,peak_rss_mb,peak_child_rss_mb,cores,finished_utc,details\n"
                                      "01_x,cpu,1.0,2.0,3.0,2,t,\n")
    assert runcost.read_run_costs(tmp_path / "old.csv")[0]["caches"] == "unrecorded"


def test_steal_percent_from_two_readings(tmp_path):
    # user nice system idle iowait irq softirq steal guest guest_nice: steal 30 of 100 ticks; the guest
    # counters are already inside user time and must not count twice
    before = [100, 0, 10, 50, 0, 0, 0, 20, 7, 0]
    after = [150, 0, 15, 65, 0, 0, 0, 50, 40, 0]
    assert runcost.steal_percent(before, after) == pytest.approx(30.0)
    assert runcost.steal_percent(before, before) is None and runcost.steal_percent(None, after) is None
    stat = tmp_path / "stat"
    stat.write_text("cpu  1 2 3 4 5 6 7 8 9 10\ncpu0 1 1 1 1 1 1 1 1 1 1\n")
    assert runcost.host_cpu_ticks(stat) == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    stat.write_text("intr 5\n")
    assert runcost.host_cpu_ticks(stat) is None and runcost.host_cpu_ticks(tmp_path / "absent") is None


def test_run_cost_records_cpu_time_and_steal(tmp_path):
    cost = runcost.RunCost("01_x", "cpu")
    t = time.process_time()
    while time.process_time() - t < 0.2:  # burn 0.2 s of CPU
        pass
    row = cost.finish(out_dir=tmp_path)
    assert row["cpu_s"] >= 0.15
    if runcost.host_cpu_ticks() is not None:  # Linux
        assert 0.0 <= row["steal_pct"] <= 100.0 and "host steal" in str(cost)
    back = runcost.read_run_costs(tmp_path / "run_costs.csv")[0]
    assert float(back["cpu_s"]) == pytest.approx(row["cpu_s"])
    assert row["host_tflops"] > 0 and float(back["host_tflops"]) == row["host_tflops"]
    assert "host speed gauge" in str(cost)
    # a row from before the columns existed reads them as empty
    (tmp_path / "old.csv").write_text("notebook,profile,caches,wall_s,peak_rss_mb,peak_child_rss_mb,cores,finished_utc,"
                                      "details\n01_x,cpu,empty,1.0,2.0,3.0,2,t,\n")
    old = runcost.read_run_costs(tmp_path / "old.csv")[0]
    assert old["steal_pct"] == "" and old["cpu_s"] == "" and old["host_tflops"] == "" and old["wall_s"] == "1.0"
    assert old["commit"] == ""


def test_a_run_records_the_commit_of_its_code(tmp_path):
    """run_costs.csv's commit is git's HEAD of the checkout (``+dirty`` with uncommitted code)."""
    import subprocess

    from garnet_lib.utils import REPO_ROOT, code_commit

    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    commit = code_commit()
    assert head.stdout.startswith(commit.removesuffix("+dirty")) and len(commit.removesuffix("+dirty")) == 12
    row = runcost.RunCost("01_x", "cpu").finish(out_dir=tmp_path)
    assert runcost.read_run_costs(tmp_path / "run_costs.csv")[0]["commit"] == row["commit"] == commit


def test_host_speed_gauge_counts_its_flops_as_torch_does():
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    conv, x, flops, bf16 = runcost.gauge_workload()
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16), counter:
        conv(x)
    assert counter.get_total_flops() == flops
    rate = runcost.host_speed_tflops(repeats=3)
    assert 0 < rate < 1e3 and rate == rate  # TFLOP/s, finite


def test_cache_state():
    assert [runcost.cache_state(c, t) for c, t in [(0, 0), (3, 3), (0, 3), (1, 3)]] == ["none", "empty", "cached",
                                                                                       "partial"]
    # every checkpoint reused: "results" only when every evaluation was read back, none computed
    hits, miss, unc = {"hits": 5, "misses": 0, "uncached": 0}, {"hits": 5, "misses": 1, "uncached": 0}, \
        {"hits": 5, "misses": 0, "uncached": 1}
    assert runcost.cache_state(0, 3, hits) == "results"
    assert [runcost.cache_state(0, 3, e) for e in (miss, unc, {"hits": 0, "misses": 0, "uncached": 0})] == ["cached"] * 3
    assert runcost.cache_state(3, 3, hits) == "empty" and runcost.cache_state(1, 3, hits) == "partial"
    assert runcost.cache_state(0, 0, hits) == "none"
    with pytest.raises(ValueError, match="0 <= computed <= total"):
        runcost.cache_state(4, 3)


def test_progress_bar_is_tqdm_in_a_terminal():
    bar = progress.progress_bar(total=3, disable=True)
    assert type(bar) is std_tqdm
    bar.close()


def test_notebook_bar_keeps_its_final_line_in_one_display(monkeypatch):
    shown = []

    class Handle:
        def update(self, obj, raw=False):
            shown.append(("update", obj["text/plain"]))

    def display(obj, raw=False, display_id=False):
        shown.append(("display", obj["text/plain"]))
        return Handle()

    import IPython.display

    monkeypatch.setattr(IPython.display, "display", display)
    monkeypatch.setattr(progress, "in_notebook", lambda: True)
    for _ in progress.progress_bar(range(5), desc="steps", mininterval=0, leave=False):
        pass
    assert [k for k, _ in shown].count("display") == 1  # one output, updated in place
    kind, last = shown[-1]
    assert kind == "update" and last.startswith("steps: 100%") and "5/5" in last


def test_viz_save_writes_the_file_and_shows_that_picture(tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_FIGURES", str(tmp_path))
    shown = []
    import IPython.display

    monkeypatch.setattr(IPython.display, "display", lambda obj: shown.append(obj))
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    assert viz.save(fig, "line.png", show=True) is None
    data = (tmp_path / "line.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(shown) == 1 and shown[0].data == data  # the inline picture is the saved file
    assert not plt.fignum_exists(fig.number)  # closed: the notebook backend does not show it twice
    fig2, _ = plt.subplots()
    viz.save(fig2, "quiet.png", show=False)
    assert len(shown) == 1 and (tmp_path / "quiet.png").exists()


def test_training_table_states_the_rule_and_the_stop(tmp_path):
    from garnet_lib.tables import training_table

    plateau = {"val_iou": {250: 0.52, 500: 0.55, 750: 0.551, 1000: 0.549}, "best_at": 750,
               "val_threshold": {250: 0.4, 500: 0.5, 750: 0.5, 1000: 0.6}, "stopped_at": 1000,
               "reason": "did not improve", "rule": {"chunk": 250, "tolerance": 0.01, "patience": 2,
                                                     "max_iterations": 1250}}
    hs = {"multi": {"grnn": {"seconds": [0.5] * 4, "meta": {}},
                    "lsm": {"seconds": [1.0] * 1000, "meta": {"plateau": plateau}}}}
    md = training_table(hs, out_dir=tmp_path)
    assert "| multi | ours+gt depth | 4 | 2 | 1.00x | fixed count | - | 4 | - |" in md
    assert "patience 2, at most 1250" in md and "250: 0.5200 (0.4), 500: 0.5500 (0.5)" in md
    assert "| 1000 | 1000 | 500.00x |" in md and "| 750 | did not improve |" in md
    assert "| single | LSM | 3 | 3 | - |" in training_table({"single": {"lsm": {"seconds": [1.0] * 3}}})  # no ours
    assert (tmp_path / "03_training.csv").exists()


def test_learnt_input_table_means_per_view(tmp_path):
    ab = {"predicted": {"iou": [[0.1, 0.2], [0.3, 0.4]]}, "true mask": {"iou": [[0.5, 0.5], [0.5, 0.7]]}}
    md = tables.learnt_input_table(ab, reference={"iou": [[1.0, 1.0], [0.0, 0.5]]}, out_dir=tmp_path)
    lines = md.splitlines()
    assert lines[0] == "| what is unprojected | IoU view 1 | IoU view 2 | mean |"
    assert lines[2] == "| ours + learnt depth, predicted depth and mask | 0.200 | 0.300 | 0.250 |"
    assert lines[3] == "| ours + learnt depth, true mask | 0.500 | 0.600 | 0.550 |"
    assert lines[4] == "| ours + gt depth (trained on true depth) | 0.500 | 0.750 | 0.625 |"
    assert (tmp_path / "03_learnt_inputs.csv").exists()


def _naive_exposed_faces(filled):
    """Loop reference: for every filled voxel and each of its 6 neighbours, a face when the
    neighbour is empty or outside the grid; as (voxel, normal) pairs."""
    X, Y, Z = filled.shape
    out = set()
    for x in range(X):
        for y in range(Y):
            for z in range(Z):
                if not filled[x, y, z]:
                    continue
                for d in range(3):
                    for step in (-1, 1):
                        n = [x, y, z]
                        n[d] += step
                        inside = 0 <= n[0] < X and 0 <= n[1] < Y and 0 <= n[2] < Z
                        if not (inside and filled[tuple(n)]):
                            normal = [0, 0, 0]
                            normal[d] = step
                            out.add((x, y, z) + tuple(normal))
    return out


def test_exposed_faces_match_a_loop_and_the_box_surface():
    rng = np.random.default_rng(3)
    filled = rng.random((5, 6, 4)) < 0.45
    quads, voxel, normal = viz.exposed_faces(filled)
    got = {tuple(int(a) for a in v) + tuple(int(b) for b in n) for v, n in zip(voxel, normal)}
    assert len(got) == len(quads) == len(_naive_exposed_faces(filled))
    assert got == _naive_exposed_faces(filled)
    # each quad is the unit square on the side of its voxel that its normal points to
    centre = voxel + 0.5
    assert np.allclose(quads.mean(axis=1), centre + 0.5 * normal)
    assert np.allclose(np.abs(quads - quads.mean(axis=1, keepdims=True)).max(axis=(1, 2)), 0.5)
    # a solid a x b x c box shows its surface, 2 (ab + bc + ca) unit faces, and nothing inside
    box = np.zeros((7, 7, 7), bool)
    box[1:4, 2:6, 1:3] = True
    assert len(viz.exposed_faces(box)[0]) == 2 * (3 * 4 + 4 * 2 + 2 * 3)
    assert len(viz.exposed_faces(np.zeros((3, 3, 3), bool))[0]) == 0
    with pytest.raises(ValueError, match="3D array"):
        viz.exposed_faces(np.zeros((3, 3), bool))


def test_voxel_image_draws_one_collection_of_the_exposed_faces():
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    lab = np.zeros((8, 8, 8), np.uint8)
    lab[2:5, 2:4, 3:6] = 1
    lab[6, 6, 6] = 2
    fig = plt.figure()
    ax = viz.voxel_image(lab, ax=fig.add_subplot(projection="3d"))
    (coll,) = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    faces = coll.get_facecolor()
    assert len(faces) == 2 * (3 * 2 + 2 * 3 + 3 * 3) + 6
    # shading keeps each label's hue: the lone voxel's 6 faces are scaled copies of its color
    ratios = faces[:, :3] / viz.INSTANCE_COLORS[2]
    assert (np.ptp(ratios, axis=1) < 1e-6).sum() == 6
    assert np.all(faces[:, 3] == 1.0)
    plt.close(fig)


def test_cite_prints_a_tables_number_from_rows_or_from_its_csv(tmp_path):
    rows = [{"method": "ours", "source": "ours", "v1": 0.6789, "v1_lo": 0.61, "v1_hi": 0.70, "n": 3},
            {"method": "ours", "source": "paper", "v1": 0.55, "v1_lo": math.nan, "v1_hi": math.nan, "n": 2},
            {"method": "LSM", "source": "ours", "v1": -0.321, "v1_lo": -0.34, "v1_hi": -0.30, "n": 1.5}]
    assert tables.cite(rows, {"method": "ours", "source": "ours"}, "v1") == "0.68"
    assert tables.cite(rows, {"method": "ours", "source": "ours"}, "v1", interval=True) == "0.68 [0.61, 0.70]"
    assert tables.cite(rows, {"source": "paper"}, "v1", interval=True) == "0.55"  # no interval: none shown
    assert tables.cite(rows, {"method": "LSM"}, "v1", digits=3, signed=True, interval=True) == "-0.321 [-0.340, -0.300]"
    assert tables.cite(rows, {"method": "ours"}, "v1", interval=("v1_hi", "v1_lo")) == "0.68 [0.70, 0.61]"
    assert tables.cite(rows, {"method": "absent"}, "v1") == "-" and tables.cite(rows, {"method": "ours"}, "nope") == "-"
    tables.write_table(rows, ["method", "source", "v1", "v1_lo", "v1_hi", "n"], tmp_path, "t")
    back = tables.read_table(tmp_path, "t")
    assert back[0]["v1"] == pytest.approx(0.6789) and back[0]["method"] == "ours" and math.isnan(back[1]["v1_lo"])
    assert tables.cite(back, {"n": 1.5}, "v1", signed=True) == "-0.32"  # numbers match as numbers
    assert tables.cite(back, {"method": "ours", "source": "ours"}, "v1", interval=True) == "0.68 [0.61, 0.70]"
    assert tables.read_table(tmp_path, "never_written") == []


def test_table1_shows_thresholds_and_runs_still_improving(tmp_path):
    from garnet_lib.tables import table1_rows

    rng = np.random.default_rng(0)
    res = {"iou": rng.random((6, 4)), "scene": np.arange(6), "threshold": 0.6}
    plateau = {"reason": "cap of 750 iterations reached (held-out IoU still improving); the best ...",
               "rule": {"max_iterations": 750}}
    rows = table1_rows({"single": {"lsm": res}}, out_dir=tmp_path, include_paper=False,
                       histories={"single": {"lsm": {"meta": {"plateau": plateau}}, "grnn": {"meta": {}}}})
    assert rows[0]["single_threshold"] == 0.6 and math.isnan(rows[0]["multi_threshold"])
    md = (tmp_path / "table1.md").read_text()
    assert "| 0.60 | - |" in md and "LSM (single) reached its cap of 750 iterations with its held-out IoU still" in md
    assert "single_threshold" in (tmp_path / "table1.csv").read_text().splitlines()[0]


def _seg(nb, start, end, wall, ended="finished"):
    return {"notebook": nb, "profile": "cpu", "started_utc": start, "ended_utc": end, "wall_s": str(wall),
            "wall_min": "", "ended": ended}


def _cost(nb, caches, finished, wall="1.0", cpu="AVX2", details=""):
    return {**{c: "" for c in runcost.RUN_COST_COLUMNS}, "notebook": nb, "profile": "cpu", "caches": caches,
            "wall_s": wall, "peak_rss_mb": "100", "peak_child_rss_mb": "10", "cpu": cpu,
            "finished_utc": finished, "details": details}


SEGMENTS = [_seg("03_a", "2026-12-25 00:00:00", "2026-12-25 00:01:40", 100, "cut off: last heartbeat"),
            _seg("03_a", "2026-12-25 00:10:00", "2026-12-25 00:13:20", 200, "cut off: last heartbeat"),
            _seg("03_a", "2026-12-25 00:20:00", "2026-12-25 00:21:10", 70),  # 3 sittings, 370 s
            _seg("04_b", "2026-12-25 00:21:10", "2026-12-25 00:22:10", 60),  # one sitting
            _seg("05_c", "2026-12-25 00:22:10", "2026-12-25 00:23:10", 60, "failed"),
            _seg("05_c", "2026-12-25 00:24:00", "2026-12-25 00:25:00", 60),  # a failed sitting ends its run
            _seg("06_d", "2026-12-25 00:25:00", "2026-12-25 00:26:00", 60, "cut off: last heartbeat")]  # still going


def test_sitting_runs_are_the_sittings_up_to_one_that_finished():
    runs = runcost.sitting_runs(SEGMENTS)
    assert runs == [{"notebook": "03_a", "profile": "cpu", "sittings": 3, "wall_s": 370.0,
                     "started_utc": "2026-12-25 00:00:00", "ended_utc": "2026-12-25 00:21:10"}]
    ones = runcost.sitting_runs(SEGMENTS, min_sittings=1)  # also the runs of one sitting, as the estimate counts them
    assert [(r["notebook"], r["sittings"], r["wall_s"], r["started_utc"]) for r in ones] == [
        ("03_a", 3, 370.0, "2026-12-25 00:00:00"), ("04_b", 1, 60.0, "2026-12-25 00:21:10"),
        ("05_c", 1, 60.0, "2026-12-25 00:24:00")]  # the failed sitting is no part of 05_c's run


def test_a_run_over_sittings_counts_as_one_run_from_empty_caches(tmp_path):
    rows = [_cost("03_a", "empty", "2026-12-24 10:00", wall="5000.0", cpu="AVX512+bf16"),  # an older run
            _cost("03_a", "cached", "2026-12-24 11:00", wall="160.0", cpu="AVX512+bf16"),
            _cost("03_a", "partial", "2026-12-25 00:21", wall="69.0", details="5 of 20 trainings ran (60 s)"),
            _cost("06_d", "partial", "2026-12-25 00:26")]
    out = runcost.with_sittings(rows, SEGMENTS)
    by = {(r["notebook"], r["caches"]): r for r in out}
    assert sorted(by) == [("03_a", "cached"), ("03_a", "empty"), ("06_d", "partial")]  # the older empty gives way
    a = by[("03_a", "empty")]
    assert float(a["wall_s"]) == 370.0 and a["sittings"] == 3 and a["cpu"] == "AVX2" and a["peak_rss_mb"] == "100"
    assert a["details"].startswith("3 sittings from 2026-12-25 00:00 to 2026-12-25 00:21 UTC summed")
    assert a["details"].endswith("5 of 20 trainings ran (60 s)")
    assert rows[2]["caches"] == "partial"  # the rows given are not changed
    total = runcost.cost_rows(out, ["03_a", "06_d"])[-1]
    assert total["empty_min"] == pytest.approx(370 / 60) and total["empty_count"] == 1
    # a newer run from empty wins over the sittings; a partial row that ended elsewhere is another run
    newer = [rows[1], _cost("03_a", "empty", "2026-12-25 02:00", wall="4000.0"), rows[2]]
    assert sorted(r["caches"] for r in runcost.with_sittings(newer, SEGMENTS)) == ["cached", "empty", "partial"]
    late = [dict(rows[2], finished_utc="2026-12-25 00:30")]
    assert runcost.with_sittings(late, SEGMENTS)[0]["caches"] == "partial"
    # recorded_runs reads the segments beside run_costs.csv, and leaves the file as it is
    with open(tmp_path / "run_costs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=runcost.RUN_COST_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    assert runcost.recorded_runs(tmp_path / "run_costs.csv") == rows
    with open(tmp_path / runcost.SEGMENTS_CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(SEGMENTS[0]))
        w.writeheader()
        w.writerows(SEGMENTS)
    before = (tmp_path / "run_costs.csv").read_bytes()
    assert [r["caches"] for r in runcost.recorded_runs(tmp_path / "run_costs.csv")] == ["cached", "empty", "partial"]
    assert (tmp_path / "run_costs.csv").read_bytes() == before
