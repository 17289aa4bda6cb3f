"""Cluttered room sub-scenes: the workbook's stand-in for the paper's SUNCG experiment (Table 2).

The paper samples sub-scenes from SUNCG houses around an object of interest. SUNCG has been
withdrawn and cannot be had, so :func:`make_room_scene` builds a procedural room instead. A
sub-scene is the memory grid's cube ``[-E/2, E/2]^3`` (``E = DataConfig.grid_extent``) around:

- the **object of interest**: any of the workbook's seven categories (:data:`CATEGORIES`), largest
  side ``RoomConfig.object_size`` x E, standing on the floor, its center within 0.04 E of the
  cube's center;
- **clutter** (``RoomConfig.clutter`` pieces): tables (some with a small object on top), shelves,
  boxes and objects of the seven categories, largest side ``clutter_size`` x E, standing on the floor
  at ``clutter_distance`` x E from the object of interest, so that many are cut by the cube's faces
  and some stand between the object and some of the views;
- the **room**: a floor, and with the probabilities ``RoomConfig.walls`` no wall, one wall, or two
  walls meeting in a corner, ``wall_distance`` x E from the object. The whole room is rotated
  uniformly about the vertical axis.

Frames and units are those of :mod:`garnet_lib.camera` (world, +Z up, the cube centered at the
origin); lengths are world units. Footprints (axis-aligned bounding boxes in the room's frame) of
the object and the pieces never overlap and keep ``RoomConfig.gap`` from each other and from the
walls, so the room is physically plausible.

Ground truth
------------
Every voxel of the cube whose center is inside the object of interest or a piece of clutter
(instance 1 is the object of interest, 2, 3, ... the clutter, in the order placed); the floor and
the walls are *not* ground truth. That is the rule of the table in the other environments, and it
holds for training and test alike: the floor and walls are rendered, with instance 0 (mask 0).

Seen from outside
-----------------
The cameras of the view sphere (radius 2 E around the origin) stand outside the room's walls for
some views. Walls are therefore one-sided (:attr:`garnet_lib.scenes.Scene.walls`): a camera sees a
wall's face that looks into the room and sees through its back, as in a cutaway drawing. Rays
still cross the cube's faces and see the floor, the walls and clutter outside the grid, as a real
camera in a room does; how the model copes is said in notebook 07.

:func:`make_room_scene` is deterministic in its generator: same seed, same meshes.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .config import CATEGORIES, MULTI_CATEGORIES, RoomConfig
from .scenes import Scene, SceneObject, rotation_z, place
from .shapes import Part, Shape, make_shape
from .shapes import box_between as _box, palette_color, near_color  # the generators' own box and palette helpers

ROOMS_KIND = "rooms"
CLUTTER_KINDS = ("table", "shelf", "box", "object")
FLOOR_THICKNESS = 0.04
CENTER_JITTER = 0.04  # the object of interest's center is within this (x E) of the cube's center
PLACEMENT_TRIES = 60
FLOORS = ((0.74, 0.71, 0.64), (0.52, 0.53, 0.56), (0.45, 0.52, 0.60), (0.62, 0.55, 0.45))  # carpet, tiles  # random positions tried for one piece of clutter before it is left out


def check_room_config(cfg: RoomConfig, extent: float = 1.0) -> None:
    """Raise ``ValueError`` saying what is wrong when rooms of ``cfg`` cannot be built around a grid of
    side ``extent``: no space for the object of interest between its walls, an object that does not fit
    in the grid, or a grid that does not fit in the room."""
    reach = cfg.object_size[1] * np.sqrt(2) / 2 + CENTER_JITTER  # farthest footprint corner, any yaw
    if reach + cfg.gap > cfg.wall_distance[0]:
        raise ValueError(f"no space for the object of interest: its footprint may reach {reach:.3f} x E from the "
                         f"cube's center (object_size up to {cfg.object_size[1]}), but a wall may stand at "
                         f"{cfg.wall_distance[0]} x E; raise wall_distance[0] above {reach + cfg.gap:.3f} or lower "
                         f"object_size")
    if cfg.object_size[1] + 2 * CENTER_JITTER > 1.0:
        raise ValueError(f"the object of interest (largest side up to {cfg.object_size[1]} x E) does not fit in the "
                         f"memory grid; object_size[1] must be at most {1 - 2 * CENTER_JITTER:.2f}")
    # the floor must cover the cube in any orientation, and the farthest clutter
    need = max(np.sqrt(2) / 2, cfg.clutter_distance[1] + cfg.clutter_size[1] * np.sqrt(2) / 2) + CENTER_JITTER
    if cfg.room_half_size < need:
        raise ValueError(f"the memory grid and its clutter do not fit in the room: the floor's half side "
                         f"room_half_size = {cfg.room_half_size} x E must be at least {need:.3f} x E (the cube's half "
                         f"diagonal {np.sqrt(2) / 2:.3f}, or the farthest clutter's reach)")
    if cfg.wall_height <= 0:
        raise ValueError(f"wall_height must be positive, got {cfg.wall_height}")


def _table_piece(rng) -> Shape:
    """A table: a top on four legs, largest side 1 (raw, then normalized by :func:`place`)."""
    L, W, H = 1.0, float(rng.uniform(0.5, 0.9)), float(rng.uniform(0.55, 0.8))
    t, leg = float(rng.uniform(0.05, 0.08)), float(rng.uniform(0.06, 0.09))
    c = palette_color(rng, "wood")
    parts = [Part("top", _box([-L / 2, -W / 2, H - t], [L / 2, W / 2, H]), c)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (L / 2 - leg), sy * (W / 2 - leg)
            parts.append(Part("leg", _box([x - leg / 2, y - leg / 2, 0], [x + leg / 2, y + leg / 2, H - t + 1e-3]), c))
    return Shape("table", parts, {"height": H, "width": W})


def _shelf_piece(rng) -> Shape:
    """A shelf: two sides, a back, a top, a bottom and one to three planks; its height is 1."""
    H, W, D = 1.0, float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.25, 0.4))
    t = 0.05
    c = palette_color(rng, "wood")
    parts = [Part("side", _box([-D / 2, -W / 2, 0], [D / 2, -W / 2 + t, H]), c),
             Part("side", _box([-D / 2, W / 2 - t, 0], [D / 2, W / 2, H]), c),
             Part("back", _box([-D / 2, -W / 2, 0], [-D / 2 + t, W / 2, H]), c),
             Part("plank", _box([-D / 2, -W / 2, H - t], [D / 2, W / 2, H]), c),
             Part("plank", _box([-D / 2, -W / 2, 0], [D / 2, W / 2, t]), c)]
    n = int(rng.integers(1, 4))
    for k in range(n):
        z = H * (k + 1) / (n + 1)
        parts.append(Part("plank", _box([-D / 2, -W / 2, z - t / 2], [D / 2, W / 2, z + t / 2]), c))
    return Shape("shelf", parts, {"width": W, "depth": D, "planks": n})


def _box_piece(rng) -> Shape:
    """A box (crate, cabinet), sometimes with a smaller box on top; largest side 1."""
    e = np.array([1.0, rng.uniform(0.5, 1.0), rng.uniform(0.4, 1.0)])[rng.permutation(3)]
    parts = [Part("box", _box([-e[0] / 2, -e[1] / 2, 0], [e[0] / 2, e[1] / 2, e[2]]),
                  palette_color(rng, "wood" if rng.random() < 0.5 else "plastic"))]
    if rng.random() < 0.3:
        f = rng.uniform(0.4, 0.7, 3) * e
        parts.append(Part("box", _box([-f[0] / 2, -f[1] / 2, e[2] - 1e-3], [f[0] / 2, f[1] / 2, e[2] + f[2]]),
                          palette_color(rng, "plastic")))
    return Shape("box", parts, {"extents": [float(x) for x in e]})


def _footprint(shape: Shape) -> np.ndarray:
    """(2, 2) min/max of a shape's bounds in x, y."""
    return shape.bounds()[:, :2]


