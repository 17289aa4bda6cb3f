"""``make estimate``: the rescaling of a recorded run, checked against the formula worked by hand,
and the measurements on real (smoke-sized) data."""
import csv

import pytest

from garnet_lib import estimate as E
from garnet_lib.config import ENVIRONMENTS, ROOMS, get_profile
from garnet_lib.runcost import RUN_COST_COLUMNS

CPU = get_profile("cpu")


def _write(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


@pytest.fixture
def recorded(tmp_path):
    """A recorded cpu run: ours trained at 0.3 s/it there; notebook 03 ran two trainings of
    ours (750 it each, 450 s) and a tuning run of LSM that was not chosen (100 it; the chosen one is the start of a run
    of 03_training.csv, not counted again), 500 s in all."""
    cost = [
        {"notebook": "01_data_rendering", "profile": "cpu", "caches": "empty", "wall_s": 200, "details": ""},
        {"notebook": "01_data_rendering", "profile": "cpu", "caches": "cached", "wall_s": 20, "details": ""},
        {"notebook": "02_unprojection_walkthrough", "profile": "cpu", "caches": "none", "wall_s": 4, "details": ""},
        {"notebook": "03_recurrent_training", "profile": "cpu", "caches": "empty", "wall_s": 700,
         "details": "3 of 3 trainings ran (500 s), the others reused cached checkpoints"},
        {"notebook": "03_recurrent_training", "profile": "cpu", "caches": "cached", "wall_s": 100, "details": ""},
        {"notebook": "03_recurrent_training", "profile": "cpu", "caches": "results", "wall_s": 40, "details": ""},
        {"notebook": "04_segmentation_clustering", "profile": "cpu", "caches": "empty", "wall_s": 300, "details": ""},
        {"notebook": "04_segmentation_clustering", "profile": "cpu", "caches": "cached", "wall_s": 100, "details": ""},
        {"notebook": "04_segmentation_clustering", "profile": "smoke", "caches": "empty", "wall_s": 9, "details": ""},
        {"notebook": "05_policy_learning", "profile": "cpu", "caches": "empty", "wall_s": 50, "details": ""},
    ]
    for r in cost:
        r["finished_utc"] = "2026-12-14 05:00"
    _write(tmp_path / "run_costs.csv", RUN_COST_COLUMNS, cost)
    _write(tmp_path / "03_training.csv", ["env", "model", "iterations", "seconds"],
           [{"env": "single", "model": "ours+gt depth", "iterations": 750, "seconds": 225},
            {"env": "multi", "model": "ours+gt depth", "iterations": 750, "seconds": 225}])
    _write(tmp_path / "03_tuning.csv", ["env", "model", "setting", "iterations", "chosen"],
           [{"env": "multi", "model": "LSM", "setting": "pos_weight 5", "iterations": 100, "chosen": ""},
            {"env": "multi", "model": "LSM", "setting": "pos_weight 2", "iterations": 100, "chosen": "**yes**"}])
    return tmp_path


def test_estimate_rescales_the_recorded_run_as_documented(recorded):
    data = {env: (2.0, 0.5) for env in ENVIRONMENTS + (ROOMS,)}
    measured = E.Measured({"grnn": 0.6, "lsm": 0.9}, data, 1.0, "AVX2")  # ours twice as slow as recorded
    rows = {r["notebook"]: r for r in E.estimate(CPU, measured, recorded)}
    assert set(rows) == {"01_data_rendering", "02_unprojection_walkthrough", "03_recurrent_training",
                         "04_segmentation_clustering", "05_policy_learning"}  # the smoke row is another profile's
    r = 0.6 / 0.3
    n_scenes = {env: sum(getattr(CPU.data, f"n_{s}")[env] for s in ("train", "test", "val")) for env in ENVIRONMENTS}
    assert rows["01_data_rendering"]["cached_s"] == pytest.approx(20)
    assert rows["01_data_rendering"]["empty_s"] == pytest.approx(20 + sum(3 * 2.0 + 0.5 * n_scenes[e] for e in ENVIRONMENTS))
    assert rows["02_unprojection_walkthrough"]["empty_s"] is None
    assert rows["02_unprojection_walkthrough"]["cached_s"] == pytest.approx(4)
    cached03 = 40 + (100 - 40) * r
    assert rows["03_recurrent_training"]["results_s"] == pytest.approx(40)
    assert rows["03_recurrent_training"]["cached_s"] == pytest.approx(cached03)
    # trainings at the measured s/it, the rest of (empty - cached) (600 - 500 s) scaled by r
    assert rows["03_recurrent_training"]["empty_s"] == pytest.approx(cached03 + 1500 * 0.6 + 100 * 0.9 + 100 * r)
    assert rows["04_segmentation_clustering"]["empty_s"] == pytest.approx(100 + 200 * r)
    # recorded from empty caches only: all of it rescaled, nothing to say about a cached run
    assert rows["05_policy_learning"]["empty_s"] == pytest.approx(50 * r) and rows["05_policy_learning"]["cached_s"] is None
    text = E.format_estimate(CPU, measured, list(rows.values()), 0.3)
    assert "AVX2" in text and "03_recurrent_training" in text and "total" in text


def test_estimate_without_a_recorded_run_says_what_to_do(tmp_path):
    measured = E.Measured({"grnn": 1.0}, {}, 1.0, "AVX2")
    with pytest.raises(FileNotFoundError, match="make reproduce PROFILE=cpu"):
        E.estimate(CPU, measured, tmp_path)


def test_measurements_on_smoke_sized_data(tmp_path):
    smoke = get_profile("smoke")
    fits, arrays = E.measure_data(smoke, envs=("single", ROOMS), workers=1, root=tmp_path, scenes=(2, 4))
    assert set(fits) == {"single", ROOMS} and all(a >= 0 and b >= 0 and a + 4 * b > 0 for a, b in fits.values())
    assert arrays["rgb"].shape == (4, 54, smoke.data.image_size, smoke.data.image_size, 3)
    its = E.measure_training(smoke, arrays, models=("grnn", "depthnet"), repeats=1)
    assert set(its) == {"grnn", "depthnet"} and all(v > 0 for v in its.values())
    assert list(tmp_path.iterdir()) == []  # the probes' scenes are gone


def test_a_saved_estimate_is_set_beside_the_runs_recorded_after_it(recorded):
    """write_estimate then compare_to_run: only later runs on the same CPU kind count; a notebook run
    from empty over two sittings is measured by their sum, one with no empty row by its one sitting;
    error = (estimated - measured) / measured."""
    data = {env: (2.0, 0.5) for env in ENVIRONMENTS + (ROOMS,)}
    measured = E.Measured({"grnn": 0.6, "lsm": 0.9}, data, 1.0, "AVX2", "host speed gauge 90 GFLOP/s")
    rows = E.estimate(CPU, measured, recorded)
    E.write_estimate(CPU, measured, rows, recorded / "estimate.csv", 0.3)
    with open(recorded / "estimate.csv", newline="") as f:
        saved = list(csv.DictReader(f))
    assert [r["notebook"] for r in saved] == [r["notebook"] for r in rows] + ["total"] and saved[0]["cpu"] == "AVX2"
    assert float(saved[0]["empty_s"]) == pytest.approx(rows[0]["empty_s"], abs=0.05)
    assert saved[0]["basis_until"] == rows[0]["recorded_until"]
    est = {r["notebook"]: r for r in rows}
    later = "9999-01-01 00:00"  # after the recorded run the estimate rescaled
    runs = [{"notebook": "01_data_rendering", "profile": "cpu", "caches": "empty", "wall_s": 100, "cpu": "AVX2",
             "finished_utc": later},
            {"notebook": "01_data_rendering", "profile": "cpu", "caches": "cached", "wall_s": 5, "cpu": "AVX512+bf16",
             "finished_utc": later},  # another CPU kind: not this estimate's
            {"notebook": "02_unprojection_walkthrough", "profile": "cpu", "caches": "none", "wall_s": 8, "cpu": "AVX2",
             "finished_utc": "2000-01-01 00:00"},  # before the estimate's basis
            {"notebook": "03_recurrent_training", "profile": "cpu", "caches": "partial", "wall_s": 900, "cpu": "AVX2",
             "finished_utc": later},
            {"notebook": "04_segmentation_clustering", "profile": "cpu", "caches": "partial", "wall_s": 70,
             "cpu": "AVX2", "finished_utc": later},
            {"notebook": "05_policy_learning", "profile": "cpu", "caches": "none", "wall_s": 40, "cpu": "AVX2",
             "finished_utc": later}]  # its own row: its sitting (kernel start and all) does not replace it
    _write(recorded / "run_costs.csv", RUN_COST_COLUMNS, runs)
    seg = ["notebook", "profile", "started_utc", "ended_utc", "wall_s", "wall_min", "ended"]
    _write(recorded / "run_segments.csv", seg,
           [{"notebook": "03_recurrent_training", "profile": "cpu", "started_utc": later + ":00", "ended_utc": later + ":00", "wall_s": 1000,
             "ended": "cut off"},
            {"notebook": "03_recurrent_training", "profile": "cpu", "started_utc": later + ":00", "ended_utc": later + ":00", "wall_s": 950,
             "ended": "finished"},
            {"notebook": "03_recurrent_training", "profile": "cpu", "started_utc": later + ":00", "ended_utc": later + ":00", "wall_s": 60,
             "ended": "finished"},  # a later rerun with its caches warm: not the run from empty
            {"notebook": "04_segmentation_clustering", "profile": "cpu", "started_utc": later + ":00", "ended_utc": later + ":00", "wall_s": 71,
             "ended": "finished"},  # one sitting, and no empty row: the sitting measures it
            {"notebook": "05_policy_learning", "profile": "cpu", "started_utc": later + ":00", "ended_utc": later + ":00",
             "wall_s": 45, "ended": "finished"}])
    got = {(r["notebook"], r["kind"]): r for r in E.compare_to_run(recorded)}
    one = got[("01_data_rendering", "empty")]
    assert one["measured_s"] == 100 and one["error_pct"] == pytest.approx(100 * (est["01_data_rendering"]["empty_s"] - 100) / 100, abs=0.05)
    assert got[("01_data_rendering", "cached")]["measured_s"] is None
    assert got[("02_unprojection_walkthrough", "cached")]["measured_s"] is None
    three = got[("03_recurrent_training", "empty")]
    assert three["measured_s"] == 1950 and "2 sittings" in three["measured_from"]
    four = got[("04_segmentation_clustering", "empty")]
    assert four["measured_s"] == 71 and four["measured_from"].startswith("its sitting")
    five = got[("05_policy_learning", "empty")]
    assert five["measured_s"] == 40 and five["measured_from"].startswith("run_costs.csv, none")
    total = got[("total", "empty")]
    assert total["measured_s"] == pytest.approx(2161) and total["estimated_s"] == pytest.approx(
        est["01_data_rendering"]["empty_s"] + est["03_recurrent_training"]["empty_s"]
        + est["04_segmentation_clustering"]["empty_s"] + est["05_policy_learning"]["empty_s"], abs=0.1)
    assert E.write_comparison(recorded).name == "estimate_vs_run.csv"
    (recorded / "estimate.csv").unlink()
    assert E.compare_to_run(recorded) == [] and E.write_comparison(recorded) is None


def test_a_saved_estimate_ends_in_its_total_over_make_reproduce_with_minutes(recorded):
    """The saved total row sums the notebooks of make reproduce (not make longer's notebook 09), a
    notebook without an estimate of a kind counted with the next kind that has one; every estimate
    also in minutes to 0.1; compare_to_run does not take the total row for a notebook."""
    with open(recorded / "run_costs.csv", newline="") as f:
        cost = list(csv.DictReader(f))
    cost.append({**cost[0], "notebook": "09_longer_training", "caches": "empty", "wall_s": "4000"})
    _write(recorded / "run_costs.csv", RUN_COST_COLUMNS, cost)
    data = {env: (2.0, 0.5) for env in ENVIRONMENTS + (ROOMS,)}
    measured = E.Measured({"grnn": 0.6, "lsm": 0.9}, data, 1.0, "AVX2")
    rows = E.estimate(CPU, measured, recorded)
    by = {r["notebook"]: r for r in rows}
    assert by["09_longer_training"]["empty_s"] == pytest.approx(4000 * 2)  # in the rows, out of the total
    mine = [r for r in rows if r["notebook"] != "09_longer_training"]
    # by hand: 02 has no empty estimate (its cached one counts), 05 no cached one (its empty one counts)
    want = {"empty_s": sum(r["empty_s"] if r["empty_s"] is not None else r["cached_s"] for r in mine),
            "cached_s": sum(r["cached_s"] if r["cached_s"] is not None else r["empty_s"] for r in mine),
            "results_s": sum(next(r[k] for k in ("results_s", "cached_s", "empty_s") if r[k] is not None) for r in mine)}
    assert E.estimate_totals(rows) == pytest.approx(want)
    E.write_estimate(CPU, measured, rows, recorded / "estimate.csv", 0.3)
    with open(recorded / "estimate.csv", newline="") as f:
        saved = list(csv.DictReader(f))
    total = saved[-1]
    assert total["notebook"] == "total" and total["cpu"] == "AVX2"
    for k, v in want.items():
        assert float(total[k]) == pytest.approx(v, abs=0.05)
        assert float(total[k[:-2] + "_min"]) == pytest.approx(round(v / 60, 1))
    for r in saved[:-1]:
        for k in ("empty", "cached", "results"):
            assert (r[f"{k}_min"] == "") == (r[f"{k}_s"] == "")
            if r[f"{k}_s"]:
                assert float(r[f"{k}_min"]) == pytest.approx(round(float(r[f"{k}_s"]) / 60, 1))
    assert "total" not in {r["notebook"] for r in E.compare_to_run(recorded) if r["kind"] == "empty"
                           and not r["measured_from"].startswith("the ")}
    text = E.format_estimate(CPU, measured, rows, 0.3)
    assert f"{want['empty_s'] / 60:.1f}" in text.splitlines()[-1]
