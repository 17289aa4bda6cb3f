"""Helpers of the experiments: frame changes for display, mesh export."""
import numpy as np
import pytest
import torch
import trimesh

from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.experiments import export_mesh, world_to_reference
from garnet_lib.metrics import iou
from garnet_lib.voxels import PartOccupancy


def test_world_to_reference_matches_direct_voxelization():
    """A solid box voxelized in a world-aligned grid, resampled into three first-view frames,
    against the box voxelized directly in those frames."""
    from garnet_lib.scenes import Scene, SceneObject
    from garnet_lib.shapes import Part, Shape

    sphere = ViewSphere()
    box = trimesh.creation.box(extents=[0.5, 0.2, 0.3])
    box.apply_translation([0.1, 0.05, 0.0])
    occ = PartOccupancy(Scene("single", [SceneObject(Shape("chair", [Part("b", box, np.ones(3))], {}), "chair", 1)]))
    views = [0, 13, 40]
    direct = torch.from_numpy((occ.labels_in_frames([sphere.rotation(v) for v in views], 32, 1.0) > 0).astype(np.float32))
    world = occ.labels_in_frames([np.eye(3)], 32, 1.0)[0] > 0
    vol = torch.from_numpy(np.stack([world] * len(views)).astype(np.float32))[:, None, None]  # (B,T=1,1,S,S,S)
    angles = torch.tensor(sphere.all_angles()[views], dtype=torch.float32)[:, None]  # (B,1,2)
    moved = world_to_reference(vol, angles, Grid(32, 1.0))[:, 0, 0]
    scores = iou(moved, direct, 0.5)
    assert scores.min() > 0.8, scores  # resampling a 32^3 grid: about a voxel of error at the boundary
    # negative control: the inverse rotation puts the box elsewhere
    wrong = world_to_reference(vol, torch.stack([-angles[..., 0], angles[..., 1] + 90], -1), Grid(32, 1.0))[:, 0, 0]
    assert (iou(wrong, direct, 0.5) < scores - 0.2).all()


def test_export_mesh_of_a_sphere(tmp_path):
    S, r = 32, 0.3
    c = (np.arange(S) + 0.5) / S - 0.5
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    prob = (np.sqrt(x ** 2 + y ** 2 + (z - 0.1) ** 2) < r).astype(np.float32)
    path = export_mesh(prob, tmp_path / "s.ply", threshold=0.4, extent=1.0)
    mesh = trimesh.load(path)
    d = np.linalg.norm(mesh.vertices - [0, 0, 0.1], axis=1)
    assert np.abs(d - r).max() < 1.5 / S
    assert mesh.is_watertight
    assert abs(mesh.volume - 4 / 3 * np.pi * r ** 3) / (4 / 3 * np.pi * r ** 3) < 0.15
    with pytest.raises(ValueError, match="threshold"):
        export_mesh(np.zeros((8, 8, 8)), tmp_path / "e.ply", threshold=0.4)
    with pytest.raises(ValueError, match="cubic"):
        export_mesh(np.zeros((8, 8)), tmp_path / "e.ply", threshold=0.4)
    assert not (tmp_path / "e.ply").exists()


