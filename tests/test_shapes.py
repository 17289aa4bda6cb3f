"""Tests of garnet_lib.shapes: watertight parts, normalization, determinism, variation, hollow
objects (checked with Open3D occupancy, independent of trimesh), thin parts surviving a 32^3
voxelization, and the ShapeNet loader on a tiny OBJ tree written to tmp_path."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy import ndimage

from garnet_lib.config import CATEGORIES as CONFIG_CATEGORIES
from garnet_lib.shapes import (
    CATEGORIES,
    SHAPENET_SYNSETS,
    Shape,
    list_shapenet,
    load_shapenet,
    make_shape,
    normalize_to_unit_cube,
)

SEEDS = range(5)


def _shape(category: str, seed: int) -> Shape:
    return make_shape(category, np.random.default_rng(seed))


def _occupancy(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside ``mesh``, by Open3D ray casting (independent of trimesh)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene.compute_occupancy(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy() > 0.5


def _union_occupancy(shape: Shape, points: np.ndarray) -> np.ndarray:
    """Inside any part (one scene per part, so overlaps do not upset the parity count)."""
    inside = np.zeros(len(points), dtype=bool)
    for part in shape.parts:
        inside |= _occupancy(part.mesh, points)
    return inside


def _raw_to_normalized(shape: Shape, point) -> np.ndarray:
    center = np.array([shape.params[f"norm_center_{a}"] for a in "xyz"])
    return shape.params["norm_scale"] * (np.asarray(point, dtype=float) - center)


def _closed_and_oriented(mesh: trimesh.Trimesh) -> tuple[bool, float]:
    """Every directed edge appears once and its reverse once; signed volume by the divergence
    theorem. Computed from the raw arrays, not from trimesh's cached properties."""
    faces = np.asarray(mesh.faces)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = directed[:, 0].astype(np.int64) * (len(mesh.vertices) + 1) + directed[:, 1]
    reverse = directed[:, 1].astype(np.int64) * (len(mesh.vertices) + 1) + directed[:, 0]
    unique_keys, counts = np.unique(keys, return_counts=True)
    closed = bool(np.all(counts == 1) and np.all(np.isin(reverse, unique_keys)))
    triangles = np.asarray(mesh.vertices)[faces]
    volume = float(np.einsum("ij,ij->i", triangles[:, 0], np.cross(triangles[:, 1], triangles[:, 2])).sum() / 6.0)
    return closed, volume


def test_categories_match_config():
    """Every category of the config has a generator (and a ShapeNet synset), and nothing else does:
    ``make_shape`` builds each by its name and refuses a name outside the config."""
    for category in CONFIG_CATEGORIES:
        assert make_shape(category, 0).category == category
    with pytest.raises(ValueError, match="unknown category"):
        make_shape("sofa", 0)
    assert set(SHAPENET_SYNSETS) == set(CONFIG_CATEGORIES) and len(CONFIG_CATEGORIES) == 7


@pytest.mark.parametrize("category", CATEGORIES)
def test_parts_watertight_and_normalized(category):
    for seed in SEEDS:
        shape = _shape(category, seed)
        assert shape.category == category
        assert len(shape.parts) >= 1 and shape.params["n_parts"] == len(shape.parts)
        for part in shape.parts:
            assert part.mesh.is_watertight and part.mesh.is_volume, (category, seed, part.name)
            closed, volume = _closed_and_oriented(part.mesh)
            assert closed, (category, seed, part.name)
            assert volume > 0, (category, seed, part.name)
            assert np.isclose(volume, part.mesh.volume, rtol=1e-6)
            color = np.asarray(part.color)
            assert color.shape == (3,) and np.all((color >= 0) & (color <= 1))
        vertices = np.concatenate([p.mesh.vertices for p in shape.parts])
        lower, upper = vertices.min(axis=0), vertices.max(axis=0)
        np.testing.assert_allclose((lower + upper) / 2, 0.0, atol=1e-6)
        assert abs(np.max(upper - lower) - 1.0) < 1e-6
        np.testing.assert_allclose(shape.bounds(), np.stack([lower, upper]))
        json.dumps(shape.params)  # JSON-serializable
        n_faces = sum(len(p.mesh.faces) for p in shape.parts)
        assert 50 <= n_faces <= 6000, n_faces