def _apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """True when two footprints (2, 2) keep at least ``gap`` between them along x or y."""
    return bool(np.maximum(a[0] - b[1], b[0] - a[1]).max() >= gap)


def make_room_scene(rng: np.random.Generator, cfg: RoomConfig = RoomConfig(), extent: float = 1.0,
                    categories=None, shape_fn=make_shape) -> Scene:
    """A random room sub-scene (see the module docstring), deterministic in ``rng``.

    ``categories`` restricts the object of interest's category (default: all seven);
    ``shape_fn(category, rng)`` makes the objects of the seven categories (default procedural; the
    furniture is always procedural).
    Returns a :class:`garnet_lib.scenes.Scene` of kind ``rooms``: ``objects[0]`` is the object of
    interest (instance 1, ``n_of_interest = 1``), then the clutter; ``surroundings`` the floor;
    ``walls`` 0-2 one-sided quads; ``params`` what was sampled (``n_walls``, ``wall_distances``,
    ``yaw``, ``floor_z``, ``clutter`` kinds, ``n_clutter_left_out``).
    Raises ``ValueError`` for a ``cfg`` that cannot be built (:func:`check_room_config`) or
    categories outside :data:`CATEGORIES`.
    """
    check_room_config(cfg, extent)
    cats = tuple(categories) if categories is not None else CATEGORIES
    bad = [c for c in cats if c not in CATEGORIES]
    if bad or not cats:
        raise ValueError(f"categories {bad or cats} not allowed for rooms; allowed: {', '.join(CATEGORIES)}")
    E = float(extent)

    # the room's frame: the object of interest near the origin, walls along +x and +y
    cat = cats[int(rng.integers(len(cats)))]
    size = float(rng.uniform(*cfg.object_size)) * E
    shape = shape_fn(cat, rng)
    h = float(shape.bounds()[1, 2] - shape.bounds()[0, 2]) * size
    center = rng.uniform(-CENTER_JITTER, CENTER_JITTER, 3) * E
    floor_z = center[2] - h / 2
    interest = place(shape, size, float(rng.uniform(0, 360)), center[:2], floor_z)
    n_walls = int(rng.choice(3, p=np.asarray(cfg.walls, float)))
    wall_d = [float(rng.uniform(*cfg.wall_distance)) * E for _ in range(n_walls)]
    R = cfg.room_half_size * E
    hi = np.array([wall_d[0] if n_walls >= 1 else R, wall_d[1] if n_walls >= 2 else R])  # room's +x, +y ends

    pieces = [SceneObject(interest, cat, 1)]
    feet = [_footprint(interest)]
    kinds, left_out = [], 0
    n_clutter = int(rng.integers(cfg.clutter[0], cfg.clutter[1] + 1))
    for _ in range(n_clutter):
        kind = CLUTTER_KINDS[int(rng.integers(len(CLUTTER_KINDS)))]
        if kind == "object":
            ccat = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
            raw = shape_fn(ccat, rng)
        else:
            ccat, raw = kind, {"table": _table_piece, "shelf": _shelf_piece, "box": _box_piece}[kind](rng)
        csize = float(rng.uniform(*cfg.clutter_size)) * E
        yaw = float(rng.choice([0.0, 90.0]) if kind != "object" and rng.random() < 0.5 else rng.uniform(0, 360))
        placed = None
        for _ in range(PLACEMENT_TRIES):
            r = float(rng.uniform(*cfg.clutter_distance)) * E
            a = float(rng.uniform(0, 2 * np.pi))
            cand = place(raw, csize, yaw, center[:2] + r * np.array([np.cos(a), np.sin(a)]), floor_z)
            f = _footprint(cand)
            if np.all(f[1] <= hi - cfg.gap * E) and np.all(f[0] >= -R) and all(_apart(f, g, cfg.gap * E) for g in feet):
                placed = cand
                break
        if placed is None:
            left_out += 1
            continue
        pieces.append(SceneObject(placed, ccat, len(pieces) + 1))
        feet.append(_footprint(placed))
        kinds.append(ccat)
        if kind == "table" and rng.random() < 0.5:  # a small object on the table top
            ocat = MULTI_CATEGORIES[int(rng.integers(len(MULTI_CATEGORIES)))]
            top = placed.bounds()
            small = min(float(rng.uniform(0.3, 0.5)) * csize, 0.8 * float((top[1, :2] - top[0, :2]).min()))
            on = place(shape_fn(ocat, rng), small, float(rng.uniform(0, 360)), (top[0, :2] + top[1, :2]) / 2,
                       float(top[1, 2]) + 1e-3)
            pieces.append(SceneObject(on, ocat, len(pieces) + 1))
            kinds.append(ocat)

    floor_color = np.clip(np.array(FLOORS[int(rng.integers(len(FLOORS)))]) + rng.normal(0, 0.03, 3), 0, 1)
    floor = Part("floor", _box([-R, -R, floor_z - FLOOR_THICKNESS * E], [hi[0], hi[1], floor_z]), floor_color)
    wall_color = np.clip(np.array([0.86, 0.84, 0.80]) + rng.normal(0, 0.05, 3), 0, 1)
    walls = []
    top = floor_z + cfg.wall_height * E
    if n_walls >= 1:  # the plane x = d, facing -x (into the room)
        walls.append(Part("wall", _quad([hi[0], -R, floor_z], [hi[0], hi[1], floor_z], [hi[0], hi[1], top],
                                        [hi[0], -R, top], normal=[-1, 0, 0]), wall_color))
    if n_walls >= 2:  # the plane y = d, facing -y
        walls.append(Part("wall", _quad([-R, hi[1], floor_z], [hi[0], hi[1], floor_z], [hi[0], hi[1], top],
                                        [-R, hi[1], top], normal=[0, -1, 0]), near_color(rng, wall_color)))

    yaw = float(rng.uniform(0, 360))
    T = rotation_z(yaw)
    for o in pieces:
        o.shape = o.shape.transformed(T)
    floor = Part("floor", floor.mesh.copy().apply_transform(T), floor.color)
    walls = [Part(w.name, w.mesh.copy().apply_transform(T), w.color) for w in walls]
    params = {"object_size": size, "n_walls": n_walls, "wall_distances": wall_d, "yaw": yaw, "floor_z": float(floor_z),
              "clutter": kinds, "n_clutter_left_out": left_out}
    return Scene(kind=ROOMS_KIND, objects=pieces, table=None, params=params, surroundings=[floor], walls=walls,
                 n_of_interest=1)


