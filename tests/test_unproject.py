"""Tests of garnet_lib.unproject: a naive per-voxel reference, an analytic sphere, a rendered scene.

Measured numbers are printed (run with ``-s`` to see them).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from garnet_lib.camera import Grid, ViewSphere, relative_rotation_torch, rotation_world_to_camera, voxel_centers
from garnet_lib.testing import (
    project_volume_to_image,
    SPHERE_CENTER,
    SPHERE_RADIUS,
    analytic_sphere_views,
    exact_sphere_reference_channels,
    naive_unproject,
)
from garnet_lib.unproject import (
    CHANNELS,
    noise_angles,
    rotate_to_reference,
    unproject_camera_frame,
    unproject_sequence,
    unproject_to_reference,
)

FOV, RADIUS, EXTENT = 30.0, 2.0, 1.0
SPH = ViewSphere(radius=RADIUS, fov_deg=FOV)  # the cameras
SPHERE_C, SPHERE_R = np.array(SPHERE_CENTER), SPHERE_RADIUS  # off-center, so rotations matter


def _random_inputs(B, H, seed):
    g = np.random.default_rng(seed)
    rgb = g.uniform(0, 1, (B, 3, H, H))
    depth = RADIUS + g.uniform(-0.45, 0.45, (B, 1, H, H))
    mask = (g.uniform(0, 1, (B, 1, H, H)) > 0.3).astype(np.float64)
    depth = depth * mask
    return [torch.tensor(a, dtype=torch.float32) for a in (rgb, depth, mask)]


def test_naive_reference_matches_camera_frame_and_fused():
    B, H, S = 3, 16, 8
    rgb, depth, mask = _random_inputs(B, H, 0)
    g = np.random.default_rng(1)
    ref = np.stack([g.uniform(10, 70, B), g.uniform(0, 360, B)], 1)
    cur = np.stack([g.uniform(10, 70, B), g.uniform(0, 360, B)], 1)
    cam_h = unproject_camera_frame(rgb, depth, mask, SPH, Grid(S, EXTENT), soft=False).double().numpy()
    cam_s = unproject_camera_frame(rgb, depth, mask, SPH, Grid(S, EXTENT)).double().numpy()
    ta, tc = torch.tensor(ref, dtype=torch.float32), torch.tensor(cur, dtype=torch.float32)
    fus_h = unproject_to_reference(rgb, depth, mask, ta, tc, SPH, Grid(S, EXTENT), soft=False).double().numpy()
    fus_s = unproject_to_reference(rgb, depth, mask, ta, tc, SPH, Grid(S, EXTENT)).double().numpy()
    n_in, n_shell = 0, 0
    for b in range(B):
        args = (rgb[b].numpy(), depth[b].numpy(), mask[b].numpy())
        naive, soft = naive_unproject(*args, np.eye(3), FOV, RADIUS, S, EXTENT)
        np.testing.assert_allclose(cam_h[b], naive, atol=1e-5, err_msg="camera frame vs naive")
        np.testing.assert_allclose(cam_s[b, 5], soft, atol=1e-4, err_msg="camera frame soft shell vs naive")
        R = rotation_world_to_camera(*cur[b]) @ rotation_world_to_camera(*ref[b]).T
        naive, soft = naive_unproject(*args, R, FOV, RADIUS, S, EXTENT)
        np.testing.assert_allclose(fus_h[b], naive, atol=1e-5, err_msg="fused vs naive")
        np.testing.assert_allclose(fus_s[b, 5], soft, atol=1e-4, err_msg="fused soft shell vs naive")
        n_in += int((naive[6] != 0).sum() + (naive[4] != 0).sum() > 0)
        n_shell += int(naive[5].sum())
    # the comparison is not vacuous: the fused grids see the images and contain shell voxels
    assert n_in == B and n_shell > 0
    assert (np.abs(fus_h[:, :3]) > 0).mean() > 0.2


def test_sequence_matches_single_view_functions():
    B, T, H, S = 2, 3, 16, 8
    rgb, depth, mask = _random_inputs(B * T, H, 2)
    g = np.random.default_rng(3)
    ang = torch.tensor(np.stack([g.uniform(10, 70, (B, T)), g.uniform(0, 360, (B, T))], -1), dtype=torch.float32)
    seq = lambda x: x.reshape(B, T, *x.shape[1:])  # noqa: E731
    fused = unproject_sequence(seq(rgb), seq(depth), seq(mask), ang, SPH, Grid(S, EXTENT), method="fused")
    two = unproject_sequence(seq(rgb), seq(depth), seq(mask), ang, SPH, Grid(S, EXTENT), method="two_step")
    assert fused.shape == (B, T, len(CHANNELS), S, S, S)
    for b in range(B):
        for t in range(T):
            n = b * T + t
            one = unproject_to_reference(rgb[n:n + 1], depth[n:n + 1], mask[n:n + 1], ang[b, :1], ang[b, t:t + 1],
                                         SPH, Grid(S, EXTENT))
            # the batched path rounds sampling coordinates differently from one view alone on some CPU
            # kernels (AVX2: up to 6.3e-6 measured, AVX-512: within 1e-6): a float32 coordinate's last
            # bit times the image's gradient, far below one colour level (1/255)
            torch.testing.assert_close(fused[b, t], one[0], atol=2e-5, rtol=0)
    # the first view is the reference: fused == two-step == camera frame there
    cam0 = unproject_camera_frame(seq(rgb)[:, 0], seq(depth)[:, 0], seq(mask)[:, 0], SPH, Grid(S, EXTENT))
    torch.testing.assert_close(fused[:, 0], cam0, atol=1e-5, rtol=0)
    torch.testing.assert_close(two[:, 0], cam0, atol=1e-5, rtol=0)
    # noise shifts later views only when it is nonzero
    z = torch.zeros(B, T, 2)
    torch.testing.assert_close(unproject_sequence(seq(rgb), seq(depth), seq(mask), ang, SPH, Grid(S, EXTENT),
                                                  noise=z), fused)


def test_rotate_to_reference_conventions():
    S = 6
    vol = torch.rand(2, 3, S, S, S)
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(rotate_to_reference(vol, eye, Grid(S, EXTENT)), vol, atol=1e-5, rtol=0)
    # 90 degrees about the optical axis: (x, y) -> (-y, x); out[j, i] = vol[i', j'] with i' = S-1-j, j' = i
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    out = rotate_to_reference(vol, Rz, Grid(S, EXTENT))
    expected = vol.flip(-1).transpose(-1, -2)  # expected[j, i] = vol[i, S-1-j]
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------
# analytic sphere
# ---------------------------------------------------------------------------------------------

def _sphere_sequence(angles, image_size):
    v = analytic_sphere_views(angles, image_size, SPH, SPHERE_C, SPHERE_R)
    return [torch.from_numpy(v[k])[None] for k in ("rgb", "depth", "mask")]


def test_fused_vs_two_step_against_exact_sphere():
    sph = ViewSphere(radius=RADIUS, fov_deg=FOV)
    views = [0, 1, 2, 5, 9, 18, 20, 25, 36, 40, 45, 53]
    angles = sph.all_angles()[views]
    S, img = 32, 64
    rgb, depth, mask = _sphere_sequence(angles, img)
    ang = torch.tensor(angles, dtype=torch.float32)[None]
    fused = unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), method="fused")[0].numpy()
    two = unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), method="two_step")[0].numpy()
    exact, inside = exact_sphere_reference_channels(angles, S, SPH, EXTENT)
    sel = np.broadcast_to(inside[:, None], exact.shape[:1] + (5,) + exact.shape[2:])
    smooth = [0, 1, 2, 3, 4]  # r, g, b, depth, mask
    diff = np.abs(fused[:, smooth] - two[:, smooth])[sel].mean()
    err_f = np.abs(fused[:, :5] - exact)[sel].mean()
    err_t = np.abs(two[:, :5] - exact)[sel].mean()
    surf = np.broadcast_to((inside & (exact[:, 4] > 0))[:, None], sel.shape)[:, :3]
    rgb_f = np.abs(fused[:, :3] - exact[:, :3])[surf].mean()
    rgb_t = np.abs(two[:, :3] - exact[:, :3])[surf].mean()
    print(f"\nfused vs two-step, smooth channels in frustum: mean |diff| = {diff:.4f}")
    print(f"error vs exact sphere (5 smooth channels, in frustum): fused {err_f:.4f}, two-step {err_t:.4f}")
    print(f"RGB error on the sphere's rays: fused {rgb_f:.4f}, two-step {rgb_t:.4f}")
    assert diff < 0.08 and diff < 1.5 * err_t  # they agree up to the two-step's own error
    assert err_f < 0.8 * err_t
    assert rgb_f < rgb_t


def _surface_distance_voxels(S, angles0):
    """Signed distance (in voxels) of each reference voxel center to the sphere, and the unit normals."""
    p = voxel_centers(S, EXTENT)
    c_ref = rotation_world_to_camera(*angles0) @ SPHERE_C
    rel = p - c_ref
    n = np.linalg.norm(rel, axis=-1)
    return (n - SPHERE_R) / (EXTENT / S), rel / n[..., None], c_ref + SPHERE_R * rel / n[..., None]


def _dilate(x: np.ndarray, r: int = 1) -> np.ndarray:
    t = torch.from_numpy(x.astype(np.float32))[None, None]
    return F.max_pool3d(t, 2 * r + 1, stride=1, padding=r)[0, 0].numpy() > 0.5


def test_sphere_shells_lie_on_surface_and_cover_it():
    sph = ViewSphere(radius=RADIUS, fov_deg=FOV)
    angles = sph.all_angles()  # all 54 views, reference = view 0
    S, img = 32, 64
    rgb, depth, mask = _sphere_sequence(angles, img)
    ang = torch.tensor(angles, dtype=torch.float32)[None]
    dist, normal, q = _surface_distance_voxels(S, angles[0])
    R0 = rotation_world_to_camera(*angles[0])
    visible = np.zeros(dist.shape, bool)  # the radial surface point faces some camera
    for e, a in angles:
        C_ref = -(rotation_world_to_camera(e, a) @ R0.T).T @ np.array([0, 0, RADIUS])
        visible |= np.sum(normal * (C_ref - q), -1) > 0
    surface = np.abs(dist) < 0.5
    inner = (dist < 0) & (dist >= -1)  # the inner layer, what shells (behind the depth) can reach
    for method in ("fused", "two_step"):
        vol = unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), method=method)[0]
        shells = vol[:, 5].numpy() > 0.5
        frac = np.array([np.mean(np.abs(dist[s]) < 1.5) for s in shells])
        union = shells.any(0)
        cov = (_dilate(union) & surface & visible).sum() / (surface & visible).sum()
        cov_inner = (union & inner & visible).sum() / (inner & visible).sum()
        print(f"\n{method}: shell voxels within 1.5 voxel of the sphere: min over 54 views {frac.min():.3f}, "
              f"mean {frac.mean():.3f} ({shells.sum((1, 2, 3)).mean():.0f} shell voxels per view)")
        print(f"{method}: visible surface voxels (|d| < .5 vox): {(surface & visible).sum()} of {surface.sum()}; "
              f"covered by the union of shells dilated by 1 voxel: {cov:.3f}; inner layer covered "
              f"without dilation: {cov_inner:.3f}")
        assert frac.min() > 0.9
        assert cov > 0.8
        assert cov_inner > 0.8
    # the test can fail: a wrong egomotion (identity) puts the shells off the sphere
    wrong = unproject_sequence(rgb, depth, mask, ang[:, :1].expand_as(ang), SPH, Grid(S, EXTENT))[0]
    frac_wrong = np.mean([np.mean(np.abs(dist[s]) < 1.5) for s in (wrong[:, 5].numpy() > 0.5)[1:]])
    print(f"with identity egomotion instead: mean fraction {frac_wrong:.3f}")
    assert frac_wrong < 0.6


def test_unproject_then_project_back_reproduces_the_image():
    sph = ViewSphere(radius=RADIUS, fov_deg=FOV)
    views = [0, 3, 7, 22, 30, 41, 50]
    angles = sph.all_angles()[views]
    S, img = 32, 64
    rgb, depth, mask = _sphere_sequence(angles, img)
    ang = torch.tensor(angles, dtype=torch.float32)[None]
    T = len(views)
    ref = ang[0, :1].expand(T, 2)
    m = mask[0, :, 0] > 0
    interior = -F.max_pool2d(-mask[0], 5, stride=1, padding=2)[:, 0] > 0.5  # 2 px from the silhouette

    def errors(vol):
        back = project_volume_to_image(vol, depth[0], ref, ang[0], SPH, Grid(S, EXTENT))
        e = (back[:, :3] + 0.5 - rgb[0]).abs().mean(1)  # (T, H, W)
        return e[m].mean().item(), e[interior].mean().item(), e[1:][interior[1:]].mean().item()

    errs = {method: errors(unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), method=method)[0])
            for method in ("fused", "two_step")}
    noise = noise_angles(np.random.default_rng(0), 1, T, 5.0)
    noisy = errors(unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), noise=noise)[0])
    spread = (rgb[0] - 0.5).abs().permute(0, 2, 3, 1)[m].mean().item()
    print("\nread-back mean |RGB error| (whole mask / 2 px inside the silhouette): "
          + ", ".join(f"{k} {v[0]:.4f} / {v[1]:.4f}" for k, v in errs.items())
          + f"; fused with 5 deg pose noise (views 1..): {noisy[2]:.4f} vs {errs['fused'][2]:.4f} exact"
          + f" (mean |rgb - 0.5| = {spread:.3f})")
    assert errs["fused"][1] < 0.005 and errs["two_step"][1] < 0.01  # smooth interior: interpolation only
    assert errs["fused"][0] < 0.04 and errs["two_step"][0] < 0.05  # silhouettes blend in the background
    assert noisy[2] > 3 * errs["fused"][2]


def test_gradcheck_depth_and_mask():
    g = torch.Generator().manual_seed(0)
    B, H, S = 1, 6, 4
    rgb = torch.rand(B, 3, H, H, generator=g, dtype=torch.float64)
    depth = (RADIUS + 0.8 * torch.rand(B, 1, H, H, generator=g, dtype=torch.float64) - 0.4).requires_grad_()
    mask = (0.2 + 0.7 * torch.rand(B, 1, H, H, generator=g, dtype=torch.float64)).requires_grad_()
    ref, cur = torch.tensor([[30.0, 10.0]]), torch.tensor([[45.0, 40.0]])
    # a sharpness of half a voxel keeps finite differences meaningful on a 4^3 grid
    cam = lambda d, m: unproject_camera_frame(rgb, d, m, SPH, Grid(S, EXTENT), sharpness=0.5)  # noqa: E731
    fus = lambda d, m: unproject_to_reference(rgb, d, m, ref, cur, SPH, Grid(S, EXTENT), sharpness=0.5)  # noqa: E731
    assert torch.autograd.gradcheck(cam, (depth, mask), eps=1e-6, atol=1e-5)
    assert torch.autograd.gradcheck(fus, (depth, mask), eps=1e-6, atol=1e-5)
    # the shell really depends on depth (not only through the depth channel)
    gd, = torch.autograd.grad(cam(depth, mask)[:, 5].sum(), depth)
    assert gd.abs().sum() > 0


def test_bad_shapes_raise_clear_errors():
    B, T, H, S = 2, 3, 8, 4
    rgb, depth, mask = torch.rand(B, T, 3, H, H), torch.rand(B, T, 1, H, H), torch.rand(B, T, 1, H, H)
    ang = torch.zeros(B, T, 2)
    with pytest.raises(ValueError, match=r"rgb must be \(B, T, 3, H, W\), got \(2, 3, 4, 8, 8\)"):
        unproject_sequence(torch.rand(B, T, 4, H, H), depth, mask, ang, SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"depth must be \(B, T, 1, H, W\)"):
        unproject_sequence(rgb, depth[:, :, :, :4], mask, ang, SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"mask must be \(B, T, 1, H, W\)"):
        unproject_sequence(rgb, depth, mask[:1], ang, SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"angles must be \(B, T, 2\)"):
        unproject_sequence(rgb, depth, mask, ang[..., :1], SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"noise must be \(B, T, 2\)"):
        unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), noise=torch.zeros(B, 2))
    with pytest.raises(ValueError, match=r"method must be one of"):
        unproject_sequence(rgb, depth, mask, ang, SPH, Grid(S, EXTENT), method="three_step")
    with pytest.raises(ValueError, match=r"rgb must be \(B, 3, H, W\)"):
        unproject_camera_frame(rgb, depth, mask, SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"cur_angles must be \(B, 2\)"):
        unproject_to_reference(rgb[:, 0], depth[:, 0], mask[:, 0], ang[:, 0], ang, SPH, Grid(S, EXTENT))
    with pytest.raises(ValueError, match=r"R_rel must be \(B, 3, 3\)"):
        rotate_to_reference(torch.rand(B, 7, S, S, S), torch.eye(3), Grid(S, EXTENT))


def test_noise_angles():
    n = noise_angles(np.random.default_rng(0), 500, 5, 2.0, "independent")
    a = noise_angles(np.random.default_rng(0), 500, 5, 2.0, "accumulating")
    assert n.shape == (500, 5, 2) and n.dtype == torch.float32
    assert torch.all(n[:, 0] == 0) and torch.all(a[:, 0] == 0)
    torch.testing.assert_close(a, torch.cumsum(n, dim=1), atol=1e-5, rtol=0)
    assert abs(n[:, 1:].std().item() - 2.0) < 0.1
    assert abs(a[:, 4].std().item() - 4.0) < 0.3  # sqrt(4) * sigma after 4 steps
    t = noise_angles(torch.Generator().manual_seed(0), 2, 3, 1.0)
    assert t.shape == (2, 3, 2)
    with pytest.raises(ValueError, match="mode"):
        noise_angles(0, 1, 2, 1.0, "drift")


# ---------------------------------------------------------------------------------------------
# a rendered scene against its voxelized ground truth
# ---------------------------------------------------------------------------------------------

def _visible_voxels(occ: np.ndarray, angles: np.ndarray, n_rays: int, radius: float, fov: float) -> np.ndarray:
    """Ground-truth voxels seen from ``angles`` (reference = angles[0]): the first occupied voxel
    along each of ``n_rays^2`` pixel rays per view, marched in steps of half a voxel."""
    S = occ.shape[0]
    occ_t = torch.from_numpy(occ)
    f = (n_rays / 2) / math.tan(math.radians(fov) / 2)
    c = (torch.arange(n_rays, dtype=torch.float64) + 0.5 - n_rays / 2) / f
    v, u = torch.meshgrid(c, c, indexing="ij")
    d = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    ang = torch.tensor(angles, dtype=torch.float32)
    R = relative_rotation_torch(ang[:1].expand_as(ang), ang).double()
    s = torch.arange(radius - 0.9 * EXTENT, radius + 0.9 * EXTENT, EXTENT / S / 2, dtype=torch.float64)
    X = d[:, None, :] * s[None, :, None] - torch.tensor([0.0, 0.0, radius], dtype=torch.float64)
    vis = torch.zeros_like(occ_t)
    for Rv in R:
        idx = torch.floor((X @ Rv + EXTENT / 2) / (EXTENT / S)).long()  # row vectors: R^T (X - t)
        ins = ((idx >= 0) & (idx < S)).all(-1)
        idx = idx.clamp(0, S - 1)
        o = occ_t[idx[..., 2], idx[..., 1], idx[..., 0]] & ins
        hit = o.any(1)
        k = idx[hit, o[hit].float().argmax(1)]
        vis[k[:, 2], k[:, 1], k[:, 0]] = True
    return vis.numpy()


@pytest.mark.parametrize("kind", ["single", "multi"])
def test_rendered_scene_shells_land_on_ground_truth(kind):
    from garnet_lib.render import render_views
    from garnet_lib.scenes import make_scene
    from garnet_lib.voxels import voxelize

    sph = ViewSphere(radius=RADIUS, fov_deg=FOV)
    S, img = 32, 64
    scene = make_scene(kind, np.random.default_rng(0), extent=EXTENT)
    out = render_views(scene, sph, img)
    angles = sph.all_angles()
    rgb = torch.from_numpy(out["rgb"]).permute(0, 3, 1, 2)[None]
    depth = torch.from_numpy(out["depth"])[None, :, None]
    mask = torch.from_numpy(out["mask"]).float()[None, :, None]
    vol = unproject_sequence(rgb, depth, mask, torch.tensor(angles, dtype=torch.float32)[None], SPH, Grid(S, EXTENT))[0]
    occ = voxelize(scene, sph.rotation(0), S, EXTENT) > 0
    shells = vol[:, 5].numpy() > 0.5
    near = _dilate(occ)
    frac = np.array([near[s].mean() for s in shells])
    union = shells.any(0)
    visible = _visible_voxels(occ, angles, img, RADIUS, FOV)
    cov = (union & visible).sum() / visible.sum()
    cov_d = (_dilate(union) & visible).sum() / visible.sum()
    print(f"\n{kind} ({', '.join(o.category for o in scene.objects)}): {occ.sum()} occupied voxels, "
          f"{visible.sum()} visible from the 54 views; shell voxels on the GT dilated by 1 voxel: min over "
          f"views {frac.min():.3f}, mean {frac.mean():.3f}; visible GT covered by the union of shells: "
          f"{cov:.3f} ({cov_d:.3f} with the union dilated by 1 voxel)")
    assert shells.sum((1, 2, 3)).min() > 0
    assert frac.min() > 0.9 and frac.mean() > 0.95
    assert cov > 0.8 and cov_d > 0.9


@pytest.mark.parametrize("method", ["fused", "two_step"])
def test_folded_output_is_the_sequence_output_time_major(method):
    """``folded=True``: the same values as the ``(B, T, ...)`` output, rows ``t*B + b``, laid out
    channels_last_3d (what GRNN reads without a copy); with egomotion noise too."""
    B, T, H, S = 2, 3, 16, 8
    rgb, depth, mask = (t.reshape((B, T) + t.shape[1:]) for t in _random_inputs(B * T, H, 3))
    g = np.random.default_rng(4)
    angles = torch.tensor(np.stack([g.uniform(10, 70, (B, T)), g.uniform(0, 360, (B, T))], -1), dtype=torch.float32)
    noise = noise_angles(5, B, T, 2.0)
    grid = Grid(S, EXTENT)
    for nz in (None, noise):
        seq = unproject_sequence(rgb, depth, mask, angles, SPH, grid, method=method, noise=nz)
        folded = unproject_sequence(rgb, depth, mask, angles, SPH, grid, method=method, noise=nz, folded=True)
        assert folded.shape == (T * B, len(CHANNELS), S, S, S)
        assert folded.is_contiguous(memory_format=torch.channels_last_3d)
        assert torch.equal(folded.reshape((T, B) + folded.shape[1:]).transpose(0, 1), seq)


def test_shell_sigmoid_clamp_changes_nothing():
    """The shell clamps its sigmoids' arguments at ``_SIGMOID_SATURATED``: float32 sigmoid is
    exactly 1 there and beyond (so the same values) and its gradient exactly 0 (the same gradients)."""
    from garnet_lib.unproject import _SIGMOID_SATURATED

    t = torch.cat([torch.linspace(17.0, 200.0, 100001), torch.tensor([_SIGMOID_SATURATED, 1e4, 3e38])])
    t.requires_grad_(True)
    y = torch.sigmoid(t)
    assert (y == 1.0).all()
    (g,) = torch.autograd.grad(y.sum(), t)
    assert (g == 0).all()