@pytest.mark.parametrize("category", CATEGORIES)
def test_deterministic_and_seed_dependent(category):
    a, b, c = _shape(category, 7), _shape(category, 7), _shape(category, 8)
    assert [p.name for p in a.parts] == [p.name for p in b.parts]
    for pa, pb in zip(a.parts, b.parts):
        assert pa.mesh.vertices.tobytes() == pb.mesh.vertices.tobytes()
        assert pa.mesh.faces.tobytes() == pb.mesh.faces.tobytes()
        assert pa.color.tobytes() == pb.color.tobytes()
    assert a.params == b.params
    assert a.params != c.params


def test_upright_and_front_conventions():
    chair = _shape("chair", 1)
    seat = next(p for p in chair.parts if p.name == "seat").mesh
    back = [p.mesh for p in chair.parts if p.name.startswith("back")]
    assert all(m.centroid[0] < seat.centroid[0] for m in back)  # back behind the seat: front is +X
    assert all(m.bounds[1, 2] > seat.bounds[1, 2] for m in back)  # back rises above the seat: up is +Z
    plane = _shape("airplane", 1)
    fuselage = next(p for p in plane.parts if p.name == "fuselage").mesh
    fin = next(p for p in plane.parts if p.name == "fin").mesh
    assert fin.centroid[0] < 0 < fin.bounds[1, 2]  # tail at -X, fin pointing up
    extent = np.ptp(fuselage.vertices, axis=0)
    assert extent[0] > 0.6 and extent[0] > 5 * max(extent[1], extent[2])  # fuselage runs along X
    camera = _shape("camera", 1)
    body = next(p for p in camera.parts if p.name == "body").mesh
    glass = next(p for p in camera.parts if p.name == "lens_glass").mesh
    assert glass.bounds[0, 0] > body.bounds[1, 0] - 0.05  # the lens looks along +X
    mug = _shape("mug", 1)
    handle = np.concatenate([p.mesh.vertices for p in mug.parts if p.name == "handle"])
    assert handle[:, 1].mean() > 0.2  # handle on +Y


def test_unknown_category_raises():
    with pytest.raises(ValueError) as info:
        make_shape("sofa", np.random.default_rng(0))
    message = str(info.value)
    assert "sofa" in message and all(name in message for name in CATEGORIES)


def test_variation_over_seeds():
    chairs = [_shape("chair", seed) for seed in range(20)]
    for key in ("has_armrests", "base_style"):
        assert len({c.params[key] for c in chairs}) == 2, key
    assert {c.params["back_style"] for c in chairs} == {"solid", "slats", "rails"}
    assert len({len(c.parts) for c in chairs}) >= 4
    cars = [_shape("car", seed) for seed in range(20)]
    assert len({c.params["style"] for c in cars}) >= 3
    assert np.ptp([c.params["wheel_radius"] for c in cars]) > 0.02
    planes = [_shape("airplane", seed) for seed in range(20)]
    assert {p.params["wing_style"] for p in planes} == {"swept", "straight"}
    assert {p.params["tail_style"] for p in planes} == {"conventional", "t_tail"}
    assert 0 in {p.params["n_engines"] for p in planes} and 4 in {p.params["n_engines"] for p in planes}
    mugs = [_shape("mug", seed) for seed in range(20)]
    assert len({m.params["handle_style"] for m in mugs}) >= 3
    bowls = [_shape("bowl", seed) for seed in range(20)]
    assert {b.params["has_foot"] for b in bowls} == {True, False}
    helmets = [_shape("helmet", seed) for seed in range(20)]
    assert {h.params["has_visor"] for h in helmets} == {True, False}
    assert len({h.params["brim"] for h in helmets}) == 3
    cameras = [_shape("camera", seed) for seed in range(20)]
    for key in ("has_viewfinder", "has_flash", "has_grip"):
        assert len({c.params[key] for c in cameras}) == 2, key
    assert np.ptp([c.params["lens_length"] for c in cameras]) > 0.15


