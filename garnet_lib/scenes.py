"""Scene composition: one object on a table, or two occluding objects as in the paper.

A :class:`Scene` is a list of placed objects (each a :class:`garnet_lib.shapes.Shape` already in
world coordinates, see :mod:`garnet_lib.camera` for the frame) plus an optional table top that is
rendered but is not part of the ground truth.

Scene kinds
-----------
``single``
    One object of ``chair``, ``car`` or ``airplane``, rotated uniformly about the vertical axis,
    largest side 0.75-0.9 of the memory grid, standing on the table top.
``multi``
    Two objects of ``helmet``, ``mug``, ``bowl``, ``camera`` of similar size (largest side 0.40-0.46)
    whose centroids lie 0.25-0.35 from the origin on a line through the origin, on opposite sides,
    the whole arrangement rotated uniformly in [-90, 90] degrees about the vertical axis (the
    paper's protocol). Seen along that line, one object hides the other. If the two footprints
    would overlap, both are pushed apart along the line (0.01 at a time) until a gap of 0.02 is left;
    the fit to the grid below then scales the pair down as a whole.

Every scene is scaled about the origin, if needed, so that all objects fit inside the memory grid
(``|x|, |y|, |z| <= 0.47`` for a grid of extent 1), so ground truth is never cut off.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from .config import MULTI_CATEGORIES, SINGLE_CATEGORIES
from .shapes import Part, Shape, make_shape

SCENE_KINDS = ("single", "multi")
FIT_HALF_EXTENT = 0.47  # objects are kept inside [-0.47, 0.47]^3 (times grid_extent)


@dataclass
class SceneObject:
    shape: Shape  # parts in world coordinates
    category: str
    instance_id: int  # 1..n; 0 is background (and the table)


@dataclass
class Scene:
    """Objects (the ground truth) and what is rendered around them but is not ground truth.

    ``table``, ``surroundings`` (e.g. a room's floor) and ``walls`` are rendered with instance id 0
    (background, mask 0) and never voxelized. ``walls`` are one-sided: each is seen only from the
    side its face normals point to (a room seen from outside through its walls, as a cutaway), see
    :func:`garnet_lib.render.render_views`. ``n_of_interest``: the first objects whose categories
    are the recognition targets (``None``: all of them; a room has one object of interest, the
    rest is clutter).
    """

    kind: str
    objects: list[SceneObject]
    table: Part | None = None
    params: dict = field(default_factory=dict)
    surroundings: list[Part] = field(default_factory=list)
    walls: list[Part] = field(default_factory=list)
    n_of_interest: int | None = None

    @property
    def n_objects(self) -> int:
        return len(self.objects)

    @property
    def categories(self) -> list[str]:
        return [o.category for o in self.objects]

    @property
    def categories_of_interest(self) -> list[str]:
        """The categories of the objects of interest (the first ``n_of_interest`` objects)."""
        return self.categories[: self.n_of_interest]

    def bounds(self) -> np.ndarray:
        """(2, 3) min/max over the objects (the table excluded)."""
        b = np.stack([o.shape.bounds() for o in self.objects])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])


def rotation_z(deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.deg2rad(deg), [0, 0, 1])


def place(shape: Shape, size: float, yaw_deg: float, xy: np.ndarray, bottom_z: float) -> Shape:
    """Scale a unit-cube shape to ``size``, rotate about Z, put its AABB bottom at ``bottom_z``."""
    T = rotation_z(yaw_deg) @ np.diag([size, size, size, 1.0])
    s = shape.transformed(T)
    b = s.bounds()
    shift = np.eye(4)
    shift[:3, 3] = [xy[0] - (b[0, 0] + b[1, 0]) / 2, xy[1] - (b[0, 1] + b[1, 1]) / 2, bottom_z - b[0, 2]]
    return s.transformed(shift)


def _table(rng: np.random.Generator, top_z: float, half_size: float = 0.8) -> Part:
    mesh = trimesh.creation.box(extents=[2 * half_size, 2 * half_size, 0.04])
    mesh.apply_translation([0.0, 0.0, top_z - 0.02])
    base = np.array([0.55, 0.42, 0.30]) if rng.random() < 0.5 else np.array([0.6, 0.6, 0.62])
    color = np.clip(base + rng.normal(0, 0.04, 3), 0, 1)
    return Part(name="table", mesh=mesh, color=color)


def _fit_to_grid(objects: list[SceneObject], table: Part | None, extent: float) -> tuple[float, Part | None]:
    b = np.stack([o.shape.bounds() for o in objects])
    reach = max(np.abs(b).max(), 1e-9)
    limit = FIT_HALF_EXTENT * extent
    if reach <= limit:
        return 1.0, table
    scale = limit / reach
    S = np.diag([scale, scale, scale, 1.0])
    for o in objects:
        o.shape = o.shape.transformed(S)
    if table is not None:
        mesh = table.mesh.copy()
        mesh.apply_transform(S)
        table = Part(table.name, mesh, table.color)
    return scale, table


def make_scene(kind: str, rng: np.random.Generator, extent: float = 1.0, categories=None,
               with_table: bool = True, shape_fn=make_shape) -> Scene:
    """A random scene of ``kind`` (``single`` or ``multi``), deterministic in ``rng``.

    ``categories`` restricts the categories drawn from (default: the kind's categories);
    ``shape_fn(category, rng) -> Shape`` makes each object (default the procedural
    :func:`garnet_lib.shapes.make_shape`; e.g. a :class:`garnet_lib.shapes.ShapeNetSource`'s ``make``).
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; allowed kinds: {', '.join(SCENE_KINDS)}")
    allowed = SINGLE_CATEGORIES if kind == "single" else MULTI_CATEGORIES
    cats = tuple(categories) if categories is not None else allowed
    bad = [c for c in cats if c not in allowed]
    if bad or not cats:
        raise ValueError(f"categories {bad or cats} not allowed for {kind!r} scenes; allowed: {', '.join(allowed)}")

    if kind == "single":
        cat = cats[rng.integers(len(cats))]
        shape = shape_fn(cat, rng)
        size = float(rng.uniform(0.75, 0.9)) * extent
        yaw = float(rng.uniform(0, 360))
        h = shape.bounds()[1, 2] - shape.bounds()[0, 2]
        bottom = -h * size / 2.0
        objects = [SceneObject(place(shape, size, yaw, np.zeros(2), bottom), cat, 1)]
        params = {"size": size, "yaw": yaw}
        table_z = bottom
    else:
        picks = [cats[rng.integers(len(cats))] for _ in range(2)]
        base = float(rng.uniform(0.40, 0.46)) * extent
        dists = rng.uniform(0.25, 0.35, size=2) * extent
        theta = float(rng.uniform(-90, 90))
        u = np.array([np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta))])
        table_z = -0.2 * extent
        shapes = [shape_fn(cat, rng) for cat in picks]
        sizes = [base * float(rng.uniform(0.92, 1.08)) for _ in picks]  # similar sizes
        yaws = [float(rng.uniform(0, 360)) for _ in picks]
        while True:  # push the pair apart along the line until their footprints do not overlap
            objects = [SceneObject(place(shapes[i], sizes[i], yaws[i], dists[i] * u * (1 if i == 0 else -1), table_z),
                                   picks[i], i + 1) for i in range(2)]
            b0, b1 = objects[0].shape.bounds(), objects[1].shape.bounds()
            gap = np.maximum(b0[0, :2] - b1[1, :2], b1[0, :2] - b0[1, :2]).max()
            if gap >= 0.02 * extent:
                break
            dists = dists + 0.01 * extent
        params = {"sizes": sizes, "yaws": yaws, "distances": dists.tolist(), "rotation": theta}

    table = _table(rng, table_z) if with_table else None
    scale, table = _fit_to_grid(objects, table, extent)
    params["fit_scale"] = scale
    return Scene(kind=kind, objects=objects, table=table, params=params)