def test_tune_chooses_by_the_start_of_the_runs_and_the_winner_goes_on(tmp_path, monkeypatch):
    """Each setting trains its own run under the rule up to the tuning point (a third of the cap);
    the best held-out IoU so far wins; a rerun and :func:`tuned_setting` read the records back
    without training; the winner's run then goes on from its record, and the loser's stays put."""
    from garnet_lib import experiments
    from garnet_lib.config import get_profile
    from garnet_lib.experiments import baseline_budget, plateau_record, train_until_plateau, tune, tuned_setting

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    caps, chunks = baseline_budget(prof.train.iterations)
    grid = {"lsm": [{"pos_weight": 2.0}, {"pos_weight": 5.0}]}
    point = experiments.tuning_point(caps["lsm"], chunks["lsm"])
    assert point == -(-caps["lsm"] // 3) == 2 and chunks["lsm"] == 1
    assert tuned_setting("lsm", prof, "single", grid=grid) is None  # nothing tuned yet
    _rising(monkeypatch, [0.3, 0.4, 0.5, 0.45])  # setting 1: best 0.4 at 2; setting 2: best 0.5 at 1
    res = tune(prof, "single", grid=grid, progress=False)
    assert [r["setting"] for r in res["rows"]] == grid["lsm"] and res["best"] == {"lsm": {"pos_weight": 5.0}}
    assert [(r["iterations"], r["at"], r["iou"]) for r in res["rows"]] == [(2, 2, 0.4), (2, 1, 0.5)]
    for setting in grid["lsm"]:
        rec = plateau_record("lsm", prof, "single", overrides=setting)
        assert sorted(rec["val_iou"]) == [1, 2] and rec["stopped_at"] is None  # stopped at the point, not finished
        assert rec["seconds"][2] > rec["seconds"][1] > 0
    _rising(monkeypatch, [])  # a rerun measures nothing
    again = tune(prof, "single", grid=grid, progress=False)
    assert again["rows"] == [{**r, "seconds": 0.0} for r in res["rows"]]
    assert tuned_setting("lsm", prof, "single", grid=grid) == {"pos_weight": 5.0}
    _rising(monkeypatch, [0.44])  # the winner goes on from 2, whose check was no gain: one more, and it stops
    _, hist = train_until_plateau("lsm", prof, "single", None, max_iterations=caps["lsm"], chunk=chunks["lsm"],
                                  overrides={"pos_weight": 5.0}, progress=False)
    assert (hist["meta"]["plateau"]["stopped_at"], hist["meta"]["best_at"], len(hist["loss"])) == (3, 1, 3)
    assert sorted(plateau_record("lsm", prof, "single", overrides={"pos_weight": 2.0})["val_iou"]) == [1, 2]


def test_ours_fixed_count_with_checks_is_the_plain_run(tmp_path, monkeypatch):
    """train_with_checks measures the held-out IoU along a fixed count without stopping it, keeps
    the last model, and its run is the very run train_model trains straight (the same bytes)."""
    from garnet_lib.config import get_profile
    from garnet_lib.experiments import plateau_model, train_with_checks
    from garnet_lib.train import train_model

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    _rising(monkeypatch, [0.5, 0.4, 0.3])  # falling: the rule would stop; a fixed count does not
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    model, hist = train_with_checks("grnn", prof, "single", None, iterations=3, chunk=1, progress=False)
    rec = hist["meta"]["plateau"]
    assert (rec["stopped_at"], rec["best_at"], rec["keep"], len(hist["loss"])) == (3, 3, "last", 3)
    assert rec["val_iou_view1"] == {1: 0.25, 2: 0.2, 3: 0.15} and "fixed count of 3" in rec["reason"]
    assert not (next(tmp_path.glob("checkpoints/smoke-single-grnn-*")) / "best.pt").exists()
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "straight"))
    straight, _ = train_model("grnn", prof, "single", iterations=3, progress=False)
    assert all(torch.equal(v, straight.state_dict()[k]) for k, v in model.state_dict().items())
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    again, hist2 = plateau_model("grnn", prof, "single")
    assert hist2["meta"]["reused"] and all(torch.equal(v, again.state_dict()[k]) for k, v in model.state_dict().items())


def test_plateau_rule_waits_its_patience_and_keeps_the_best():
    from garnet_lib.experiments import plateau_stop

    # two checks in a row not 1% above the best: stops at the second; the highest is kept
    stop, best, reason = plateau_stop({250: 0.5, 500: 0.6, 750: 0.603, 1000: 0.604}, 250, 0.01, 2000, patience=2)
    assert (stop, best) == (1000, 1000) and "in 2 checks" in reason and "at 1000, is kept" in reason
    assert plateau_stop({250: 0.5, 500: 0.6, 750: 0.603}, 250, 0.01, 2000, patience=1)[:2] == (750, 750)
    assert plateau_stop({250: 0.5, 500: 0.6}, 250, 0.01, 2000) == (None, 500, "")  # must measure 750 next
    # a dip, then a real gain: the count starts again
    assert plateau_stop({250: 0.5, 500: 0.6, 750: 0.55, 1000: 0.65}, 250, 0.01, 2000)[0] is None
    # the best is kept, not the last
    assert plateau_stop({250: 0.5, 500: 0.6, 750: 0.58, 1000: 0.59}, 250, 0.01, 2000)[:2] == (1000, 500)
    stop, best, reason = plateau_stop({250: 0.5, 500: 0.6, 600: 0.7}, 250, 0.01, 600)
    assert (stop, best) == (600, 600) and "cap of 600" in reason and "still improving" in reason
    assert "still improving" not in plateau_stop({250: 0.5, 500: 0.6, 600: 0.6}, 250, 0.01, 600)[2]
    # a fixed count (patience None): never stopped early, the last kept
    falling = {250: 0.6, 500: 0.5, 750: 0.4, 1000: 0.3}
    assert plateau_stop(falling, 250, 0.01, 1000, patience=None)[:2] == (1000, 1000)
    assert plateau_stop({250: 0.6, 500: 0.5, 750: 0.4}, 250, 0.01, 1000, patience=None) == (None, None, "")


