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
# # 01 · Data: the synthetic scenes of the paper, rendered headless
#
# The paper (Sec. 4) renders ShapeNet scenes of single objects and of two occluding objects on a table
# from a **3 × 18 view sphere** (elevations 20°, 40°, 60°; azimuths 0°, 20°, …, 340°) and voxelizes
# them for ground truth. ShapeNet cannot be downloaded here, so the workbook generates **procedural,
# parametric** versions of the paper's seven categories (chair, car, airplane for single objects;
# helmet, mug, bowl, camera for the two-object scenes) — or loads ShapeNetCore for users who have it
# (`garnet_lib.shapes.load_shapenet`).
#
# Rendering uses Open3D offscreen and headless: `open3d.t.geometry.RaycastingScene` casts one ray per
# pixel on the CPU; we shade RGB from the hit normals (Lambert + ambient + cast shadows). Per view:
# RGB, metric z-depth, foreground mask and instance ids; per scene: instance-labelled voxel ground
# truth in the memory frame of every view (and in a world-aligned grid for the LSM baseline).
# All conventions are stated once, in `garnet_lib/camera.py`.

# %% tags=[]
import os
import platform

import numpy as np
import torch
import trimesh

from garnet_lib import data, render, runcost, voxels, viz
from garnet_lib.camera import ViewSphere
from garnet_lib.config import CATEGORIES, ENVIRONMENTS, budget, get_profile
from garnet_lib.utils import cache_root, import_open3d, seed_everything

open3d = import_open3d()  # quietly: no WebVisualizer banner in the notebook
print("python", platform.python_version(), "| torch", torch.__version__, "| open3d", open3d.__version__,
      "| trimesh", trimesh.__version__, "| numpy", np.__version__)

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
GALLERY_PER_CATEGORY = 6
VISIBILITY_SCENES = None  # scenes per environment for the visibility study (None: the profile's budget)
WORKERS = None  # data-generation processes (None: the profile's budget; 1 runs in the kernel)

# %% tags=[]
cost = runcost.RunCost("01_data_rendering", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
cfg = profile.data
sphere = ViewSphere.from_config(cfg)
n_visibility = VISIBILITY_SCENES or budget(profile.name).visibility_scenes
workers = WORKERS or budget(profile.name).data_workers
print(f"{profile.name}: images {cfg.image_size}^2, grid {cfg.grid_size}^3, {sphere.n_views} views, "
      f"scenes train {cfg.n_train}, test {cfg.n_test}; seed {SEED}")

# %% [markdown] tags=[]
# ## The categories and their variation
# Each category is a small parametric program: proportions vary, and parts come and go (chairs with
# or without armrests, slatted or solid backs, four legs or a pedestal; airplanes with or without
# engines, swept or straight wings, T-tails; hollow mugs and bowls whose inside matters). Every part
# is a watertight mesh with its own color, so voxel inside-tests are exact.

# %% tags=[]
images, titles = render.shape_gallery(CATEGORIES, GALLERY_PER_CATEGORY, SEED)
viz.save(viz.shape_gallery(images, titles, GALLERY_PER_CATEGORY), "01_gallery.png")

# %% [markdown] tags=[]
# ## One two-object scene from all 54 views
# Two objects of similar size, centroids 0.25–0.35 from the origin on a line through it, the pair
# rotated uniformly in [−90°, 90°]. From azimuths along that line one object hides the other: this is
# what later makes a second and third view worth having.

# %% tags=[]
scene = data.make_split_scene(cfg, "multi", "train", 0, SEED)
out = render.render_views(scene, sphere, cfg.image_size)
print("objects:", scene.categories, "| params:", {k: np.round(v, 3).tolist() for k, v in scene.params.items()})
viz.save(viz.contact_sheet(out["rgb"], sphere), "01_contact_sheet.png")

# %% tags=[]
viz.save(viz.view_panels(out, view=sphere.view_index(0, 4)), "01_view_channels.png")

# %% [markdown] tags=[]
# ## Ground truth voxels
# Ground truth lives in the *memory frame* of a sequence's first view: a cube of side
# `grid_extent` centered at the origin, axis-aligned with that camera (depth into the picture). Below,
# the same scene voxelized in the frames of two different first views and in the world-aligned grid;
# colors are instance ids.

# %% tags=[]
frames = {"first view = (20°, 0°)": sphere.rotation(0),
          "first view = (60°, 180°)": sphere.rotation(sphere.view_index(2, 9)),
          "world-aligned": np.eye(3)}
viz.save(viz.ground_truth_frames(voxels.voxelize_frames(scene, frames, cfg.grid_size, cfg.grid_extent)), "01_gt_voxels.png")

# %% [markdown] tags=[]
# ## How much of each object does a view see?
# A single view sees only part of each object's surface: its back is hidden by itself
# (self-occlusion), and in two-object scenes part of the front is hidden by the other object. We
# sample points on each object's outer surface and ray-cast from every camera. *Coverage after t
# views* is the share of surface points seen by at least one of the first t views of random
# adjacent-view walks — the information that a multi-view model can accumulate.

# %% tags=[]
vis = data.visibility_study(cfg, ENVIRONMENTS, n_visibility, seed=SEED, walk_len=4)
summary = data.visibility_summary(vis)
for env, r in summary.items():
    print(f"{env:6s}: one view sees {r['visible']:.1f}% of an object's surface ({r['visible_alone']:.1f}% if it "
          f"were alone); coverage after 1..4 views: " + " / ".join(f"{c:.1f}%" for c in r["coverage"]))
m = summary["multi"]
print(f"two-object scenes: in {m['occluded_over_20']:.1f}% of (object, view) pairs the other object hides more than "
      f"20% of the surface; in its worst view an object has on average {m['worst_view_hidden_mean']:.0f}% of its "
      f"surface hidden by the other (at most {m['worst_view_hidden_max']:.0f}%)")
viz.save(viz.visibility_figure(vis), "01_visibility.png")

# %% [markdown] tags=[]
# ## The data sets
# Deterministic train, test and val splits per environment (val: held-out scenes that decide when a
# baseline of notebook 03 stops training; never trained or tested on), generated once and cached (keyed by profile,
# config hash and the generator version `garnet_lib.data.GENERATOR_VERSION`, with a manifest and
# per-shard digests; a partial or corrupted cache is regenerated, never silently used). Scene `i` of
# a split has its own seed, so splits are disjoint and the same seed gives the same bytes.

# %% tags=[]
caches = {(env, split): data.get_split(profile, env, split, seed=SEED) for env in ENVIRONMENTS for split in data.SPLITS}
generated = [key for key, c in caches.items() if not c.is_valid()]  # generated by this run (the rest reused)
summaries = {key: data.split_summary(c.load(workers=workers)) for key, c in caches.items()}  # one split in memory at a time
print(data.category_table(summaries))
print("cache folder (under the cache root):", caches["single", "train"].path.parent.parent.relative_to(cache_root()))

# %% tags=[]
viz.save(viz.dataset_figure(summaries), "01_dataset_stats.png")

# %% tags=[]
cost.finish(details=f"{len(generated)} of {len(caches)} splits generated", caches=runcost.cache_state(len(generated), len(caches)))
print(cost)
