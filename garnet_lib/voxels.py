"""Ground-truth voxel grids: occupancy, instance ids and category ids at the memory's resolution.

A grid's frame is given by a rotation ``R`` (world to grid axes), centered at the world origin:
``R = sphere.rotation(view)`` gives the memory frame of a sequence whose first view is ``view``
(see :mod:`garnet_lib.camera`), ``R = I`` a world-aligned grid (used by the LSM baseline, which
works with absolute poses). A voxel is occupied by an object when its *center* is inside one of the
object's (watertight) parts; when two objects claim a voxel, the lower instance id wins.

Inside tests use ``RaycastingScene.compute_occupancy`` one part at a time (its parity test would
be wrong for overlapping parts of one object), restricted to the voxels in the part's bounding box
(:meth:`PartOccupancy.labels_in_frames`; open meshes such as ShapeNet's get a majority vote of
several rays).
"""
from __future__ import annotations

import numpy as np

from .camera import voxel_centers
from .utils import import_open3d as o3d, to_o3d_mesh


class PartOccupancy:
    """Inside tests for every part of a scene, built once and queried for many grid frames."""

    def __init__(self, scene):
        core = o3d().core
        self.parts = []  # (instance id, bounds (2,3), RaycastingScene)
        for obj in scene.objects:
            for part in obj.shape.parts:
                rs = o3d().t.geometry.RaycastingScene()
                rs.add_triangles(to_o3d_mesh(part.mesh))
                watertight = bool(getattr(part.mesh, "is_watertight", True))
                self.parts.append((obj.instance_id, np.asarray(part.mesh.bounds), rs, watertight, part.mesh))
        self._core = core
        self.n_objects = scene.n_objects

    def labels_in_frames(self, rotations, grid_size: int, extent: float) -> np.ndarray:
        """``(F, S, S, S)`` labels in the grid frames of ``rotations`` (F, 3, 3), world -> grid.

        Fast path: for each part and frame only the block of voxels inside the part's bounding box
        (rotated into the grid frame) is tested, one ``compute_occupancy`` call per part.
        """
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        F, S, E = len(rotations), int(grid_size), float(extent)
        centers = voxel_centers(S, E)  # (S,S,S,3) [k,j,i] -> (x,y,z)
        out = np.zeros((F, S, S, S), dtype=np.uint8)
        flat = out.reshape(-1)
        h = E / S
        for inst, b, rs, watertight, mesh in sorted(self.parts, key=lambda p: -p[0]):
            corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            pts, idx = [], []
            for f, R in enumerate(rotations):
                g = corners @ R.T  # grid-frame (x, y, z)
                lo = np.clip(np.floor((g.min(0) + E / 2) / h - 0.5).astype(int), 0, S - 1)
                hi = np.clip(np.ceil((g.max(0) + E / 2) / h - 0.5).astype(int), -1, S - 1)
                if np.any(hi < lo):
                    continue
                (i0, j0, k0), (i1, j1, k1) = lo, hi
                block = centers[k0:k1 + 1, j0:j1 + 1, i0:i1 + 1].reshape(-1, 3) @ R  # world points
                kk, jj, ii = np.meshgrid(np.arange(k0, k1 + 1), np.arange(j0, j1 + 1), np.arange(i0, i1 + 1), indexing="ij")
                inb = np.all((block >= b[0]) & (block <= b[1]), axis=1)
                pts.append(block[inb])
                idx.append((((f * S + kk) * S + jj) * S + ii).reshape(-1)[inb])
            if not pts:
                continue
            q = np.concatenate(pts).astype(np.float32)
            if len(q) == 0:
                continue
            inside = rs.compute_occupancy(self._core.Tensor(q), nsamples=1 if watertight else 5).numpy() > 0
            flat[np.concatenate(idx)[inside]] = inst
        return out


def voxelize(scene, rotation: np.ndarray, grid_size: int, extent: float = 1.0,
             occupancy: PartOccupancy | None = None) -> np.ndarray:
    """``(S, S, S)`` uint8 instance labels, indexed ``[k, j, i]`` = (z, y, x) of the grid frame."""
    occ = occupancy or PartOccupancy(scene)
    return occ.labels_in_frames(rotation, grid_size, extent)[0]


def voxelize_frames(scene, frames: dict, grid_size: int, extent: float = 1.0) -> dict:
    """``{title: (S, S, S) uint8 instance labels}`` of ``scene`` in each frame of ``frames`` ``{title:
    world-to-frame rotation (3, 3)}`` (:func:`voxelize`, the inside tests built once)."""
    occ = PartOccupancy(scene)
    return {title: voxelize(scene, R, grid_size, extent, occupancy=occ) for title, R in frames.items()}
