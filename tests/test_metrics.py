"""IoU (metrics), evaluation, Table 1 (reports) and space carving (analytic sphere scenes with exact depth maps)."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from garnet_lib.camera import ViewSphere, voxel_centers
from garnet_lib.carving import SpaceCarving, carve_sequence
from garnet_lib.config import CATEGORIES, get_profile
from garnet_lib.data import ViewSequenceDataset, collate
from garnet_lib.evaluation import depth_quality, evaluate
from garnet_lib.metrics import area_under_curve, iou, mean_per_view, per_category, per_view_iou
from garnet_lib.tables import paper_table1, paper_tables_path, table1_rows

# ---------------------------------------------------------------------------------------------
# Analytic scenes: a sphere (optionally above a table plane), exact z-depth from camera.py
# ---------------------------------------------------------------------------------------------


def ray_dirs_world(sphere: ViewSphere, view: int, H: int) -> np.ndarray:
    """(H, W, 3) world directions of pixel-center rays, scaled so that camera z = 1."""
    f = sphere.intrinsics(H)[0, 0]
    u, v = np.meshgrid(np.arange(H) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - H / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1)
    return d_cam @ sphere.rotation(view)  # R^T d


def analytic_depth(sphere: ViewSphere, views, H: int, rad: float, table_z: float | None = None):
    """(V, H, W) z-depth and object mask of a sphere of radius ``rad`` at the origin (+ table plane)."""
    depths, masks = [], []
    for view in views:
        C = sphere.camera_center(view)
        d = ray_dirs_world(sphere, view, H)
        a, b, c = (d ** 2).sum(-1), 2 * (d @ C), C @ C - rad ** 2
        disc = b * b - 4 * a * c
        t_s = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t_p = np.full((H, H), np.inf)
        if table_z is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (table_z - C[2]) / d[..., 2]
            t_p = np.where(t > 0, t, np.inf)
        t = np.minimum(t_s, t_p)  # with z-normalized directions, t is the z-depth
        depths.append(np.where(np.isfinite(t), t, 0.0))
        masks.append(np.isfinite(t_s) & (t_s <= t_p))
    return np.stack(depths).astype(np.float32), np.stack(masks)


def sphere_gt(S: int, E: float, rad: float) -> np.ndarray:
    return np.linalg.norm(voxel_centers(S, E), axis=-1) <= rad


def sphere_batch(data_cfg, views, rad=0.3, table_z=None) -> dict:
    sphere = ViewSphere.from_config(data_cfg)
    d, m = analytic_depth(sphere, views, data_cfg.image_size, rad, table_z)
    return {
        "depth": torch.from_numpy(d)[None, :, None],
        "mask": torch.from_numpy(m.astype(np.float32))[None, :, None],
        "angles": torch.tensor(sphere.all_angles()[np.asarray(views)], dtype=torch.float32)[None],
    }


def sphere_arrays(data_cfg, radii, categories) -> dict:
    """A data.py-style arrays dict of sphere scenes (all 54 views), for evaluate()."""
    sphere = ViewSphere.from_config(data_cfg)
    V, H, S = sphere.n_views, data_cfg.image_size, data_cfg.grid_size
    out = {k: [] for k in ("rgb", "depth", "instance", "labels", "labels_world", "categories")}
    for rad, cats in zip(radii, categories):
        d, m = analytic_depth(sphere, range(V), H, rad)
        gt = sphere_gt(S, data_cfg.grid_extent, rad).astype(np.uint8)  # rotation invariant
        out["rgb"].append(np.zeros((V, H, H, 3), np.uint8))
        out["depth"].append(d.astype(np.float16))
        out["instance"].append(m.astype(np.uint8))
        out["labels"].append(np.broadcast_to(gt, (V,) + gt.shape).copy())
        out["labels_world"].append(gt)
        out["categories"].append(np.array(cats, np.int8))
    return {k: np.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def cfg():
    return get_profile("cpu").data  # 64x64 images, 32^3 grid


# ---------------------------------------------------------------------------------------------
# IoU
# ---------------------------------------------------------------------------------------------


def test_iou_hand_computed():
    pred = torch.tensor([[0.1, 0.4, 0.5, 0.39, 0.9, 0.0],
                         [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    target = torch.tensor([[0, 1, 0, 1, 1, 0],
                           [0, 0, 0, 0, 0, 0],
                           [1, 0, 0, 0, 0, 0]], dtype=torch.float32)
    # row 0 at p >= 0.4: pred {1, 2, 4}, target {1, 3, 4}: |inter| = 2, |union| = 4
    out = iou(pred, target, threshold=0.4)
    assert out.shape == (3,)
    assert out[0].item() == pytest.approx(0.5)
    assert out[1].item() == 1.0  # empty vs empty
    assert out[2].item() == 0.0
    # 0.4 itself counts as occupied (p >= threshold): at 0.41 row 0 becomes {2, 4} vs {1, 3, 4}
    assert iou(pred, target, threshold=0.41)[0].item() == pytest.approx(1 / 4)
    # booleans are taken as they are; numpy works too
    assert iou(pred.numpy() >= 0.4, target.numpy(), threshold=0.99)[0].item() == pytest.approx(0.5)


def test_iou_matches_sklearn():
    sk = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    prob = rng.random((5, 1, 6, 6, 6))
    tgt = (rng.random((5, 1, 6, 6, 6)) < 0.3).astype(np.float32)
    ours = iou(torch.from_numpy(prob), torch.from_numpy(tgt), 0.4).numpy()
    ref = [sk.jaccard_score(tgt[b].ravel().astype(int), (prob[b].ravel() >= 0.4).astype(int)) for b in range(5)]
    np.testing.assert_allclose(ours, ref, rtol=1e-12)


def test_per_view_iou_and_summaries():
    rng = np.random.default_rng(1)
    tgt = torch.from_numpy((rng.random((3, 1, 4, 4, 4)) < 0.4).astype(np.float32))
    pred = torch.from_numpy(rng.random((3, 4, 1, 4, 4, 4)))
    pv = per_view_iou(pred, tgt, 0.4)
    assert pv.shape == (3, 4)
    for b in range(3):
        for t in range(4):
            assert pv[b, t].item() == pytest.approx(iou(pred[b, t][None], tgt[b][None], 0.4).item())
    res = {"iou": np.array([[0.2, 0.4], [0.6, 0.8], [1.0, 1.0]]),
           "categories": np.array([[0, -1], [3, 4], [4, -1]])}
    np.testing.assert_allclose(mean_per_view(res), [0.6, 0.7333333333])
    pc = per_category(res)
    assert set(pc) == {CATEGORIES[0], CATEGORIES[3], CATEGORIES[4]}
    np.testing.assert_allclose(pc[CATEGORIES[4]], [0.8, 0.9])  # the two-object scene counts for both
    np.testing.assert_allclose(pc[CATEGORIES[3]], [0.6, 0.8])
    assert area_under_curve([0.2, 0.4, 0.6, 0.8]) == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------
# Table 1
# ---------------------------------------------------------------------------------------------


def test_paper_table_is_package_data():
    p = paper_tables_path()
    assert p.exists() and "garnet_lib" in p.parts and "shared" not in p.parts
    t1 = paper_table1()
    np.testing.assert_allclose(t1["single"]["LSM"], [0.63, 0.66, 0.68, 0.69])
    np.testing.assert_allclose(t1["multi"]["ours+learnt depth"], [0.45, 0.56, 0.60, 0.62])
    assert "ours+learnt depth" not in t1["single"]


def test_table1_rows_and_files(tmp_path):
    ours = {"single": {"grnn": np.array([0.5, 0.6, 0.7, 0.8]), "carving": np.array([0.2, 0.3, 0.4, 0.5])},
            "multi": {"grnn": {"iou": np.array([[0.4, 0.5, 0.6, 0.7]] * 2)}}}
    rows = table1_rows(ours, out_dir=tmp_path, name="t1")
    by = {(r["method"], r["source"]): r for r in rows}
    assert by[("ours+gt depth", "ours")]["single_view_2"] == pytest.approx(0.6)
    assert by[("ours+gt depth", "ours")]["single_auc"] == pytest.approx(0.65)
    assert by[("ours+gt depth", "ours")]["multi_view_4"] == pytest.approx(0.7)
    assert by[("ours+gt depth", "paper")]["single_view_1"] == pytest.approx(0.55)
    assert by[("ours+gt depth", "paper")]["multi_auc"] == pytest.approx(np.mean([0.47, 0.58, 0.62, 0.64]))
    assert math.isnan(by[("space carving (no learning)", "ours")]["multi_view_1"])
    assert ("space carving (no learning)", "paper") not in by
    assert math.isnan(by[("ours+learnt depth", "paper")]["single_view_1"])
    assert [r["method"] for r in rows][:2] == ["1D-LSTM", "LSM"]  # the paper's row order
    with open(tmp_path / "t1.csv") as f:
        back = list(csv.DictReader(f))
    assert len(back) == len(rows) and back[0]["source"] == "paper"
    md = (tmp_path / "t1.md").read_text()
    assert "| ours+gt depth | ours | 0.50 | 0.60 | 0.70 | 0.80 | 0.65 | 0.40 |" in md
    assert "single view-1" in md and "multi AUC" in md


# ---------------------------------------------------------------------------------------------
# Space carving
# ---------------------------------------------------------------------------------------------


def test_carving_sphere_many_views_approaches_sphere(cfg):
    S, E, rad = cfg.grid_size, cfg.grid_extent, 0.3
    views = np.arange(54)
    occ = carve_sequence(sphere_batch(cfg, views, rad), cfg)
    assert occ.shape == (1, 54, 1, S, S, S)
    assert set(torch.unique(occ).tolist()) <= {0.0, 1.0}
    gt = torch.from_numpy(sphere_gt(S, E, rad)).float()[None, None]
    pv = per_view_iou(occ, gt, 0.5)[0]
    assert pv[-1] > 0.93, pv[-1]
    assert pv[-1] > pv[0] + 0.4  # one view leaves everything behind the sphere
    # occupancy only shrinks with more views
    assert torch.all(occ[:, 1:] <= occ[:, :-1])
    # never removes a truly occupied voxel, except within one voxel of the sphere's surface
    removed = (occ[0, -1, 0] == 0).numpy() & sphere_gt(S, E, rad)
    dist = np.linalg.norm(voxel_centers(S, E), axis=-1)
    assert np.all(dist[removed] > rad - E / S)
    assert removed.sum() < 0.06 * sphere_gt(S, E, rad).sum()


def test_carving_four_views_and_unseen_choice(cfg):
    S, E, rad = cfg.grid_size, cfg.grid_extent, 0.25
    sphere = ViewSphere.from_config(cfg)
    views = sphere.random_walk(np.random.default_rng(3), 4)
    batch = sphere_batch(cfg, views, rad)
    gt = torch.from_numpy(sphere_gt(S, E, rad)).float()[None, None]
    occ = carve_sequence(batch, cfg)
    free_unseen = carve_sequence(batch, cfg, unseen="free")
    assert torch.all(free_unseen <= occ)  # unseen="free" only removes voxels no view has seen
    # the first view cannot see the grid's near corners: they stay occupied by default
    assert occ[0, 0, 0, 0, 0, 0] == 1 and free_unseen[0, 0, 0, 0, 0, 0] == 0
    pv = per_view_iou(occ, gt, 0.5)[0].numpy()
    assert np.all(np.diff(pv) >= -1e-9) and pv[-1] > pv[0]
    assert 0.1 < pv[0] < 0.8


def test_carving_table_frees_only_in_front(cfg):
    S, E, rad, table_z = cfg.grid_size, cfg.grid_extent, 0.2, -0.25
    sphere = ViewSphere.from_config(cfg)
    views = [sphere.view_index(2, 0)]  # elevation 60: the table fills most of the image
    batch = sphere_batch(cfg, views, rad, table_z=table_z)
    assert (batch["mask"] == 0).any() and ((batch["mask"] == 0) & (batch["depth"] > 0)).any()
    occ = carve_sequence(batch, cfg)[0, 0, 0]
    occ_all = carve_sequence(batch, cfg, carve_behind_table=True)[0, 0, 0]
    assert torch.all(occ_all <= occ)
    # voxels well below the table top, seen by the camera: kept by default, freed with the option
    R = torch.tensor(sphere.rotation(views[0]), dtype=torch.float32)
    world = torch.from_numpy(voxel_centers(S, E).reshape(-1, 3)).float() @ R  # grid -> world
    below = (world[:, 2] < table_z - 2 * E / S).reshape(S, S, S)
    above = (world[:, 2] > table_z + 2 * E / S).reshape(S, S, S)
    ball = torch.from_numpy(sphere_gt(S, E, rad))
    seen_below = below & (occ_all == 0)
    assert seen_below.sum() > 50
    assert torch.all(occ[seen_below] == 1)
    # above the table and outside the sphere's shadow, the table pixels do free space
    assert (occ[above & ~ball] == 0).float().mean() > 0.5
    assert torch.all(occ[ball & (torch.from_numpy(np.linalg.norm(voxel_centers(S, E), axis=-1)) < rad - E / S)] == 1)


# ---------------------------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------------------------


def test_evaluate_oracle_and_carving(cfg, tmp_path):
    arrays = sphere_arrays(cfg, radii=[0.2, 0.3, 0.25], categories=[[0, -1], [3, 5], [1, -1]])
    ds = ViewSequenceDataset(arrays, cfg, walks_per_scene=2, seed=7)

    def oracle(batch):
        T = batch["depth"].shape[1]
        return batch["occupancy"][:, None].expand(-1, T, -1, -1, -1, -1) * 0.6  # 0.6 >= 0.4

    res = evaluate(oracle, ds, batch_size=4, threshold=0.4)
    assert res["iou"].shape == (6, 4)
    np.testing.assert_allclose(res["iou"], 1.0)
    assert res["category"][1] == f"{CATEGORIES[3]}+{CATEGORIES[5]}" and res["frame"] == "reference"
    assert res["threshold"] == 0.4
    # with threshold 0.7 the oracle predicts nothing: IoU 0
    np.testing.assert_allclose(evaluate(oracle, ds, batch_size=4, threshold=0.7)["iou"], 0.0)

    carve = evaluate(SpaceCarving(cfg), ds, batch_size=3, threshold=0.4)
    direct = per_view_iou(carve_sequence(collate([ds[i] for i in range(6)]), cfg),
                          collate([ds[i] for i in range(6)])["occupancy"], 0.4)
    np.testing.assert_allclose(carve["iou"], direct.numpy())
    pv = mean_per_view(carve)
    assert np.all(np.diff(pv) >= -1e-9)


def test_threshold_sweep_equals_evaluate_at_each_threshold(cfg):
    from garnet_lib.evaluation import best_threshold, threshold_sweep

    arrays = sphere_arrays(cfg, radii=[0.2, 0.3, 0.25], categories=[[0, -1], [3, 5], [1, -1]])
    ds = ViewSequenceDataset(arrays, cfg, walks_per_scene=2, seed=7)
    carving = SpaceCarving(cfg)
    sweep = threshold_sweep(carving, ds, thresholds=(0.2, 0.5, 0.8), batch_size=3)
    assert sweep["iou"].shape == (3, 6, 4)
    for k, th in enumerate((0.2, 0.5, 0.8)):
        np.testing.assert_allclose(sweep["iou"][k], evaluate(carving, ds, batch_size=3, threshold=th)["iou"])

    def graded(batch):  # occupancy 0.6 inside, 0.3 on a one-voxel shell outside: best at 0.4 to 0.6
        occ = batch["occupancy"].float()
        shell = (torch.nn.functional.max_pool3d(occ, 3, stride=1, padding=1) - occ).clamp(min=0)
        T = batch["depth"].shape[1]
        return (0.6 * occ + 0.3 * shell)[:, None].expand(-1, T, -1, -1, -1, -1)

    g = threshold_sweep(graded, ds, thresholds=(0.2, 0.5, 0.7))
    np.testing.assert_allclose(g["iou"][1], 1.0)
    assert g["iou"][0].mean() < 1 and best_threshold(g) == 0.5 and best_threshold(g, view=1) == 0.5


def test_depth_quality_against_hand_computed_errors():
    """A depthnet stand-in whose predictions are known: errors and mask IoU computed by hand."""

    H = 4
    gt_depth = torch.full((1, 1, 1, H, H), 2.0)
    gt_mask = torch.zeros(1, 1, 1, H, H)
    gt_mask[..., :2, :] = 1.0  # top half foreground: 8 pixels

    class Fixed(torch.nn.Module):
        def forward(self, rgb):
            inv = torch.full((rgb.shape[0], 1, H, H), 1.0 / 2.5)  # depth 2.5: error 0.5 everywhere
            logits = torch.full((rgb.shape[0], 1, H, H), -10.0)
            logits[..., :3, :] = 10.0  # predicted mask: top 3 rows (12 pixels)
            return {"inv_depth": inv, "mask_logits": logits}

    class DS:
        def __len__(self):
            return 3

        def __getitem__(self, i):
            return {"rgb": torch.zeros(1, 3, H, H), "depth": gt_depth[0] * gt_mask[0], "mask": gt_mask[0]}

    q = depth_quality(Fixed(), DS(), batch_size=2)
    assert q["n_views"] == 3
    assert abs(q["depth_abs_error"] - 0.5) < 1e-6 and abs(q["depth_rel_error"] - 0.25) < 1e-6
    assert abs(q["mask_iou"] - 8 / 12) < 1e-6


def test_bootstrap_ci_equals_a_naive_resampling_of_scenes():
    from garnet_lib.metrics import bootstrap_ci

    rng = np.random.default_rng(5)
    scene = np.repeat(np.arange(30), rng.integers(1, 4, 30))  # 1-3 sequences per scene
    values = rng.random((len(scene), 4))
    ci = bootstrap_ci(values, scene, n_boot=300, seed=7)
    # naive: draw scene ids with the same generator, concatenate their sequences, average
    ids = np.unique(scene)
    draws = np.random.default_rng(7).integers(len(ids), size=(300, len(ids)))
    means = np.stack([np.concatenate([values[scene == ids[d]] for d in row]).mean(axis=0) for row in draws])
    assert np.allclose(ci["lo"], np.quantile(means, 0.025, axis=0))
    assert np.allclose(ci["hi"], np.quantile(means, 0.975, axis=0))
    assert np.allclose(ci["mean"], values.mean(axis=0))


def test_bootstrap_over_scenes_and_seeds_equals_a_naive_resampling_of_both():
    from garnet_lib.metrics import bootstrap_ci

    rng = np.random.default_rng(6)
    n_scenes, n_seeds = 12, 3
    scene = np.tile(np.repeat(np.arange(n_scenes), 2), n_seeds)  # 2 episodes per scene, for every seed
    runs = np.repeat(np.arange(n_seeds), 2 * n_scenes)
    values = rng.random((len(scene), 2)) + 0.3 * runs[:, None]  # the seeds differ
    ci = bootstrap_ci(values, scene, n_boot=200, seed=3, runs=runs)
    gen = np.random.default_rng(3)
    sd = gen.integers(n_scenes, size=(200, n_scenes))
    rd = gen.integers(n_seeds, size=(200, n_seeds))
    means = np.stack([np.concatenate([values[(scene == a) & (runs == b)] for a in s_row for b in r_row]).mean(0)
                      for s_row, r_row in zip(sd, rd)])
    assert np.allclose(ci["lo"], np.quantile(means, 0.025, axis=0))
    assert np.allclose(ci["hi"], np.quantile(means, 0.975, axis=0))
    scenes_only = bootstrap_ci(values, scene, n_boot=200, seed=3)
    assert ((ci["hi"] - ci["lo"]) > (scenes_only["hi"] - scenes_only["lo"])).all()  # the seeds' spread counts
    with pytest.raises(ValueError, match="runs"):
        bootstrap_ci(values, scene, runs=runs[:5])


def test_bootstrap_ci_matches_the_normal_interval_for_iid_data():
    from garnet_lib.metrics import bootstrap_ci

    x = np.random.default_rng(0).normal(0.5, 0.1, 400)
    ci = bootstrap_ci(x, np.arange(400))
    half = 1.96 * x.std(ddof=1) / np.sqrt(400)
    assert abs((ci["hi"] - ci["lo"]) / 2 - half) < 0.1 * half
    assert ci["lo"] < x.mean() < ci["hi"]
    with pytest.raises(ValueError, match="scene"):
        bootstrap_ci(np.zeros((3, 4)), np.zeros(2))


def test_table1_intervals_come_from_the_scene_bootstrap(tmp_path):
    from garnet_lib.metrics import bootstrap_ci

    rng = np.random.default_rng(2)
    res = {"iou": rng.random((40, 4)), "scene": np.repeat(np.arange(20), 2)}
    rows = table1_rows({"multi": {"lsm": res}}, out_dir=tmp_path, name="t1", include_paper=False)
    (row,) = rows
    ci = bootstrap_ci(res["iou"], res["scene"])
    auc = bootstrap_ci(res["iou"].mean(axis=1), res["scene"])
    assert row["multi_view_3_lo"] == pytest.approx(ci["lo"][2]) and row["multi_view_3_hi"] == pytest.approx(ci["hi"][2])
    assert row["multi_auc_lo"] == pytest.approx(auc["lo"]) and row["multi_auc_lo"] < row["multi_auc"] < row["multi_auc_hi"]
    assert math.isnan(row["single_view_1_lo"])
    md = (tmp_path / "t1.md").read_text()
    assert f"{row['multi_view_1']:.2f} [{row['multi_view_1_lo']:.2f}, {row['multi_view_1_hi']:.2f}]" in md
    assert "bootstrap intervals over test scenes" in md
    with open(tmp_path / "t1.csv") as f:
        assert "multi_view_4_hi" in next(csv.reader(f))


def test_table1_claims_verdicts_follow_the_paired_intervals():
    from garnet_lib.claims import table1_claims

    rng = np.random.default_rng(0)
    n, scene = 60, np.repeat(np.arange(30), 2)
    base = rng.random((n, 4)) * 0.5
    common = {"item": np.arange(n), "views": np.zeros((n, 4)), "scene": scene}
    res = {"single": {"grnn": dict(common, iou=base + 0.2),  # clearly above LSM after every view
                      "lsm": dict(common, iou=base + rng.normal(0, 0.01, (n, 4)))}}
    md = table1_claims(res)
    lines = {ln.split(" | ")[0].strip("| "): ln for ln in md.splitlines()[2:]}
    assert "reversed" in lines["LSM outperforms ours on the first input view"]
    line = [ln for ln in md.splitlines() if "after more views" in ln][0]
    assert line.rstrip(" |").endswith("holds") and "1D-LSTM" not in md  # missing models are skipped
    res["single"]["lsm"]["item"] = np.arange(n)[::-1]
    with pytest.raises(ValueError, match="same test sequences"):
        table1_claims(res)


def test_verdict_of_an_interval():
    from garnet_lib.metrics import verdict

    assert verdict(0.01, 0.2) == "holds"
    assert verdict(-0.3, -0.01) == "reversed"
    assert verdict(-0.01, 0.02) == "not resolved"
    assert verdict(0.0, 0.1) == "not resolved"  # an interval touching 0 does not resolve it
