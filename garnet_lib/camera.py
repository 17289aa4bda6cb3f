"""The view sphere, intrinsics and poses. Every coordinate convention of the workbook lives here.

Conventions (stated once; every other module imports them)
------------------------------------------------------------
World frame
    Right-handed, ``+Z`` up. The scene is centered at the origin and fits in the cube
    ``[-grid_extent/2, grid_extent/2]^3``; a table top (when present) lies below the objects.

Camera frame (OpenCV)
    ``+x`` right, ``+y`` down, ``+z`` forward (the optical axis). A camera at elevation ``e`` and
    azimuth ``a`` (degrees) sits at ``C = radius * (cos e cos a, cos e sin a, sin e)`` and looks
    at the origin. World to camera: ``X_cam = R @ X_world + t`` with ``t = (0, 0, radius)`` for
    every view, because every camera looks at the origin from the same distance.

Depth
    Metric *z-depth*: the ``z`` coordinate of the surface point in the camera frame, not the
    distance along the ray. Background pixels have depth ``0`` (and mask ``0``).

Pixels
    Image arrays are ``(H, W)`` = ``(rows v, columns u)``. Pixel ``(v, u)`` covers
    ``[u, u+1) x [v, v+1)``; its center is ``(u + 0.5, v + 0.5)``. Intrinsics
    ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` with ``f = (W/2) / tan(fov/2)``
    (:func:`focal_length`). In ``torch.nn.functional.grid_sample`` terms this is
    ``align_corners=False``: ``x_norm = 2 u / W - 1``. :func:`project` (numpy, pixels) and
    :func:`project_normalized` (batched torch, grid_sample coordinates) are the one projection.

Memory (voxel) frame
    The memory grid is a cube of side ``grid_extent`` with ``S^3`` voxels, centered at the world
    origin and axis-aligned with the *reference* camera (the first view of a sequence). Tensors
    are ``(..., D, H, W)`` = ``(z, y, x)`` of that camera: index ``[k, j, i]`` has its center at
    camera coordinates ``x = -E/2 + (i + 0.5) E / S``, ``y`` likewise with ``j``, and
    ``z = radius - E/2 + (k + 0.5) E / S``. So ``D`` runs away from the reference camera,
    ``H`` runs down its image and ``W`` runs right. Ground truth for a sequence is voxelized in
    this frame, so that losses and IoU compare like with like. :class:`Grid` holds ``(S, E)``.

Moves
    The 8 actions step to an adjacent view: ``(d_elev, d_azim)`` in ``{-1, 0, 1}^2`` minus
    ``(0, 0)``, in units of one elevation ring (20 deg) and one azimuth step (20 deg). Azimuth
    wraps around; elevation is clamped to the sphere, so at the top or bottom ring the elevation
    part of a move is dropped (a pure elevation move off the sphere stays in place).

Walks (:meth:`ViewSphere.random_walk`, :data:`WALK_RULE`)
    A sequence of ``T`` randomly selected *nearby* views visits ``T`` distinct views, each a
    neighbour of the previous one: the next view is drawn uniformly among the *distinct, unvisited*
    views the 8 moves reach (a middle-ring view has 8, a top or bottom ring view 5). A walk is boxed
    in when every neighbour is visited; it then jumps to an unvisited view the fewest moves away
    (uniform among ties). Every view has at least 5 distinct neighbours, so a walk of up to 6 views
    is never boxed in. Training, test sequences and the random policy all use this rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import torch

WORLD_UP = np.array([0.0, 0.0, 1.0])

#: The 8 adjacent-view moves as (d_elevation_index, d_azimuth_index).
ACTIONS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
#: The identity of the walk rule; it enters every training run's identity
#: (:func:`garnet_lib.checkpoints.run_config`), so a new rule never reuses a checkpoint of the old.
#: Version 1 forbade only staying in place (steps straight back and duplicate moves were allowed).
WALK_RULE = "distinct-unvisited-neighbours-v2"
ACTION_NAMES = ("up", "down", "left", "right", "up-left", "up-right", "down-left", "down-right")


@dataclass(frozen=True)
class ViewSphere:
    """The ``len(elevations) x n_azimuths`` grid of views; a view is an index ``e * n_az + a``."""

    elevations: tuple = (20.0, 40.0, 60.0)
    azimuth_step: float = 20.0
    radius: float = 2.0
    fov_deg: float = 30.0

    @classmethod
    def from_config(cls, data_cfg) -> "ViewSphere":
        return cls(tuple(data_cfg.elevations), data_cfg.azimuth_step, data_cfg.radius, data_cfg.fov_deg)

    @property
    def n_elev(self) -> int:
        return len(self.elevations)

    @property
    def n_azim(self) -> int:
        n = 360.0 / self.azimuth_step
        if abs(n - round(n)) > 1e-9:
            raise ValueError(f"azimuth step {self.azimuth_step} must divide 360")
        return int(round(n))

    @property
    def n_views(self) -> int:
        return self.n_elev * self.n_azim

    @property
    def azimuths(self) -> np.ndarray:
        return np.arange(self.n_azim) * self.azimuth_step

    def view_index(self, e_idx: int, a_idx: int) -> int:
        return int(e_idx) * self.n_azim + int(a_idx) % self.n_azim

    def view_coords(self, view: int) -> tuple[int, int]:
        """``(elevation index, azimuth index)`` of a view index."""
        if not 0 <= int(view) < self.n_views:
            raise ValueError(f"view index {view} out of range 0..{self.n_views - 1}")
        return divmod(int(view), self.n_azim)

    def angles(self, view: int) -> tuple[float, float]:
        """``(elevation, azimuth)`` in degrees."""
        e, a = self.view_coords(view)
        return float(self.elevations[e]), float(a * self.azimuth_step)

    def all_angles(self) -> np.ndarray:
        """``(n_views, 2)`` array of (elevation, azimuth) degrees, in view-index order."""
        return np.array([self.angles(v) for v in range(self.n_views)])

    def move(self, view: int, action: int) -> int:
        """The view reached from ``view`` by ``ACTIONS[action]`` (wrap azimuth, clamp elevation)."""
        if not 0 <= int(action) < len(ACTIONS):
            raise ValueError(f"action {action} out of range 0..{len(ACTIONS) - 1}")
        e, a = self.view_coords(view)
        de, da = ACTIONS[int(action)]
        e = min(max(e + de, 0), self.n_elev - 1)
        return self.view_index(e, a + da)

    def neighbors(self, view: int) -> list[int]:
        """The views reached by the 8 actions (in action order; duplicates at the edges)."""
        return [self.move(view, k) for k in range(len(ACTIONS))]

    def action_mask(self, view: int) -> np.ndarray:
        """``(8,)`` bool: which of :data:`ACTIONS` stay on the sphere from ``view``.

        A move whose elevation part would leave the top or bottom ring is *masked* (False): it is
        the move that :meth:`move` would clamp (into a repeat of the view, or into a duplicate of a
        pure azimuth move). The unmasked moves reach distinct views, all different from ``view``:
        8 from a middle ring, 5 from the top or bottom ring. The active policy (notebook 05)
        chooses among these only.
        """
        e, _ = self.view_coords(view)
        return np.array([0 <= e + de < self.n_elev for de, _ in ACTIONS], dtype=bool)

    def unvisited_moves(self, view: int, visited=()) -> np.ndarray:
        """``(8,)`` bool: the moves of :data:`ACTIONS` from ``view`` that stay on the sphere
        (:meth:`action_mask`) and reach a view not in ``visited``: the rule of a walk of distinct
        views, which the random walks and every policy of notebook 05 follow."""
        seen = {int(v) for v in visited}
        mask = self.action_mask(view)
        return np.array([bool(ok) and self.move(view, k) not in seen for k, ok in enumerate(mask)], dtype=bool)

    def distinct_neighbors(self, view: int) -> list[int]:
        """The distinct views other than ``view`` that one move reaches, in first-action order."""
        return list(dict.fromkeys(v for v in self.neighbors(view) if v != int(view)))

    def random_walk(self, rng: np.random.Generator, length: int, start: int | None = None) -> np.ndarray:
        """``length`` distinct views by the rule of the module docstring (*Walks*): each next view
        uniform among the distinct unvisited neighbours; boxed in, the nearest unvisited view.

        Returns ``(length,)`` int64 view indices. ``start``: the first view (default uniform).
        Raises ``ValueError`` when ``length`` is not in ``1..n_views``.
        """
        length = int(length)
        if not 1 <= length <= self.n_views:
            raise ValueError(f"a walk of distinct views has 1..{self.n_views} views, got length {length}")
        view = int(rng.integers(self.n_views)) if start is None else int(start)
        self.view_coords(view)  # validates start
        out, seen = [view], {view}
        while len(out) < length:
            choices = [v for v in self.distinct_neighbors(view) if v not in seen]
            if not choices:
                choices = self._nearest_unvisited(view, seen)
            view = int(choices[rng.integers(len(choices))])
            out.append(view)
            seen.add(view)
        return np.array(out, dtype=np.int64)

    def _nearest_unvisited(self, view: int, seen: set) -> list[int]:
        """The unvisited views the fewest moves from ``view`` (breadth-first), in index order."""
        frontier, reached = {view}, {view}
        while frontier:
            frontier = {n for v in frontier for n in self.distinct_neighbors(v)} - reached
            reached |= frontier
            hits = sorted(frontier - seen)
            if hits:
                return hits
        raise ValueError("every view is visited")

    def intrinsics(self, image_size: int) -> np.ndarray:
        return intrinsics(image_size, self.fov_deg)

    def focal(self, image_size: int) -> float:
        """Focal length in pixels of a square ``image_size`` image (:func:`focal_length`)."""
        return focal_length(image_size, self.fov_deg)

    def rotation(self, view: int) -> np.ndarray:
        return rotation_world_to_camera(*self.angles(view))

    def extrinsics(self, view: int) -> np.ndarray:
        return extrinsics(*self.angles(view), self.radius)

    def camera_center(self, view: int) -> np.ndarray:
        return camera_center(*self.angles(view), self.radius)


@dataclass(frozen=True)
class Grid:
    """The memory grid: ``size`` voxels ``S`` per side of a cube of side ``extent`` ``E`` (world
    units), centered ``radius`` in front of the reference camera (see the module docstring)."""

    size: int = 32
    extent: float = 1.0

    def __post_init__(self):
        if not isinstance(self.size, (int, np.integer)) or self.size < 1:
            raise ValueError(f"grid size must be a positive int, got {self.size!r}")
        if not self.extent > 0:
            raise ValueError(f"grid extent must be positive (world units), got {self.extent!r}")

    @classmethod
    def from_config(cls, data_cfg) -> "Grid":
        return cls(int(data_cfg.grid_size), float(data_cfg.grid_extent))

    @property
    def voxel(self) -> float:
        """Side of one voxel, ``E / S`` world units."""
        return self.extent / self.size

    def centers(self) -> np.ndarray:
        """``(S, S, S, 3)`` voxel centers relative to the grid center (:func:`voxel_centers`)."""
        return voxel_centers(self.size, self.extent)

    def centers_torch(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """:meth:`centers` as a tensor."""
        return torch.as_tensor(self.centers(), dtype=dtype, device=device)


def focal_length(image_size: int, fov_deg: float) -> float:
    """Focal length in pixels, ``f = (W/2) / tan(fov/2)``, of a square image with full field of view ``fov_deg``."""
    return (image_size / 2.0) / math.tan(math.radians(fov_deg) / 2.0)


def pixel_ray_directions(image_size: int, fov_deg: float) -> np.ndarray:
    """``(H, W, 3)`` float64 camera-frame directions of the rays through the pixel centers of a
    square ``image_size`` image: ``((u + 0.5 - W/2) / f, (v + 0.5 - H/2) / f, 1)`` for pixel
    ``[v, u]``, ``f`` of :func:`focal_length`. Their ``z`` is 1, so a ray's parameter ``t`` at a hit
    *is* the hit's z-depth. The one back-projection of pixels (the renderer's camera rays, the
    amodal masks' rays)."""
    f = focal_length(image_size, fov_deg)
    c = (np.arange(image_size) + 0.5 - image_size / 2.0) / f
    u, v = np.meshgrid(c, c, indexing="xy")
    return np.stack([u, v, np.ones_like(u)], -1)