def test_plateau_next_is_the_first_unmeasured_point_of_the_grid():
    from garnet_lib.experiments import plateau_grid, plateau_next

    assert plateau_next({}, 250, 1000) == 250
    assert plateau_next({250: 1.0, 500: 0.9}, 250, 1000) == 750
    assert plateau_next({250: 1.0, 500: 0.9, 600: 0.8}, 250, 600) is None  # the cap is a point of the grid
    assert plateau_next({4: 1.0, 8: 0.9, 12: 0.8}, 13, 80) == 13  # a record written under another chunk
    assert plateau_grid(250, 600) == [250, 500, 600] and plateau_grid(250, 750) == [250, 500, 750]


def _rising(monkeypatch, scores):
    """held_out_score returns the given scores in turn (threshold 0.4)."""
    from garnet_lib import experiments

    it = iter(scores)

    def score(*a, **k):
        iou = next(it)
        return {"iou": iou, "threshold": 0.4, "iou_view1": iou / 2}

    monkeypatch.setattr(experiments, "held_out_score", score)


def test_train_until_plateau_continues_a_compatible_record_and_refuses_another(tmp_path, monkeypatch):
    """A record written under another chunk or cap is continued (``extend=True``) when this rule's
    grid can still be measured, and refused by the run store when the run is past a point it needs:
    a stored run is never cut to a shorter request (:class:`RunLengthError`, nothing written)."""
    import json

    from garnet_lib.checkpoints import RunLengthError
    from garnet_lib.config import get_profile
    from garnet_lib.experiments import train_until_plateau, val_dataset

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    _rising(monkeypatch, [1 - 1 / (n + 1) for n in range(1, 30)])  # always improving: only the cap stops
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    val = val_dataset(prof, "single")
    kw = dict(progress=False)
    _, hist = train_until_plateau("lstm", prof, "single", val, max_iterations=2, chunk=1, **kw)
    assert sorted(hist["meta"]["plateau"]["val_iou"]) == [1, 2] and hist["meta"]["best_at"] == 2
    # every 2, at most 4: iteration 2 is measured, 4 is ahead of the run; it trains on to 4
    _, hist = train_until_plateau("lstm", prof, "single", val, max_iterations=4, chunk=2, **kw)
    assert len(hist["loss"]) == 4 and sorted(hist["meta"]["plateau"]["val_iou"]) == [1, 2, 4]
    path = next(tmp_path.glob("checkpoints/smoke-single-lstm-*/plateau.json"))
    before, ckpt = path.read_text(), (path.parent / "checkpoint.pt").read_bytes()
    # every 3: iteration 3 was never measured and the run is at 4; refused, nothing written
    with pytest.raises(RunLengthError, match=r"every 3 iterations, at most 9\) needs the run at iteration 3; "
                                             r"its record plateau.json has measurements at \[1, 2, 4\]"
                                             r"(.|\n)*finished run of 4 iterations(.|\n)*retrain=True"):
        train_until_plateau("lstm", prof, "single", val, max_iterations=9, chunk=3, **kw)
    assert path.read_text() == before and (path.parent / "checkpoint.pt").read_bytes() == ckpt
    # retrain starts the run over under the new rule
    _, hist = train_until_plateau("lstm", prof, "single", val, max_iterations=6, chunk=3, retrain=True, **kw)
    assert sorted(map(int, json.loads(path.read_text())["val_iou"])) == [3, 6] and len(hist["loss"]) == 6


