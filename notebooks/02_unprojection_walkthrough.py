# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     notebook_metadata_filter: kernelspec,jupytext
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: garnet (.venv)
#     language: python
#     name: garnet
# ---

# %% [markdown] tags=[]
# # 02 · Unprojection: from one RGB-D view to a 3D feature tensor (the paper's Figure 2)
#
# The geometry-aware RNN keeps its memory as a 3D feature tensor. Each new view is *unprojected*
# into that tensor (paper, Sec. 3.1, "Unprojection"): every voxel of the $S^3$ grid is projected
# into the current camera and filled with the bilinearly interpolated RGB, depth and mask found
# there. All voxels on one camera ray receive (nearly) the same values: the image is smeared along
# its rays. Two channels come from geometry: the **grid depth** (each voxel's own depth along the
# camera axis) and the **surface shell**, the thin layer of voxels just behind the observed depth
# (what the camera actually sees). The 7-channel tensor of view $t$ is then rotated into the frame
# of the first view ("Recurrent memory update"), so that the same physical point lands in the same
# voxel whatever the view, and fed to the 3D convolutional GRU.
#
# This notebook goes through it on a rendered scene: the channels, the ray-shaped smear, the shell,
# shells of several views accumulating in the first view's frame against the ground truth, and the
# two ways of warping (the paper's unproject-then-rotate vs a fused single sampling).
# Conventions (OpenCV camera frame, z-depth, grid layout) are those of `garnet_lib/camera.py`; the
# code is `garnet_lib/unproject.py`.

# %% tags=[]
import os
import platform

import matplotlib
import numpy as np
import torch

from garnet_lib import metrics, render, runcost, scenes, voxels, unproject as U, viz, viz_unproject as VU
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.config import get_profile
from garnet_lib.testing import time_call

print("python", platform.python_version(), "| torch", torch.__version__, "| numpy", np.__version__,
      "| matplotlib", matplotlib.__version__)

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
KIND = "multi"  # scene kind: "single" or "multi" (two objects, one may hide the other)
VIEWS = None  # view indices of the sequence; None: 6 views around the sphere (azimuth step 60 deg)

# %% tags=[]
cost = runcost.RunCost("02_unprojection_walkthrough", PROFILE)
profile = get_profile(PROFILE)
cfg = profile.data
torch.manual_seed(SEED)
sphere, grid = ViewSphere.from_config(cfg), Grid.from_config(cfg)  # the cameras and the memory grid
S, E, H = grid.size, grid.extent, cfg.image_size

