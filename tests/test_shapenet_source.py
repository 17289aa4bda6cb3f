"""Data generation from a local ShapeNetCore v2 (a fake one, written here): wiring, splits, cache keys."""
import hashlib

import numpy as np
import pytest
import trimesh

from garnet_lib import data
from garnet_lib.camera import voxel_centers
from garnet_lib.config import CATEGORIES, get_profile
from garnet_lib.scenes import Scene, SceneObject
from garnet_lib.shapes import SHAPENET_BUCKETS, SHAPENET_ENV, SHAPENET_SYNSETS, ShapeNetSource, load_shapenet
from garnet_lib.utils import arrays_digest
from garnet_lib.voxels import voxelize

SMOKE = get_profile("smoke")


def bucket(model_id: str) -> int:  # the rule of SHAPENET_BUCKETS, computed independently
    return int(hashlib.sha256(model_id.encode()).hexdigest(), 16) % 10


def split_of(model_id: str) -> str:
    b = bucket(model_id)
    return "test" if b in (0, 1) else "val" if b == 2 else "train"


@pytest.fixture
def fake_shapenet(tmp_path, monkeypatch, isolated_cache):
    """Per category: 2 train, 1 test and 1 val models; boxes, one of them open (not watertight)."""
    root = tmp_path / "ShapeNetCore.v2"
    for ci, cat in enumerate(CATEGORIES):
        want = {"train": 2, "test": 1, "val": 1}
        k = 0
        while any(want.values()):
            mid = f"{cat}{k:03d}"
            k += 1
            if want[split_of(mid)] == 0:
                continue
            want[split_of(mid)] -= 1
            box = trimesh.creation.box(extents=[0.3 + 0.05 * ci, 0.2, 0.4])  # ShapeNet frame: +Y up
            if want["train"] == 1 and split_of(mid) == "train":  # one open model per category
                box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
            folder = root / SHAPENET_SYNSETS[cat] / mid / "models"
            folder.mkdir(parents=True)
            box.export(folder / "model_normalized.obj")
    monkeypatch.setenv(SHAPENET_ENV, str(root))
    return root


def test_models_are_split_by_id_and_never_shared(fake_shapenet):
    src = ShapeNetSource(fake_shapenet)
    for cat in CATEGORIES:
        splits = {s: set(src.model_ids(cat, s)) for s in ("train", "val", "test")}
        assert splits["train"] and splits["val"] and splits["test"]
        assert not (splits["train"] & splits["test"]) and not (splits["train"] & splits["val"])
        assert set().union(*splits.values()) == set(src.model_ids(cat))
        for s, ids in splits.items():
            assert all(split_of(m) == s for m in ids)
    assert SHAPENET_BUCKETS == {"test": (0, 1), "val": (2,)}


def test_scenes_use_the_split_models_and_the_cache_key_follows(fake_shapenet, monkeypatch):
    with_sn = data.dataset_dir("smoke", SMOKE.data, 0)
    for env in ("single", "multi"):
        for split in ("train", "test"):
            sc = data.make_split_scene(SMOKE.data, env, split, 0)
            for o in sc.objects:
                assert o.shape.params["source"] == "shapenet"
                assert split_of(o.shape.params["model_id"]) == split
    rec = data.generate_scene_record(SMOKE.data, "multi", "test", 1)
    assert (rec["labels"] > 0).any() and set(np.unique(rec["instance"])) <= {0, 1, 2}
    assert arrays_digest(rec) == arrays_digest(data.generate_scene_record(SMOKE.data, "multi", "test", 1))
    monkeypatch.delenv(SHAPENET_ENV)
    assert data.dataset_dir("smoke", SMOKE.data, 0) != with_sn  # procedural data keep their own cache
    assert data.make_split_scene(SMOKE.data, "single", "train", 0).objects[0].shape.params.get("source") != "shapenet"


def test_open_meshes_are_voxelized_by_majority_vote(fake_shapenet):
    """An open box (two faces missing) still fills its inside in the ground truth."""
    src = ShapeNetSource(fake_shapenet)
    shapes = [load_shapenet(fake_shapenet, c, m) for c in CATEGORIES for m in src.model_ids(c, "train")]
    open_shapes = [s for s in shapes if not s.params["watertight"]]
    assert len(open_shapes) == len(CATEGORIES)  # one per category, as the fixture wrote them
    shape = open_shapes[0].transformed(np.diag([0.8, 0.8, 0.8, 1.0]))
    lab = voxelize(Scene("single", [SceneObject(shape, shape.category, 1)]), np.eye(3), 16, 1.0)
    b = shape.bounds()
    c = voxel_centers(16, 1.0)
    inside = np.all((c > b[0] + 0.04) & (c < b[1] - 0.04), axis=-1)  # well inside the box
    outside = np.any((c < b[0] - 0.04) | (c > b[1] + 0.04), axis=-1)
    assert inside.any() and lab[inside].min() == 1 and lab[outside].max() == 0


def test_missing_models_are_a_clear_error(fake_shapenet, tmp_path, monkeypatch):
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv(SHAPENET_ENV, str(empty))
    with pytest.raises(FileNotFoundError, match="no ShapeNet"):
        data.make_split_scene(SMOKE.data, "single", "train", 0)
    monkeypatch.setenv(SHAPENET_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="not a folder"):
        data.make_split_scene(SMOKE.data, "single", "train", 0)
