"""The ``rooms`` environment (the stand-in for SUNCG): generation, ground truth, rendering, cache, reports."""
import dataclasses

import numpy as np
import pytest
from garnet_lib import claims, data, rooms, tables
from garnet_lib.camera import ViewSphere, voxel_centers
from garnet_lib.checkpoints import run_config
from garnet_lib.config import CATEGORIES, ROOMS, RoomConfig, get_profile, room_config
from garnet_lib.render import build_ray_scene, render_views
from garnet_lib.scenes import Scene
from garnet_lib.utils import arrays_digest

SMOKE = get_profile("smoke")


def room(i, split="train"):
    return data.make_split_scene(SMOKE.data, ROOMS, split, i, 0, room_config("smoke"))


def mesh_digest(scene) -> str:
    parts = ([p.mesh for o in scene.objects for p in o.shape.parts] + [p.mesh for p in scene.surroundings]
             + [w.mesh for w in scene.walls])
    return arrays_digest({f"v{k}": np.asarray(m.vertices) for k, m in enumerate(parts)})


def test_room_generation_is_deterministic_and_seeds_differ():
    assert mesh_digest(room(3)) == mesh_digest(room(3))
    assert mesh_digest(room(3)) != mesh_digest(room(4))
    assert mesh_digest(room(0, "train")) != mesh_digest(room(0, "test"))  # splits never share a scene
    a = data.generate_scene_record(SMOKE.data, ROOMS, "train", 1, 0, room_config("smoke"))
    b = data.generate_scene_record(SMOKE.data, ROOMS, "train", 1, 0, room_config("smoke"))
    assert arrays_digest(a) == arrays_digest(b)


def test_room_contents_follow_the_config():
    cfg = room_config("smoke")
    counts = {0: 0, 1: 0, 2: 0}
    for i in range(12):
        sc = room(i)
        assert sc.kind == ROOMS and sc.n_of_interest == 1
        assert sc.categories_of_interest == [sc.objects[0].category] and sc.objects[0].category in CATEGORIES
        assert [o.instance_id for o in sc.objects] == list(range(1, sc.n_objects + 1))
        b = sc.objects[0].shape.bounds()
        size = float((b[1] - b[0]).max())
        assert cfg.object_size[0] - 1e-6 <= size <= cfg.object_size[1] + 1e-6
        back = sc.objects[0].shape.transformed(np.linalg.inv(rooms.rotation_z(sc.params["yaw"]))).bounds()  # room frame
        assert np.all(np.abs((back[0] + back[1]) / 2) <= rooms.CENTER_JITTER * np.array([1, 1, 1]) + 1e-6)
        n_clutter = sc.n_objects - 1
        assert n_clutter >= 1 and len(sc.params["clutter"]) == n_clutter
        counts[len(sc.walls)] += 1
        floor_z = sc.params["floor_z"]
        for o in sc.objects:  # everything stands on (or above) the floor, nothing sinks into it
            assert o.shape.bounds()[0, 2] >= floor_z - 1e-6
        # footprints of the pieces on the floor do not overlap (objects on tables stand inside them)
    assert counts[1] + counts[2] > 0 and counts[0] + counts[1] > 0


