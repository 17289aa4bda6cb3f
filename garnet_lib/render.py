"""Headless rendering with Open3D's ``RaycastingScene`` (CPU ray casting, no display, no GPU).

Per view we cast one ray through each pixel center, get the first hit's distance, geometry id and
face normal, and shade RGB ourselves: Lambert from one directional light plus ambient, with cast
shadows from a second ray cast toward the light. Open3D's Filament ``OffscreenRenderer`` would be
the obvious choice but needs software Vulkan here and takes 0.4-60 s per frame (see the reference
notes); ray casting gives the same geometry (depth, masks, ids) exactly and about a thousand times
faster. ``tests/benchmarks/bench_render.py`` measures both.

Conventions are those of :mod:`garnet_lib.camera`: depth is metric z-depth, 0 on the background.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from .camera import ViewSphere, pixel_ray_directions
from .utils import import_open3d, to_o3d_mesh

# Open3D is imported lazily (and quietly) by garnet_lib.utils; the short name keeps the code below.
o3d = import_open3d


@dataclass
class RayScene:
    """A built ``RaycastingScene`` and the per-geometry colors and instance ids.

    ``walls``: one ``RaycastingScene`` per one-sided wall of the scene (each alone, so that a ray
    passing through one wall's back can still hit the front of another); wall ``w`` has the color
    ``colors[G + w]`` and instance 0. Geometry ids of ``scene`` are ``0..G-1``; the last row of
    ``colors`` is the background.
    """

    scene: object
    colors: np.ndarray  # (G + n_walls + 1, 3): color of geometry g, then of each wall, last row = background
    instance: np.ndarray  # (G + n_walls + 1,) uint8: instance id (0 = table, floor, walls, background)
    walls: list = field(default_factory=list)


def build_ray_scene(scene, background=(0.92, 0.92, 0.92)) -> RayScene:
    """Add every part of every object, the table and the surroundings to one ``RaycastingScene``,
    and each one-sided wall to one of its own (see :class:`garnet_lib.scenes.Scene`)."""
    rs = o3d().t.geometry.RaycastingScene()
    colors, inst = [], []
    for obj in scene.objects:
        for part in obj.shape.parts:
            rs.add_triangles(to_o3d_mesh(part.mesh))
            colors.append(part.color)
            inst.append(obj.instance_id)
    for part in ([scene.table] if scene.table is not None else []) + list(scene.surroundings):
        rs.add_triangles(to_o3d_mesh(part.mesh))
        colors.append(part.color)
        inst.append(0)
    walls = []
    for part in scene.walls:
        w = o3d().t.geometry.RaycastingScene()
        w.add_triangles(to_o3d_mesh(part.mesh))
        walls.append(w)
        colors.append(part.color)
        inst.append(0)
    colors.append(background)
    inst.append(0)
    return RayScene(rs, np.asarray(colors, dtype=np.float32), np.asarray(inst, dtype=np.uint8), walls)


def camera_rays(sphere: ViewSphere, views, image_size: int) -> np.ndarray:
    """``(V, H, W, 6)`` float32 rays (origin, direction) through pixel centers.

    Directions have camera-frame ``z = 1``, so a ray's ``t_hit`` *is* the z-depth of its hit.
    """
    d_cam = pixel_ray_directions(image_size, sphere.fov_deg)
    out = np.empty((len(views), image_size, image_size, 6), dtype=np.float32)
    for i, view in enumerate(views):
        R = sphere.rotation(view)
        out[i, ..., :3] = sphere.camera_center(view)
        out[i, ..., 3:] = d_cam @ R  # R^T d: camera to world
    return out


@dataclass(frozen=True)
class Light:
    direction: tuple = (0.45, 0.3, 0.84)  # toward the light, world frame
    ambient: float = 0.35
    diffuse: float = 0.65
    shadows: bool = True


def render_views(scene, sphere: ViewSphere, image_size: int, views=None, light: Light = Light(),
                 ray_scene: RayScene | None = None) -> dict:
    """Render ``views`` (default: all of the sphere) of ``scene``.

    Returns a dict of arrays, ``V`` views of ``H = W = image_size``:
      - ``rgb``: (V, H, W, 3) float32 in [0, 1]
      - ``depth``: (V, H, W) float32 metric z-depth, 0 where no surface was hit
      - ``mask``: (V, H, W) bool, foreground objects (not the table)
      - ``instance``: (V, H, W) uint8 instance id per pixel (0: background or table)
      - ``normal``: (V, H, W, 3) float32 world-frame normals facing the camera (0 on background)
    """
    views = list(range(sphere.n_views)) if views is None else [int(v) for v in views]
    rs = ray_scene or build_ray_scene(scene)
    core = o3d().core
    rays = camera_rays(sphere, views, image_size)
    hit = rs.scene.cast_rays(core.Tensor(rays))
    t = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    n = hit["primitive_normals"].numpy()
    d = rays[..., 3:]
    first_wall = len(rs.colors) - 1 - len(rs.walls)
    for w, wall in enumerate(rs.walls):  # one-sided: a hit counts only on the face toward the camera
        wh = wall.cast_rays(core.Tensor(rays))
        tw, nw = wh["t_hit"].numpy(), wh["primitive_normals"].numpy()
        front = np.isfinite(tw) & (np.sum(nw * d, -1) < 0) & ~(tw >= t)
        t = np.where(front, tw, t)
        gid = np.where(front, first_wall + w, gid)
        n = np.where(front[..., None], nw, n)
    valid = np.isfinite(t)
    gid = np.where(valid, gid, len(rs.colors) - 1)
    depth = np.where(valid, t, 0.0).astype(np.float32)

    n = np.where((np.sum(n * d, -1, keepdims=True) > 0), -n, n)  # face the camera
    n = np.where(valid[..., None], n, 0.0)
    L = np.asarray(light.direction, dtype=np.float32)
    L = L / np.linalg.norm(L)
    lambert = np.clip(n @ L, 0.0, 1.0)
    if light.shadows and valid.any():
        p = rays[..., :3] + d * depth[..., None]
        sr = np.concatenate([p[valid] + 1e-3 * n[valid], np.broadcast_to(L, (int(valid.sum()), 3))], -1)
        occluded = rs.scene.test_occlusions(core.Tensor(sr.astype(np.float32))).numpy()
        shadow = np.ones_like(depth)
        shadow[valid] = np.where(occluded, 0.0, 1.0)
        lambert = lambert * shadow
    shade = np.where(valid, light.ambient + light.diffuse * lambert, 1.0)
    rgb = np.clip(rs.colors[gid] * shade[..., None], 0.0, 1.0).astype(np.float32)
    instance = rs.instance[gid]
    return {
        "rgb": rgb,
        "depth": depth,
        "mask": instance > 0,
        "instance": instance,
        "normal": n.astype(np.float32),
    }


def surface_visibility(scene, sphere: ViewSphere, n_points: int = 2000, seed: int = 0,
                       ray_scene: RayScene | None = None, objects=None) -> dict:
    """How much of each object's surface each view sees (``objects``: the indices into
    ``scene.objects`` to measure, default all; one-sided walls are not part of this test).

    Samples ``n_points`` points on each object's surface (area-weighted, on the union's outside:
    points inside another part of the same object are discarded) and tests, for every view, whether
    the segment from the camera to the point is free. Returns:
      - ``visible``: (V, n_objects) fraction visible with everything in the scene
      - ``visible_alone``: (V, n_objects) fraction visible if the object were alone (self-occlusion only)
      - ``points_visible``: list over objects of (V, N) bool, per sampled point and view
    The difference of the first two is the share hidden by the *other* objects (and the table).
    """
    rng = np.random.default_rng(seed)
    rs = ray_scene or build_ray_scene(scene)
    core = o3d().core
    V = sphere.n_views
    centers = np.stack([sphere.camera_center(v) for v in range(V)])
    which_objects = list(range(scene.n_objects)) if objects is None else [int(k) for k in objects]
    vis = np.zeros((V, len(which_objects)))
    alone = np.zeros((V, len(which_objects)))
    per_point = []
    for k, obj in enumerate(scene.objects[i] for i in which_objects):
        merged = trimesh.util.concatenate([p.mesh for p in obj.shape.parts])
        pts, fidx = trimesh.sample.sample_surface(merged, n_points * 2, seed=int(rng.integers(2**31)))
        normals = merged.face_normals[fidx]
        own = build_ray_scene(type(scene)(scene.kind, [obj], None))
        # keep points on the outside of the union of parts
        occ = np.zeros(len(pts), bool)
        for part in obj.shape.parts:
            single = o3d().t.geometry.RaycastingScene()
            single.add_triangles(to_o3d_mesh(part.mesh))
            occ |= single.compute_occupancy(core.Tensor((pts + 1e-3 * normals).astype(np.float32))).numpy() > 0
        pts = pts[~occ][:n_points]
        for which, target in ((rs, vis), (own, alone)):
            d = pts[None] - centers[:, None]  # (V, N, 3) camera -> point
            rays = np.concatenate([np.broadcast_to(centers[:, None], d.shape), d], -1).reshape(-1, 6)
            hit = which.scene.cast_rays(core.Tensor(rays.astype(np.float32)), nthreads=0)
            t = hit["t_hit"].numpy().reshape(V, -1)
            seen = t > 1.0 - 2e-3 / np.linalg.norm(d, axis=-1)
            target[:, k] = seen.mean(1)
            if which is rs:
                per_point.append(seen)
    return {"visible": vis, "visible_alone": alone, "points_visible": per_point}


def shape_gallery(categories, n_per: int, seed: int, image_size: int = 96,
                  view: tuple = (30.0, 35.0)) -> tuple[list, list]:
    """Render ``n_per`` random shapes of each category alone (no table) from one view ``(elevation,
    azimuth)`` in degrees: ``(images, titles)``, the ``(image_size, image_size, 3)`` uint8 images
    category by category, and each category's name on its first image."""
    from .scenes import Scene, SceneObject
    from .shapes import make_shape

    sphere = ViewSphere(elevations=(view[0],), azimuth_step=view[1] if 360 % view[1] == 0 else 30.0,
                        radius=2.2, fov_deg=30.0)
    imgs, titles = [], []
    for ci, cat in enumerate(categories):
        rng = np.random.default_rng([seed, ci])
        for k in range(n_per):
            shape = make_shape(cat, rng)
            out = render_views(Scene("single", [SceneObject(shape, cat, 1)]), sphere, image_size, views=[1])
            imgs.append(out["rgb"][0])
            titles.append(cat if k == 0 else "")
    return imgs, titles