def intrinsics(image_size: int, fov_deg: float) -> np.ndarray:
    """``(3, 3)`` pinhole intrinsics of a square image, principal point at the image center."""
    f = focal_length(image_size, fov_deg)
    return np.array([[f, 0.0, image_size / 2.0], [0.0, f, image_size / 2.0], [0.0, 0.0, 1.0]])


def camera_center(elev_deg: float, azim_deg: float, radius: float) -> np.ndarray:
    e, a = np.deg2rad(elev_deg), np.deg2rad(azim_deg)
    return radius * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def rotation_world_to_camera(elev_deg: float, azim_deg: float) -> np.ndarray:
    """``(3, 3)`` rotation ``R`` with rows = camera x (right), y (down), z (forward) in world."""
    fwd = -camera_center(elev_deg, azim_deg, 1.0)
    right = np.cross(fwd, WORLD_UP)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd])


def extrinsics(elev_deg: float, azim_deg: float, radius: float) -> np.ndarray:
    """``(4, 4)`` world-to-camera matrix ``[[R, t], [0, 1]]`` with ``t = (0, 0, radius)``."""
    T = np.eye(4)
    T[:3, :3] = rotation_world_to_camera(elev_deg, azim_deg)
    T[:3, 3] = [0.0, 0.0, radius]
    return T