scene = scenes.make_scene(KIND, np.random.default_rng(SEED), extent=E)
walk = np.array(VIEWS if VIEWS is not None else
                [sphere.view_index(t % sphere.n_elev, t * sphere.n_azim // 6) for t in range(6)])
out = render.render_views(scene, sphere, H, views=walk)
angles = sphere.all_angles()[walk]  # (T, 2) elevation, azimuth; view 0 is the reference
gt = voxels.voxelize(scene, sphere.rotation(int(walk[0])), S, E) > 0  # ground truth in view 0's frame
rgb, depth, mask = U.views_as_tensors(out)  # (1, T, 3|1|1, H, W)
ang = torch.tensor(angles, dtype=torch.float32)[None]
print(f"profile {profile.name}: {H}x{H} images, {S}^3 grid of side {E}, fov {sphere.fov_deg} deg, radius {sphere.radius}")
print("objects:", [o.category for o in scene.objects], "| walk (elev, azim):", [(int(e), int(a)) for e, a in angles])
print("GT occupied voxels:", int(gt.sum()))

# %% [markdown] tags=[]
# ## One view, unprojected in its own camera frame
# The first view of the sequence is the reference: its memory grid is axis-aligned with it, depth index
# $k$ running away from the camera. We look at one *horizontal* slice of the grid (fixed image row
# $y$, red line below): in it, rows are depths (camera at the bottom) and columns are $x$.

# %% tags=[]
cam0 = U.unproject_camera_frame(rgb[:, 0], depth[:, 0], mask[:, 0], sphere, grid)[0]  # (7, S, S, S)
j = VU.best_slice(gt)
row = int((j + 0.5) / S * H)  # the image row through the slice's center at the grid center depth
viz.save(VU.plot_inputs(rgb[0, 0], depth[0, 0], mask[0, 0], row=row,
                        title=f"view 0 (elev {angles[0, 0]:.0f}, azim {angles[0, 1]:.0f})"), "02_inputs.png")
viz.save(VU.plot_channel_slices(cam0, j, title=f"the 7 channels at horizontal slice y = {j} (camera below, depth upward)"),
         "02_channels.png")

# %% [markdown] tags=[]
# Channels, in order (`unproject.CHANNELS`): RGB minus 0.5 (so that zero, the value outside the
# view frustum, is neutral), depth $(d - \text{radius})\cdot m$ (zero on the background), mask $m$,
# surface shell, grid depth. Outside the frustum (the two dark wedges at the bottom corners) all
# channels are zero. Depth, mask and RGB are constant along each ray; the grid depth is the
# voxel's own depth and varies along it; the shell is where the two agree.
#
# The shell is soft by default, $\sigma((z - d)/\tau)\,\sigma((d + \text{th} - z)/\tau)\,m$
# with thickness th = 3/64 of the grid's side (0.047 world units: 1.5 voxels at this profile's 32³, the
# authors' 3 voxels at 64³; never under 1.5 voxels, so that the shell has no holes on coarse grids,
# `garnet_lib.unproject.default_thickness`) and $\tau$ = 0.1 voxel, so that it is differentiable in
# depth and mask (`soft=False` gives the binary version).

# %% [markdown] tags=[]
# ## The ray-shaped smear
# Below, the RGB channels of the slice for the reference view in its own frame, and for three other
# views at the same elevation (azimuths 40°, 80° and -40°) warped into the reference frame. Each
# view's colors are smeared along *its* rays, which fan out from its own camera (off the picture,
# in the direction of that camera); only near the surfaces do the views agree.

# %% tags=[]
fused = U.unproject_sequence(rgb, depth, mask, ang, sphere, grid, method="fused")[0]  # (T, 7, S, S, S)
e0, a0 = sphere.view_coords(int(walk[0]))
smear_views = [sphere.view_index(e0, a0 + d) for d in (0, 2, 4, -2)]
a2 = torch.tensor(sphere.all_angles()[smear_views], dtype=torch.float32)[None]
smear = U.unproject_sequence(*U.views_as_tensors(render.render_views(scene, sphere, H, views=smear_views)),
                             a2, sphere, grid)[0]
viz.save(VU.plot_rgb_smears(list(smear), j, [f"view ({e:.0f}, {a:.0f})" for e, a in a2[0].tolist()],
                            suptitle=f"RGB channels at slice y = {j}, all in the frame of view "
                                     f"({a2[0, 0, 0]:.0f}, {a2[0, 0, 1]:.0f})"), "02_rgb_smear.png")

# %% [markdown] tags=[]
# ## The surface shell
# The shell of the reference view against the ground truth voxels (grey): green shell voxels lie
# within one voxel of an occupied voxel, red ones do not. A single view only sees the front of the
# objects, and not what one object hides of the other.

# %% tags=[]
stats = metrics.shell_stats(fused[:, 5], gt)
viz.save(VU.plot_shells_3d([fused[0, 5]], gt, ["view 0 shell vs GT"], j=j), "02_shell.png")
print(f"view 0: {int((fused[0, 5] > 0.5).sum())} shell voxels, {100 * stats['on_gt'][0]:.1f}% of them occupied in the GT "
      f"({100 * stats['near_gt'][0]:.1f}% within one voxel); they cover {100 * stats['coverage'][0]:.1f}% of the GT voxels")

# %% [markdown] tags=[]
# ## Shells accumulating in the first view's frame
# Rotated by the relative egomotion into the first view's frame, the shells of successive views
# land on the same ground-truth voxels and together cover more of the objects (each view's shell
# is the layer just behind the surface it sees, so it lies inside the objects). This is what makes
# memory updates geometrically consistent; without egomotion (last panel: each view unprojected as
# if it were the reference camera) the shells do not line up and fall off the objects.
#
# A shell voxel lies just *behind* the surface its view sees, so it should be inside an object; the
# ones that are only next to the ground truth come from walls thinner than the 1.5-voxel shell (mugs
# and bowls are hollow) and from the ground truth's voxel-center inside test. On a solid analytic
# sphere 99% of shell voxels are inside it (`tests/test_unproject.py`).

# %% tags=[]
steps = sorted(set([1, 2, len(walk) // 2, len(walk)]))
wrong = U.unproject_sequence(rgb, depth, mask, ang[:, :1].expand_as(ang), sphere, grid)[0]  # no egomotion
ws = metrics.shell_stats(wrong[:, 5], gt)
viz.save(VU.plot_shells_3d([(fused[:n, 5] > 0.5).any(0) for n in steps] + [(wrong[:, 5] > 0.5).any(0)], gt,
                           [f"views 0..{n - 1}: {100 * stats['coverage'][n - 1]:.0f}% of GT" for n in steps]
                           + [f"no egomotion: {100 * ws['coverage'][-1]:.0f}% of GT"],
                           suptitle="union of surface shells in view 0's frame vs ground truth", j=j),
         "02_shell_accumulation.png")
print(VU.shell_table(stats, angles))
print(f"without egomotion, views 1..: shells occupied in GT {100 * np.nanmean(ws['on_gt'][1:]):.1f}% "
      f"({100 * np.nanmean(ws['near_gt'][1:]):.1f}%), GT covered {100 * ws['coverage'][-1]:.1f}%")

# %% [markdown] tags=[]
# ## Two-step vs fused warp
# The paper unprojects into the current camera's frame and then rotates the tensor into the
# reference frame (two interpolations: bilinear in the image, trilinear in the volume). Composing
# the rotation with the projection instead fills the reference grid with one bilinear sampling of
# the images. The two agree up to the second interpolation, which blurs the two-step tensor (soft
# silhouettes, a thicker but fainter shell); the fused one also skips the intermediate volume (the
# timings below compare the two).

# %% tags=[]
t = len(walk) - 1
two = U.unproject_sequence(rgb, depth, mask, ang, sphere, grid, method="two_step")[0]
viz.save(VU.plot_warp_comparison(fused[t], two[t], j, title=f"view {t} warped into view 0's frame, slice y = {j}"),
         "02_warp_comparison.png")
inside = fused[1:, 6] != 0
d = (fused[1:, :5] - two[1:, :5]).abs().permute(1, 0, 2, 3, 4)[:, inside].mean(1)
print("mean |fused - two-step| in the frustum, views 1..:", ", ".join(f"{c} {v:.4f}" for c, v in zip(U.CHANNELS, d.tolist())))
for method in ("fused", "two_step"):
    timing = time_call(lambda: U.unproject_sequence(rgb, depth, mask, ang, sphere, grid, method=method), repeats=3)
    print(f"{method}: {timing} for {len(walk)} views at {S}^3")
ts = metrics.shell_stats(two[:, 5], gt)
print(f"shell voxels occupied in the GT: two-step {100 * np.nanmean(ts['on_gt']):.1f}%, fused {100 * np.nanmean(stats['on_gt']):.1f}%; "
      f"GT covered by all shells: two-step {100 * ts['coverage'][-1]:.1f}%, fused {100 * stats['coverage'][-1]:.1f}%")

# %% [markdown] tags=[]
# `tests/test_unproject.py` checks all this quantitatively: a naive per-voxel loop gives the same
# tensor; on an analytic sphere the shells of all 54 views lie within 1.5 voxels of the surface and
# their union covers the visible surface; the fused warp is closer to the exact sphere than the
# two-step one; reading the volume back at each pixel's surface point reproduces the image; the
# soft shell passes `gradcheck`. `tests/benchmarks/bench_unproject.py` times both warps.

# %% tags=[]
cost.finish()
print(cost)
