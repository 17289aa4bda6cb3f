"""Segmentation, classification, matching and amodal projection (notebook 04), against hand-made
cases and independent computations."""
import numpy as np
import pytest
import torch
from matplotlib.path import Path as PolygonPath
from scipy.spatial import ConvexHull

from garnet_lib import segmentation as sg
from garnet_lib.camera import Grid, ViewSphere, intrinsics, relative_rotation_torch
from garnet_lib.config import get_profile, multi_class_index
from garnet_lib.models import build_model, contrastive_embedding_loss, object_class_loss

S = 16


def two_blobs(gap: int = 2, noise: float = 0.1, seed: int = 0):
    """Two boxes of voxels (labels 1, 2) ``gap`` voxels apart, embeddings near two distinct points."""
    lab = np.zeros((S, S, S), np.int64)
    lab[3:9, 3:9, 2:7] = 1
    lab[3:9, 3:9, 7 + gap:12 + gap] = 2
    rng = np.random.default_rng(seed)
    emb = rng.normal(0, noise, (4, S, S, S))
    emb[0][lab == 1] += 3.0
    emb[1][lab == 2] += 3.0
    return lab, emb


def test_two_separated_blobs_are_clustered_perfectly():
    lab, emb = two_blobs()
    seg = sg.segment(emb, (lab > 0).astype(float), n_objects=2)
    m = sg.match_segments(seg, lab)
    assert m["mean"] == 1.0 and sorted(m["segment_of"]) == [1, 2]
    assert ((seg > 0) == (lab > 0)).all()


def test_oversegmented_blob_merges_back_and_touching_blobs_do_not():
    """One blob cut in 8 by k-means is merged into one; two blobs touching on one face, each
    with its own embedding, keep apart (their R is small: one face of contact)."""
    one = np.zeros((S, S, S), np.int64)
    one[2:14, 2:14, 2:14] = 1
    rng = np.random.default_rng(0)
    emb = rng.normal(0, 1.0, (4, S, S, S))  # no structure: k-means cuts the blob anywhere
    over = sg.oversegment(emb, one.astype(float), 8)
    assert over.max() == 8
    merged = sg.merge_clusters(over)
    assert merged.max() == 1 and ((merged > 0) == (one > 0)).all()

    lab = np.zeros((S, S, S), np.int64)
    lab[6:9, 6:9, 1:8] = 1  # two thin bars touching end to end: a 3x3 contact
    lab[6:9, 6:9, 8:15] = 2
    A = sg.adjacency(lab)
    # independent count: pairs of 26-neighbours across the plane between columns 7 and 8
    pairs = sum(1 for k in range(6, 9) for j in range(6, 9) for dk in (-1, 0, 1) for dj in (-1, 0, 1)
                if 6 <= k + dk < 9 and 6 <= j + dj < 9)
    assert A[1, 2] == A[2, 1] == pairs
    steps = sg.merge_sequence(lab)
    assert steps == [(1, 2, pairs / 63)]
    assert sg.merge_clusters(lab, threshold=1.5).max() == 2  # R = 25/63 < 1.5: kept apart
    assert sg.merge_clusters(lab, threshold=0.3).max() == 1  # a lower threshold merges them


