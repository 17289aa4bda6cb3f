"""Camera conventions, the ray-casting renderer and voxel ground truth, against analytic answers."""
import numpy as np
import pytest
import trimesh

from garnet_lib.camera import ACTIONS, ViewSphere, intrinsics, relative_rotation_torch
from garnet_lib.config import get_profile
from garnet_lib.render import camera_rays, render_views
from garnet_lib.scenes import Scene, SceneObject
from garnet_lib.shapes import Part, Shape
from garnet_lib.testing import category_grid, grid_points_world, project, voxelize_views
from garnet_lib.voxels import voxelize

SPHERE = ViewSphere()


def one_part_scene(mesh, color=(0.8, 0.2, 0.2)):
    shape = Shape(category="chair", parts=[Part("p", mesh, np.array(color))], params={})
    return Scene(kind="single", objects=[SceneObject(shape, "chair", 1)], table=None)


def test_view_sphere_layout():
    assert SPHERE.n_views == 54
    ang = SPHERE.all_angles()
    assert sorted(set(ang[:, 0])) == [20.0, 40.0, 60.0]
    assert sorted(set(ang[:, 1])) == [20.0 * k for k in range(18)]
    for v in range(54):
        C = SPHERE.camera_center(v)
        e, a = np.deg2rad(SPHERE.angles(v))
        assert np.isclose(np.linalg.norm(C), 2.0)
        assert np.isclose(C[2] / 2.0, np.sin(e))
        assert np.isclose(np.arctan2(C[1], C[0]) % (2 * np.pi), a % (2 * np.pi))


@pytest.mark.parametrize("view", range(54))
def test_known_points_project_where_they_should(view):
    """Origin -> image center; a point along the horizontal tangent -> right of center, same row;
    a point straight up -> above the center in the same column."""
    H = 64
    K = intrinsics(H, 30.0)
    f = K[0, 0]
    T = SPHERE.extrinsics(view)
    e, a = np.deg2rad(SPHERE.angles(view))
    right = np.array([-np.sin(a), np.cos(a), 0.0])  # independent of camera.py's cross products
    uv, z = project(np.stack([np.zeros(3), 0.3 * right, np.array([0, 0, 0.3])]), K, T)
    assert np.allclose(uv[0], [H / 2, H / 2]) and np.isclose(z[0], 2.0)
    assert np.allclose(uv[1], [H / 2 + f * 0.3 / 2.0, H / 2])
    # (0,0,h): camera coords y = -h cos(e) (up on the image), z = 2 - h sin(e)
    h = 0.3
    assert np.isclose(uv[2, 0], H / 2)
    assert np.isclose(uv[2, 1], H / 2 - f * h * np.cos(e) / (2.0 - h * np.sin(e)))
    # the renderer's ray through that pixel passes through the point
    rays = camera_rays(SPHERE, [view], H)[0]
    P = np.array([0.1, -0.2, 0.15])
    uv1, zz = project(P[None], K, T)
    u, v = uv1[0]
    # bilinear blend of the 4 nearest ray directions approximates the direction through (u, v)
    d_cam = np.linalg.inv(K) @ np.array([u, v, 1.0])
    d_world = SPHERE.rotation(view).T @ d_cam
    assert np.allclose(rays[0, 0, :3], SPHERE.camera_center(view))
    assert np.allclose(SPHERE.camera_center(view) + zz[0] * d_world, P, atol=1e-6)
    i, j = int(u), int(v)
    assert np.allclose(rays[j, i, 3:], SPHERE.rotation(view).T @ (np.linalg.inv(K) @ [i + 0.5, j + 0.5, 1]), atol=1e-6)


def test_moves_wrap_and_clamp():
    v = SPHERE.view_index(0, 17)
    assert SPHERE.move(v, ACTIONS.index((0, 1))) == SPHERE.view_index(0, 0)  # azimuth wraps
    assert SPHERE.move(v, ACTIONS.index((-1, 0))) == v  # off the bottom ring: stay
    assert SPHERE.move(v, ACTIONS.index((-1, 1))) == SPHERE.view_index(0, 0)  # elevation part dropped
    top = SPHERE.view_index(2, 3)
    assert SPHERE.move(top, ACTIONS.index((1, -1))) == SPHERE.view_index(2, 2)
    mid = SPHERE.view_index(1, 5)
    assert len(set(SPHERE.neighbors(mid))) == 8
    walk = SPHERE.random_walk(np.random.default_rng(0), 6)
    for p, q in zip(walk[:-1], walk[1:]):
        assert q in SPHERE.neighbors(p) and q != p
    with pytest.raises(ValueError, match="action"):
        SPHERE.move(0, 8)


