"""Unprojection of RGB, depth and mask into the 7-channel memory tensor, and egomotion warps.

This is the paper's "Unprojection" and "Recurrent memory update" step (Sec. 3.1): every voxel of
the ``S^3`` memory grid is projected into the current view and filled with the bilinearly
interpolated RGB, depth and mask found there, so all voxels along one camera ray carry (nearly)
the same values -- the ray-shaped smear of the paper's Figure 2. Two extra channels are computed
from geometry alone: a *surface shell* (the thin layer of voxels just behind the observed depth)
and the *grid depth* (each voxel's own depth along the camera axis). The tensor is then expressed
in the frame of the first (reference) camera of the sequence.

All conventions (OpenCV camera frame, z-depth, pixel centers at ``+0.5``, the memory grid's
``(D, H, W) = (z, y, x)`` layout centered ``radius`` in front of the reference camera) are those
of :mod:`garnet_lib.camera`. Everything here is plain differentiable torch, batched, stateless.

Channels (:data:`CHANNELS`), in order
-------------------------------------
``r, g, b``
    Sampled RGB minus 0.5, so that 0 (what out-of-frustum voxels get) is a neutral grey.
``depth``
    ``(d - radius) * m`` where ``m`` is the sampled mask and ``d`` the sampled depth; zero on the
    background. We sample the premultiplied image ``(depth - radius) * mask`` (bilinear is
    linear, so this *is* ``(d - radius) * m`` with ``d`` the mask-weighted ("normalized
    convolution") depth ``d = sample((depth - radius) * mask) / sample(mask) + radius``). Taking
    ``d`` as the plain bilinear sample of the raw depth instead would mix the background's 0 into
    ``d`` at silhouettes (half a pixel off the edge ``d`` would be ~1 unit in front of the object).
``mask``
    Sampled mask.
``surface``
    The shell of voxels directly visible from the camera: inside the mask and with grid z in
    ``[d, d + thickness)``. Soft (default, differentiable in depth and mask)::

        shell = sigmoid((z - d) / tau) * sigmoid((d + thickness - z) / tau) * m

    with ``tau = sharpness * E / S`` (default ``sharpness = 0.1`` voxel: the window's edges rise
    from 0.12 to 0.88 within +-0.2 voxel). Hard (``soft=False``): ``1[d <= z < d + thickness] *
    1[m >= 0.5]``, a binary grid as in the paper. The default thickness is *metric*, the same at
    every grid size: :data:`SHELL_THICKNESS` ``= 3/64`` of the grid's side ``E`` (0.047 units for
    ``E = 1``), the authors' ~3 voxels at 64^3 (1.5 voxels at 32^3), floored at 1.5 voxels for
    coarse grids (16^3, the smoke profile: 3/64 E would be 0.75 voxel). The floor is why: any window
    at least one voxel long contains a voxel center of each grid column, so the shell has no holes
    seen from the camera, and the extra half voxel absorbs bilinear depth error and the soft edges.
``grid_depth``
    ``(z - radius) / (E / 2)``: the voxel's depth along the *current* camera's axis, in ``[-1, 1]``
    for a camera-frame grid (up to ``sqrt 3`` in magnitude for a rotated one).

Out-of-frustum voxels (behind the camera, or projecting outside the image: ``|u_norm| > 1`` or
``|v_norm| > 1``) are all zero: they are sampled far outside the image (zero padding) and the grid
depth is multiplied by the hard in-frustum indicator. Voxels projecting within half a pixel inside
the image border blend with the zero padding, as bilinear sampling does.

Two ways to the reference frame
-------------------------------
``two_step`` (the paper's): :func:`unproject_camera_frame` fills a grid axis-aligned with the
current camera, then :func:`rotate_to_reference` resamples it trilinearly into the reference grid.
``fused`` (:func:`unproject_to_reference`): each reference voxel center is mapped straight into
the current camera (rotation composed with projection) and the images are sampled once. It avoids
the second interpolation (less blur, exact silhouettes and shell edges) and the intermediate
7-channel volume (faster); see ``tests/benchmarks/bench_unproject.py``.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .camera import Grid, ViewSphere, project_normalized, relative_rotation_torch

CHANNELS = ("r", "g", "b", "depth", "mask", "surface", "grid_depth")
N_CHANNELS = len(CHANNELS)
METHODS = ("fused", "two_step")

_MASK_EPS = 1e-6


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def _shape_str(t) -> str:
    return "(" + ", ".join(str(s) for s in t.shape) + ")"


def _check(t, name: str, expected: str, ndim: int, checks: dict) -> None:
    """Raise ``ValueError("<name> must be <expected>, got (...)")`` unless ``t`` fits."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {expected}, got {type(t).__name__}")
    if t.dim() != ndim or any(t.shape[d] != v for d, v in checks.items() if v is not None):
        raise ValueError(f"{name} must be {expected}, got {_shape_str(t)}")