def test_merge_ratio_of_two_halves_matches_the_flat_interface_count():
    """Two halves of an n^3 cube: 26-neighbour pairs across the interface = (3n - 2)^2, R = that / (n^3 / 2)."""
    n = 8
    lab = np.zeros((S, S, S), np.int64)
    lab[0:n, 0:n, 0:n // 2] = 1
    lab[0:n, 0:n, n // 2:n] = 2
    assert sg.adjacency(lab)[1, 2] == (3 * n - 2) ** 2
    assert sg.merge_sequence(lab)[0][2] == pytest.approx((3 * n - 2) ** 2 / (n ** 3 / 2))


def test_matching_gives_one_for_ground_truth_and_the_right_value_by_hand():
    lab, _ = two_blobs()
    m = sg.match_segments(lab, lab)
    assert m["mean"] == 1.0 and list(m["segment_of"]) == [1, 2]
    # swapped labels are matched back
    swapped = np.where(lab == 1, 2, np.where(lab == 2, 1, 0))
    assert sg.match_segments(swapped, lab)["mean"] == 1.0
    # hand-made: gt objects a (4 voxels) and b (4 voxels); prediction 1 = a's 4 + 2 of b, prediction 2 = b's other 2
    gt = np.zeros((4, 4, 4), np.int64)
    gt[0, 0, :4] = 1
    gt[1, 0, :4] = 2
    pred = np.zeros_like(gt)
    pred[0, 0, :4] = 1
    pred[1, 0, :2] = 1
    pred[1, 0, 2:] = 2
    m = sg.match_segments(pred, gt)
    # a-1: 4/6, b-2: 2/4; the alternative a-2: 0, b-1: 2/8 -> the first is optimal
    assert m["iou"] == pytest.approx([4 / 6, 2 / 4])
    assert m["mean"] == pytest.approx((4 / 6 + 2 / 4) / 2)


def test_empty_prediction_scores_zero_and_bad_inputs_are_clear_errors():
    lab, emb = two_blobs()
    empty = sg.segment(emb, np.zeros((S, S, S)), n_objects=2)
    assert empty.max() == 0
    m = sg.match_segments(empty, lab)
    assert m["mean"] == 0.0 and not np.isnan(m["mean"]) and list(m["segment_of"]) == [0, 0]
    with pytest.raises(ValueError, match="only 3 points"):
        sg.kmeans(np.zeros((3, 2)), 5)
    with pytest.raises(ValueError, match="same shape"):
        sg.match_segments(lab[:8], lab)
    with pytest.raises(ValueError, match="matching occupied"):
        sg.cluster_voxels(emb[:, :8], lab > 0, 2)
    with pytest.raises(ValueError, match="no object"):
        sg.match_segments(lab, np.zeros_like(lab))
    with pytest.raises(ValueError, match="n_objects"):
        sg.segment(emb, lab > 0, n_objects=0)
    with pytest.raises(ValueError, match="threshold"):
        sg.apply_merges(lab, [], threshold=-1)
    # fewer occupied voxels than clusters: every voxel its own segment (a defined result)
    few = np.zeros((S, S, S))
    few[0, 0, :3] = 1
    assert sg.segment(emb, few, n_objects=None).max() <= 3


def test_contrastive_loss_is_lower_for_separated_embeddings_than_for_shuffled_ones():
    lab, emb = two_blobs(noise=0.05)
    emb_t = torch.as_tensor(emb, dtype=torch.float32)[None]
    lab_t = torch.as_tensor(lab)[None]
    g = torch.Generator().manual_seed(0)
    good = contrastive_embedding_loss(emb_t, lab_t, 256, generator=g)
    perm = torch.randperm(S ** 3, generator=g)
    shuffled = emb_t.reshape(1, 4, -1)[..., perm].reshape(emb_t.shape)
    bad = contrastive_embedding_loss(shuffled, lab_t, 256, generator=torch.Generator().manual_seed(0))
    assert good < 0.2 * bad


def test_object_class_loss_equals_cross_entropy_of_mean_logits():
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 4, 4, 4)
    inst = torch.zeros(2, 4, 4, 4, dtype=torch.long)
    inst[0, :2] = 1
    inst[0, 2:] = 2
    inst[1, 1] = 1  # scene 1: object 2 absent (-1)
    classes = torch.tensor([[3, 0], [2, -1]])
    got = object_class_loss(logits, inst, classes)
    means = torch.stack([logits[0][:, :2].mean((1, 2, 3)), logits[0][:, 2:].mean((1, 2, 3)), logits[1][:, 1].mean((1, 2))])
    ref = torch.nn.functional.cross_entropy(means, torch.tensor([3, 0, 2]))
    torch.testing.assert_close(got, ref)
    with pytest.raises(ValueError, match="classes must be in"):
        object_class_loss(logits, inst, torch.tensor([[4, 0], [0, 0]]))


def test_segmentation_model_trains_its_heads():
    from garnet_lib.testing import synthetic_batch

    smoke = get_profile("smoke")
    b = synthetic_batch(smoke, B=2, T=2)
    b["object_categories"] = torch.tensor([[3, 5], [6, 4]])
    torch.manual_seed(0)
    model = build_model("grnn_seg", smoke)
    out = model(b)
    terms = model.auxiliary_loss(out, b)
    assert set(terms) == {"embedding", "class"} and all(torch.isfinite(v) for v in terms.values())
    sum(terms.values()).backward()
    assert model.unet.embed_out.weight.grad.abs().sum() > 0 and model.unet.class_out.weight.grad.abs().sum() > 0
    assert multi_class_index(b["object_categories"]).tolist() == [[0, 2], [3, 1]]


def test_segment_classes_take_the_argmax_of_the_mean_logits():
    lab = np.zeros((4, 4, 4), np.int64)
    lab[:2] = 1
    lab[2:] = 2
    logits = np.zeros((3, 2, 2, 2))  # half resolution: cell k covers voxels 2k, 2k+1
    logits[2, 0] = 1.0
    logits[1, 1] = 1.0
    assert list(sg.segment_classes(logits, lab)) == [-1, 2, 1]


def test_amodal_mask_of_a_voxel_box_equals_its_analytic_projection():
    """A box of voxels cast into two views equals the convex hull of its 8 projected corners,
    pixel centre by pixel centre (away from the hull's edge)."""
    sphere, grid, H = ViewSphere(), Grid(S, 1.0), 48
    lab = np.zeros((S, S, S), np.int64)
    k0, k1, j0, j1, i0, i1 = 3, 9, 5, 12, 2, 7
    lab[k0:k1, j0:j1, i0:i1] = 1
    v = grid.extent / S
    corners_ref = np.array([[i * v - 0.5, j * v - 0.5, k * v - 0.5] for i in (i0, i1) for j in (j0, j1) for k in (k0, k1)])
    K = intrinsics(H, sphere.fov_deg)
    c = np.arange(H) + 0.5
    U, V = np.meshgrid(c, c, indexing="xy")
    pix = np.stack([U.ravel(), V.ravel()], 1)
    ref = np.array([20.0, 0.0])
    for cur in (np.array([20.0, 0.0]), np.array([40.0, 60.0])):
        R = relative_rotation_torch(torch.tensor(ref).float(), torch.tensor(cur).float()).double().numpy()
        X = corners_ref @ R.T + [0, 0, sphere.radius]
        uv = X @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        hull = PolygonPath(uv[ConvexHull(uv).vertices])
        inside = hull.contains_points(pix).reshape(H, H)
        near_edge = (hull.contains_points(pix, radius=0.02) != hull.contains_points(pix, radius=-0.02)).reshape(H, H)
        got = sg.project_segments(lab, ref, cur, sphere, grid, H)
        assert got["amodal"].shape == (1, H, H)
        assert ((got["amodal"][0] != inside) & ~near_edge).sum() == 0
        assert (got["visible"] == 1).sum() == got["amodal"][0].sum()
        assert inside.sum() > 50


def test_visible_map_is_the_nearer_box_and_amodal_includes_the_hidden_part():
    sphere, grid, H = ViewSphere(), Grid(S, 1.0), 32
    lab = np.zeros((S, S, S), np.int64)
    lab[2:5, 6:10, 6:10] = 1  # near the reference camera (small k)
    lab[10:14, 4:12, 4:12] = 2  # behind it, larger
    p = sg.project_segments(lab, (20.0, 0.0), (20.0, 0.0), sphere, grid, H)
    front, back = p["amodal"][0], p["amodal"][1]
    assert (front & back).any()  # the back box is partly hidden
    assert (p["visible"][front] == 1).all()
    assert ((p["visible"] == 2) == (back & ~front)).all()


def test_boxes_and_mask_ious():
    a = np.zeros((8, 8), bool)
    a[1:3, 2:6] = True
    assert sg.mask_box(a) == (2, 1, 6, 3)
    assert sg.mask_box(np.zeros((4, 4), bool)) is None
    assert sg.box_iou((0, 0, 2, 2), (1, 0, 3, 2)) == pytest.approx(2 / 6)
    assert sg.box_iou(None, (0, 0, 1, 1)) == 0.0
    assert sg.mask_iou(a, a) == 1.0 and sg.mask_iou(np.zeros_like(a), np.zeros_like(a)) == 0.0


def test_majority_class_accuracy():
    r = sg.majority_class_accuracy([0, 1, 1, 2, -1], [1, 1, 0, 3])
    assert r == {"class": 1, "accuracy": 0.5}


def test_most_occluded_picks_one_view_per_object():
    am = {"item": np.array([0, 0, 0, 0, 1]), "object": np.array([1, 1, 2, 2, 1]),
          "occlusion": np.array([0.1, 0.6, 0.3, 0.2, 0.0])}
    assert list(sg.most_occluded(am)) == [False, True, True, False, True]


def test_contrastive_loss_over_views_is_the_mean_of_each_view_with_the_same_samples():
    torch.manual_seed(0)
    emb = torch.randn(2, 3, 4, 8, 8, 8)
    lab = torch.zeros(2, 8, 8, 8, dtype=torch.long)
    lab[:, 1:3] = 1
    lab[:, 5:7] = 2
    lab[1, 5:7] = 0  # scene 1: one object
    every = contrastive_embedding_loss(emb, lab, 64, generator=torch.Generator().manual_seed(3))
    each = [contrastive_embedding_loss(emb[:, t], lab, 64, generator=torch.Generator().manual_seed(3)) for t in range(3)]
    torch.testing.assert_close(every, torch.stack(each).mean())


def _hand_made_results(grow: float, n: int = 40, T: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.3, 0.5, (n, 1)) + grow * np.arange(T)[None]
    res = {k: base.copy() for k in ("occupancy_iou", "seg_iou_known", "seg_iou_estimated", "accuracy_known",
                                     "accuracy_estimated")}
    res["scene"] = np.arange(n) // 2
    th = np.array([0.5, 1.5, 3.0])
    res.update(sweep_thresholds=th, sweep_seg_iou=np.repeat(base[:, :, None], 3, 2),
               sweep_n_found=np.tile(np.array([1, 2, 3])[None, None], (n, T, 1)), n_objects=np.full(n, 2))
    return res


def test_table4_claims_verdicts_follow_the_numbers(tmp_path):
    from garnet_lib import claims

    up = claims.table4_claims(_hand_made_results(0.05), {"accuracy": 0.2}, out_dir=tmp_path)
    assert up.count("| holds |") == 4
    down = claims.table4_claims(_hand_made_results(-0.05), {"accuracy": 0.9})
    assert down.count("| reversed |") == 4
    flat = claims.table4_claims(_hand_made_results(0.0), {"accuracy": 0.2})
    assert flat.count("| not resolved |") == 3 and flat.count("| holds |") == 1
    assert (tmp_path / "table4_claims.csv").exists()


def test_table4_rows_and_merge_table(tmp_path):
    from garnet_lib import tables

    res = _hand_made_results(0.05)
    md = tables.table4_rows(res, {"accuracy": 0.25, "class": 0}, out_dir=tmp_path)
    assert "3D segmentation IoU, k known" in md and "| paper |" in md
    import csv

    rows = list(csv.DictReader(open(tmp_path / "table4.csv")))
    ours = next(r for r in rows if r["source"] == "ours" and r["metric"].startswith("3D voxel"))
    assert float(ours["view_4"]) == pytest.approx(res["occupancy_iou"][:, 3].mean())
    assert float(ours["view_4_lo"]) < float(ours["view_4"]) < float(ours["view_4_hi"])
    paper = next(r for r in rows if r["source"] == "paper" and r["metric"].startswith("3D segmentation IoU, k known"))
    assert float(paper["view_1"]) == pytest.approx(0.60)
    mt = tables.merge_threshold_table(res, out_dir=tmp_path)
    assert mt.count("\n") == 2 + 3
    exact = list(csv.DictReader(open(tmp_path / "04_merge_threshold.csv")))
    assert [float(r["exact"]) for r in exact] == [0.0, 1.0, 0.0]


class _Oracle(torch.nn.Module):
    """A 'model' that returns the ground truth: occupancy logits +-10 from ``occupancy``, embeddings
    one-hot of the instance labels, class logits one-hot of each object's class (both at full
    resolution: the pipeline takes any resolution that divides the grid's)."""

    output_frame = "reference"

    def forward(self, batch):
        B, T = batch["rgb"].shape[:2]
        occ = batch["occupancy"][:, None].expand(B, T, 1, *batch["occupancy"].shape[-3:])
        half = batch["instance_grid"].long()
        emb = torch.nn.functional.one_hot(half, 4).permute(0, 4, 1, 2, 3).float() * 3.0
        cls = multi_class_index(batch["object_categories"])
        lut = torch.cat([torch.zeros(B, 1, dtype=torch.long), cls.clamp(min=0)], 1)
        per_voxel = torch.gather(lut, 1, half.reshape(B, -1)).reshape(half.shape)
        logits = torch.nn.functional.one_hot(per_voxel, 4).permute(0, 4, 1, 2, 3).float() * 5.0
        rep = lambda x: x[:, None].expand(B, T, *x.shape[1:])  # noqa: E731
        return {"occupancy_logits": occ * 20.0 - 10.0, "embeddings": rep(emb), "class_logits": rep(logits)}


def _two_object_dataset():
    from garnet_lib.experiments import test_dataset
    from garnet_lib.testing import synthetic_batch  # noqa: F401  (the smoke data are rendered once per cache)

    return test_dataset(get_profile("smoke"), "multi", walks_per_scene=1)


def test_evaluation_of_a_perfect_model_scores_one(tmp_path, monkeypatch):
    """Fed the ground truth, the whole Table 4 pipeline scores 1 (k known), classifies every object,
    and its amodal masks equal the cast ground truth; the visible masks agree with the renderer's up
    to the 16^3 voxelization."""
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    smoke = get_profile("smoke")
    test = _two_object_dataset()
    res = sg.evaluate_segmentation(_Oracle(), test, 0.4, max_items=3)
    assert np.allclose(res["occupancy_iou"], 1.0)
    assert np.allclose(res["seg_iou_known"], 1.0) and np.allclose(res["accuracy_known"], 1.0)
    assert res["sweep_seg_iou"].shape == (3, smoke.data.seq_len, len(sg.default_thresholds()))
    am = sg.evaluate_amodal(_Oracle(), test, ViewSphere.from_config(smoke.data), Grid.from_config(smoke.data),
                            max_items=2)
    assert len(am["item"]) == 2 * smoke.data.seq_len * 2
    assert np.allclose(am["amodal_mask_iou"], 1.0) and np.allclose(am["amodal_box_iou"], 1.0)
    assert 0.5 < am["visible_mask_iou"].mean() < 1.0
    assert ((am["occlusion"] >= 0) & (am["occlusion"] <= 1)).all()
