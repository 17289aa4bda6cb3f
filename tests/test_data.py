"""Scenes, cached data sets and view-sequence datasets."""
import json

import numpy as np
import pytest

from garnet_lib.camera import ViewSphere
from garnet_lib.config import get_profile
from garnet_lib.data import (SPLITS, ViewSequenceDataset, collate, generate_scene_record, get_split,
                             make_split_scene)
from garnet_lib.scenes import make_scene
from garnet_lib.utils import arrays_digest


@pytest.fixture
def smoke(tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    return get_profile("smoke").with_overrides(data={"n_train": {"single": 4, "multi": 3},
                                                     "n_test": {"single": 2, "multi": 2}, "shard_size": 2})


def test_arrays_digest_is_sha256_of_names_dtypes_shapes_and_c_order_bytes():
    """Against the definition written out with hashlib and ``tobytes`` (which copies): strided and
    transposed views hash as their C-order copies, empty and 0-d arrays as their dtype and shape."""
    import hashlib

    rng = np.random.default_rng(0)
    arrays = {"b": rng.random((3, 4)).astype(np.float32)[:, ::2], "a": np.arange(6, dtype=np.int16).reshape(2, 3).T,
              "e": np.zeros((0, 3)), "s": np.array(5), "m": rng.random(7) > 0.5}
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    assert arrays_digest(arrays) == h.hexdigest()
    assert arrays_digest({**arrays, "b": arrays["b"].copy()}) == h.hexdigest()
    assert arrays_digest({**arrays, "s": np.array(5.0)}) != h.hexdigest()  # the dtype counts
    assert arrays_digest({**arrays, "e": np.zeros((3, 0))}) != h.hexdigest()  # the shape counts


def test_generation_is_deterministic():
    cfg = get_profile("smoke").data
    a = generate_scene_record(cfg, "multi", "train", 3, seed=7)
    b = generate_scene_record(cfg, "multi", "train", 3, seed=7)
    c = generate_scene_record(cfg, "multi", "train", 4, seed=7)
    assert arrays_digest(a) == arrays_digest(b)
    assert arrays_digest(a) != arrays_digest(c)


def test_splits_are_disjoint():
    cfg = get_profile("smoke").data

    def fingerprint(env, split, i):
        s = make_split_scene(cfg, env, split, i, seed=0)
        return tuple(np.round(np.concatenate([o.shape.bounds().ravel() for o in s.objects]), 6))

    for env in ("single", "multi"):
        train = {fingerprint(env, "train", i) for i in range(20)}
        test = {fingerprint(env, "test", i) for i in range(20)}
        assert len(train) == 20 and len(test) == 20
        assert not train & test


def test_multi_scenes_follow_the_paper_protocol():
    rng = np.random.default_rng(0)
    for _ in range(10):
        s = make_scene("multi", rng)
        assert s.n_objects == 2 and set(s.categories) <= {"helmet", "mug", "bowl", "camera"}
        c = [o.shape.bounds().mean(0)[:2] for o in s.objects]
        # on a line through the origin, on opposite sides
        cross = c[0][0] * c[1][1] - c[0][1] * c[1][0]
        assert abs(cross) < 1e-2 * (np.linalg.norm(c[0]) * np.linalg.norm(c[1]) + 1e-9) + 0.02
        assert np.dot(c[0], c[1]) < 0
        assert np.abs(s.bounds()).max() <= 0.47 + 1e-6
    with pytest.raises(ValueError, match="single, multi"):
        make_scene("kitchen", rng)
    with pytest.raises(ValueError, match="allowed: chair, car, airplane"):
        make_scene("single", rng, categories=["mug"])


def test_cache_roundtrip_manifest_and_corruption(smoke):
    cache = get_split(smoke, "single", "train")
    arrays = cache.load(workers=1, progress=False)
    assert arrays["rgb"].shape == (4, 54, 32, 32, 3) and arrays["labels"].shape == (4, 54, 16, 16, 16)
    man = json.loads(cache.manifest_path.read_text())
    assert [s["count"] for s in man["shards"]] == [2, 2]
    assert cache.is_valid(check_digests=True)
    # scene 2 of the cache is the scene generated on its own
    one = generate_scene_record(smoke.data, "single", "train", 2, seed=0)
    assert np.array_equal(arrays["labels"][2], one["labels"]) and np.array_equal(arrays["rgb"][2], one["rgb"])

    # a truncated shard is detected and regenerated, never silently used
    shard = cache.path / man["shards"][1]["file"]
    shard.write_bytes(shard.read_bytes()[:100])
    assert not cache.is_valid()
    again = cache.load(workers=1, progress=False)
    assert arrays_digest(again) == arrays_digest(arrays)

    # a shard with the right size but different content fails its digest
    other = cache.path / man["shards"][0]["file"]
    data = bytearray(other.read_bytes())
    data[len(data) // 2] ^= 0xFF
    other.write_bytes(bytes(data))
    again = cache.load(workers=1, progress=False)
    assert arrays_digest(again) == arrays_digest(arrays)

    # a different config is a different cache folder
    p2 = smoke.with_overrides(data={"fov_deg": 35.0})
    assert get_split(p2, "single", "train").path != cache.path


def test_failed_generation_leaves_no_valid_manifest(smoke, monkeypatch):
    import garnet_lib.data as data

    cache = get_split(smoke, "multi", "test")
    calls = {"n": 0}
    real = data.generate_scene_record

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("interrupted")
        return real(*a, **k)

    monkeypatch.setattr(data, "generate_scene_record", flaky)
    with pytest.raises(RuntimeError):
        cache.generate(workers=1, progress=False)
    assert not cache.manifest_path.exists() and not cache.is_valid()


def test_view_sequence_dataset(smoke):
    arrays = get_split(smoke, "multi", "train").load(workers=1, progress=False)
    ds = ViewSequenceDataset(arrays, smoke.data, seq_len=4, walks_per_scene=5, seed=3)
    assert len(ds) == 15
    sphere = ViewSphere.from_config(smoke.data)
    item = ds[7]
    v = item["views"].numpy()
    for p, q in zip(v[:-1], v[1:]):
        assert q in sphere.neighbors(p) and q != p
    assert np.array_equal(ds[7]["views"].numpy(), v)  # an index always gives the same walk
    s = int(item["scene"])
    assert np.array_equal(item["instance_grid"].numpy(), arrays["labels"][s, v[0]])
    assert np.allclose(item["angles"].numpy(), sphere.all_angles()[v])
    assert np.array_equal(item["mask"][:, 0].numpy() > 0, arrays["instance"][s, v] > 0)
    batch = collate([ds[i] for i in range(3)])
    assert batch["rgb"].shape == (3, 4, 3, 32, 32) and batch["occupancy"].shape == (3, 1, 16, 16, 16)
    assert 0.0 <= float(batch["rgb"].min()) and float(batch["rgb"].max()) <= 1.0


def test_bad_names():
    with pytest.raises(ValueError, match="single, multi"):
        get_split(get_profile("smoke"), "indoor", "train")
    with pytest.raises(ValueError, match="train, test, val"):
        get_split(get_profile("smoke"), "single", "validation")
    assert SPLITS == ("train", "test", "val")


def test_val_split_is_sized_by_n_val_and_shares_no_scene():
    smoke = get_profile("smoke")
    assert get_split(smoke, "multi", "val").n_scenes == smoke.data.n_val["multi"]
    recs = {split: generate_scene_record(smoke.data, "single", split, 0)["rgb"].tobytes() for split in SPLITS}
    assert len(set(recs.values())) == 3  # scene 0 of each split is a different scene
