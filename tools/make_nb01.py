from nbbuild import build

cells = [
("md", """
# 01 · Data: the synthetic scenes of the paper, rendered headless

The paper (Sec. 4) renders ShapeNet scenes of single objects and of two occluding objects on a table
from a **3 × 18 view sphere** (elevations 20°, 40°, 60°; azimuths 0°, 20°, …, 340°) and voxelizes
them for ground truth. ShapeNet cannot be downloaded here, so the workbook generates **procedural,
parametric** versions of the paper's seven categories (chair, car, airplane for single objects;
helmet, mug, bowl, camera for the two-object scenes) — or loads ShapeNetCore for users who have it
(`garnet_lib.shapes.load_shapenet`).

Rendering uses Open3D offscreen and headless: `open3d.t.geometry.RaycastingScene` casts one ray per
pixel on the CPU; we shade RGB from the hit normals (Lambert + ambient + cast shadows). Per view:
RGB, metric z-depth, foreground mask and instance ids; per scene: instance-labelled voxel ground
truth in the memory frame of every view (and in a world-aligned grid for the LSM baseline).
All conventions are stated once, in `garnet_lib/camera.py`.
"""),
("code", """
import os, platform
import numpy as np, torch, open3d, trimesh, matplotlib
import garnet_lib
from garnet_lib.config import get_profile, CATEGORIES, SINGLE_CATEGORIES, MULTI_CATEGORIES, ENVIRONMENTS
from garnet_lib.camera import ViewSphere
from garnet_lib import data, render, scenes, viz, voxels
from garnet_lib.utils import seed_everything
print("python", platform.python_version(), "| torch", torch.__version__, "| open3d", open3d.__version__,
      "| trimesh", trimesh.__version__, "| numpy", np.__version__)
"""),
("params", """
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
GALLERY_PER_CATEGORY = 6
VISIBILITY_SCENES = None  # scenes per environment for the visibility study (None: from the profile)
"""),
("code", """
profile = get_profile(PROFILE)
seed_everything(SEED)
cfg = profile.data
sphere = ViewSphere.from_config(cfg)
VISIBILITY_SCENES = VISIBILITY_SCENES or (3 if PROFILE == "smoke" else 24)
print(profile.name, "| images", cfg.image_size, "| grid", cfg.grid_size, "^3 | views", sphere.n_views,
      "| scenes train", cfg.n_train, "test", cfg.n_test)
"""),
("md", """
## The categories and their variation
Each category is a small parametric program: proportions vary, and parts come and go (chairs with
or without armrests, slatted or solid backs, four legs or a pedestal; airplanes with or without
engines, swept or straight wings, T-tails; hollow mugs and bowls whose inside matters). Every part
is a watertight mesh with its own color, so voxel inside-tests are exact.
"""),
("code", """
fig = viz.shape_gallery(CATEGORIES, GALLERY_PER_CATEGORY, SEED)
viz.save(fig, "01_gallery.png");
"""),
("md", """
## One two-object scene from all 54 views
Two objects of similar size, centroids 0.25–0.35 from the origin on a line through it, the pair
rotated uniformly in [−90°, 90°]. From azimuths along that line one object hides the other: this is
what later makes a second and third view worth having.
"""),
("code", """
scene = data.make_split_scene(cfg, "multi", "train", 0, SEED)
out = render.render_views(scene, sphere, cfg.image_size)
print("objects:", scene.categories, "| params:", {k: np.round(v, 3).tolist() for k, v in scene.params.items()})
fig = viz.contact_sheet(out["rgb"], sphere)
viz.save(fig, "01_contact_sheet.png");
"""),
("code", """
fig = viz.view_panels(out, view=sphere.view_index(0, 4))
viz.save(fig, "01_view_channels.png");
"""),
("md", """
## Ground truth voxels
Ground truth lives in the *memory frame* of a sequence's first view: a cube of side
`grid_extent` centered at the origin, axis-aligned with that camera (depth into the picture). Below,
the same scene voxelized in the frames of two different first views and in the world-aligned grid;
colors are instance ids.
"""),
("code", """
import matplotlib.pyplot as plt
occ = voxels.PartOccupancy(scene)
frames = [("first view = (20°, 0°)", sphere.rotation(0)), ("first view = (60°, 180°)", sphere.rotation(sphere.view_index(2, 9))),
          ("world-aligned", np.eye(3))]
fig = plt.figure(figsize=(12, 4))
for k, (title, R) in enumerate(frames):
    lab = voxels.voxelize(scene, R, cfg.grid_size, cfg.grid_extent, occupancy=occ)
    viz.voxel_image(lab, ax=fig.add_subplot(1, 3, k + 1, projection="3d"), title=f"{title}: {int((lab > 0).sum())} voxels")
viz.save(fig, "01_gt_voxels.png");
"""),
("md", """
## How much of each object does a view see?
A single view sees only part of each object's surface: its back is hidden by itself
(self-occlusion), and in two-object scenes part of the front is hidden by the other object. We
sample points on each object's outer surface and ray-cast from every camera. *Coverage after t
views* is the share of surface points seen by at least one of the first t views of random
adjacent-view walks — the information that a multi-view model can accumulate.
"""),
("code", """
vis = data.visibility_study(cfg, ENVIRONMENTS, VISIBILITY_SCENES, seed=SEED, walk_len=4)
for env, r in vis.items():
    print(f"{env:6s}: one view sees {100 * r['visible'].mean():.1f}% of an object's surface "
          f"({100 * r['visible_alone'].mean():.1f}% if it were alone); coverage after 1..4 views: "
          + " / ".join(f"{100 * c:.1f}%" for c in r['coverage']))
fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
for env, r in vis.items():
    axes[0].plot(range(1, 5), 100 * r["coverage"], marker="o", label=env)
hidden = 100 * (vis["multi"]["visible_alone"] - vis["multi"]["visible"])
print(f"two-object scenes: in {100 * (hidden > 20).mean():.1f}% of (object, view) pairs the other object hides "
      f"more than 20% of the surface; in its worst view an object has on average {hidden.max(1).mean():.0f}% "
      f"of its surface hidden by the other (at most {hidden.max():.0f}%)")
axes[0].set(xlabel="views along a random walk", ylabel="% of surface seen", title="surface coverage"); axes[0].legend()
axes[1].hist(hidden.ravel(), bins=25)
axes[1].set(xlabel="% of an object's surface hidden by the other object", ylabel="(object, view) pairs",
            title="two-object scenes: inter-object occlusion")
viz.save(fig, "01_visibility.png");
"""),
("md", """
## The data sets
Deterministic train and test splits per environment, generated once and cached (keyed by profile
and config hash, with a manifest and per-shard digests; a partial or corrupted cache is regenerated,
never silently used). Scene `i` of a split has its own seed, so splits are disjoint and the same
seed gives the same bytes.
"""),
("code", """
caches = {(env, split): data.get_split(profile, env, split, seed=SEED) for env in ENVIRONMENTS for split in data.SPLITS}
# generation workers: separate processes; the smoke profile's few scenes are made in the kernel itself
arrays = {key: c.load(workers=1 if PROFILE == "smoke" else 2) for key, c in caches.items()}
stats = data.category_table(arrays)
print(stats)
print("cache:", caches["single", "train"].path.parent.parent)
"""),
("code", """
fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
data.plot_category_counts(arrays, ax=axes[0])
occ_frac = {f"{e}/{s}": (a["labels"][:, 0] > 0).mean(axis=(1, 2, 3)) for (e, s), a in arrays.items()}
axes[1].boxplot(list(occ_frac.values()), tick_labels=list(occ_frac.keys()))
axes[1].set(ylabel="occupied fraction of the grid", title="ground-truth occupancy")
first = arrays["multi", "train"]["rgb"][: min(8, len(arrays["multi", "train"]["rgb"])), 0]
axes[2].imshow(np.concatenate(list(first), axis=1)); axes[2].axis("off"); axes[2].set_title("multi/train, view 0")
viz.save(fig, "01_dataset_stats.png");
"""),
]
build("notebooks/01_data_rendering.ipynb", cells)