def test_relative_rotation_matches_numpy():
    import torch

    ang = torch.tensor(SPHERE.all_angles(), dtype=torch.float32)
    R = relative_rotation_torch(ang[:1].expand(54, 2), ang)
    for v in (0, 7, 30, 53):
        ref = SPHERE.rotation(v) @ SPHERE.rotation(0).T
        assert np.allclose(R[v].numpy(), ref, atol=1e-5)


def test_rendered_depth_matches_analytic_sphere():
    r, H = 0.35, 64
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=r)
    out = render_views(one_part_scene(mesh), SPHERE, H)
    rays = camera_rays(SPHERE, range(54), H).astype(np.float64)
    o, d = rays[..., :3], rays[..., 3:]
    # ray-sphere intersection: |o + t d|^2 = r^2, smallest t; d has camera z = 1 so t = z-depth
    A = (d * d).sum(-1)
    B = 2 * (o * d).sum(-1)
    C = (o * o).sum(-1) - r * r
    disc = B * B - 4 * A * C
    hit = disc > 0
    t = (-B - np.sqrt(np.where(hit, disc, 0))) / (2 * A)
    inner = hit & (disc > 0.05 * disc.max())  # away from the silhouette, where facets dominate
    err = np.abs(out["depth"][inner] - t[inner])
    assert err.max() < 3e-3, err.max()
    assert (out["mask"] == hit).mean() > 0.995
    assert np.all(out["depth"][~out["mask"]] == 0)
    assert out["rgb"].shape == (54, H, H, 3) and out["rgb"].dtype == np.float32
    assert set(np.unique(out["instance"])) == {0, 1}


def test_voxel_occupancy_matches_analytic_inside_test():
    """A rotated box: voxel labels in several view frames against |R^T p| < half extents."""
    half = np.array([0.3, 0.12, 0.2])
    box = trimesh.creation.box(extents=2 * half)
    Rb = trimesh.transformations.rotation_matrix(0.5, [0.3, 0.2, 1.0])
    box.apply_transform(Rb)
    scene = one_part_scene(box)
    S = 32
    labels = voxelize_views(scene, SPHERE, S, 1.0, views=[0, 11, 40])

    for k, v in enumerate([0, 11, 40]):
        p = grid_points_world(SPHERE.rotation(v), S, 1.0)
        local = p @ Rb[:3, :3]  # R^T p
        inside = np.all(np.abs(local) < half, axis=1).reshape(S, S, S)
        margin = np.min(half - np.abs(local), axis=1).reshape(S, S, S)
        clear = np.abs(margin) > 1e-4  # skip centers lying on a face within float error
        assert np.array_equal(labels[k][clear] > 0, inside[clear])
        assert inside.sum() > 500
    assert np.array_equal(voxelize(scene, SPHERE.rotation(11), S), labels[1])


def test_two_objects_lower_id_wins_and_categories():

    a = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    b = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    b.apply_translation([0.1, 0, 0])
    objs = [SceneObject(Shape("mug", [Part("a", a, np.ones(3))], {}), "mug", 1),
            SceneObject(Shape("bowl", [Part("b", b, np.ones(3))], {}), "bowl", 2)]
    lab = voxelize(Scene("multi", objs), np.eye(3), 16)
    assert set(np.unique(lab)) == {0, 1, 2}
    # world-aligned grid: index [k, j, i] = (z, y, x); voxel x centers > 0.15 belong to object 2 only
    x = (np.arange(16) + 0.5) / 16 - 0.5
    assert np.all(lab[:, :, x > 0.16][lab[:, :, x > 0.16] > 0] == 2)
    assert np.all(lab[8, 8, (x > -0.15) & (x < 0.15)] == 1)
    cat = category_grid(lab, [6, 5])
    assert set(np.unique(cat)) == {-1, 5, 6}


