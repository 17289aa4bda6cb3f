"""Procedural, part-based 3D shapes for the seven categories of the workbook, and a ShapeNet loader.

ShapeNet cannot be had here, so every category is a small parametric generator that assembles
watertight parts (boxes, cylinders, convex hulls, revolved profiles, swept tubes) and colors
each part from a category-plausible palette. The single-object experiments use ``chair``,
``car`` and ``airplane``; the two-object experiments use ``helmet``, ``mug``, ``bowl`` and
``camera``.

Conventions
-----------
- World frame right-handed, ``+Z`` up. Every shape returned by :func:`make_shape` stands upright
  with its *front* facing ``+X`` (a chair's seat opens towards ``+X``, a car drives to ``+X``, an
  airplane's nose points to ``+X``, a camera's lens looks along ``+X``, a mug's handle is on
  ``+Y``: the right-hand side seen from the front).
- Shapes are normalized like ShapeNet: the axis-aligned bounding box of the union of all parts is
  centered at the origin and its largest side is exactly ``1.0`` (world units).
- Occupancy is the union of the interiors of the parts; parts may overlap. Each part on its own is
  watertight (``mesh.is_watertight`` and ``mesh.is_volume``) with outward normals.
- Mugs, bowls and helmets are hollow: an open top (bottom for helmets), a real cavity and a wall
  about 0.04-0.08 of the object size thick. Thin parts (legs, wing tips, handles) are at least
  about 0.045 of the object size thick, so they survive a 32^3 voxelization of the unit cube.
- ``Shape.params`` holds the sampled parameters in the generator's *raw* units (before
  normalization) plus ``norm_scale`` and ``norm_center_{x,y,z}``, so that a raw point ``p``
  lands at ``norm_scale * (p - norm_center)`` in the returned shape.

:func:`make_shape` is deterministic given the state of the ``numpy.random.Generator`` it is
passed: same seed, same vertices, byte for byte.

No trimesh boolean operation is used (no engine is installed) and nothing needs ``shapely``:
partial revolutions and sweeps are built by :func:`_loft`.
"""
from __future__ import annotations

import copy
import functools
import hashlib
import os
from dataclasses import dataclass, field

import numpy as np
import trimesh
from trimesh.transformations import rotation_matrix, translation_matrix

from garnet_lib.config import CATEGORIES, MULTI_CATEGORIES, SINGLE_CATEGORIES

__all__ = [
    "CATEGORIES",
    "SINGLE_CATEGORIES",
    "MULTI_CATEGORIES",
    "SHAPENET_SYNSETS",
    "SHAPENET_TO_WORLD",
    "Part",
    "Shape",
    "make_shape",
    "normalize_to_unit_cube",
    "load_shapenet",
    "list_shapenet",
    "ShapeNetSource",
    "shapenet_source",
]

SHAPENET_SYNSETS = {
    "chair": "03001627",
    "car": "02958343",
    "airplane": "02691156",
    "helmet": "03513137",
    "mug": "03797390",
    "bowl": "02880940",
    "camera": "02942699",
}