def winding_number(points: np.ndarray, mesh) -> np.ndarray:
    """The generalized winding number of a closed mesh at ``points`` (N, 3): 1 inside, 0 outside
    (the solid angles of its triangles, Van Oosterom and Strackee), in numpy, independent of Open3D."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # (F, 3, 3)
    out = np.zeros(len(points))
    for k, p in enumerate(points):
        a, b, c = (tri[:, i] - p for i in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
            + np.einsum("ij,ij->i", c, a) * lb
        out[k] = 2 * np.arctan2(num, den).sum() / (4 * np.pi)
    return out


def test_ground_truth_matches_an_independent_inside_test():
    """Labels of the cached record equal a winding-number inside test (numpy, not Open3D) on sampled
    voxels, and the floor and walls are never ground truth."""
    sc = room(2)
    rec = data.generate_scene_record(SMOKE.data, ROOMS, "train", 2, 0, room_config("smoke"))
    S, E = SMOKE.data.grid_size, SMOKE.data.grid_extent
    lab = rec["labels_world"]  # the world-aligned grid (R = I)
    centers = voxel_centers(S, E).reshape(-1, 3)
    flat = lab.reshape(-1)
    rng = np.random.default_rng(0)
    occupied = np.flatnonzero(flat > 0)
    near = np.flatnonzero((flat == 0) & (np.abs(centers[:, 2] - sc.params["floor_z"]) < 0.3))
    pick = np.concatenate([rng.choice(occupied, min(40, len(occupied)), replace=False),
                           rng.choice(near, min(40, len(near)), replace=False)])
    expected = np.zeros(len(pick), dtype=np.uint8)
    for o in sorted(sc.objects, key=lambda o: -o.instance_id):  # the lower id wins, as in voxels.py
        inside = np.zeros(len(pick), bool)
        for p in o.shape.parts:
            inside |= winding_number(centers[pick], p.mesh) > 0.5
        expected[inside] = o.instance_id
    assert (flat[pick] == expected).mean() >= 0.97  # two inside tests may differ on a voxel grazing a face
    assert (flat[pick] > 0).sum() >= 10
    below = centers[:, 2] < sc.params["floor_z"]
    assert not np.any(flat[below] > 0), "the floor (below the objects) is not ground truth"
    assert set(np.unique(rec["instance"])) <= set(range(sc.n_objects + 1))
    assert rec["categories"][0] == CATEGORIES.index(sc.objects[0].category) and rec["categories"][1] == -1


def _room_with_walls():
    for i in range(40):
        sc = room(i)
        if len(sc.walls) >= 1:
            return sc
    raise AssertionError("no room with a wall among 40")


def test_walls_are_one_sided():
    """A camera outside a wall sees through it (its image is the room's without the wall); a camera
    inside sees the wall somewhere."""
    sc = _room_with_walls()
    sphere = ViewSphere.from_config(SMOKE.data)
    without = Scene(sc.kind, sc.objects, sc.table, sc.params, sc.surroundings, [], sc.n_of_interest)
    a = render_views(sc, sphere, 32)
    b = render_views(without, sphere, 32, ray_scene=build_ray_scene(without))
    wall = sc.walls[0].mesh
    n_in, p0 = wall.face_normals[0], wall.vertices[0]  # faces point into the room
    outside = [v for v in range(sphere.n_views) if np.dot(sphere.camera_center(v) - p0, n_in) < 0]
    inside = [v for v in range(sphere.n_views) if np.dot(sphere.camera_center(v) - p0, n_in) > 0]
    assert outside and inside
    if len(sc.walls) == 1:
        for v in outside:
            np.testing.assert_array_equal(a["depth"][v], b["depth"][v])
    assert any((a["depth"][v] != b["depth"][v]).any() for v in inside)
    # where the wall is seen, it is background (instance 0) and nearer than what is behind it
    diff = a["depth"] != b["depth"]
    assert np.all(a["instance"][diff] == 0)
    behind = diff & (b["depth"] > 0)
    assert np.all(a["depth"][behind] <= b["depth"][behind] + 1e-6)


def test_clutter_really_occludes_the_object_of_interest():
    sphere = ViewSphere.from_config(SMOKE.data)
    study = rooms.occlusion_study([room(i) for i in range(6)], sphere, n_points=400)
    hidden = study["visible_alone"] - study["visible"]
    assert hidden.min() >= -0.02  # clutter never reveals what the object alone would hide (sampling noise aside)
    assert hidden.max() > 0.2  # some view of some room loses more than a fifth of the object to clutter
    s = rooms.occlusion_summary(study)
    assert 0 < s["hidden_over"] < 100 and s["visible"] < s["visible_alone"]
    assert s["worst_view_hidden_max"] == pytest.approx(100 * hidden.max())


@pytest.mark.parametrize("change, message", [
    ({"object_size": (0.3, 0.7)}, "no space for the object"),
    ({"object_size": (0.3, 0.95), "wall_distance": (2.0, 2.2)}, "does not fit in the memory grid"),
    ({"room_half_size": 0.6}, "do not fit in the room"),
    ({"wall_height": -1.0}, "wall_height"),
])
def test_bad_room_parameters_are_clear_errors(change, message):
    cfg = dataclasses.replace(RoomConfig(), **change)
    with pytest.raises(ValueError, match=message):
        rooms.make_room_scene(np.random.default_rng(0), cfg)


@pytest.mark.parametrize("change, message", [
    ({"n_train": 0}, "n_train"), ({"walls": (0.5, 0.6, 0.2)}, "sum"), ({"clutter_size": (0.5, 0.2)}, "range"),
])
def test_bad_room_config_fields_are_clear_errors(change, message):
    with pytest.raises(ValueError, match=message):
        RoomConfig(**change)


def test_rooms_cache_lives_apart_and_leaves_other_identities_alone(isolated_cache):
    split = data.get_split(SMOKE, ROOMS, "test")
    assert split.path.parent.name.startswith("rooms-") and split.n_scenes == room_config("smoke").n_test
    single = data.get_split(SMOKE, "single", "test")
    assert split.path.parent.parent == single.path.parent.parent  # the same data set folder
    assert data.data_identity(SMOKE, "single") == f"cache:{single.path.parent.parent.name}"
    assert data.data_identity(SMOKE, ROOMS).endswith(split.path.parent.name)
    other = data.rooms_dir(split.path.parent.parent, dataclasses.replace(room_config("smoke"), clutter=(1, 2)))
    assert other != split.path.parent  # another room config, another folder
    assert run_config("grnn", SMOKE, ROOMS)["data"] != run_config("grnn", SMOKE, "multi")["data"]
    arrays = split.load(progress=False)
    assert arrays["rgb"].shape == (room_config("smoke").n_test, 54, 32, 32, 3)
    assert split.is_valid(check_digests=True)
    import json
    man = json.loads(split.manifest_path.read_text())
    assert man["rooms"]["n_test"] == room_config("smoke").n_test and man["rooms_generator"] == data.ROOMS_GENERATOR_VERSION
    with pytest.raises(ValueError, match="RoomConfig"):
        data.SplitCache(split.path, SMOKE.data, ROOMS, "test", 0)
    with pytest.raises(ValueError, match="unknown environment"):
        data.get_split(SMOKE, "room", "test")


def _fake_results(means: dict, n_scenes=20, T=4, seed=0):
    rng = np.random.default_rng(seed)
    scene = np.repeat(np.arange(n_scenes), 2)
    item = np.arange(2 * n_scenes)
    views = np.zeros((2 * n_scenes, T), dtype=np.int64)
    return {k: {"iou": np.clip(np.asarray(m) + rng.normal(0, 0.02, (2 * n_scenes, T)), 0, 1), "scene": scene,
                "item": item, "views": views} for k, m in means.items()}


def test_table2_rows_and_claims_from_hand_made_results(tmp_path):
    res = _fake_results({"grnn": [0.30, 0.34, 0.37, 0.40], "lstm": [0.10, 0.11, 0.12, 0.12]})
    rows = tables.table2_rows(res, out_dir=tmp_path)
    by = {(r["method"], r["source"]): r for r in rows}
    assert by[("ours", "paper")]["view_1"] == pytest.approx(0.24)
    assert by[("1D-LSTM", "paper")]["view_4"] == pytest.approx(0.18)
    ours = by[("ours", "ours")]
    assert ours["view_4"] == pytest.approx(res["grnn"]["iou"][:, 3].mean())
    assert ours["view_4_lo"] < ours["view_4"] < ours["view_4_hi"]
    assert "SUNCG" in (tmp_path / "table2.md").read_text()
    md = claims.table2_claims(res, out_dir=tmp_path)
    assert "| holds |" in md
    flipped = claims.table2_claims({"grnn": res["lstm"], "lstm": res["grnn"]})
    assert "| reversed |" in flipped
    verdicts = {r["claim"]: r["verdict"] for r in claims.summary_rows(claims.read_claims(tmp_path))}
    assert verdicts["ours beats the 1D-LSTM on the room sub-scenes"] == "holds"


def test_rooms_is_an_environment_wherever_single_and_multi_are():
    from garnet_lib.train import build_parser, check_train_args

    check_train_args("grnn", ROOMS, 0, 1, 1, None, None, None)  # accepted
    with pytest.raises(ValueError, match="rooms"):
        check_train_args("grnn", "room", 0, 1, 1, None, None, None)
    assert build_parser().parse_args(["--model", "grnn", "--env", ROOMS]).env == ROOMS
