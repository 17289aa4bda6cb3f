"""Test fixtures and independent references, shared by the tests and the benchmarks.

- :func:`synthetic_batch`: random tensors in the batch format of the data sets, no rendering;
- an analytic scene, a textured sphere: exact views (:func:`analytic_sphere_views`), exact ray hits
  and the exact unprojected channels at every voxel (:func:`exact_sphere_reference_channels`);
- :func:`naive_unproject`: a per-voxel numpy loop, the reference of the batched unprojection;
- :func:`time_call`: the benchmarks' one timing helper (warm-up, repeats, median and spread);
- references only tests and benchmarks use: :func:`project` (world points to pixels),
  :func:`project_volume_to_image` (a volume read back at the observed surface), the voxel helpers
  :func:`grid_points_world`, :func:`voxelize_views`, :func:`category_grid`, and
  :func:`brute_force_final_iou` (every path of a policy search tree run from scratch).

Nothing here is used by the workbook's experiments; it lives in the package so that tests and
benchmarks import it like any other module (no ``sys.path`` edits).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from .camera import (Grid, ViewSphere, focal_length, relative_rotation_torch, rotation_world_to_camera,
                     voxel_centers)
from .utils import autocast
from .voxels import PartOccupancy

if TYPE_CHECKING:  # annotations only
    from .policy import ActiveEnv, SearchTree

#: The analytic sphere of the tests: off-center, so that rotations matter.
SPHERE_CENTER = (0.1, -0.05, 0.05)
SPHERE_RADIUS = 0.3


# ---------------------------------------------------------------------------------------------
# A batch without rendering
# ---------------------------------------------------------------------------------------------

def synthetic_batch(profile, B: int = 2, T: int = 3, seed: int = 0) -> dict:
    """Random tensors in the batch format of :meth:`ViewSequenceDataset.sample` (with the batch
    dimension), random-walk angles on the view sphere, a blob of depth and mask and a box of
    occupancy: for tests and benchmarks of the models without rendering."""
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    H, S, r = profile.data.image_size, profile.data.grid_size, profile.data.radius
    sphere = ViewSphere.from_config(profile.data)
    views = np.stack([sphere.random_walk(rng, T) for _ in range(B)])
    angles = torch.tensor(np.array([[sphere.angles(v) for v in row] for row in views]), dtype=torch.float32)
    # a blob in the middle of the image, so that depth/mask have structure
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(H), indexing="ij")
    blob = (((yy - H / 2) ** 2 + (xx - H / 2) ** 2) < (H / 4) ** 2).float()
    mask = (blob * (torch.rand(B, T, 1, H, H, generator=g) > 0.1)).float()
    depth = mask * (r - 0.2 + 0.2 * torch.rand(B, T, 1, H, H, generator=g))
    occ = torch.zeros(B, 1, S, S, S)
    occ[..., S // 4: 3 * S // 4, S // 4: 3 * S // 4, S // 3: 2 * S // 3] = 1.0
    inst = occ[:, 0].long()
    inst[..., : S // 2] *= 2
    return {"rgb": torch.rand(B, T, 3, H, H, generator=g), "depth": depth, "mask": mask, "angles": angles,
            "views": torch.as_tensor(views), "occupancy": occ, "occupancy_world": occ.flip(-1),
            "instance_grid": inst, "object_categories": torch.tensor([[0, 1]] * B)}


def synthetic_arrays(profile, n: int = 12, seed: int = 0, categories=("chair",)) -> dict:
    """Arrays shaped as :meth:`garnet_lib.data.SplitCache.load` returns them, without rendering:
    random RGB, blobs of instance pixels with a depth in [1.6, 2.4], a ball as ground truth in every
    frame, and scene ``i`` holding one object of ``categories[i % len(categories)]``."""
    from .config import CATEGORIES

    rng = np.random.default_rng(seed)
    H, S, V = profile.data.image_size, profile.data.grid_size, ViewSphere.from_config(profile.data).n_views
    inst = (rng.random((n, V, H, H)) < 0.3).astype(np.uint8)
    c = np.linspace(-1, 1, S)
    ball = (c[:, None, None] ** 2 + c[None, :, None] ** 2 + c[None, None, :] ** 2) < 0.4
    cats = np.array([[CATEGORIES.index(categories[i % len(categories)]), -1] for i in range(n)], np.int8)
    return {"rgb": rng.integers(0, 255, (n, V, H, H, 3), dtype=np.uint8),
            "depth": (inst * rng.uniform(1.6, 2.4, (n, V, H, H))).astype(np.float16),
            "instance": inst,
            "labels": np.broadcast_to(ball, (n, V, S, S, S)).astype(np.uint8),
            "labels_world": np.broadcast_to(ball, (n, S, S, S)).astype(np.uint8),
            "categories": cats}


# ---------------------------------------------------------------------------------------------
# An analytic scene: a textured sphere
# ---------------------------------------------------------------------------------------------

def sphere_texture(points_world: np.ndarray) -> np.ndarray:
    """Smooth RGB in [0.1, 0.9] of world points ``(..., 3)``: a fixed pattern painted on space."""
    p = np.asarray(points_world, dtype=np.float64)
    phase = np.array([0.0, 2.0, 4.0])
    return 0.5 + 0.4 * np.sin(6.0 * p[..., [0, 1, 2]] + 3.0 * p[..., [1, 2, 0]] + phase)


def sphere_ray_hits(points_cam: np.ndarray, rotation: np.ndarray, center, r: float, radius: float):
    """Exact first hit of camera rays through ``points_cam (..., 3)`` with a sphere.

    ``rotation`` is the camera's world-to-camera ``R``; the sphere has world ``center`` and radius
    ``r``. Returns ``(depth, hit, rgb)``: z-depth ``(...)`` (0 where missed), bool ``(...)``,
    ``(..., 3)`` texture color (0 where missed).
    """
    R = np.asarray(rotation, dtype=np.float64)
    c_cam = R @ np.asarray(center, dtype=np.float64) + np.array([0.0, 0.0, radius])
    P = np.asarray(points_cam, dtype=np.float64)
    d = P / P[..., 2:3]  # z = 1, so the ray parameter is the z-depth
    dd = np.sum(d * d, -1)
    dc = d @ c_cam
    disc = dc ** 2 - dd * (c_cam @ c_cam - r * r)
    hit = disc > 0
    s = np.where(hit, (dc - np.sqrt(np.maximum(disc, 0.0))) / dd, 0.0)
    hit &= s > 0
    s = np.where(hit, s, 0.0)
    X_world = (d * s[..., None] - np.array([0.0, 0.0, radius])) @ R  # R^T (X - t)
    rgb = np.where(hit[..., None], sphere_texture(X_world), 0.0)
    return s, hit, rgb


def analytic_sphere_views(angles, image_size: int, sphere: ViewSphere, center=(0.0, 0.0, 0.0),
                          r: float = 0.3) -> dict:
    """Exact views of a textured sphere (world ``center``, radius ``r``) from the cameras of
    ``sphere`` (its ``fov_deg`` and ``radius``) at ``angles (V, 2)`` (elevation, azimuth) degrees.

    Returns float32 numpy ``rgb (V, 3, H, W)``, ``depth (V, 1, H, W)`` z-depth (0 on background),
    ``mask (V, 1, H, W)`` in {0, 1}; pixel rays through pixel centers, as the renderer.
    """
    f = focal_length(image_size, sphere.fov_deg)
    radius = sphere.radius
    c = (np.arange(image_size) + 0.5 - image_size / 2.0) / f
    v, u = np.meshgrid(c, c, indexing="ij")
    P = np.stack([u, v, np.ones_like(u)], -1)
    out = {"rgb": [], "depth": [], "mask": []}
    for e, a in np.asarray(angles, dtype=np.float64):
        s, hit, rgb = sphere_ray_hits(P, rotation_world_to_camera(e, a), center, r, radius)
        out["rgb"].append(rgb.transpose(2, 0, 1))
        out["depth"].append(s[None])
        out["mask"].append(hit[None].astype(np.float64))
    return {k: np.stack(vs).astype(np.float32) for k, vs in out.items()}


def exact_sphere_reference_channels(angles, S: int, sphere: ViewSphere, extent: float = 1.0,
                                     center=SPHERE_CENTER, r: float = SPHERE_RADIUS):
    """(T, 3, S, S, S) exact [rgb - .5, (depth - radius) * mask, mask] at each reference voxel's ray
    into each view (no pixel interpolation) and the in-frustum mask (T, S, S, S), for the
    analytic sphere of :func:`analytic_sphere_views`. ``angles (T, 2)``: the first is the reference."""
    FOV, RADIUS, EXTENT = sphere.fov_deg, sphere.radius, extent
    p = voxel_centers(S, EXTENT)
    R0 = rotation_world_to_camera(*angles[0])
    f = (0.5) / math.tan(math.radians(FOV) / 2)  # in units of the image width
    out, inside = [], []
    for e, a in angles:
        R = rotation_world_to_camera(e, a)
        X = p @ (R @ R0.T).T + np.array([0, 0, RADIUS])
        s, hit, rgb = sphere_ray_hits(X, R, center, r, RADIUS)
        un, vn = 2 * f * X[..., 0] / X[..., 2], 2 * f * X[..., 1] / X[..., 2]
        inside.append((np.abs(un) <= 1) & (np.abs(vn) <= 1))
        ch = np.concatenate([rgb - 0.5, ((s - RADIUS) * hit)[..., None],
                             hit[..., None].astype(float)], -1)
        out.append(np.moveaxis(ch, -1, 0))
    return np.stack(out), np.stack(inside)


# ---------------------------------------------------------------------------------------------
# A naive reference of the unprojection
# ---------------------------------------------------------------------------------------------

def bilinear_naive(img, x, y):
    """img (C, H, W); x, y continuous pixel coordinates (pixel centers at +0.5); zero padding."""
    C, H, W = img.shape
    x, y = x - 0.5, y - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = np.zeros(C)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < W and 0 <= yi < H:
                out += w * img[:, yi, xi]
    return out


def naive_unproject(rgb, depth, mask, R_rel, fov, radius, S, E, thickness=None, tau=None):
    """A per-voxel numpy loop with its own projection and interpolation: the reference the
    batched unprojection is tested against. (7, S, S, S) float64 for one view; ``rgb (3, H, W)``,
    ``depth``/``mask (1, H, W)``; R_rel (3, 3) reference -> current (identity: camera frame).

    Returns (volume with the hard shell, soft shell (S, S, S) with sigmoid width ``tau``).
    """
    H, W = depth.shape[1:]
    f = (W / 2) / math.tan(math.radians(fov) / 2)
    vox = E / S
    th = 1.5 * vox if thickness is None else thickness
    tau = 0.1 * vox if tau is None else tau
    img = np.concatenate([rgb, depth, mask]).astype(np.float64)
    out = np.zeros((7, S, S, S))
    soft = np.zeros((S, S, S))
    sig = lambda a: 1 / (1 + math.exp(-a))  # noqa: E731
    for k in range(S):
        for j in range(S):
            for i in range(S):
                p = np.array([-E / 2 + (i + .5) * vox, -E / 2 + (j + .5) * vox, -E / 2 + (k + .5) * vox])
                X, Y, Z = R_rel @ p + np.array([0, 0, radius])
                if Z <= 0:
                    continue
                u, v = f * X / Z + W / 2, f * Y / Z + H / 2
                if not (0 <= u <= W and 0 <= v <= H):
                    continue
                pre = np.concatenate([img[:3] - 0.5, (img[3:4] - radius) * img[4:5], img[4:5]])
                s = bilinear_naive(pre, u, v)
                m = s[4]
                zr = Z - radius
                out[:3, k, j, i] = s[:3]
                out[3, k, j, i] = s[3]
                out[4, k, j, i] = m
                out[6, k, j, i] = zr / (E / 2)
                if m > 1e-6:
                    d = s[3] / m
                    out[5, k, j, i] = float(d <= zr < d + th and m >= 0.5)
                    soft[k, j, i] = sig((zr - d) / tau) * sig((d + th - zr) / tau) * m
    return out, soft


# ---------------------------------------------------------------------------------------------
# Timing for benchmarks
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Timing:
    """Seconds per call of ``repeats`` timed calls after ``warmup`` untimed ones."""

    median: float
    spread: float  # (75th - 25th percentile) / 2: half the interquartile range
    min: float
    repeats: int

    def __str__(self) -> str:
        return f"{self.median * 1e3:.2f} ms +- {self.spread * 1e3:.2f}"


def time_call(fn, repeats: int = 5, warmup: int = 1) -> Timing:
    """Time ``fn()``: ``warmup`` untimed calls, then the median and spread of ``repeats`` calls."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats}, {warmup}")
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    q1, q3 = np.percentile(ts, [25, 75])
    return Timing(float(np.median(ts)), float((q3 - q1) / 2), float(min(ts)), len(ts))