def grid_points(grid: Grid, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(S, S, S, 3)`` voxel centers ``[k, j, i] -> (x, y, z)`` relative to the grid center."""
    return grid.centers_torch(dtype, device)


#: The surface shell's default thickness as a fraction of the grid's side (see the module docstring).
SHELL_THICKNESS = 3.0 / 64.0
#: Its floor in voxels, for coarse grids.
SHELL_MIN_VOXELS = 1.5


def default_thickness(grid: Grid) -> float:
    """Default shell thickness in world units: ``max(SHELL_THICKNESS * E, SHELL_MIN_VOXELS * E / S)``
    (3 voxels at 64^3, 1.5 at 32^3 and 16^3; see the module docstring)."""
    return max(SHELL_THICKNESS * grid.extent, SHELL_MIN_VOXELS * grid.voxel)


def _image_stack(rgb, depth, mask, radius):
    """``(N, 5, H, W)`` = [rgb - 0.5, (depth - radius) * mask, mask]; what gets sampled."""
    return torch.cat([rgb - 0.5, (depth - radius) * mask, mask], dim=1)


#: ``sigmoid(t)`` is exactly 1.0 in float32 for every ``t >= 17``; larger arguments are clamped to
#: this (same values, same zero gradient) because ``sigmoid`` of arguments near 90, whose
#: ``exp(-t)`` is subnormal, runs ~6x slower on this CPU (measured: 1.57 against 0.25 ms for
#: (16, 32^3)), and the shell's arguments reach +-E/(sharpness * voxel) = +-320 at 32^3.
_SIGMOID_SATURATED = 80.0


def _features(samples, Z, valid, radius, grid: Grid, shell_thickness, soft, sharpness, channels_last=False):
    """Build the 7 channels from sampled images and per-voxel camera depth.

    samples: (N, 5, S, S, S) sampled [rgb-0.5, (depth-radius)*mask, mask]
    Z: (N, S, S, S) voxel z in the current camera frame; valid: (N, S, S, S) bool in-frustum.
    Returns (N, 7, S, S, S), in channels_last_3d memory if ``channels_last`` (the same values).
    """
    voxel = grid.voxel
    th = default_thickness(grid) if shell_thickness is None else float(shell_thickness)
    dm, m = samples[:, 3], samples[:, 4]
    # mask-normalized depth; where m <= eps the shell is ~0 anyway (it is multiplied by m)
    d_rel = dm / m.clamp_min(_MASK_EPS)
    z_rel = Z - radius  # voxel z relative to the grid center, along the current camera axis
    if soft:
        inv_tau = 1.0 / (sharpness * voxel)
        a = z_rel - d_rel
        shell = torch.sigmoid((a * inv_tau).clamp_max_(_SIGMOID_SATURATED)) \
            * torch.sigmoid(((th - a) * inv_tau).clamp_max_(_SIGMOID_SATURATED)) * m
    else:
        a = z_rel - d_rel
        shell = ((a >= 0) & (a < th) & (m >= 0.5)).to(samples.dtype)  # m = 0 outside the frustum
    gd = z_rel * (2.0 / grid.extent) * valid.to(samples.dtype)
    # samples (hence shell, a multiple of m) are exactly 0 outside the frustum: see camera.project_normalized
    if channels_last:  # one interleaving copy, straight into the layout the networks read
        return torch.cat([samples.permute(0, 2, 3, 4, 1), shell[..., None], gd[..., None]], dim=-1) \
            .permute(0, 4, 1, 2, 3)
    return torch.cat([samples, shell[:, None], gd[:, None]], dim=1)


def _sample_images(images, X, fov_deg):
    """Sample ``(N, C, H, W)`` images at camera-frame points ``X (N, S, S, S, 3)``.

    Returns samples ``(N, C, S, S, S)`` and the in-frustum mask ``(N, S, S, S)``.
    """
    N, C, H, W = images.shape
    S = X.shape[1]
    uv, valid = project_normalized(X, H, W, fov_deg)
    grid = uv.reshape(N, S, S * S, 2).to(images.dtype)
    out = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(N, C, S, S, S), valid


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------

def _check_images(rgb, depth, mask):
    _check(rgb, "rgb", "(B, 3, H, W)", 4, {1: 3})
    B, _, H, W = rgb.shape
    _check(depth, "depth", f"(B, 1, H, W) = ({B}, 1, {H}, {W}) like rgb", 4, {0: B, 1: 1, 2: H, 3: W})
    _check(mask, "mask", f"(B, 1, H, W) = ({B}, 1, {H}, {W}) like rgb", 4, {0: B, 1: 1, 2: H, 3: W})
    if H != W:
        raise ValueError(f"images must be square (H == W, as camera.intrinsics), got {H}x{W}")


def unproject_camera_frame(rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, sphere: ViewSphere,
                           grid: Grid, shell_thickness: float | None = None, soft: bool = True,
                           sharpness: float = 0.1) -> torch.Tensor:
    """Unproject into a memory grid axis-aligned with the *current* camera.

    Args:
        rgb: ``(B, 3, H, W)`` in [0, 1]; depth: ``(B, 1, H, W)`` metric z-depth, 0 on background;
        mask: ``(B, 1, H, W)`` in [0, 1]. ``H == W``.
        sphere: the cameras (its ``fov_deg`` and ``radius`` are used); grid: the memory grid ``(S, E)``.
        shell_thickness: metric thickness of the surface shell (world units; default :func:`default_thickness`).
        soft: smooth (differentiable) shell window; ``False`` gives a binary shell.
        sharpness: width ``tau`` of the soft window's sigmoids, in voxel sizes.

    Returns:
        ``(B, 7, S, S, S)`` tensor, channels :data:`CHANNELS`, indexed ``[k, j, i]`` = (z, y, x)
        of the current camera.
    """
    _check_images(rgb, depth, mask)
    dtype, device = rgb.dtype, rgb.device
    B, S, radius = rgb.shape[0], grid.size, sphere.radius
    X = grid_points(grid, dtype, device).clone()
    X[..., 2] += radius
    X = X.expand(B, S, S, S, 3)
    samples, valid = _sample_images(_image_stack(rgb, depth, mask, radius), X, sphere.fov_deg)
    return _features(samples, X[..., 2], valid, radius, grid, shell_thickness, soft, sharpness)


def rotate_to_reference(volume: torch.Tensor, R_rel: torch.Tensor, grid: Grid, mode: str = "bilinear") -> torch.Tensor:
    """Resample a current-camera-frame volume into the reference camera's grid.

    For each reference voxel center ``p`` (relative to the grid center) its position in the current
    camera's grid is ``R_rel p`` (``X_cur - t = R_rel (X_ref - t)``, see
    :func:`garnet_lib.camera.relative_rotation_torch`); the volume is sampled there trilinearly
    (``mode="bilinear"`` on a 5-D input; ``"nearest"`` for label grids), zeros outside. The
    rotation is about the grid center, so the camera distance is not needed.

    Args:
        volume: ``(B, C, S, S, S)``; R_rel: ``(B, 3, 3)`` reference-to-current rotation;
        grid: the memory grid (``grid.size`` must be ``S``).
    Returns:
        ``(B, C, S, S, S)`` in the reference frame.
    """
    _check(volume, "volume", "(B, C, S, S, S)", 5, {})
    B, S = volume.shape[0], volume.shape[2]
    if volume.shape[3] != S or volume.shape[4] != S:
        raise ValueError(f"volume must be a cube (B, C, S, S, S), got {_shape_str(volume)}")
    _check(R_rel, "R_rel", f"(B, 3, 3) with B = {B}", 3, {0: B, 1: 3, 2: 3})
    if grid.size != S:
        raise ValueError(f"volume has S = {S} voxels per side but the grid has {grid.size}")
    p = grid_points(grid, volume.dtype, volume.device)  # (S, S, S, 3) reference
    q = torch.einsum("bij,kyxj->bkyxi", R_rel.to(volume.dtype), p)  # current frame, rel. center
    coords = q / (grid.extent / 2.0)  # align_corners=False: center of voxel i <-> 2 (i + .5) / S - 1
    return F.grid_sample(volume, coords, mode=mode, padding_mode="zeros", align_corners=False)


def _angles_check(a, name, B):
    _check(a, name, f"(B, 2) = ({B}, 2) (elevation, azimuth) in degrees", 2, {0: B, 1: 2})


def unproject_to_reference(rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, ref_angles: torch.Tensor,
                           cur_angles: torch.Tensor, sphere: ViewSphere, grid: Grid,
                           angle_noise: torch.Tensor | None = None, shell_thickness: float | None = None,
                           soft: bool = True, sharpness: float = 0.1) -> torch.Tensor:
    """Fused unprojection: fill the *reference* grid directly with one sampling.

    Each reference voxel center ``p`` is mapped into the current camera, ``X = R_rel p + t``, and
    projected; the images are sampled there. ``grid_depth`` is the voxel's depth along the current
    camera's axis, ``(X_z - radius) / (E / 2)``; the shell compares that same ``X_z`` with the
    sampled depth. Same channels and arguments as :func:`unproject_camera_frame`.

    Args:
        rgb, depth, mask: ``(B, 3|1|1, H, W)``, as :func:`unproject_camera_frame`.
        ref_angles, cur_angles: ``(B, 2)`` (elevation, azimuth) in degrees.
        angle_noise: ``(B, 2)`` degrees added to ``cur_angles`` (egomotion noise), or None.
    Returns:
        ``(B, 7, S, S, S)`` in the reference frame.
    """
    _check_images(rgb, depth, mask)
    B = rgb.shape[0]
    _angles_check(ref_angles, "ref_angles", B)
    _angles_check(cur_angles, "cur_angles", B)
    if angle_noise is not None:
        _angles_check(angle_noise, "angle_noise", B)
        cur_angles = cur_angles + angle_noise
    R_rel = relative_rotation_torch(ref_angles, cur_angles)
    return _fused(rgb, depth, mask, R_rel, sphere, grid, shell_thickness, soft, sharpness)


def _fused(rgb, depth, mask, R_rel, sphere: ViewSphere, grid: Grid, shell_thickness, soft, sharpness,
           channels_last=False):
    dtype, device = rgb.dtype, rgb.device
    radius = sphere.radius
    p = grid_points(grid, dtype, device)
    X = torch.einsum("bij,kyxj->bkyxi", R_rel.to(dtype), p)
    X = X + torch.tensor([0.0, 0.0, radius], dtype=dtype, device=device)
    samples, valid = _sample_images(_image_stack(rgb, depth, mask, radius), X, sphere.fov_deg)
    return _features(samples, X[..., 2], valid, radius, grid, shell_thickness, soft, sharpness, channels_last)


def unproject_sequence(rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, angles: torch.Tensor,
                       sphere: ViewSphere, grid: Grid, method: str = "fused",
                       noise: torch.Tensor | None = None, shell_thickness: float | None = None,
                       soft: bool = True, sharpness: float = 0.1, folded: bool = False) -> torch.Tensor:
    """Unproject every view of a sequence into the frame of its first view (vectorized over B*T).

    Args:
        rgb: ``(B, T, 3, H, W)``; depth, mask: ``(B, T, 1, H, W)``.
        angles: ``(B, T, 2)`` true (elevation, azimuth) degrees of each view; ``angles[:, 0]`` is the
            reference.
        sphere: the cameras (``fov_deg``, ``radius``); grid: the memory grid ``(S, E)``.
        method: ``"fused"`` (:func:`unproject_to_reference`) or ``"two_step"``
            (:func:`unproject_camera_frame` then :func:`rotate_to_reference`).
        noise: ``(B, T, 2)`` degrees added to the angles of each view when computing its relative
            pose to the (un-noised) reference -- the pose the observer *believes*
            (see :func:`noise_angles`; its first view has zero noise). None: exact egomotion.
        folded: return the time-major ``(T*B, 7, S, S, S)`` instead (row ``t*B + b``: view ``t`` of
            sequence ``b``, the recurrent models' order) in channels_last_3d memory: the same
            values, written straight into the layout the models' networks read.
    Returns:
        ``(B, T, 7, S, S, S)`` (or, ``folded``, ``(T*B, 7, S, S, S)``).
    """
    _check(rgb, "rgb", "(B, T, 3, H, W)", 5, {2: 3})
    B, T, _, H, W = rgb.shape
    _check(depth, "depth", f"(B, T, 1, H, W) = ({B}, {T}, 1, {H}, {W}) like rgb", 5, {0: B, 1: T, 2: 1, 3: H, 4: W})
    _check(mask, "mask", f"(B, T, 1, H, W) = ({B}, {T}, 1, {H}, {W}) like rgb", 5, {0: B, 1: T, 2: 1, 3: H, 4: W})
    _check(angles, "angles", f"(B, T, 2) = ({B}, {T}, 2) (elevation, azimuth) in degrees", 3, {0: B, 1: T, 2: 2})
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    angles = angles.to(rgb.dtype)
    cur = angles if noise is None else angles + _noise_checked(noise, B, T).to(angles.dtype)
    ref = angles[:, :1].expand(B, T, 2)
    if folded:  # time-major rows t*B + b
        flat = lambda x: x.transpose(0, 1).reshape((T * B,) + tuple(x.shape[2:]))  # noqa: E731
    else:
        flat = lambda x: x.reshape((B * T,) + tuple(x.shape[2:]))  # noqa: E731
    R_rel = relative_rotation_torch(flat(ref), flat(cur)).to(rgb.dtype)
    kw = dict(shell_thickness=shell_thickness, soft=soft, sharpness=sharpness)
    if method == "fused":
        out = _fused(flat(rgb), flat(depth), flat(mask), R_rel, sphere, grid, channels_last=folded, **kw)
    else:
        cam = unproject_camera_frame(flat(rgb), flat(depth), flat(mask), sphere, grid, **kw)
        out = rotate_to_reference(cam, R_rel, grid)
        if folded:
            out = out.contiguous(memory_format=torch.channels_last_3d)
    return out if folded else out.reshape((B, T) + tuple(out.shape[1:]))


def views_as_tensors(views: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rendered views (:func:`garnet_lib.render.render_views`: ``rgb (T, H, W, 3)`` in [0, 1],
    ``depth (T, H, W)``, ``mask (T, H, W)``) as one sequence ``rgb (1, T, 3, H, W)``,
    ``depth (1, T, 1, H, W)``, ``mask (1, T, 1, H, W)`` (float), the inputs of :func:`unproject_sequence`."""
    rgb = torch.as_tensor(np.asarray(views["rgb"])).permute(0, 3, 1, 2)[None]
    depth = torch.as_tensor(np.asarray(views["depth"]))[None, :, None]
    mask = torch.as_tensor(np.asarray(views["mask"])).float()[None, :, None]
    return rgb, depth, mask


def _noise_checked(noise, B, T):
    _check(noise, "noise", f"(B, T, 2) = ({B}, {T}, 2) degrees", 3, {0: B, 1: T, 2: 2})
    return noise


#: The kinds of egomotion noise of :func:`noise_angles` (the paper's Table 5).
NOISE_MODES = ("independent", "accumulating")


def check_noise(sigma_deg, mode) -> None:
    """Raise ``ValueError`` unless ``sigma_deg`` is a finite number >= 0 (degrees) and ``mode`` one
    of :data:`NOISE_MODES`."""
    if mode not in NOISE_MODES:
        raise ValueError(f"noise mode must be one of {', '.join(repr(m) for m in NOISE_MODES)}, got {mode!r}")
    if isinstance(sigma_deg, bool) or not isinstance(sigma_deg, (int, float, np.integer, np.floating)) \
            or not np.isfinite(sigma_deg) or sigma_deg < 0:
        raise ValueError(f"noise sigma_deg must be a finite number of degrees >= 0, got {sigma_deg!r}")


def noise_angles(rng, B: int, T: int, sigma_deg: float, mode: str = "independent") -> torch.Tensor:
    """``(B, T, 2)`` float32 egomotion perturbations in degrees (elevation, azimuth).

    The first view has zero noise (it defines the memory frame). ``independent``: each later view
    gets iid ``N(0, sigma_deg^2)`` per angle; ``accumulating``: a random walk, the cumulative sum
    of such steps (error that grows with the sequence, as integrated odometry: the error at view
    ``i`` is the error at view ``i - 1`` plus a fresh draw, so its variance is ``(i - 1) sigma^2``).
    Both modes scale the same standard-normal draws of ``rng``, so one seed gives paired noise
    across modes and sigmas; ``sigma_deg = 0`` gives exact zeros.

    ``rng`` is a ``numpy.random.Generator``, a ``torch.Generator`` or an int seed. Raises
    ``ValueError`` for a negative or non-finite ``sigma_deg``, an unknown ``mode`` or ``T < 1``.
    """
    check_noise(sigma_deg, mode)
    if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T < 1 or isinstance(B, bool) \
            or not isinstance(B, (int, np.integer)) or B < 0:
        raise ValueError(f"noise_angles needs integers B >= 0 and T >= 1, got B={B!r}, T={T!r}")
    if isinstance(rng, torch.Generator):
        steps = torch.randn(B, T - 1, 2, generator=rng, dtype=torch.float64).numpy()
    else:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        steps = gen.standard_normal((B, T - 1, 2))
    steps = steps * float(sigma_deg)
    if mode == "accumulating":
        steps = np.cumsum(steps, axis=1)
    out = np.concatenate([np.zeros((B, 1, 2)), steps], axis=1)
    return torch.as_tensor(out, dtype=torch.float32)
