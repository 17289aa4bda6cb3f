"""Notebook 09's study of more training (garnet_lib.longer): its plan, its own run folder, the
round-robin training that a time budget stops and the next call resumes, and its two questions."""
import numpy as np
import pytest

from garnet_lib import experiments, longer
from garnet_lib.config import get_profile


def _flat_scores(monkeypatch):
    """The held-out IoU is the same at every check: the rule stops each run at its third check."""
    monkeypatch.setattr(experiments, "held_out_score", lambda *a, **k: {"iou": 0.5, "threshold": 0.4, "iou_view1": 0.4})


def test_the_plan_is_eight_times_notebook_03s_length():
    prof = get_profile("cpu")
    plan = longer.plan(prof)
    caps, _ = experiments.baseline_budget(prof.train.iterations)
    assert plan["grnn"]["cap"] == 8 * prof.train.iterations and plan["lsm"]["cap"] == 8 * caps["lsm"]
    assert {p["chunk"] for p in plan.values()} == {prof.train.iterations // 2}
    for p in plan.values():  # the study's checks pass through notebook 03's length
        assert p["notebook03_cap"] % p["chunk"] == 0


def test_the_study_trains_in_its_own_folder_resumes_and_stops(tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    _flat_scores(monkeypatch)
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    over = {"grnn": {}, "lsm": {}, "lsm_depth": {}}
    val = experiments.val_dataset(prof, "single")
    nothing = longer.train(prof, "single", val, seconds=0, over=over, progress=False)
    assert not any(r["finished"] for r in nothing.values()) and all(r["model"] is None for r in nothing.values())
    runs = longer.train(prof, "single", val, over=over, progress=False)
    chunk = longer.plan(prof)["grnn"]["chunk"]
    for m, r in runs.items():
        assert r["finished"] and r["record"]["stopped_at"] == 3 * chunk and r["record"]["best_at"] == chunk
        assert len(r["history"]["seconds"]) == 3 * chunk
        assert longer.run_dir(m, prof, "single").parent == tmp_path / "checkpoints" / longer.STUDY
    # notebook 03's store holds none of these runs: the two never share a record
    assert not list((tmp_path / "checkpoints").glob("smoke-single-*/plateau.json"))
    again = longer.train(prof, "single", val, over=over, progress=False)
    assert all(r["history"]["meta"]["reused"] and r["seconds"] == 0.0 for r in again.values())
    assert longer.notebook03_models(prof, "single", over=over) == {m: None for m in longer.MODELS}


def _fake(means: dict, n_scenes=16, seed=0):
    rng = np.random.default_rng(seed)
    scene = np.repeat(np.arange(n_scenes), 2)
    return {k: {"iou": np.clip(np.asarray(m) + rng.normal(0, 0.01, (2 * n_scenes, 4)), 0, 1), "scene": scene,
                "item": np.arange(2 * n_scenes)} for k, m in means.items()}


def test_the_two_questions_are_paired_differences():
    short = _fake({"grnn": [0.6, 0.62, 0.63, 0.64], "lsm": [0.3, 0.32, 0.33, 0.34], "lsm_depth": [0.4, 0.45, 0.5, 0.5]})
    long = _fake({"grnn": [0.62, 0.66, 0.68, 0.7], "lsm": [0.7, 0.72, 0.73, 0.74], "lsm_depth": [0.5, 0.5, 0.5, 0.5]},
                 seed=1)
    rows = longer.questions({"notebook 03": short, "longer": long}, "single")
    by = {r["comparison"]: r for r in rows}
    assert by["LSM − ours+gt depth"]["verdict"] == "holds"  # LSM overtakes ours at view 1 when trained longer
    assert by["LSM+gt depth − ours+gt depth"]["verdict"] == "reversed"
    gain = by["ours+gt depth: gain longer − gain notebook 03"]
    want = np.mean((long["grnn"]["iou"][:, 3] - long["grnn"]["iou"][:, 0])
                   - (short["grnn"]["iou"][:, 3] - short["grnn"]["iou"][:, 0]))
    assert gain["mean"] == pytest.approx(want) and gain["verdict"] == "holds"
    assert by["LSM+gt depth: gain longer − gain notebook 03"]["verdict"] == "reversed"
    moved = dict(long, grnn=dict(long["grnn"], scene=long["grnn"]["scene"][::-1]))
    with pytest.raises(ValueError, match="same test sequences"):
        longer.questions({"notebook 03": short, "longer": moved}, "single")