def _cavity_and_wall_points(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Normalized points: one in the cavity (on the axis, above the inner floor), one mid-wall.

    Computed from the raw parameters and the stored normalization, not from the meshes."""
    p = shape.params
    if shape.category == "mug":
        z_floor, z_top = p["floor"], p["height"]
        z = (z_floor + z_top) / 2
        r_outer = p["radius_bottom"] + (p["radius_top"] - p["radius_bottom"]) * z / p["height"]
        cavity = [0.0, 0.0, z]
        wall = [0.0, -(r_outer - p["wall"] / 2), z]  # -Y: away from the handle
    elif shape.category == "bowl":
        cavity = [0.0, 0.0, p["floor"] + 0.5 * (p["depth"] - p["floor"])]
        s, q, b, R, D = 0.5, p["roundness"], p["base_radius"], p["radius"], p["depth"]
        outer = np.array([b + (R - b) * (1 - (1 - s) ** q), D * s])
        tangent = np.array([(R - b) * q * (1 - s) ** (q - 1), D])
        normal = np.array([tangent[1], -tangent[0]]) / np.linalg.norm(tangent)
        r, z = outer - p["wall"] / 2 * normal
        wall = [r, 0.0, z]
    else:  # helmet: dome of radius R stretched by (stretch_x, 1, stretch_z), open at the bottom
        R, t, sz = p["radius"], p["wall"], p["stretch_z"]
        cavity = [0.0, 0.0, sz * 0.5 * (max(p["rim_z"], 0.0) + R - t)]
        wall = [0.0, 0.0, sz * (R - t / 2)]
    return _raw_to_normalized(shape, cavity), _raw_to_normalized(shape, wall)


@pytest.mark.parametrize("category", ["mug", "bowl", "helmet"])
def test_hollow_objects_have_a_cavity(category):
    for seed in SEEDS:
        shape = _shape(category, seed)
        cavity, wall = _cavity_and_wall_points(shape)
        inside = _union_occupancy(shape, np.stack([cavity, wall]))
        assert not inside[0], (category, seed, "cavity point is inside a part")
        assert inside[1], (category, seed, "wall point is not inside a part")
        # the opening: straight up (down for helmets) from the cavity point nothing is hit
        direction = -1.0 if category == "helmet" else 1.0
        ray_points = cavity + direction * np.linspace(0.0, 1.0, 40)[:, None] * np.array([0.0, 0.0, 1.0])
        assert not _union_occupancy(shape, ray_points).any(), (category, seed, "no opening")
        # the wall thickness is a sensible fraction of the (unit) size
        wall_normalized = shape.params["wall"] * shape.params["norm_scale"]
        assert 0.035 <= wall_normalized <= 0.09, (category, seed, wall_normalized)


def test_bowl_volume_well_below_hull_and_monte_carlo_agrees():
    rng = np.random.default_rng(123)
    points = rng.uniform(-0.5, 0.5, size=(60000, 3))
    for seed in SEEDS:
        shape = _shape("bowl", seed)
        summed = sum(p.mesh.volume for p in shape.parts)
        hull = trimesh.convex.convex_hull(np.concatenate([p.mesh.vertices for p in shape.parts]))
        assert summed / hull.volume < 0.6, summed / hull.volume
        monte_carlo = _union_occupancy(shape, points).mean()  # the unit cube has volume 1
        assert abs(monte_carlo - summed) < 0.12 * summed + 0.002, (monte_carlo, summed)


THIN_PARTS = {
    "chair": {"leg", "spoke", "column", "back_slat", "back_rail", "back_post", "armrest", "arm_support", "stretcher", "seat", "back"},
    "airplane": {"wing", "fin", "stabilizer", "fuselage", "engine"},
    "mug": {"handle", "body"},
    "helmet": {"shell", "visor", "brim", "ridge"},
    "bowl": {"body", "foot"},
}


@pytest.mark.parametrize("category", sorted(THIN_PARTS))
def test_thin_parts_survive_32_voxelization(category):
    size = 32
    centers = (np.arange(size) + 0.5) / size - 0.5
    grid = np.stack(np.meshgrid(centers, centers, centers, indexing="ij"), -1).reshape(-1, 3)
    for seed in range(3):
        shape = _shape(category, seed)
        union = np.zeros(len(grid), dtype=bool)
        for part in shape.parts:
            occupied = _occupancy(part.mesh, grid)
            union |= occupied
            if part.name in THIN_PARTS[category]:
                assert occupied.any(), (category, seed, part.name)
        labels, _ = ndimage.label(union.reshape(size, size, size), structure=np.ones((3, 3, 3)))
        component_sizes = np.bincount(labels.ravel())[1:]
        assert component_sizes.max() / component_sizes.sum() > 0.99, (category, seed)


def test_transformed_copies_and_normalize():
    shape = _shape("car", 3)
    before = shape.parts[0].mesh.vertices.copy()
    matrix = np.diag([2.0, 3.0, 0.5, 1.0])
    matrix[:3, 3] = [1.0, -2.0, 0.25]
    moved = shape.transformed(matrix)
    np.testing.assert_array_equal(shape.parts[0].mesh.vertices, before)  # original untouched
    np.testing.assert_allclose(moved.parts[0].mesh.vertices, before * [2.0, 3.0, 0.5] + [1.0, -2.0, 0.25])
    renormalized = normalize_to_unit_cube(moved)
    np.testing.assert_allclose(renormalized.bounds().sum(axis=0), 0.0, atol=1e-9)
    assert abs(np.ptp(renormalized.bounds(), axis=0).max() - 1.0) < 1e-9
    # norm_* keep describing make_shape's map from the raw generator frame
    for key in ("norm_scale", "norm_center_x", "norm_center_y", "norm_center_z"):
        assert renormalized.params[key] == shape.params[key]
    # normalizing an already normalized shape changes nothing
    again = normalize_to_unit_cube(shape)
    for pa, pb in zip(shape.parts, again.parts):
        np.testing.assert_allclose(pa.mesh.vertices, pb.mesh.vertices, atol=1e-12)


def test_norm_params_map_raw_points():
    """The bowl's raw rim (radius R at height depth) lands on the normalized AABB's top."""
    shape = _shape("bowl", 2)
    p = shape.params
    rim = _raw_to_normalized(shape, [p["radius"], 0.0, p["depth"]])
    np.testing.assert_allclose(rim, [0.5, 0.0, shape.bounds()[1, 2]], atol=1e-9)


# ---------------------------------------------------------------------------------- ShapeNet


def _write_model(root, synset, model_id, mesh):
    folder = root / synset / model_id / "models"
    folder.mkdir(parents=True)
    mesh.export(folder / "model_normalized.obj")


def _tetrahedron() -> trimesh.Trimesh:
    # ShapeNet frame: +Y up, front -Z. Tip (0, 2, 0) is "up", tip (0, 0, -4) is "front".
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, -4]], dtype=float)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mesh = trimesh.Trimesh(vertices, faces)
    mesh.fix_normals()
    return mesh


def test_load_shapenet_rotates_and_normalizes(tmp_path):
    _write_model(tmp_path, "03001627", "abc", _tetrahedron())
    shape = load_shapenet(tmp_path, "chair", "abc", color=(0.2, 0.4, 0.6))
    assert shape.category == "chair"
    assert len(shape.parts) == 1 and shape.parts[0].name == "model"
    np.testing.assert_allclose(shape.parts[0].color, [0.2, 0.4, 0.6])
    assert shape.params["watertight"] is True
    vertices = shape.parts[0].mesh.vertices
    # world = (-z, -x, y): tips go to (4, 0, 0) front and (0, 0, 2) up, (1, 0, 0) -> (0, -1, 0);
    # bounds [0, 4] x [-1, 0] x [0, 2] -> center (2, -0.5, 1), scale 1/4.
    expected = {
        "front": [(4 - 2) / 4, (0 + 0.5) / 4, (0 - 1) / 4],
        "up": [(0 - 2) / 4, (0 + 0.5) / 4, (2 - 1) / 4],
        "side": [(0 - 2) / 4, (-1 + 0.5) / 4, (0 - 1) / 4],
    }
    for name, point in expected.items():
        assert np.min(np.linalg.norm(vertices - point, axis=1)) < 1e-6, name
    np.testing.assert_allclose(shape.bounds().sum(axis=0), 0.0, atol=1e-9)
    assert abs(np.ptp(shape.bounds(), axis=0).max() - 1.0) < 1e-9
    # by synset id too, default gray color
    same = load_shapenet(tmp_path, "03001627", "abc")
    np.testing.assert_allclose(same.parts[0].mesh.vertices, vertices)
    np.testing.assert_allclose(same.parts[0].color, [0.6, 0.6, 0.6])


def test_load_shapenet_open_mesh_is_flagged(tmp_path):
    mesh = _tetrahedron()
    open_mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[:3])
    _write_model(tmp_path, "02958343", "open", open_mesh)
    shape = load_shapenet(tmp_path, "car", "open")
    assert shape.params["watertight"] is False


def test_load_shapenet_missing_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="model_normalized.obj"):
        load_shapenet(tmp_path / "nowhere", "chair", "abc")
    _write_model(tmp_path, "03001627", "abc", _tetrahedron())
    with pytest.raises(FileNotFoundError, match="model_normalized.obj"):
        load_shapenet(tmp_path, "chair", "missing")
    with pytest.raises(FileNotFoundError, match="model_normalized.obj"):
        list_shapenet(tmp_path, "mug")


def _write_obj_text(root, synset, model_id, text) -> str:
    """An OBJ file with raw ``text`` at the ShapeNet layout; returns its path."""
    folder = root / synset / model_id / "models"
    folder.mkdir(parents=True)
    path = folder / "model_normalized.obj"
    path.write_bytes(text.encode("latin-1") if isinstance(text, str) else text)
    return str(path)


@pytest.mark.parametrize("text", [
    pytest.param("", id="empty"),
    pytest.param("this is not an OBJ file\n\x00\x01 garbage 12 ab\nhello world\n", id="garbage"),
    pytest.param("v 1 2\nv a b c\nf 1 2 3 4\n", id="malformed-lines"),
    pytest.param("# only vertices\nv 0 0 0\nv 1 0 0\nv 0 1 0\n", id="no-faces"),
    pytest.param("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n", id="one-point"),
])
def test_load_shapenet_bad_obj_raises_naming_the_file(tmp_path, text):
    path = _write_obj_text(tmp_path, "03001627", "bad", text)
    with pytest.raises(ValueError) as info:
        load_shapenet(tmp_path, "chair", "bad")
    message = str(info.value)
    assert path in message, message
    assert "expected" in message and "OBJ triangle mesh" in message, message
    assert "zero-size array" not in message, message


def test_list_shapenet(tmp_path):
    for model_id in ("m2", "m1"):
        _write_model(tmp_path, "03797390", model_id, _tetrahedron())
    (tmp_path / "03797390" / "empty" / "models").mkdir(parents=True)  # no OBJ: not listed
    assert list_shapenet(tmp_path, "mug") == ["m1", "m2"]
    assert list_shapenet(tmp_path, "03797390") == ["m1", "m2"]
    with pytest.raises(ValueError) as info:
        list_shapenet(tmp_path, "sofa")
    assert "mug" in str(info.value) and "03797390" in str(info.value)