def project_normalized(X: torch.Tensor, H: int, W: int, fov_deg: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points ``(..., 3)`` to grid_sample coordinates ``(..., 2)`` and an in-frustum mask ``(...)``.

    ``u = f X / Z + W/2``, ``u_norm = 2 u / W - 1 = 2 f X / (W Z)`` (``align_corners=False``), and
    ``v_norm = 2 f Y / (H Z)``. Square pixels: ``f`` is :func:`focal_length` of the width. A point
    is in the frustum when ``Z > 0`` and ``|u_norm|, |v_norm| <= 1``. Points outside it are sent
    to ``(-2, -2)``, far outside the image, so that ``grid_sample`` with zero padding reads exact
    zeros there (points behind the camera get a clamped ``Z`` before that).
    """
    f = focal_length(W, fov_deg)
    Z = X[..., 2:3]
    scale = torch.tensor([2.0 * f / W, 2.0 * f / H], dtype=X.dtype, device=X.device)
    uv = X[..., :2] * scale / Z.clamp_min(1e-6)
    valid = (Z[..., 0] > 1e-6) & (uv.abs().amax(-1) <= 1.0)
    uv = uv.masked_fill(~valid[..., None], -2.0)
    return uv, valid


def voxel_centers(grid_size: int, extent: float) -> np.ndarray:
    """``(S, S, S, 3)`` centers, indexed ``[k, j, i]``, as (x, y, z) *relative to the grid center*.

    Add ``(0, 0, radius)`` for coordinates in the reference camera frame.
    """
    c = (np.arange(grid_size) + 0.5) * (extent / grid_size) - extent / 2.0
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    return np.stack([x, y, z], axis=-1)


# ---------------------------------------------------------------------------------------------
# Batched torch versions (differentiable in the angles, used by unprojection and noise ablations)
# ---------------------------------------------------------------------------------------------

def rotation_world_to_camera_torch(elev_deg: torch.Tensor, azim_deg: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations for broadcastable tensors of elevations and azimuths in degrees."""
    e = torch.deg2rad(torch.as_tensor(elev_deg, dtype=torch.float32))
    a = torch.deg2rad(torch.as_tensor(azim_deg, dtype=torch.float32))
    e, a = torch.broadcast_tensors(e, a)
    ce, se, ca, sa = torch.cos(e), torch.sin(e), torch.cos(a), torch.sin(a)
    zero = torch.zeros_like(e)
    fwd = torch.stack([-ce * ca, -ce * sa, -se], dim=-1)
    # fwd x up, normalized: (-ce*sa, ce*ca, 0) / ce  ->  (-sa, ca, 0)
    right = torch.stack([-sa, ca, zero], dim=-1)
    down = torch.linalg.cross(fwd, right, dim=-1)
    return torch.stack([right, down, fwd], dim=-2)


def relative_rotation_torch(ref_angles: torch.Tensor, cur_angles: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation taking reference-camera coordinates to current-camera coordinates.

    ``ref_angles`` and ``cur_angles`` are ``(..., 2)`` (elevation, azimuth) in degrees. Because every
    camera looks at the origin from the same distance, ``X_cur - t = R_rel (X_ref - t)``.
    """
    R_ref = rotation_world_to_camera_torch(ref_angles[..., 0], ref_angles[..., 1])
    R_cur = rotation_world_to_camera_torch(cur_angles[..., 0], cur_angles[..., 1])
    return R_cur @ R_ref.transpose(-1, -2)
