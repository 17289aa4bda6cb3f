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