# ShapeNetCore v2 OBJ files are pre-aligned with up = +Y and front = -Z (release notes of
# ShapeNetCore v2). Ours: up = +Z, front = +X. So world = R @ shapenet with
#   x_world = -z_sn,  y_world = -x_sn,  z_world = y_sn      (det R = +1, a proper rotation).
SHAPENET_TO_WORLD = np.array(
    [
        [0.0, 0.0, -1.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

SHAPENET_LAYOUT = "<root>/<synset>/<model_id>/models/model_normalized.obj"

SECTIONS = 24  # facets around every cylinder / revolved profile

# --------------------------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------------------------


@dataclass
class Part:
    """One watertight piece of a shape.

    name:  what the piece is ("seat", "leg", "wheel", ...); several parts may share a name.
    mesh:  watertight triangle mesh with outward normals, world units.
    color: (3,) float RGB in [0, 1].
    """

    name: str
    mesh: trimesh.Trimesh
    color: np.ndarray


@dataclass
class Shape:
    """A categorized object made of parts; occupancy is the union of the parts' interiors."""

    category: str
    parts: list[Part]
    params: dict = field(default_factory=dict)

    def bounds(self) -> np.ndarray:
        """(2, 3) array: row 0 the min, row 1 the max over the vertices of all parts."""
        vertices = np.concatenate([part.mesh.vertices for part in self.parts], axis=0)
        return np.stack([vertices.min(axis=0), vertices.max(axis=0)])

    def transformed(self, matrix: np.ndarray) -> "Shape":
        """New Shape whose every part mesh is a transformed copy (``matrix``: (4, 4) homogeneous).

        The original shape is left untouched; colors and params are copied.
        """
        matrix = np.asarray(matrix, dtype=np.float64)
        parts = []
        for part in self.parts:
            mesh = part.mesh.copy()
            mesh.apply_transform(matrix)
            parts.append(Part(part.name, mesh, np.array(part.color, dtype=np.float64)))
        return Shape(self.category, parts, copy.deepcopy(self.params))

    def to_mesh(self) -> trimesh.Trimesh:
        """All parts concatenated into one mesh (not a union: overlaps stay)."""
        return trimesh.util.concatenate([part.mesh for part in self.parts])


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def make_shape(category: str, rng: np.random.Generator) -> Shape:
    """Sample one shape of ``category``, normalized to the unit cube, upright, front to ``+X``.

    category: one of :data:`CATEGORIES`.
    rng:      a ``numpy.random.Generator`` (an int seed is accepted too); the only source of
              randomness, so equal generator states give identical meshes.
    Raises ValueError for an unknown category.
    """
    if category not in _GENERATORS:
        raise ValueError(f"unknown category {category!r}; allowed: {', '.join(CATEGORIES)}")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    parts, params = _GENERATORS[category](rng)
    params = {key: _to_json_scalar(value) for key, value in params.items()}
    params["n_parts"] = len(parts)
    return normalize_to_unit_cube(Shape(category, parts, params))


def normalize_to_unit_cube(shape: Shape) -> Shape:
    """New Shape scaled and translated so its AABB is centered at the origin, largest side 1.

    The first normalization of a shape records its map ``p -> norm_scale * (p - norm_center)``
    in ``params["norm_scale"]`` and ``params["norm_center_{x,y,z}"]``; later transforms and
    normalizations leave those keys alone (they describe make_shape's raw frame).
    """
    lower, upper = shape.bounds()
    center = (lower + upper) / 2.0
    extent = float(np.max(upper - lower))
    if not extent > 0:
        raise ValueError("cannot normalize a shape with an empty bounding box")
    scale = 1.0 / extent
    matrix = np.eye(4)
    matrix[:3, :3] *= scale
    matrix[:3, 3] = -scale * center
    out = shape.transformed(matrix)
    if "norm_scale" not in out.params:  # the first normalization: from the raw generator frame
        out.params["norm_scale"] = float(scale)
        for axis, value in zip("xyz", center):
            out.params[f"norm_center_{axis}"] = float(value)
    return out


def list_shapenet(root, synset: str) -> list[str]:
    """Sorted model ids under ``<root>/<synset>/`` that have ``models/model_normalized.obj``.

    synset: a category name (a key of :data:`SHAPENET_SYNSETS`) or an 8-digit synset id.
    Raises ValueError for an unknown name, FileNotFoundError when the synset folder is missing.
    """
    synset_id = _synset_id(synset)
    folder = os.path.join(os.fspath(root), synset_id)
    if not os.path.isdir(folder):
        raise FileNotFoundError(
            f"no ShapeNet synset folder {folder!r}; expected layout {SHAPENET_LAYOUT}"
        )
    return sorted(
        name
        for name in os.listdir(folder)
        if os.path.isfile(os.path.join(folder, name, "models", "model_normalized.obj"))
    )


def load_shapenet(root, synset: str, model_id: str, color=None) -> Shape:
    """Load a ShapeNetCore v2 model as a one-part Shape in our frame, normalized to the unit cube.

    root:     folder holding ``<synset>/<model_id>/models/model_normalized.obj``.
    synset:   a category name or an 8-digit synset id.
    color:    (3,) RGB in [0, 1] for the single part "model"; gray (0.6, 0.6, 0.6) by default.

    The mesh is rotated from ShapeNet's frame (+Y up, front -Z) to ours (+Z up, front +X) by
    ``SHAPENET_TO_WORLD``::

        [x]   [ 0  0 -1] [x_sn]
        [y] = [-1  0  0] [y_sn]
        [z]   [ 0  1  0] [z_sn]

    and then normalized (AABB centered, largest side 1). ShapeNet meshes are often not
    watertight; they are kept as they are and ``params["watertight"]`` tells the voxelizer
    whether it may trust inside/outside tests.
    Raises FileNotFoundError (naming the expected layout) when the file is missing, ValueError
    (naming the file) when it holds no usable triangle mesh: empty, unparsable, no faces, or all
    vertices in one point.
    """
    synset_id = _synset_id(synset)
    path = os.path.join(os.fspath(root), synset_id, model_id, "models", "model_normalized.obj")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no ShapeNet model at {path!r}; expected layout {SHAPENET_LAYOUT}")
    mesh = _read_obj_mesh(path)
    mesh.apply_transform(SHAPENET_TO_WORLD)
    rgb = np.array([0.6, 0.6, 0.6] if color is None else color, dtype=np.float64)
    category = next((name for name, sid in SHAPENET_SYNSETS.items() if sid == synset_id), synset_id)
    params = {
        "source": "shapenet",
        "synset": synset_id,
        "model_id": str(model_id),
        "watertight": bool(mesh.is_watertight),
    }
    return normalize_to_unit_cube(Shape(category, [Part("model", mesh, rgb)], params))


#: The environment variable that points the workbook at a local ShapeNetCore v2 (see
#: :class:`ShapeNetSource`); unset, every shape is procedural.
SHAPENET_ENV = "GARNET_SHAPENET"
#: A model's split is fixed by its id: ``sha256(model_id) % 10`` in ``test`` -> test split, in ``val``
#: -> val split, any other bucket -> train, so the splits never share a model.
SHAPENET_BUCKETS = {"test": (0, 1), "val": (2,)}
#: The palette a ShapeNet model of each category is painted from (its materials are not read).
SHAPENET_PALETTES = {"chair": "fabric", "car": "car_paint", "airplane": "aircraft", "helmet": "helmet",
                     "mug": "ceramic", "bowl": "ceramic", "camera": "camera"}


class ShapeNetSource:
    """The models of a local ShapeNetCore v2 as a drop-in for :func:`make_shape` in scene generation.

    ``root`` holds ``<synset>/<model_id>/models/model_normalized.obj`` (:data:`SHAPENET_LAYOUT`).
    :meth:`make` draws a model of a category for a split with the scene's generator, loads it in our
    frame normalized to the unit cube (:func:`load_shapenet`) and paints it one color of the
    category's palette. Models are split by id (:data:`SHAPENET_BUCKETS`), so train, val and test
    scenes never share a model. :meth:`identity` (a digest of the model ids found per category) names
    the data cache, so ShapeNet data never reuses the procedural cache or its checkpoints.
    ShapeNet meshes are often not watertight: the voxelizer then takes a majority vote of several rays
    (:mod:`garnet_lib.voxels`).
    """

    def __init__(self, root):
        self.root = os.fspath(root)
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{SHAPENET_ENV}={self.root!r} is not a folder; expected a ShapeNetCore v2 root "
                                    f"laid out as {SHAPENET_LAYOUT}")
        self._ids: dict = {}

    def model_ids(self, category: str, split: str | None = None) -> list[str]:
        """Sorted model ids of ``category`` (all, or those of ``split``: train, val or test)."""
        if category not in self._ids:
            try:
                self._ids[category] = list_shapenet(self.root, category)
            except FileNotFoundError:
                self._ids[category] = []
        ids = self._ids[category]
        if split is None:
            return list(ids)
        if split not in ("train", "val", "test"):
            raise ValueError(f"unknown split {split!r}; allowed: train, val, test")
        held = {b for v in SHAPENET_BUCKETS.values() for b in v}

        def bucket(m):
            return int(hashlib.sha256(m.encode()).hexdigest(), 16) % 10

        if split == "train":
            return [m for m in ids if bucket(m) not in held]
        return [m for m in ids if bucket(m) in SHAPENET_BUCKETS[split]]

    def make(self, category: str, rng: np.random.Generator, split: str = "train") -> Shape:
        """One model of ``category`` for ``split``, drawn with ``rng``; a clear error when there is none."""
        ids = self.model_ids(category, split)
        if not ids:
            raise FileNotFoundError(
                f"no ShapeNet {category!r} model for the {split!r} split under {self.root!r} "
                f"({len(self.model_ids(category))} models of the synset {SHAPENET_SYNSETS[category]} in all; "
                f"a model's split is sha256(model_id) % 10 in {SHAPENET_BUCKETS}, the rest trains)")
        model = ids[int(rng.integers(len(ids)))]
        return load_shapenet(self.root, category, model, color=palette_color(rng, SHAPENET_PALETTES[category]))

    def identity(self) -> dict:
        """What names the data cache: a digest of the model ids per category (not the folder's path)."""
        listing = {c: self.model_ids(c) for c in CATEGORIES}
        digest = hashlib.sha256(repr(sorted(listing.items())).encode()).hexdigest()[:16]
        return {"shapenet": digest, "models": {c: len(v) for c, v in listing.items()}}


def shapenet_source() -> "ShapeNetSource | None":
    """The :class:`ShapeNetSource` of ``$GARNET_SHAPENET``, or ``None`` (procedural shapes) when unset.

    One source per root and process, so its folder is listed once (every cache key and every
    scene asks for it); models added to the folder while a process runs are seen by the next one."""
    root = os.environ.get(SHAPENET_ENV)
    return _shapenet_source(os.path.abspath(root)) if root else None


@functools.lru_cache(maxsize=8)
def _shapenet_source(root: str) -> ShapeNetSource:
    return ShapeNetSource(root)


def _read_obj_mesh(path: str) -> trimesh.Trimesh:
    """The triangle mesh of an OBJ file (vertices and faces only), or a ValueError naming ``path``.

    trimesh reads an empty or garbage OBJ as a mesh with no vertices (and a malformed ``v``/``f``
    line as a numpy ValueError); both end here instead of in a numpy reduction further on.
    """
    expected = "an OBJ triangle mesh ('v x y z' vertex lines and 'f i j k' face lines)"
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except (ValueError, IndexError, KeyError, TypeError) as e:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"cannot read the ShapeNet model {path!r} ({type(e).__name__}: {e}); "
                         f"expected {expected}") from e
    if isinstance(loaded, trimesh.Scene):  # defensive: older trimesh may still give a scene
        geometry = list(loaded.dump())
        loaded = trimesh.util.concatenate(geometry) if geometry else None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(f"the ShapeNet model {path!r} holds no mesh ({len(vertices)} vertices, "
                         f"{len(faces)} faces); expected {expected}")
    if not np.ptp(vertices[np.unique(faces)], axis=0).max() > 0:
        raise ValueError(f"the ShapeNet model {path!r} holds no mesh with an extent (all its faces' "
                         f"vertices are one point); expected {expected}")
    return trimesh.Trimesh(vertices=vertices, faces=faces)


def _synset_id(synset: str) -> str:
    if synset in SHAPENET_SYNSETS:
        return SHAPENET_SYNSETS[synset]
    if synset in SHAPENET_SYNSETS.values():
        return synset
    raise ValueError(
        f"unknown ShapeNet synset {synset!r}; allowed names: {', '.join(SHAPENET_SYNSETS)} "
        f"or ids: {', '.join(SHAPENET_SYNSETS.values())}"
    )


# --------------------------------------------------------------------------------------------
# Geometry helpers (all sizes in raw world units)
# --------------------------------------------------------------------------------------------


def _box(size, center) -> trimesh.Trimesh:
    """Axis-aligned box of extents ``size`` (3,) centered at ``center`` (3,)."""
    return trimesh.creation.box(extents=np.asarray(size, float), transform=translation_matrix(center))


def box_between(lower, upper) -> trimesh.Trimesh:
    """Axis-aligned box spanning corners ``lower`` (3,) and ``upper`` (3,)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    return _box(upper - lower, (lower + upper) / 2.0)


def _cylinder(radius, start, end, sections=SECTIONS) -> trimesh.Trimesh:
    """Solid cylinder of ``radius`` whose axis runs from point ``start`` to point ``end``."""
    return trimesh.creation.cylinder(
        radius=float(radius), segment=np.array([start, end], dtype=float), sections=sections
    )


def _hull(points) -> trimesh.Trimesh:
    """Convex hull of (N, 3) points: watertight with outward normals."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def _prism_hull(profile_xz, y_min, y_max) -> trimesh.Trimesh:
    """Convex hull of a (N, 2) x-z profile extruded along Y from ``y_min`` to ``y_max``."""
    profile_xz = np.asarray(profile_xz, float)
    points = [(x, y, z) for x, z in profile_xz for y in (y_min, y_max)]
    return _hull(points)


def _revolve(profile_rz, sections=SECTIONS) -> trimesh.Trimesh:
    """Full revolution about +Z of a closed (or axis-ended) (N, 2) profile of (radius, z).

    The profile is oriented automatically so that the solid has positive volume.
    """
    profile_rz = np.asarray(profile_rz, dtype=float)
    if not np.allclose(profile_rz[0], profile_rz[-1]):
        profile_rz = np.concatenate([profile_rz, profile_rz[:1]])
    mesh = trimesh.creation.revolve(profile_rz, sections=sections)
    if mesh.volume < 0:
        mesh = trimesh.creation.revolve(profile_rz[::-1], sections=sections)
    return mesh


def _loft(rings: np.ndarray, cap: str = "fan") -> trimesh.Trimesh:
    """Watertight solid through K cross-section loops of N points each, capped at both ends.

    rings: (K, N, 3); loop k is joined to loop k+1 by quads; the first and last loops are closed
           by caps.
    cap:   "fan" - triangles from the loop centroid (for convex loops);
           "strip" - the loop is a band ``o_0..o_m, i_m..i_0`` (N = 2(m+1)) and point j is
           joined to point N-1-j (for thin curved bands whose centroid is outside them).
    The face winding is flipped if needed so the volume is positive.
    """
    rings = np.asarray(rings, dtype=float)
    n_rings, n_points, _ = rings.shape
    vertices = [rings.reshape(-1, 3)]
    faces = []
    index = np.arange(n_rings * n_points).reshape(n_rings, n_points)
    for k in range(n_rings - 1):
        a, b = index[k], index[k + 1]
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        faces.append(np.stack([a, a1, b1], axis=1))
        faces.append(np.stack([a, b1, b], axis=1))
    n_vertices = n_rings * n_points
    for k, flip in ((0, False), (n_rings - 1, True)):
        loop = index[k]
        if cap == "fan":
            vertices.append(rings[k].mean(axis=0, keepdims=True))
            center = np.full(n_points, n_vertices)
            n_vertices += 1
            tri = np.stack([center, np.roll(loop, -1), loop], axis=1)
        elif cap == "strip":
            half = n_points // 2
            j = np.arange(half - 1)
            o0, o1 = loop[j], loop[j + 1]
            i0, i1 = loop[n_points - 1 - j], loop[n_points - 2 - j]
            tri = np.concatenate([np.stack([o0, i1, o1], 1), np.stack([o0, i0, i1], 1)])
        else:
            raise ValueError(f"unknown cap {cap!r}; allowed: fan, strip")
        faces.append(tri[:, ::-1] if flip else tri)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _partial_revolve(profile_rz, angle_start, angle_end, sections=SECTIONS, cap="fan"):
    """Revolve a (N, 2) (radius, z) loop about +Z from ``angle_start`` to ``angle_end`` (radians,
    0 = +X, counter-clockwise seen from +Z), with flat end caps (see :func:`_loft`)."""
    profile_rz = np.asarray(profile_rz, dtype=float)
    n_steps = max(2, int(np.ceil(sections * abs(angle_end - angle_start) / (2 * np.pi))) + 1)
    rings = []
    for theta in np.linspace(angle_start, angle_end, n_steps):
        c, s = np.cos(theta), np.sin(theta)
        rings.append(np.stack([profile_rz[:, 0] * c, profile_rz[:, 0] * s, profile_rz[:, 1]], 1))
    return _loft(np.array(rings), cap=cap)


def _sweep_circle(path, radius, frame_normal=(1.0, 0.0, 0.0), sections=16) -> trimesh.Trimesh:
    """Tube of circular cross-section ``radius`` swept along a (K, 3) polyline ``path``.

    frame_normal: a fixed unit vector perpendicular to the (planar) path, used as one axis of
    every cross-section; the other is ``tangent x frame_normal``.
    """
    path = np.asarray(path, dtype=float)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normal = np.asarray(frame_normal, float)
    phi = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    rings = []
    for point, tangent in zip(path, tangents):
        u = normal - tangent * np.dot(normal, tangent)
        u /= np.linalg.norm(u)
        v = np.cross(tangent, u)
        rings.append(point + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
    return _loft(np.array(rings), cap="fan")


def _transform(mesh: trimesh.Trimesh, matrix) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.apply_transform(matrix)
    return mesh


def _scale_matrix(sx, sy, sz) -> np.ndarray:
    return np.diag([sx, sy, sz, 1.0])


def _u(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _choice(rng: np.random.Generator, options, p=None) -> str:
    return str(options[int(rng.choice(len(options), p=p))])


def _flag(rng: np.random.Generator, probability: float) -> bool:
    return bool(rng.random() < probability)


def _to_json_scalar(value):
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    raise TypeError(f"param value {value!r} is not a JSON scalar")


# --------------------------------------------------------------------------------------------
# Colors
# --------------------------------------------------------------------------------------------

PALETTES = {
    "wood": [(0.55, 0.36, 0.20), (0.70, 0.50, 0.30), (0.38, 0.24, 0.14), (0.82, 0.68, 0.48)],
    "fabric": [(0.62, 0.12, 0.12), (0.20, 0.30, 0.60), (0.30, 0.30, 0.32), (0.80, 0.75, 0.65),
               (0.20, 0.48, 0.30), (0.85, 0.55, 0.15)],
    "metal": [(0.62, 0.62, 0.65), (0.22, 0.22, 0.24), (0.78, 0.78, 0.80)],
    "plastic": [(0.92, 0.92, 0.90), (0.12, 0.12, 0.12), (0.75, 0.15, 0.12), (0.15, 0.45, 0.70)],
    "car_paint": [(0.75, 0.08, 0.08), (0.10, 0.22, 0.55), (0.92, 0.92, 0.92), (0.08, 0.08, 0.09),
                  (0.65, 0.66, 0.68), (0.90, 0.75, 0.10), (0.12, 0.40, 0.22)],
    "glass": [(0.14, 0.19, 0.27), (0.20, 0.26, 0.33)],
    "tire": [(0.07, 0.07, 0.07)],
    "chrome": [(0.80, 0.80, 0.82), (0.60, 0.60, 0.63)],
    "aircraft": [(0.92, 0.92, 0.94), (0.80, 0.82, 0.85), (0.60, 0.63, 0.66), (0.45, 0.50, 0.42)],
    "livery": [(0.10, 0.25, 0.60), (0.75, 0.10, 0.10), (0.95, 0.60, 0.10), (0.15, 0.50, 0.35),
               (0.92, 0.92, 0.94)],
    "ceramic": [(0.95, 0.94, 0.90), (0.82, 0.20, 0.18), (0.20, 0.35, 0.68), (0.95, 0.78, 0.28),
                (0.30, 0.58, 0.40), (0.50, 0.50, 0.52), (0.12, 0.12, 0.14)],
    "helmet": [(0.85, 0.10, 0.10), (0.95, 0.80, 0.10), (0.95, 0.95, 0.95), (0.10, 0.10, 0.10),
               (0.15, 0.30, 0.70), (0.35, 0.40, 0.25), (0.95, 0.45, 0.10)],
    "visor": [(0.18, 0.22, 0.28), (0.35, 0.40, 0.48)],
    "camera": [(0.10, 0.10, 0.11), (0.70, 0.70, 0.72), (0.28, 0.28, 0.30)],
    "lens_glass": [(0.10, 0.16, 0.32)],
    "rubber": [(0.05, 0.05, 0.05), (0.15, 0.15, 0.15)],
    "flash": [(0.88, 0.88, 0.85)],
    "light": [(0.95, 0.93, 0.75)],
    "taillight": [(0.80, 0.05, 0.05)],
}


def palette_color(rng: np.random.Generator, palette: str, jitter: float = 0.04) -> np.ndarray:
    """A (3,) RGB in [0, 1]: a random entry of ``PALETTES[palette]`` plus Gaussian jitter."""
    options = PALETTES[palette]
    base = np.array(options[int(rng.integers(len(options)))], dtype=np.float64)
    return np.clip(base + rng.normal(0.0, jitter, 3), 0.0, 1.0)


def near_color(rng: np.random.Generator, color: np.ndarray, jitter: float = 0.03) -> np.ndarray:
    """A (3,) RGB close to ``color`` (the same material on another part)."""
    return np.clip(color + rng.normal(0.0, jitter, 3), 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Categories. Each returns (parts, params) in raw units; make_shape normalizes.
# --------------------------------------------------------------------------------------------


def _chair(rng: np.random.Generator):
    """Seat, back (solid / vertical slats / horizontal rails, tilted), four legs or a pedestal
    (column + spokes, optional casters), optional stretchers and armrests. Back at -X."""
    seat_width = _u(rng, 0.42, 0.60)  # Y
    seat_depth = _u(rng, 0.40, 0.55)  # X
    seat_height = _u(rng, 0.38, 0.50)  # top of the seat
    seat_thickness = _u(rng, 0.05, 0.10)
    back_height = _u(rng, 0.30, 0.55)  # above the seat top
    size = seat_height + back_height
    thin = 0.045 * size
    leg_thickness = _u(rng, 0.045, 0.075) * size
    base_style = _choice(rng, ["legs", "pedestal"], p=[0.7, 0.3])
    back_style = _choice(rng, ["solid", "slats", "rails"], p=[0.45, 0.3, 0.25])
    back_thickness = max(thin, _u(rng, 0.04, 0.07) * size)
    back_tilt_deg = _u(rng, 0.0, 14.0)
    has_armrests = _flag(rng, 0.4)
    frame_material = _choice(rng, ["wood", "metal", "plastic"], p=[0.5, 0.3, 0.2])
    upholstered = _flag(rng, 0.5)
    frame_color = palette_color(rng, frame_material)
    seat_color = palette_color(rng, "fabric") if upholstered else near_color(rng, frame_color)
    back_color = near_color(rng, seat_color) if back_style == "solid" else near_color(rng, frame_color)

    parts = []
    seat_bottom = seat_height - seat_thickness
    parts.append(Part("seat", _box([seat_depth, seat_width, seat_thickness],
                                   [0, 0, seat_height - seat_thickness / 2]), seat_color))

    params = dict(seat_width=seat_width, seat_depth=seat_depth, seat_height=seat_height,
                  seat_thickness=seat_thickness, back_height=back_height, base_style=base_style,
                  back_style=back_style, back_tilt_deg=back_tilt_deg, has_armrests=has_armrests,
                  leg_thickness=leg_thickness, frame_material=frame_material,
                  upholstered=upholstered)

    # ---- base
    if base_style == "legs":
        leg_shape = _choice(rng, ["square", "round"])
        inset = _u(rng, 0.0, 0.04)
        has_stretchers = _flag(rng, 0.35)
        params.update(leg_shape=leg_shape, leg_inset=inset, has_stretchers=has_stretchers)
        half_x = seat_depth / 2 - inset - leg_thickness / 2
        half_y = seat_width / 2 - inset - leg_thickness / 2
        corners = [(sx * half_x, sy * half_y) for sx in (1, -1) for sy in (1, -1)]
        for x, y in corners:
            if leg_shape == "square":
                leg = _box([leg_thickness, leg_thickness, seat_bottom + 0.01], [x, y, (seat_bottom + 0.01) / 2])
            else:
                leg = _cylinder(leg_thickness / 2, [x, y, 0.0], [x, y, seat_bottom + 0.01], sections=16)
            parts.append(Part("leg", leg, near_color(rng, frame_color, 0.01)))
        if has_stretchers:
            z = _u(rng, 0.10, 0.18)
            bar = thin
            for sx in (1, -1):  # along Y, front and back
                parts.append(Part("stretcher", _box([bar, 2 * half_y, bar], [sx * half_x, 0, z]), frame_color))
            for sy in (1, -1):  # along X, both sides
                parts.append(Part("stretcher", _box([2 * half_x, bar, bar], [0, sy * half_y, z]), frame_color))
    else:
        n_spokes = int(rng.integers(4, 6))
        spoke_length = _u(rng, 0.22, 0.30)
        column_radius = max(thin / 2, _u(rng, 0.025, 0.045))
        has_casters = _flag(rng, 0.6)
        params.update(n_spokes=n_spokes, spoke_length=spoke_length, has_casters=has_casters)
        caster_height = 0.05 if has_casters else 0.0
        spoke_thickness = thin * 1.1
        spoke_z = caster_height + spoke_thickness / 2
        parts.append(Part("column", _cylinder(column_radius, [0, 0, spoke_z], [0, 0, seat_bottom + 0.01]),
                          palette_color(rng, "metal")))
        for k in range(n_spokes):
            angle = 2 * np.pi * k / n_spokes + np.pi / n_spokes
            spoke = _box([spoke_length, spoke_thickness * 1.3, spoke_thickness], [spoke_length / 2, 0, spoke_z])
            spoke = _transform(spoke, rotation_matrix(angle, [0, 0, 1]))
            parts.append(Part("spoke", spoke, near_color(rng, frame_color, 0.01)))
            if has_casters:
                cx, cy = (spoke_length - 0.02) * np.cos(angle), (spoke_length - 0.02) * np.sin(angle)
                caster = _cylinder(caster_height / 2 + 0.005, [cx, cy - 0.025, caster_height / 2],
                                   [cx, cy + 0.025, caster_height / 2], sections=12)
                parts.append(Part("caster", caster, palette_color(rng, "rubber")))

    # ---- back (built upright at x = -seat_depth/2, then tilted about the seat's back edge)
    back_parts = []
    x_back = -seat_depth / 2 + back_thickness / 2
    z0, z1 = seat_height - 0.01, seat_height + back_height
    if back_style == "solid":
        back_parts.append(Part("back", _box([back_thickness, seat_width, z1 - z0],
                                            [x_back, 0, (z0 + z1) / 2]), back_color))
    else:
        post = max(leg_thickness, back_thickness)
        rail_height = _u(rng, 0.06, 0.10)
        for sy in (1, -1):
            y = sy * (seat_width / 2 - post / 2)
            back_parts.append(Part("back_post", _box([back_thickness, post, z1 - z0],
                                                     [x_back, y, (z0 + z1) / 2]), frame_color))
        back_parts.append(Part("back_rail", _box([back_thickness, seat_width, rail_height],
                                                 [x_back, 0, z1 - rail_height / 2]), back_color))
        inner_width = seat_width - 2 * post
        if back_style == "slats":
            n_slats = int(rng.integers(2, 6))
            slat_width = max(thin, _u(rng, 0.035, 0.06))
            params.update(n_slats=n_slats)
            for k in range(n_slats):
                y = -inner_width / 2 + inner_width * (k + 1) / (n_slats + 1)
                back_parts.append(Part("back_slat", _box([back_thickness * 0.8, slat_width, z1 - z0],
                                                         [x_back, y, (z0 + z1) / 2]), back_color))
        else:
            n_rails = int(rng.integers(1, 4))
            params.update(n_rails=n_rails)
            span = back_height - rail_height
            for k in range(n_rails):
                z = seat_height + span * (k + 1) / (n_rails + 1)
                back_parts.append(Part("back_rail", _box([back_thickness * 0.8, seat_width, thin],
                                                         [x_back, 0, z]), back_color))
    tilt = rotation_matrix(-np.radians(back_tilt_deg), [0, 1, 0], [-seat_depth / 2, 0, seat_height])
    parts += [Part(p.name, _transform(p.mesh, tilt), p.color) for p in back_parts]

    # ---- armrests
    if has_armrests:
        arm_height = _u(rng, 0.17, 0.26)
        arm_width = max(thin, _u(rng, 0.05, 0.08))
        arm_length = seat_depth * _u(rng, 0.75, 0.95)
        z_arm = seat_height + arm_height
        params.update(arm_height=arm_height)
        arm_color = near_color(rng, frame_color)
        for sy in (1, -1):
            y = sy * (seat_width / 2 - arm_width / 2 + 0.01)
            x_front = -seat_depth / 2 + arm_length
            parts.append(Part("armrest", _box([arm_length, arm_width, thin],
                                              [x_front - arm_length / 2, y, z_arm]), arm_color))
            parts.append(Part("arm_support", _box([thin, thin, arm_height],
                                                  [x_front - thin, y, seat_height + arm_height / 2 - thin / 2]),
                              arm_color))
    return parts, params


def _car(rng: np.random.Generator):
    """Lower body (hull with beveled nose/tail), cabin (glass) + roof, four wheels with hubs,
    head- and tail-lights; cabin styles sedan / hatchback / pickup / suv. Drives to +X."""
    style = _choice(rng, ["sedan", "hatchback", "pickup", "suv"], p=[0.35, 0.25, 0.2, 0.2])
    length = {"sedan": 1.0, "hatchback": _u(rng, 0.78, 0.9), "pickup": 1.0, "suv": _u(rng, 0.9, 1.0)}[style]
    width = _u(rng, 0.38, 0.48)
    wheel_radius = _u(rng, 0.085, 0.13) * (1.1 if style in ("suv", "pickup") else 1.0)
    wheel_width = _u(rng, 0.06, 0.09)
    wheelbase = length * _u(rng, 0.56, 0.66)
    clearance = wheel_radius * _u(rng, 0.45, 0.75)
    body_height = _u(rng, 0.14, 0.20) * (1.2 if style == "suv" else 1.0)
    hood_drop = _u(rng, 0.0, 0.05)
    cabin_height = _u(rng, 0.13, 0.18) * (1.25 if style == "suv" else 1.0)
    paint = palette_color(rng, "car_paint")
    glass = palette_color(rng, "glass", 0.02)
    thin = 0.045 * length

    half_l, half_w = length / 2, width / 2
    z_bottom, z_top = clearance, clearance + body_height
    body_profile = [
        (-half_l + 0.03, z_bottom), (half_l - 0.04, z_bottom),
        (half_l, z_bottom + 0.35 * body_height), (half_l - 0.03, z_top - hood_drop),
        (-half_l + 0.02, z_top), (-half_l, z_bottom + 0.3 * body_height),
    ]
    parts = [Part("body", _prism_hull(body_profile, -half_w, half_w), paint)]

    # cabin: base from x_rear to x_front on the body top; top inset by the rear and windshield slopes
    if style == "sedan":
        x_rear, x_front = -half_l + length * _u(rng, 0.17, 0.25), length * _u(rng, 0.08, 0.18)
        rear_inset, front_inset = _u(rng, 0.08, 0.14), _u(rng, 0.12, 0.18)
    elif style == "hatchback":
        x_rear, x_front = -half_l + 0.02, length * _u(rng, 0.12, 0.22)
        rear_inset, front_inset = _u(rng, 0.04, 0.10), _u(rng, 0.13, 0.18)
    elif style == "pickup":
        x_rear, x_front = length * _u(rng, -0.15, -0.05), length * _u(rng, 0.12, 0.2)
        rear_inset, front_inset = 0.01, _u(rng, 0.07, 0.11)
    else:  # suv
        x_rear, x_front = -half_l + 0.02, length * _u(rng, 0.14, 0.22)
        rear_inset, front_inset = _u(rng, 0.01, 0.04), _u(rng, 0.10, 0.15)
    cabin_half_w = half_w - _u(rng, 0.02, 0.04)
    z_cab0 = z_top - 0.01
    z_cab1 = z_top + cabin_height
    cabin_profile = [(x_rear, z_cab0), (x_front, z_cab0 - hood_drop * 0.5),
                     (x_front - front_inset, z_cab1), (x_rear + rear_inset, z_cab1)]
    parts.append(Part("cabin", _prism_hull(cabin_profile, -cabin_half_w, cabin_half_w), glass))
    roof_profile = [(x_rear + rear_inset - 0.01, z_cab1 - 0.025), (x_front - front_inset + 0.01, z_cab1 - 0.025),
                    (x_front - front_inset, z_cab1 + 0.02), (x_rear + rear_inset, z_cab1 + 0.02)]
    parts.append(Part("roof", _prism_hull(roof_profile, -cabin_half_w - 0.005, cabin_half_w + 0.005), paint))
    if style == "pickup":
        bed_height = _u(rng, 0.05, 0.09)
        x0, x1 = -half_l + 0.02, x_rear + 0.01
        for sy in (1, -1):
            parts.append(Part("bed_wall", _box([x1 - x0, thin, bed_height + 0.01],
                                               [(x0 + x1) / 2, sy * (half_w - thin / 2), z_top + bed_height / 2 - 0.005]),
                              paint))
        parts.append(Part("tailgate", _box([thin, width, bed_height + 0.01], [x0 + thin / 2, 0, z_top + bed_height / 2 - 0.005]), paint))

    # wheels: axis along Y, slightly proud of the body sides
    tire = palette_color(rng, "tire", 0.01)
    hub = palette_color(rng, "chrome")
    front_axle = wheelbase / 2 + length * _u(rng, 0.0, 0.04)
    for x in (front_axle, front_axle - wheelbase):
        for sy in (1, -1):
            y_out = sy * (half_w + 0.01)
            y_in = y_out - sy * wheel_width
            parts.append(Part("wheel", _cylinder(wheel_radius, [x, y_in, wheel_radius], [x, y_out, wheel_radius]), tire))
            parts.append(Part("hub", _cylinder(wheel_radius * 0.55, [x, y_out - sy * 0.01, wheel_radius],
                                               [x, y_out + sy * 0.006, wheel_radius], sections=16), hub))
    # lights
    light_z = z_bottom + 0.62 * body_height
    light_size = [0.05, _u(rng, 0.07, 0.11), max(thin * 0.7, 0.035)]
    light = palette_color(rng, "light", 0.02)
    red = palette_color(rng, "taillight", 0.03)
    for sy in (1, -1):
        y = sy * (half_w - light_size[1] / 2 - 0.03)
        x_front_face = half_l - 0.03 * (light_z - z_bottom - 0.35 * body_height) / (0.65 * body_height - hood_drop + 1e-9)
        parts.append(Part("headlight", _box(light_size, [x_front_face - 0.02, y, light_z]), light))
        parts.append(Part("taillight", _box(light_size, [-half_l + 0.015, y, z_top - 0.03]), red))

    params = dict(style=style, length=length, width=width, wheel_radius=wheel_radius,
                  wheel_width=wheel_width, wheelbase=wheelbase, clearance=clearance,
                  body_height=body_height, cabin_height=cabin_height, hood_drop=hood_drop)
    return parts, params


def _airplane(rng: np.random.Generator):
    """Revolved fuselage along X, swept or straight wings (low/high, dihedral), vertical fin,
    conventional or T-tail stabilizer, 0/2/4 wing engines or 2 rear engines. Nose at +X."""
    length = 1.0
    span = _u(rng, 0.75, 1.1)
    size = max(length, span)
    thin = 0.045 * size
    radius = _u(rng, 0.045, 0.07)
    wing_style = _choice(rng, ["swept", "straight"], p=[0.65, 0.35])
    sweep_deg = _u(rng, 22, 38) if wing_style == "swept" else _u(rng, 0, 6)
    root_chord = _u(rng, 0.17, 0.28)
    taper = _u(rng, 0.3, 0.6) if wing_style == "swept" else _u(rng, 0.55, 0.9)
    wing_mount = _choice(rng, ["low", "high"], p=[0.7, 0.3])
    dihedral_deg = _u(rng, 2, 7) if wing_mount == "low" else _u(rng, -3, 1)
    tail_style = _choice(rng, ["conventional", "t_tail"], p=[0.7, 0.3])
    engine_layout = _choice(rng, ["none", "wing2", "wing4", "rear2"], p=[0.2, 0.45, 0.2, 0.15])
    if engine_layout == "rear2" and tail_style != "t_tail":
        tail_style = "t_tail"
    wing_position = _u(rng, -0.08, 0.06)  # root leading edge x relative to the middle
    root_thickness = max(thin * 1.2, root_chord * 0.14)
    tip_thickness = thin

    body_color = palette_color(rng, "aircraft")
    livery = palette_color(rng, "livery")

    # fuselage profile (radius, position along the length), revolved about +Z then turned to +X
    nose_length = length * _u(rng, 0.10, 0.18)
    tail_length = length * _u(rng, 0.25, 0.34)
    tail_radius = max(0.35 * radius, thin * 0.6)
    x_nose, x_tail = length / 2, -length / 2
    profile = [(0.0, x_tail), (tail_radius, x_tail)]
    for s in np.linspace(0, 1, 5)[1:]:
        profile.append((tail_radius + (radius - tail_radius) * (1 - (1 - s) ** 2), x_tail + s * tail_length))
    for s in np.linspace(0, 1, 7)[:-1]:
        profile.append((radius * np.sqrt(1 - s ** 2), x_nose - nose_length + s * nose_length))
    profile.append((0.0, x_nose))
    fuselage = _transform(_revolve(profile, sections=20), rotation_matrix(np.pi / 2, [0, 1, 0]))
    parts = [Part("fuselage", fuselage, body_color)]

    # wings: one convex hull per side between root (y = 0) and tip sections
    wing_z = -0.45 * radius if wing_mount == "low" else 0.55 * radius
    half_span = span / 2
    sweep_offset = half_span * np.tan(np.radians(sweep_deg))
    tip_chord = root_chord * taper
    tip_rise = half_span * np.tan(np.radians(dihedral_deg))
    x_le_root = wing_position + root_chord / 2

    def section(x_le, chord, y, z, thickness):
        return [(x_le, y, z + sz * thickness * 0.3) for sz in (1, -1)] + \
               [(x_le - 0.12 * chord, y, z + sz * thickness / 2) for sz in (1, -1)] + \
               [(x_le - chord, y, z + sz * thickness * 0.4) for sz in (1, -1)]

    def wing_le(y_abs):
        return x_le_root - sweep_offset * y_abs / half_span

    def wing_zc(y_abs):
        return wing_z + tip_rise * y_abs / half_span

    wing_color = near_color(rng, body_color)
    for sy in (1, -1):
        points = section(x_le_root, root_chord, 0.0, wing_z, root_thickness) + \
                 section(x_le_root - sweep_offset, tip_chord, sy * half_span, wing_z + tip_rise, tip_thickness)
        parts.append(Part("wing", _hull(points), wing_color))

    # vertical fin and horizontal stabilizer
    fin_height = _u(rng, 0.13, 0.21)
    fin_root_chord = _u(rng, 0.14, 0.22)
    fin_tip_chord = fin_root_chord * _u(rng, 0.45, 0.75)
    fin_sweep = fin_height * np.tan(np.radians(_u(rng, 25, 45)))
    fin_te_root = x_tail + 0.015
    fin_le_root = fin_te_root + fin_root_chord
    fin_top = tail_radius + fin_height
    fin_tip_le = max(fin_le_root - fin_sweep, fin_te_root + fin_tip_chord - 0.02)  # tip ends near the tail
    fin_points = [(fin_le_root, sy * thin / 2, 0.0) for sy in (1, -1)] + \
                 [(fin_te_root, sy * thin / 2, 0.0) for sy in (1, -1)] + \
                 [(fin_tip_le, sy * thin / 2, fin_top) for sy in (1, -1)] + \
                 [(fin_tip_le - fin_tip_chord, sy * thin / 2, fin_top) for sy in (1, -1)]
    parts.append(Part("fin", _hull(fin_points), livery))
    stab_half_span = _u(rng, 0.14, 0.22)
    stab_chord = _u(rng, 0.09, 0.14)
    stab_sweep = stab_half_span * np.tan(np.radians(_u(rng, 10, 35)))
    if tail_style == "t_tail":
        stab_z = fin_top - thin / 2
        stab_le = fin_tip_le + 0.01
    else:
        stab_z = 0.2 * tail_radius
        stab_le = x_tail + stab_chord + 0.03
    for sy in (1, -1):
        points = [(stab_le, 0.0, stab_z + dz) for dz in (thin / 2, -thin / 2)] + \
                 [(stab_le - stab_chord, 0.0, stab_z + dz) for dz in (thin / 2, -thin / 2)] + \
                 [(stab_le - stab_sweep, sy * stab_half_span, stab_z + dz) for dz in (thin / 2, -thin / 2)] + \
                 [(stab_le - stab_sweep - stab_chord * 0.55, sy * stab_half_span, stab_z + dz) for dz in (thin / 2, -thin / 2)]
        parts.append(Part("stabilizer", _hull(points), near_color(rng, livery if tail_style == "t_tail" else body_color)))

    # engines
    engine_radius = _u(rng, 0.032, 0.05)
    engine_length = _u(rng, 0.12, 0.18)
    engine_color = palette_color(rng, "metal")
    if engine_layout in ("wing2", "wing4"):
        fractions = [0.35] if engine_layout == "wing2" else [0.28, 0.58]
        for fraction in fractions:
            for sy in (1, -1):
                y = sy * fraction * half_span
                x_le = wing_le(abs(y))
                zc = wing_zc(abs(y)) - root_thickness * 0.4 - engine_radius - 0.01
                x_front = x_le + engine_length * 0.45
                parts.append(Part("engine", _cylinder(engine_radius, [x_front - engine_length, y, zc], [x_front, y, zc]),
                                  engine_color))
                parts.append(Part("pylon", box_between([x_le - 0.09, y - thin / 2, zc], [x_le + 0.01, y + thin / 2, wing_zc(abs(y))]),
                                  near_color(rng, body_color)))
    elif engine_layout == "rear2":
        for sy in (1, -1):
            x_center = x_tail + tail_length * 0.75
            y = sy * (radius * 0.9 + engine_radius + 0.01)
            zc = radius * 0.35
            parts.append(Part("engine", _cylinder(engine_radius, [x_center - engine_length / 2, y, zc],
                                                  [x_center + engine_length / 2, y, zc]), engine_color))
            parts.append(Part("pylon", box_between([x_center - 0.05, min(0, y), zc - thin / 2],
                                                    [x_center + 0.03, max(0, y), zc + thin / 2]), near_color(rng, body_color)))

    params = dict(span=span, fuselage_radius=radius, wing_style=wing_style, sweep_deg=sweep_deg,
                  root_chord=root_chord, taper=taper, wing_mount=wing_mount, dihedral_deg=dihedral_deg,
                  tail_style=tail_style, engine_layout=engine_layout,
                  n_engines={"none": 0, "wing2": 2, "wing4": 4, "rear2": 2}[engine_layout],
                  fin_height=fin_height)
    return parts, params


def _helmet(rng: np.random.Generator):
    """Hollow dome shell (open at the bottom, elongated front-back), optional face visor,
    brim (none / front peak / full ring) and crest ridge. Front at +X."""
    radius = 0.5
    bottom_deg = _u(rng, -22.0, 8.0)  # latitude of the rim (negative: below the equator)
    stretch_x = _u(rng, 1.05, 1.25)
    stretch_z = _u(rng, 0.85, 1.1)
    has_visor = _flag(rng, 0.4)
    brim = _choice(rng, ["none", "peak", "full"], p=[0.45, 0.35, 0.2])
    has_ridge = _flag(rng, 0.3)
    brim_width = {"none": 0.0, "full": _u(rng, 0.05, 0.12), "peak": _u(rng, 0.10, 0.18)}[brim]
    visor_gap = 0.01
    # largest side of the result (raw units) so that walls are a fraction of the final size
    front_extra = max(brim_width, 0.08 if has_visor else 0.0)
    size = stretch_x * (2 * radius + front_extra + (brim_width if brim == "full" else 0.0))
    thin = 0.045 * size
    wall = _u(rng, 0.045, 0.07) * size / min(1.0, stretch_z)
    shell_color = palette_color(rng, "helmet")
    deform = _scale_matrix(stretch_x, 1.0, stretch_z)

    latitudes = np.radians(np.linspace(bottom_deg, 90.0, 10))
    outer = [(radius * np.cos(a), radius * np.sin(a)) for a in latitudes]
    inner = [((radius - wall) * np.cos(a), (radius - wall) * np.sin(a)) for a in latitudes[::-1]]
    outer[-1] = (0.0, radius)
    inner[0] = (0.0, radius - wall)
    shell = _transform(_revolve(outer + inner), deform)
    parts = [Part("shell", shell, shell_color)]
    rim_z = radius * np.sin(np.radians(bottom_deg))
    rim_r = radius * np.cos(np.radians(bottom_deg))

    if has_visor:  # a curved band in front of the face, just outside the shell
        low, high = np.radians(bottom_deg - _u(rng, 10, 25)), np.radians(min(bottom_deg + 45, _u(rng, 20, 35)))
        lats = np.linspace(low, high, 8)
        r_in = radius + visor_gap
        r_out = r_in + thin * 1.1
        band = [(r_out * np.cos(a), r_out * np.sin(a)) for a in lats] + \
               [(r_in * np.cos(a), r_in * np.sin(a)) for a in lats[::-1]]
        half_angle = np.radians(_u(rng, 40, 62))
        visor = _partial_revolve(band, -half_angle, half_angle, cap="strip")
        parts.append(Part("visor", _transform(visor, deform), palette_color(rng, "visor", 0.02)))
    brim_thickness = thin * 1.1 / min(1.0, stretch_z)
    if brim != "none":
        r0 = rim_r - wall * 0.5
        profile = [(r0, rim_z), (rim_r + brim_width, rim_z), (rim_r + brim_width, rim_z + brim_thickness),
                   (r0, rim_z + brim_thickness)]
        if brim == "full":
            ring = trimesh.creation.annulus(r_min=r0, r_max=rim_r + brim_width, height=brim_thickness,
                                            sections=SECTIONS,
                                            transform=translation_matrix([0, 0, rim_z + brim_thickness / 2]))
        else:
            half_angle = np.radians(_u(rng, 45, 70))
            ring = _partial_revolve(profile, -half_angle, half_angle, cap="fan")
        parts.append(Part("brim", _transform(ring, deform), near_color(rng, shell_color)))
    if has_ridge:  # crest over the top from front to back, in the XZ plane
        ridge_width = max(thin, _u(rng, 0.05, 0.08))
        ridge_height = _u(rng, 0.02, 0.04)
        start = np.radians(max(bottom_deg, 0.0) + 15.0)
        profile = [(radius - wall / 2, -ridge_width / 2), (radius + ridge_height, -ridge_width / 2),
                   (radius + ridge_height, ridge_width / 2), (radius - wall / 2, ridge_width / 2)]
        arc = _partial_revolve(profile, start, np.pi - start, cap="fan")  # in the XY plane, over +Y
        arc = _transform(arc, rotation_matrix(np.pi / 2, [1, 0, 0]))  # +Y -> +Z
        parts.append(Part("ridge", _transform(arc, deform), near_color(rng, shell_color, 0.06)))

    params = dict(radius=radius, wall=wall, rim_latitude_deg=bottom_deg, stretch_x=stretch_x,
                  stretch_z=stretch_z, has_visor=has_visor, brim=brim, brim_width=brim_width,
                  has_ridge=has_ridge, rim_z=rim_z)
    return parts, params


def _mug(rng: np.random.Generator):
    """Hollow (optionally tapered) cylindrical body with a floor, and a handle on +Y of one of
    the shapes round (C), D-shaped, ear (tall oval) or square (three bars)."""
    height = _u(rng, 0.75, 1.0)
    radius_bottom = _u(rng, 0.28, 0.40)
    taper = _choice(rng, ["straight", "flared", "narrowing"], p=[0.5, 0.3, 0.2])
    radius_top = radius_bottom * {"straight": 1.0, "flared": _u(rng, 1.08, 1.2), "narrowing": _u(rng, 0.85, 0.95)}[taper]
    handle_style = _choice(rng, ["round", "d", "ear", "square"])
    handle_reach = _u(rng, 0.16, 0.26)
    size = max(height, 2 * max(radius_top, radius_bottom) + handle_reach + 0.04)
    wall = _u(rng, 0.045, 0.07) * size
    floor = _u(rng, 0.05, 0.09) * size
    handle_thickness = max(0.045 * size, _u(rng, 0.05, 0.075) * size)
    handle_span = height * _u(rng, 0.45, 0.75)  # vertical distance between the attachment points
    handle_center = height * _u(rng, 0.45, 0.58)
    body_color = palette_color(rng, "ceramic")

    profile = [(0.0, 0.0), (radius_bottom, 0.0), (radius_top, height), (radius_top - wall, height),
               (radius_bottom - wall + (radius_top - radius_bottom) * floor / height, floor), (0.0, floor)]
    parts = [Part("body", _revolve(profile), body_color)]

    def wall_radius(z):  # outer radius of the body at height z
        return radius_bottom + (radius_top - radius_bottom) * z / height

    z_top = min(handle_center + handle_span / 2, height - handle_thickness * 0.6)
    z_bottom = max(handle_center - handle_span / 2, floor + handle_thickness * 0.6)
    z_mid, half_span = (z_top + z_bottom) / 2, (z_top - z_bottom) / 2
    y_top = wall_radius(z_top) - wall * 0.35  # attachment points, sunk into the wall
    y_bottom = wall_radius(z_bottom) - wall * 0.35
    handle_color = near_color(rng, body_color, 0.02)
    if handle_style == "square":
        bar = handle_thickness
        y_out = max(y_top, y_bottom) + wall * 0.35 + handle_reach
        parts.append(Part("handle", box_between([-bar / 2, y_top, z_top - bar / 2], [bar / 2, y_out, z_top + bar / 2]), handle_color))
        parts.append(Part("handle", box_between([-bar / 2, y_bottom, z_bottom - bar / 2], [bar / 2, y_out, z_bottom + bar / 2]), handle_color))
        parts.append(Part("handle", box_between([-bar / 2, y_out - bar, z_bottom - bar / 2], [bar / 2, y_out, z_top + bar / 2]), handle_color))
    else:
        # planar path in the YZ plane from the top attachment, out to +Y and back to the bottom one
        t = np.linspace(0.0, np.pi, 17)
        if handle_style == "round":
            exponent, lift = 2.0, 0.0
        elif handle_style == "d":
            exponent, lift = 5.0, 0.0  # superellipse: flatter outer side, squarer corners
        else:  # ear: bulges above the middle
            exponent, lift = 2.0, 0.25
        c, s = np.cos(t), np.sin(t)
        bulge = np.abs(s) ** (2.0 / exponent)
        z = z_mid + half_span * np.sign(c) * np.abs(c) ** (2.0 / exponent) + lift * half_span * s ** 2
        base = y_bottom + (y_top - y_bottom) * (z - z_bottom) / (z_top - z_bottom)
        y = base + (handle_reach + wall * 0.35) * bulge
        path = np.stack([np.zeros_like(t), y, z], axis=1)
        parts.append(Part("handle", _sweep_circle(path, handle_thickness / 2), handle_color))

    params = dict(height=height, radius_bottom=radius_bottom, radius_top=radius_top, taper=taper,
                  wall=wall, floor=floor, handle_style=handle_style, handle_reach=handle_reach,
                  handle_thickness=handle_thickness, handle_z_top=z_top, handle_z_bottom=z_bottom)
    return parts, params


def _bowl(rng: np.random.Generator):
    """Hollow revolved bowl: depth, base radius and flare (rounded to conical) vary; wall offset
    along the normal; optional foot ring below."""
    radius = 0.5
    depth = _u(rng, 0.18, 0.45)
    base_radius = radius * _u(rng, 0.25, 0.55)
    roundness = _u(rng, 1.0, 2.6)  # 1: conical wall, larger: rounder (steep near the rim)
    wall = _u(rng, 0.045, 0.07)
    min_floor = _u(rng, 0.045, 0.07)
    has_foot = _flag(rng, 0.5)
    color = palette_color(rng, "ceramic")

    s = np.linspace(0.0, 1.0, 12)
    outer = np.stack([base_radius + (radius - base_radius) * (1 - (1 - s) ** roundness), depth * s], 1)
    tangent = np.gradient(outer, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], 1)  # outward: right of the upward tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    inner = outer - wall * normal
    floor = max(min_floor, float(inner[0, 1]))
    # inner wall as r(z), clipped to [floor, depth]: a flat floor and a flat rim
    increasing = inner[:, 1] > np.maximum.accumulate(np.concatenate([[-np.inf], inner[:-1, 1]]))
    z_inner, r_inner = inner[increasing, 1], inner[increasing, 0]
    inside = (z_inner > floor + 1e-3) & (z_inner < depth - 1e-3)
    z_wall = np.concatenate([[floor], z_inner[inside], [depth]])
    r_wall = np.interp(z_wall, z_inner, r_inner)
    inner_wall = list(zip(r_wall[::-1], z_wall[::-1]))  # from the rim down to the floor
    profile = [(0.0, 0.0)] + [tuple(p) for p in outer] + inner_wall + [(0.0, floor)]
    parts = [Part("body", _revolve(profile), color)]
    if has_foot:
        foot_height = _u(rng, 0.04, 0.07)
        foot_outer = base_radius * _u(rng, 0.85, 1.0)
        foot_inner = foot_outer - max(0.045, _u(rng, 0.045, 0.07))
        parts.append(Part("foot", trimesh.creation.annulus(
            r_min=foot_inner, r_max=foot_outer, height=foot_height + 0.01, sections=SECTIONS,
            transform=translation_matrix([0, 0, -foot_height / 2 + 0.005])), near_color(rng, color)))
    params = dict(radius=radius, depth=depth, base_radius=base_radius, roundness=roundness,
                  wall=wall, floor=floor, has_foot=has_foot)
    return parts, params


def _camera(rng: np.random.Generator):
    """Box body, lens barrel along +X (mount, barrel, focus ring, glass; short to long),
    optional viewfinder hump, flash, grip; shutter button and mode dial. Styles dslr /
    mirrorless / compact change the probabilities and the proportions."""
    style = _choice(rng, ["dslr", "mirrorless", "compact"])
    body_width = _u(rng, 0.75, 1.0)  # Y
    body_height = body_width * _u(rng, 0.55, 0.72) * (0.85 if style == "compact" else 1.0)
    body_depth = _u(rng, 0.22, 0.36) * (0.8 if style == "compact" else 1.0)
    lens_radius = body_height * _u(rng, 0.28, 0.38) * (0.8 if style == "compact" else 1.0)
    lens_length = {"dslr": _u(rng, 0.15, 0.45), "mirrorless": _u(rng, 0.08, 0.3), "compact": _u(rng, 0.05, 0.14)}[style]
    has_viewfinder = {"dslr": True, "mirrorless": _flag(rng, 0.6), "compact": False}[style]
    has_flash = _flag(rng, {"dslr": 0.35, "mirrorless": 0.4, "compact": 0.85}[style])
    has_grip = _flag(rng, {"dslr": 0.95, "mirrorless": 0.7, "compact": 0.3}[style])
    size = max(body_width, body_depth + lens_length + 0.05)
    thin = 0.045 * size
    body_color = palette_color(rng, "camera")
    black = palette_color(rng, "rubber", 0.02)

    half_w, front = body_width / 2, body_depth / 2
    parts = [Part("body", _box([body_depth, body_width, body_height], [0, 0, body_height / 2]), body_color)]

    grip_width = body_width * _u(rng, 0.16, 0.24)
    lens_y_min = -half_w + (grip_width if has_grip else 0.0) + lens_radius * 1.1 + 0.02
    lens_y_max = half_w - lens_radius * 1.1 - 0.02
    if style == "compact":
        lens_y = _u(rng, lens_y_min, lens_y_max)
    else:
        lens_y = float(np.clip(_u(rng, -0.03, 0.06), lens_y_min, lens_y_max))
    lens_z = body_height * _u(rng, 0.42, 0.5)
    mount_length = max(thin, 0.04)
    x0 = front - 0.005
    parts.append(Part("lens_mount", _cylinder(lens_radius * 1.1, [x0, lens_y, lens_z], [x0 + mount_length, lens_y, lens_z]),
                      palette_color(rng, "chrome") if style != "compact" else body_color))
    x1 = x0 + mount_length + lens_length
    parts.append(Part("lens", _cylinder(lens_radius, [x0 + mount_length - 0.005, lens_y, lens_z], [x1, lens_y, lens_z]), black))
    ring_length = max(thin, lens_length * 0.3)
    ring_start = x0 + mount_length + lens_length * _u(rng, 0.1, 0.5)
    ring_end = min(ring_start + ring_length, x1)
    parts.append(Part("focus_ring", _cylinder(lens_radius * 1.06, [ring_end - ring_length, lens_y, lens_z], [ring_end, lens_y, lens_z]),
                      near_color(rng, black, 0.05)))
    parts.append(Part("lens_glass", _cylinder(lens_radius * 0.75, [x1 - 0.02, lens_y, lens_z], [x1 + 0.012, lens_y, lens_z]),
                      palette_color(rng, "lens_glass", 0.03)))

    top = body_height
    if has_viewfinder:
        hump_width = body_width * _u(rng, 0.25, 0.36)
        hump_height = body_height * _u(rng, 0.18, 0.3)
        hump_depth = body_depth * _u(rng, 0.7, 0.95)
        y = lens_y
        points = [(sx * hump_depth / 2, y + sy * hump_width / 2, top - 0.01) for sx in (1, -1) for sy in (1, -1)] + \
                 [(sx * hump_depth * 0.3 - hump_depth * 0.1, y + sy * hump_width * 0.3, top + hump_height)
                  for sx in (1, -1) for sy in (1, -1)]
        parts.append(Part("viewfinder", _hull(points), near_color(rng, body_color)))
    if has_flash:
        flash_size = [max(thin, body_depth * 0.35), body_width * _u(rng, 0.12, 0.18), max(thin, 0.05)]
        y = half_w - flash_size[1] / 2 - 0.04 if not has_viewfinder else lens_y - body_width * 0.28
        if style == "compact":  # a window on the front face, upper corner
            parts.append(Part("flash", _box([max(thin, 0.045), flash_size[1], flash_size[1] * 0.6],
                                            [front, half_w - flash_size[1] / 2 - 0.04, top - flash_size[1] * 0.5]),
                              palette_color(rng, "flash", 0.02)))
        else:
            parts.append(Part("flash", _box(flash_size, [front - flash_size[0] / 2 - 0.02, y, top + flash_size[2] / 2 - 0.005]),
                              palette_color(rng, "flash", 0.02)))
    if has_grip:
        grip_depth = _u(rng, 0.06, 0.12)
        grip = box_between([front - 0.02, -half_w, 0.02], [front + grip_depth, -half_w + grip_width, body_height * _u(rng, 0.8, 0.95)])
        parts.append(Part("grip", grip, black))
    button_y = -half_w + grip_width * 0.5
    parts.append(Part("shutter_button", _cylinder(max(thin / 2, 0.035), [front - 0.07, button_y, top - 0.01],
                                                  [front - 0.07, button_y, top + max(thin, 0.04)], sections=16),
                      palette_color(rng, "chrome")))
    dial_y = -half_w + grip_width + 0.09
    parts.append(Part("mode_dial", _cylinder(_u(rng, 0.05, 0.08), [-0.02, dial_y, top - 0.01],
                                             [-0.02, dial_y, top + max(thin, 0.045)], sections=16), near_color(rng, body_color, 0.08)))

    params = dict(style=style, body_width=body_width, body_height=body_height, body_depth=body_depth,
                  lens_radius=lens_radius, lens_length=lens_length, lens_y=lens_y,
                  has_viewfinder=has_viewfinder, has_flash=has_flash, has_grip=has_grip)
    return parts, params


_GENERATORS = {
    "chair": _chair,
    "car": _car,
    "airplane": _airplane,
    "helmet": _helmet,
    "mug": _mug,
    "bowl": _bowl,
    "camera": _camera,
}