def _quad(p0, p1, p2, p3, normal) -> trimesh.Trimesh:
    """A planar quad (two triangles) with corners in order and faces wound so their normal is ``normal``."""
    v = np.array([p0, p1, p2, p3], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(v[1] - v[0], v[2] - v[0])
    if np.dot(n, normal) < 0:
        faces = faces[:, ::-1]
    return trimesh.Trimesh(v, faces, process=False)


# ---------------------------------------------------------------------------------------------
# How much the clutter hides the object of interest
# ---------------------------------------------------------------------------------------------

def occlusion_study(scenes, sphere, n_points: int = 1500) -> dict:
    """For each room of ``scenes``: the share of the object of interest's surface each view sees.

    Returns ``{"visible": (n, V), "visible_alone": (n, V)}``: with everything in the room (clutter and
    floor; walls, one-sided, are left out of this test), and with the object alone (self-occlusion
    only). ``visible_alone - visible`` is the share the clutter hides (:func:`occlusion_summary`).
    """
    from .render import build_ray_scene, surface_visibility

    vis, alone = [], []
    for i, scene in enumerate(scenes):
        r = surface_visibility(scene, sphere, n_points=n_points, seed=i, ray_scene=build_ray_scene(scene),
                               objects=[0])
        vis.append(r["visible"][:, 0])
        alone.append(r["visible_alone"][:, 0])
    return {"visible": np.array(vis), "visible_alone": np.array(alone)}


def occlusion_summary(study: dict, hidden_over: float = 20.0) -> dict:
    """Percent figures of :func:`occlusion_study`: ``visible`` (mean share seen by one view),
    ``visible_alone``, ``hidden_over`` (the share of (room, view) pairs where the clutter hides more than
    ``hidden_over`` percent of the object's surface), ``rooms_hidden_over`` (the share of rooms with at
    least one such view), ``worst_view_hidden_mean`` and ``worst_view_hidden_max`` (per room, the view
    where the clutter hides most)."""
    hidden = 100 * (study["visible_alone"] - study["visible"])
    return {"visible": 100 * float(study["visible"].mean()), "visible_alone": 100 * float(study["visible_alone"].mean()),
            "hidden_over": 100 * float((hidden > hidden_over).mean()),
            "rooms_hidden_over": 100 * float((hidden > hidden_over).any(1).mean()),
            "worst_view_hidden_mean": float(hidden.max(1).mean()), "worst_view_hidden_max": float(hidden.max()),
            "threshold": float(hidden_over)}