def test_bad_profile_and_grid_size():
    from garnet_lib.config import check_grid_size

    with pytest.raises(ValueError, match="smoke, cpu, paper"):
        get_profile("laptop")
    with pytest.raises(ValueError, match="multiple of"):
        check_grid_size(20, 4)


def _exact_walk_probabilities(T: int) -> dict:
    """The rule of camera.py's *Walks*, enumerated exactly from the 8 moves (no sampling):
    ``{walk: probability}`` over every walk of ``T`` views (T <= 6: never boxed in)."""
    n_az = SPHERE.n_azim
    def nbrs(v):
        e, a = divmod(v, n_az)
        out = set()
        for de, da in ACTIONS:
            out.add(min(max(e + de, 0), SPHERE.n_elev - 1) * n_az + (a + da) % n_az)
        out.discard(v)
        return sorted(out)
    probs = {(v,): 1.0 / SPHERE.n_views for v in range(SPHERE.n_views)}
    for _ in range(T - 1):
        nxt = {}
        for w, p in probs.items():
            free = [u for u in nbrs(w[-1]) if u not in w]
            assert free, "a walk of <= 6 views is never boxed in"
            for u in free:
                nxt[w + (u,)] = p / len(free)
        probs = nxt
    return probs


def test_random_walks_visit_distinct_neighbours_uniformly():
    """Over many walks of 4 views: every view distinct, each a neighbour of the previous, and the
    frequencies of the first three steps' relative moves match the exact enumeration of the rule."""
    rng = np.random.default_rng(0)
    walks = np.stack([SPHERE.random_walk(rng, 4) for _ in range(20000)])
    assert all(len(set(w)) == 4 for w in walks)  # the old rule: 40% of walks repeated a view
    assert all(q in SPHERE.neighbors(p) for w in walks[:2000] for p, q in zip(w[:-1], w[1:]))
    exact = _exact_walk_probabilities(3)
    def move_class(w):  # (elevation ring of view 1, the two moves): a coarse, well-populated statistic
        (e0, a0), (e1, a1), (e2, a2) = (divmod(int(v), SPHERE.n_azim) for v in w[:3])
        d = lambda x, y: (y - x + 9) % 18 - 9
        return e0, e1 - e0, d(a0, a1), e2 - e1, d(a1, a2)
    expected = {}
    for w, p in exact.items():
        expected[move_class(w)] = expected.get(move_class(w), 0.0) + p
    observed = {}
    for w in walks:
        observed[move_class(w)] = observed.get(move_class(w), 0) + 1
    assert set(observed) <= set(expected)
    for k, p in expected.items():  # binomial 5-sigma bounds
        n = len(walks)
        assert abs(observed.get(k, 0) / n - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-9, k
    # a top-ring view has 5 distinct neighbours, a middle one 8
    assert len(SPHERE.distinct_neighbors(SPHERE.view_index(2, 0))) == 5
    assert len(SPHERE.distinct_neighbors(SPHERE.view_index(1, 0))) == 8


def test_boxed_in_walks_jump_to_the_nearest_unvisited_view():
    walk = SPHERE.random_walk(np.random.default_rng(1), SPHERE.n_views)
    assert sorted(walk.tolist()) == list(range(SPHERE.n_views))  # every view once
    with pytest.raises(ValueError, match="1..54"):
        SPHERE.random_walk(np.random.default_rng(0), 55)


@pytest.mark.parametrize("size", [16, 64])
def test_pixel_rays_project_back_onto_their_pixel_centers(size):
    """K d = (u + 0.5, v + 0.5, 1) for the ray d of pixel [v, u]: the back-projection inverts the
    pinhole intrinsics, z = 1."""
    from garnet_lib.camera import pixel_ray_directions

    d = pixel_ray_directions(size, 30.0)
    assert d.shape == (size, size, 3) and np.all(d[..., 2] == 1.0)
    back = d @ intrinsics(size, 30.0).T
    v, u = np.mgrid[:size, :size]
    np.testing.assert_allclose(back[..., 0], u + 0.5, atol=1e-9)
    np.testing.assert_allclose(back[..., 1], v + 0.5, atol=1e-9)