def test_the_best_model_is_kept_and_reused_by_notebook_06(tmp_path, monkeypatch):
    """The rule stops two checks after the best (patience 2) and returns the best model, not the
    last; notebook 06 (:func:`noise_study.train_models`) reuses notebook 03's LSM as the rule kept it;
    a request for another length is refused by the run store and changes nothing."""
    from garnet_lib import experiments, noise_study
    from garnet_lib.checkpoints import RunLengthError
    from garnet_lib.config import get_profile
    from garnet_lib.experiments import plateau_path, plateau_record, train_until_plateau, val_dataset
    from garnet_lib.train import train_model

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    _rising(monkeypatch, [0.5, 0.6, 0.55, 0.58])  # best at 2, then two checks without a gain
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    over = {"pos_weight": 3.0}
    assert plateau_record("lsm", prof, "single", overrides=over) is None
    kept, hist = train_until_plateau("lsm", prof, "single", val_dataset(prof, "single"), max_iterations=5,
                                     chunk=1, overrides=over, progress=False)
    record = plateau_record("lsm", prof, "single", overrides=over)
    assert (record["stopped_at"], record["best_at"]) == (4, 2) and len(hist["loss"]) == 4
    assert record["val_iou"] == {1: 0.5, 2: 0.6, 3: 0.55, 4: 0.58} and hist["meta"]["best_at"] == 2
    assert not hist["meta"]["reused"]  # trained by this call, although its best model was read back
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "straight"))  # the same run trained to 2 alone
    two, _ = train_model("lsm", prof, "single", iterations=2, overrides={"train": over}, progress=False)
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    assert all(torch.equal(v, two.state_dict()[k]) for k, v in kept.state_dict().items())
    out = noise_study.train_models(prof, "single", iterations=1, lsm={"overrides": over, "iterations": None, "cap": 5},
                                   progress=False)
    assert all(torch.equal(v, two.state_dict()[k]) for k, v in out["lsm"][0].state_dict().items())
    assert out["lsm"][1]["meta"]["reused"] and out["lsm"][1]["meta"]["best_at"] == 2
    out = noise_study.train_models(prof, "single", iterations=1, progress=False,
                                   lsm={"overrides": {"pos_weight": 7.0}, "iterations": None, "cap": 2})
    assert len(out["lsm"][1]["loss"]) == 2  # no record for this setting: its cap
    ckpt = plateau_path("lsm", prof, "single", overrides=over).parent / "checkpoint.pt"
    before = ckpt.read_bytes()
    with pytest.raises(RunLengthError, match="finished run of 4 iterations, and 5 iterations were asked for"):
        noise_study.train_models(prof, "single", iterations=1, progress=False,
                                 lsm={"overrides": over, "iterations": 5, "cap": 5})
    assert ckpt.read_bytes() == before
    (ckpt.parent / "best.pt").unlink()
    with pytest.raises(FileNotFoundError, match="best model is at iteration 2"):
        experiments.plateau_model("lsm", prof, "single", overrides=over)


def test_train_until_plateau_resumes_from_its_record(tmp_path, monkeypatch):
    import json

    from garnet_lib.checkpoints import RunLengthError
    from garnet_lib.config import get_profile
    from garnet_lib.experiments import train_until_plateau, val_dataset

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    val = val_dataset(prof, "single")
    model, hist = train_until_plateau("lstm", prof, "single", val, max_iterations=3, chunk=1, patience=1,
                                      progress=False)
    rec = hist["meta"]["plateau"]
    assert len(hist["loss"]) == rec["stopped_at"] and sorted(rec["val_iou"]) == list(range(1, rec["stopped_at"] + 1))
    assert not hist["meta"].get("reused")  # trained here: notebook 03's cost record counts it as run
    assert all(0.1 <= t <= 0.9 for t in rec["val_threshold"].values())
    path = next(tmp_path.glob("checkpoints/smoke-single-lstm-*/plateau.json"))
    assert {int(k): v for k, v in json.loads(path.read_text())["val_iou"].items()} == rec["val_iou"]
    again, hist2 = train_until_plateau("lstm", prof, "single", val, max_iterations=3, chunk=1, patience=1,
                                       progress=False)
    assert hist2["meta"].get("reused") and hist2["meta"]["plateau"] == rec  # read back, not retrained
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in model.state_dict().items())
    with pytest.raises(ValueError, match="max_iterations >= chunk"):
        train_until_plateau("lstm", prof, "single", val, max_iterations=1, chunk=2, progress=False)
    if rec["stopped_at"] > 1:  # a lower cap than the cached run's: a clear error that names the folder
        n = rec["stopped_at"]
        with pytest.raises(RunLengthError, match=rf"at most {n - 1}\) needs the run at iteration {n - 1}.*"
                                                 rf"smoke-single-lstm-.*finished run of {n} iterations"):
            train_until_plateau("lstm", prof, "single", val, max_iterations=n - 1, chunk=1, patience=1,
                                progress=False)