# ---------------------------------------------------------------------------------------------
# References that only the tests and benchmarks use (they were in the modules they check)
# ---------------------------------------------------------------------------------------------

def project(points_world: np.ndarray, K: np.ndarray, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ``(N, 3)`` world points: returns pixel coords ``(N, 2)`` as (u, v) and z-depth ``(N,)``."""
    pts = np.asarray(points_world, dtype=np.float64)
    cam = pts @ T_wc[:3, :3].T + T_wc[:3, 3]
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:3], cam[:, 2]


def project_volume_to_image(volume: torch.Tensor, depth: torch.Tensor, ref_angles: torch.Tensor,
                            cur_angles: torch.Tensor, sphere: ViewSphere, grid: Grid) -> torch.Tensor:
    """Read a reference-frame volume back into a view, at the view's observed surface.

    Each pixel's 3D surface point ``X = depth * K^-1 (u + .5, v + .5, 1)`` (current camera) is
    mapped to the reference grid, ``p = R_rel^T (X - t)``, and the volume is sampled there
    trilinearly. Pixels with ``depth == 0`` (background) read 0. The inverse of unprojection on the
    observed surface: ``project_volume_to_image(unproject(...))[:, :3] + 0.5`` reproduces the RGB
    inside the mask up to interpolation.

    Args:
        volume: ``(B, C, S, S, S)`` reference frame; depth: ``(B, 1, H, W)``; angles ``(B, 2)``;
        sphere: the cameras; grid: the memory grid.
    Returns:
        ``(B, C, H, W)``.
    """
    B = volume.shape[0]
    if volume.dim() != 5 or depth.dim() != 4 or depth.shape[:2] != (B, 1) \
            or ref_angles.shape != (B, 2) or cur_angles.shape != (B, 2):
        raise ValueError(f"project_volume_to_image needs volume (B, C, S, S, S), depth (B, 1, H, W) and angles "
                         f"(B, 2); got {tuple(volume.shape)}, {tuple(depth.shape)}, {tuple(ref_angles.shape)}, "
                         f"{tuple(cur_angles.shape)}")
    H, W = depth.shape[2:]
    dtype, device = volume.dtype, volume.device
    radius, extent = sphere.radius, grid.extent
    f = focal_length(W, sphere.fov_deg)
    u = (torch.arange(W, dtype=dtype, device=device) + 0.5 - W / 2.0) / f
    v = (torch.arange(H, dtype=dtype, device=device) + 0.5 - H / 2.0) / f
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    ray = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (H, W, 3), z = 1
    d = depth[:, 0].to(dtype)
    X = ray[None] * d[..., None]  # (B, H, W, 3)
    X = X - torch.tensor([0.0, 0.0, radius], dtype=dtype, device=device)
    R_rel = relative_rotation_torch(ref_angles, cur_angles).to(dtype)
    p = torch.einsum("bji,bhwj->bhwi", R_rel, X)  # R_rel^T (X - t)
    coords = (p / (extent / 2.0))[:, None]  # (B, 1, H, W, 3)
    out = F.grid_sample(volume, coords, mode="bilinear", padding_mode="zeros", align_corners=False)[:, :, 0]
    return out * (d > 0)[:, None].to(dtype)


def grid_points_world(rotation: np.ndarray, grid_size: int, extent: float) -> np.ndarray:
    """``(S^3, 3)`` world coordinates of the voxel centers of a grid with axes ``rotation`` (world->grid)."""
    p = voxel_centers(grid_size, extent).reshape(-1, 3)
    return p @ np.asarray(rotation)  # R^T p for row vectors


def voxelize_views(scene, sphere, grid_size: int, extent: float = 1.0, views=None) -> np.ndarray:
    """``(V, S, S, S)`` instance labels in the memory frame of each view (default: all 54)."""
    views = range(sphere.n_views) if views is None else views
    return PartOccupancy(scene).labels_in_frames([sphere.rotation(v) for v in views], grid_size, extent)


def category_grid(labels: np.ndarray, object_categories) -> np.ndarray:
    """Map instance labels to category ids: ``object_categories[i-1]`` for label ``i``, -1 for empty."""
    lut = np.concatenate([[-1], np.asarray(object_categories, dtype=np.int64)])
    return lut[labels]


def brute_force_final_iou(env: ActiveEnv, tree: SearchTree, batch_size: int = 16) -> np.ndarray:
    """The final IoU of every path of ``tree``, each run from scratch by ``GRNN.forward`` on the
    sequence of its distinct views (a revisit adds no view): ``(P,)`` float64. The reference for
    :func:`search_tree` (tests, benchmark)."""
    model = env.model
    ds = env.dataset
    seqs = [list(dict.fromkeys(int(v) for v in p)) for p in tree.views]
    out = np.zeros(len(seqs))
    by_len: dict = {}
    for i, s in enumerate(seqs):
        by_len.setdefault(len(s), []).append(i)
    for n, idx in by_len.items():
        for s0 in range(0, len(idx), batch_size):
            part = idx[s0:s0 + batch_size]
            items = [ds.sample(tree.scene, seqs[i]) for i in part]
            batch = {k: torch.stack([it[k] for it in items]).to(env.device) for k in ("rgb", "depth", "mask", "angles")}
            occ = torch.stack([it["occupancy"] for it in items]).to(env.device)
            with torch.no_grad(), autocast(env.device, env.amp):
                logits = model(batch)["occupancy_logits"][:, -1]
            out[part] = env.score(logits, occ)
    return out


class TinyReconstruction(torch.nn.Module):
    """A reconstruction model that trains in milliseconds, for tests of the training loop and the run
    store: a learned per-voxel prior ``(1, 1, S, S, S)`` mixed with each view's mean masked depth by a
    3^3 convolution; occupancy logits ``(B, T, 1, S, S, S)`` in the first view's frame."""

    output_frame = "reference"

    def __init__(self, name=None, profile=None):
        super().__init__()
        S = profile.data.grid_size
        self.S = S
        self.prior = torch.nn.Parameter(torch.zeros(1, 1, S, S, S))
        self.conv = torch.nn.Conv3d(2, 1, 3, padding=1)
        self.calls = 0

    def forward(self, batch):
        self.calls += 1
        B, T = batch["depth"].shape[:2]
        S = self.S
        stat = (batch["depth"] * batch["mask"]).mean(dim=(2, 3, 4)).reshape(B * T, 1, 1, 1, 1)
        x = torch.cat([self.prior.expand(B * T, 1, S, S, S), stat.expand(B * T, 1, S, S, S)], 1)
        return {"occupancy_logits": self.conv(x).reshape(B, T, 1, S, S, S)}


def golden_main(doc: str, record, compare, setup=None) -> None:
    """The command line of a golden test file: ``--record`` calls ``record()``, ``--compare`` calls
    ``compare()``, anything else prints the help and exits 2. ``setup()`` runs first when given."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--record", action="store_true", help="recompute and write the references")
    ap.add_argument("--compare", action="store_true", help="print this machine's differences from them")
    args = ap.parse_args()
    if setup is not None:
        setup()
    if args.record:
        record()
    elif args.compare:
        compare()
    else:
        ap.print_help()
        sys.exit(2)