def test_baseline_budget_caps_are_checks_and_follow_ours_iterations():
    from garnet_lib.experiments import BASELINE_BUDGET, baseline_budget, plateau_grid

    caps, chunks = baseline_budget(750)  # the cpu profile's
    assert caps == {"lstm": 2000, "lsm": 750, "lsm_depth": 750} and chunks == {"lstm": 250, "lsm": 125, "lsm_depth": 125}
    for it in (1, 2, 6, 10, 750, 10000):
        caps, chunks = baseline_budget(it)
        assert set(caps) == set(chunks) == set(BASELINE_BUDGET)
        for name in caps:
            assert chunks[name] >= 1 and caps[name] >= chunks[name]
            grid = plateau_grid(chunks[name], caps[name])
            assert grid[-1] == caps[name] and all(b > a for a, b in zip(grid, grid[1:]))
            num, den = BASELINE_BUDGET[name]["cap"]
            assert caps[name] == max(chunks[name], it * num // den)
            if it >= 6:  # room for the rule (patience 2) to stop a run at half its cap
                assert len(grid) >= 6
    with pytest.raises(ValueError, match="iterations >= 1"):
        baseline_budget(0)


def test_view_sensitivity_separates_first_view_models_from_integrating_ones():
    from garnet_lib.evaluation import view_sensitivity

    B, T, S = 2, 4, 8
    g = torch.Generator().manual_seed(0)
    batch = {"rgb": torch.rand(B, T, 3, 8, 8, generator=g), "depth": torch.rand(B, T, 1, 8, 8, generator=g),
             "mask": torch.ones(B, T, 1, 8, 8), "angles": torch.rand(B, T, 2, generator=g),
             "views": torch.arange(T).repeat(B, 1)}

    def first_only(b):  # sees view 1 only: every later prediction is the same
        x = b["rgb"][:, :1].mean(dim=(2, 3, 4)).reshape(B, 1, 1, 1, 1, 1)
        return x.expand(B, T, 1, S, S, S)

    def running_mean(b):  # averages the views seen so far
        m = b["rgb"].mean(dim=(2, 3, 4)).cumsum(1) / torch.arange(1, T + 1)
        return m.reshape(B, T, 1, 1, 1, 1).expand(B, T, 1, S, S, S)

    a = view_sensitivity(first_only, batch, threshold=0.5)
    assert a["change"] == [0.0] * T and a["later_views"] == 0.0 and a["flipped"] == [0.0] * T
    b = view_sensitivity(running_mean, batch, threshold=0.5)
    expected = (running_mean(batch)[:, -1] - first_only(batch)[:, -1]).abs().mean().item()
    assert b["later_views"] == pytest.approx(expected) and b["later_views"] > 0
    assert b["change"][0] == 0.0 and b["change"][-1] > 0


def test_one_pass_scores_a_world_grid_model_in_both_frames():
    """evaluate_reference(also_world=True) scores one forward pass twice; each score equals the
    separate evaluation it replaces (world: against the world voxelization; reference: resampled)."""
    from functools import partial

    from garnet_lib.config import get_profile
    from garnet_lib.data import ViewSequenceDataset
    from garnet_lib.evaluation import evaluate, evaluate_reference, reference_frame_probs
    from garnet_lib.testing import synthetic_arrays

    profile = get_profile("smoke")
    S = profile.data.grid_size
    data = ViewSequenceDataset(synthetic_arrays(profile, n=5), profile.data, seq_len=3, walks_per_scene=1, seed=3)
    calls = []

    class WorldModel(torch.nn.Module):
        output_frame = "world"

        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            c = torch.linspace(-1, 1, S)
            self.field = (c[:, None, None] ** 2 + 0.5 * c[None, :, None] + c[None, None, :] ** 3)  # not symmetric

        def forward(self, batch):
            calls.append(1)
            B, T = batch["angles"].shape[:2]
            shift = batch["rgb"].float().mean(dim=(2, 3, 4)).reshape(B, T, 1, 1, 1, 1) / 255.0
            return {"occupancy_probs": torch.sigmoid(4 * (0.4 - self.field - 0.2 * shift)).expand(B, T, 1, S, S, S)}

    model, grid = WorldModel(), Grid.from_config(profile.data)
    ref, world = evaluate_reference(model, data, 0.4, grid, also_world=True, batch_size=2, amp="off")
    assert len(calls) == 3  # 5 sequences in batches of 2: one forward pass each
    assert np.array_equal(world["iou"], evaluate(model, data, 0.4, batch_size=2, amp="off")["iou"])
    sep = evaluate(partial(reference_frame_probs, model, grid=grid), data, 0.4, frame="reference", batch_size=2, amp="off")
    assert np.array_equal(ref["iou"], sep["iou"]) and not np.array_equal(ref["iou"], world["iou"])
    assert (ref["frame"], world["frame"]) == ("reference", "world") and ref["category"] is not world["category"]
    assert np.array_equal(evaluate_reference(model, data, 0.4, grid, batch_size=2, amp="off")["iou"], ref["iou"])
    with pytest.raises(TypeError, match="batchsize"):
        evaluate_reference(model, data, 0.4, grid, batchsize=2)
    # a first-view-frame model has no world score
    model.output_frame = "reference"
    res, none = evaluate_reference(model, data, 0.4, grid, also_world=True, batch_size=2, amp="off")
    assert none is None and res["frame"] == "reference"


def test_space_carving_ignores_autocast():
    """Carving is geometry: the same probabilities in fp32 and under evaluation's bf16 autocast."""
    from garnet_lib.carving import SpaceCarving
    from garnet_lib.config import get_profile
    from garnet_lib.data import collate, ViewSequenceDataset
    from garnet_lib.testing import synthetic_arrays

    profile = get_profile("smoke")
    data = ViewSequenceDataset(synthetic_arrays(profile, n=2), profile.data, seq_len=3, walks_per_scene=1, seed=1)
    batch = collate([data[0], data[1]])
    carve = SpaceCarving(profile.data, carve_behind_table=True)
    fp32 = carve(batch)["occupancy_probs"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = carve(batch)["occupancy_probs"]
    assert bf16.dtype == fp32.dtype == torch.float32 and torch.equal(bf16, fp32)


def test_learnt_input_ablation_with_true_inputs_is_the_gt_depth_network():
    """Fed the true depth and mask, a learnt-depth model's 3D part scores exactly what the same
    weights score in a plain GRNN that reads depth and mask from the batch; the other variants
    differ from it and from each other, and the model's own depthnet is back afterwards."""
    from garnet_lib.camera import Grid
    from garnet_lib.config import get_profile
    from garnet_lib.data import ViewSequenceDataset
    from garnet_lib.evaluation import LEARNT_INPUT_VARIANTS, evaluate_reference, learnt_input_ablation, true_inputs
    from garnet_lib.models import build_model
    from garnet_lib.testing import synthetic_arrays

    profile = get_profile("smoke")
    grid = Grid.from_config(profile.data)
    data = ViewSequenceDataset(synthetic_arrays(profile, n=4), profile.data, seq_len=3, walks_per_scene=1, seed=5)
    torch.manual_seed(0)
    learnt, plain = build_model("grnn_learnt_depth", profile).eval(), build_model("grnn", profile).eval()
    plain.load_state_dict({k: v for k, v in learnt.state_dict().items() if not k.startswith("depthnet.")})
    kw = dict(threshold=0.4, grid=grid, batch_size=2, amp="off")
    res = learnt_input_ablation(learnt, data, **kw)
    assert list(res) == list(LEARNT_INPUT_VARIANTS)
    np.testing.assert_array_equal(res["true both"]["iou"], evaluate_reference(plain, data, **kw)["iou"])
    ious = [res[v]["iou"] for v in LEARNT_INPUT_VARIANTS]
    assert all(not np.array_equal(a, b) for i, a in enumerate(ious) for b in ious[i + 1:])
    # nested: leaving the inner block gives the outer substitution back, not the model's own
    with true_inputs(learnt, depth=True, mask=True):
        with true_inputs(learnt, depth=False, mask=True):
            pass
        np.testing.assert_array_equal(evaluate_reference(learnt, data, **kw)["iou"], res["true both"]["iou"])
    # restored: the model's own prediction again
    np.testing.assert_array_equal(evaluate_reference(learnt, data, **kw)["iou"], res["predicted"]["iou"])
    with pytest.raises(ValueError, match="needs a model with a depthnet"):
        with true_inputs(plain, depth=True, mask=True):
            pass
    with pytest.raises(ValueError, match="unknown variants"):
        learnt_input_ablation(learnt, data, variants=("oracle",), **kw)


def test_learnt_depth_starts_from_ours_or_from_the_depthnet_alone(tmp_path, monkeypatch):
    """``learnt_depth_init``: ``"ours"`` initializes ours + learnt depth from the trained grnn and the
    pretrained depthnet, ``"depthnet"`` from the depthnet alone (its 3D part is not the grnn's); a
    bad value is refused before anything trains."""
    import torch

    from garnet_lib.config import get_profile
    from garnet_lib.experiments import run_reconstruction

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    kw = dict(iterations={"grnn": 2, "grnn_learnt_depth": 0}, pretrain_depth=2, eval_walks=1, progress=False)
    with pytest.raises(ValueError, match="learnt_depth_init must be one of"):
        run_reconstruction(prof, "multi", ["grnn", "grnn_learnt_depth"], learnt_depth_init="grnn", **kw)
    assert not list(tmp_path.glob("checkpoints/*"))
    ours = run_reconstruction(prof, "multi", ["grnn", "grnn_learnt_depth"], **kw)
    alone = run_reconstruction(prof, "multi", ["grnn_learnt_depth"], learnt_depth_init="depthnet", **kw)
    dn_id = ours["histories"]["grnn_learnt_depth"]["meta"]["init"][-1]
    assert ours["histories"]["grnn_learnt_depth"]["meta"]["init"] == [
        f"{ours['histories']['grnn']['meta']['hash']}@2", dn_id]
    assert alone["histories"]["grnn_learnt_depth"]["meta"]["init"] == [dn_id]
    # 0 iterations: the initialized models themselves
    grnn, a, b = (ours["models"]["grnn"].state_dict(), ours["models"]["grnn_learnt_depth"].state_dict(),
                  alone["models"]["grnn_learnt_depth"].state_dict())
    dn = ours["models"]["depthnet"].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in dn)  # both start from the same pretrained depthnet
    assert all(torch.equal(a[k], grnn[k]) for k in grnn)
    assert any(not torch.equal(b[k], grnn[k]) for k in grnn)


def test_every_model_is_scored_at_its_own_val_threshold_and_at_the_fixed_one(tmp_path, monkeypatch):
    """run_reconstruction picks each model's threshold on the val split (threshold_sweep, the best
    mean IoU after the last view) and scores the test split at it and at the fixed threshold."""
    from garnet_lib.camera import Grid
    from garnet_lib.carving import SpaceCarving
    from garnet_lib.config import get_profile
    from garnet_lib.evaluation import best_threshold, evaluate_reference, threshold_sweep
    from garnet_lib.experiments import FIXED, run_reconstruction, val_dataset

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    prof = get_profile("smoke").with_overrides(train={"amp": "off"})
    run = run_reconstruction(prof, "single", ["grnn", "lsm"], iterations=2, eval_walks=1, progress=False,
                             extra_methods={"carving": SpaceCarving(prof.data)})
    grid = Grid.from_config(prof.data)
    val = val_dataset(prof, "single")
    for name in ("grnn", "lsm"):
        model = run["models"][name]
        chosen = best_threshold(threshold_sweep(model, val, grid=grid))  # lsm: in the first view's frame
        assert run["thresholds"][name] == chosen and run["results"][name]["threshold"] == chosen
        fixed = run["results"][name + FIXED]
        assert fixed["threshold"] == prof.train.iou_threshold
        np.testing.assert_array_equal(fixed["iou"], evaluate_reference(model, run["test"], prof.train.iou_threshold,
                                                                       grid=grid)["iou"])
    assert "lsm@world" in run["results"] and "carving" + FIXED in run["results"] and "carving" in run["thresholds"]
