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
# # 07 · Cluttered room sub-scenes: the stand-in for SUNCG (Table 2)
#
# The paper's Table 2 reconstructs sub-scenes sampled from SUNCG houses around an object of interest:
# the 1D-LSTM reaches 0.12 → 0.18 IoU over views 1-4, the geometry-aware model 0.24 → 0.32.
# **SUNCG has been withdrawn and cannot be had.** This notebook builds a procedural stand-in instead,
# the environment `rooms` (`garnet_lib/rooms.py`, whose docstring states every rule once), and runs
# the same experiment on it. Its numbers are *not* SUNCG numbers: they sit beside the paper's only to
# compare how the two methods behave in clutter.
#
# A sub-scene is the memory grid's cube around an object of interest inside a room:
# - the **object of interest**, any of the workbook's seven categories, near the cube's center,
#   standing on the floor;
# - **clutter**: tables (some with a small object on top), shelves, boxes and other objects at several
#   scales, many cut by the cube's faces, some standing between the object and some of the views;
# - a **floor** and none, one, or two **walls** meeting in a corner, where the cube reaches them.
#
# **Ground truth** is every voxel of the cube whose center lies inside the object of interest or a piece
# of clutter, in the first view's frame. The floor and walls are *not* ground truth. That is the rule of
# the table in the other environments: they are rendered, with instance 0, so the mask channel marks them
# as background. The rule is the same for training and test.
#
# **Seen from outside.** The 54 cameras of the view sphere stand 2 grid sides from the object, outside the
# walls for some views. Walls are therefore one-sided: a camera sees a wall's inner face and sees through
# its back, as in a cutaway drawing.
#
# **Surfaces outside the grid.** The rays cross the cube's faces, so the images show the floor, the walls
# and clutter beyond the grid, as a real camera in a room would. The unprojection needs nothing special
# for this. It fills each voxel from the pixel it projects to, whatever that pixel shows. A surface
# beyond the grid then only tells the voxels in front of it, through the depth channel, that they are
# empty. Its own voxels are not in the grid and are never predicted. The floor and walls are background
# in the mask channel, like the table. What the model must learn is the cut: clutter partly inside the
# cube is ground truth only up to the cube's face.

# %% tags=[]
import os
import platform

import numpy as np
import torch
from IPython.display import Markdown, display

from garnet_lib import claims, data, experiments, metrics, rooms, runcost, tables, viz
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.config import ROOMS, get_profile, room_config
from garnet_lib.evaluation import reference_frame_probs
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
ITERATIONS = None  # fine-tuning iterations of ours on the rooms (None: 2/5 of the profile's train.iterations)
LSTM_ITERATIONS = None  # of the 1D-LSTM (None: 4x ours', about the same wall-clock time)
EVAL_WALKS = 2  # random test sequences per test room
OCCLUSION_ROOMS = 24  # training rooms of the occlusion study
FIGURE_ITEMS = [0, 1]  # test sequences drawn in the reconstruction figure

# %% tags=[]
cost = runcost.RunCost("07_room_scenes", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
rcfg = room_config(profile.name)
sphere, grid = ViewSphere.from_config(profile.data), Grid.from_config(profile.data)
THRESHOLD = profile.train.iou_threshold
print(f"{profile.name}: grid {grid.size}^3, images {profile.data.image_size}^2; rooms: {rcfg.n_train} train, "
      f"{rcfg.n_test} test, {rcfg.n_val} val")
print(rcfg)

# %% [markdown] tags=[]
# ## The rooms
# Scenes are generated like the other environments': scene `i` of a split from its own seed, rendered
# by the same ray caster from the same 3 × 18 view sphere, voxelized by the same inside test, and cached
# with a manifest and digests. The rooms' folder is named by the hash of their config and of
# `data.ROOMS_GENERATOR_VERSION`, so a change to the rooms regenerates only the rooms. A few training
# rooms from their first view:

# %% tags=[]
caches = {split: data.get_split(profile, ROOMS, split, seed=SEED) for split in ("train", "test")}
generated = [split for split, c in caches.items() if not c.is_valid()]  # generated by this run (the rest reused)
train_arrays = caches["train"].load()
n_show = min(12, len(train_arrays["rgb"]))
viz.save(viz.image_grid(train_arrays["rgb"][:n_show, 0], titles=[f"room {i}" for i in range(n_show)], ncols=6,
                        size=1.7), "07_rooms.png", dpi=90)

# %% tags=[]
viz.save(viz.contact_sheet(train_arrays["rgb"][0], sphere), "07_contact_sheet.png", dpi=70)

# %% [markdown] tags=[]
# Above: all 54 views of room 0 (rows: elevations 20°, 40°, 60°; columns: azimuths 0°-340°). Where a
# wall stands between a camera and the object, the camera sees through its back.
#
# What fills the cube, per room (share of occupied voxels in the first view's frame, and how many pieces
# of clutter were placed):

# %% tags=[]
occupied = (train_arrays["labels"][:, 0] > 0).mean(axis=(1, 2, 3))
pieces = np.array([len(np.unique(lab)) - 1 for lab in train_arrays["labels"][:, 0]])  # instances in the cube
interest = (train_arrays["labels"][:, 0] == 1).mean(axis=(1, 2, 3))
print(f"occupied voxels: {100 * occupied.mean():.1f}% of the cube on average (object of interest "
      f"{100 * interest.mean():.1f}%), range {100 * occupied.min():.1f}-{100 * occupied.max():.1f}%")
print(f"instances with voxels in the cube (the object and the clutter inside the grid): mean {pieces.mean():.1f}, "
      f"range {pieces.min()}-{pieces.max()}")
del train_arrays  # the training loop reads the cache itself

# %% [markdown] tags=[]
# ## Does the clutter occlude?
# For some training rooms, points are sampled on the object of interest's surface, and for every view we
# test whether the segment from the camera to each point is free: once with the whole room (clutter and
# floor; walls left out) and once with the object alone. The difference is the share the clutter hides,
# measured like notebook 01's visibility study.

# %% tags=[]
n_occ = min(OCCLUSION_ROOMS, rcfg.n_train)
study = rooms.occlusion_study([data.make_split_scene(profile.data, ROOMS, "train", i, SEED, rcfg)
                               for i in range(n_occ)], sphere)
occ = rooms.occlusion_summary(study)
print(f"{n_occ} rooms: one view sees {occ['visible']:.1f}% of the object's surface ({occ['visible_alone']:.1f}% "
      f"if it were alone). The clutter hides more than {occ['threshold']:.0f}% of it in {occ['hidden_over']:.1f}% "
      f"of the (room, view) pairs, and in at least one view of {occ['rooms_hidden_over']:.0f}% of the rooms; "
      f"the worst view hides {occ['worst_view_hidden_mean']:.1f}% on average (at most {occ['worst_view_hidden_max']:.1f}%).")
viz.save(viz.occlusion_figure(study, sphere, occ["threshold"]), "07_occlusion.png", dpi=100)

# %% [markdown] tags=[]
# **How to read the occlusion study.** The line above gives how much of the object one view sees with
# the clutter and without it, and how often the clutter hides more than the threshold; the figure
# splits it by view. Compare the low cameras with the high ones, which look down over the furniture.

# %% [markdown] tags=[]
# ## Train and evaluate
# The paper trains both methods on SUNCG's sub-scenes from random nearby views. Here both start from
# their two-object models of notebook 03 and are **fine-tuned on the rooms' training split**, on random
# walks of distinct nearby views (the rule of `camera.py`), with the occupancy loss at every view
# (`experiments.run_rooms`):
# - **ours** (geometry-aware, ground-truth depth) for `ITERATIONS` iterations with its own recipe;
# - **the 1D-LSTM** with notebook 03's tuned learning rate and positive weight, for 4x the iterations,
#   meant to give it about ours' wall-clock time, the rule of notebook 03 (the training log below
#   prints both times).
#
# Starting from the two-object models is what keeps this notebook within its budget of a few minutes,
# and it gives both methods the same head start. Both are scored on the same fixed test sequences of
# the test rooms, which are never trained on.

# %% tags=[]
run = experiments.run_rooms(profile, seed=SEED, iterations=ITERATIONS, lstm_iterations=LSTM_ITERATIONS,
                            eval_walks=EVAL_WALKS)
print(f"{len(run['test'])} test sequences; 1D-LSTM recipe from notebook 03: {run['lstm_recipe']}")
for name, h in run["histories"].items():
    print(f"{tables.TABLE2_LABELS[name]}: {len(h['seconds'])} iterations, {sum(h['seconds']):.0f} s of training "
          f"as recorded{' (reused)' if h.get('meta', {}).get('reused') else ''}")

# %% tags=[]
viz.save(viz.loss_curves({ROOMS: run["histories"]}, title="fine-tuning on the rooms"), "07_loss_curves.png")

# %% [markdown] tags=[]
# ## Table 2
# Mean IoU over the test sequences after each view, each model at its own occupancy threshold
# (chosen on the rooms' val split, as in Table 1); in brackets the 95% bootstrap interval over test
# rooms (`metrics.bootstrap_ci`: 2000 resamples of the rooms, seeded; a room's walks are resampled
# together). The paper's rows are SUNCG. Ours are the procedural rooms.

# %% tags=[]
results = {k: v for k, v in run["results"].items() if not k.endswith(experiments.FIXED)}
rows = tables.table2_rows(results, out_dir=figures_dir())
display(Markdown((figures_dir() / "table2.md").read_text()))
fixed = {k: metrics.mean_per_view(run["results"][k + experiments.FIXED]) for k in results}
print("each model at its own threshold, chosen on the rooms' val split as in Table 1: "
      + ", ".join(f"{tables.TABLE2_LABELS[k]} p >= {th:.1f}" for k, th in run["thresholds"].items())
      + f"; at the fixed p >= {THRESHOLD} after the last view: "
      + ", ".join(f"{tables.TABLE2_LABELS[k]} {v[-1]:.3f}" for k, v in fixed.items()))

# %% tags=[]
display(Markdown(claims.table2_claims(results, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **How to read Table 2.** These rooms are simpler than SUNCG's houses (seven procedural categories,
# boxes and planks for furniture, no textures), and both models start from notebook 03's two-object
# models, so the absolute numbers are not comparable with the paper's: the ordering of the two
# methods, and how much each gains from the later views, is what this stand-in tests. The cell below
# prints each row's gain from view 1 to view 4 beside the paper's, and the claim's verdict with its
# paired differences.

# %% tags=[]
for method in tables.TABLE2_LABELS.values():
    gain = {r["source"]: r["view_4"] - r["view_1"] for r in rows if r["method"] == method}
    print(f"{method}: from view 1 to 4 " + ", ".join(f"{g:+.2f} ({'rooms' if s == 'ours' else 'paper, SUNCG'})"
                                                   for s, g in gain.items()))
for r in claims.summary_rows(claims.read_claims(figures_dir()), claims.claims_of("table2")):
    print(f"{r['verdict']}: {r['claim']} ({r['evidence']})")

# %% tags=[]
curves = {f"{tables.TABLE2_LABELS[k]}, here (rooms)": np.asarray(v["iou"]).mean(0) for k, v in results.items()}
curves.update({f"{m}, paper (SUNCG)": v for m, v in tables.paper_table2().items()})
viz.save(viz.iou_per_view_figure({ROOMS: curves}, THRESHOLD), "07_iou_per_view.png")

# %% [markdown] tags=[]
# ## Reconstructions
# For two test sequences: the input views, the reconstruction after 1-4 views of each method in the first
# view's frame, and the ground truth (colors: instances; 1, the object of interest, is orange), like the
# paper's supplementary figure of SUNCG scenes.

# %% tags=[]
batch = experiments.example_batch(run["test"], FIGURE_ITEMS)
preds = {tables.TABLE2_LABELS[name]: reference_frame_probs(model, batch, grid) for name, model in run["models"].items()}
viz.save(viz.reconstruction_figure(batch, preds, items=list(range(len(FIGURE_ITEMS))), threshold=THRESHOLD),
         "07_reconstructions.png", dpi=80)

# %% [markdown] tags=[]
# **What differs from the paper, and why.**
# - **The data.** Procedural rooms instead of SUNCG's houses, which have been withdrawn. The paper
#   gives no sampling rule for its sub-scenes beyond "around an object of interest". The rules here are
#   in `garnet_lib/rooms.py`, and the counts per profile are in `config.ROOM_CONFIGS` (cpu: 200
#   training rooms, 50 test rooms).
# - **Training.** Both models are fine-tuned from their two-object models of notebook 03 (ours for
#   `ITERATIONS`, the 1D-LSTM for 4x as many), not trained from scratch on SUNCG, which is what keeps
#   this notebook's budget to minutes, data included.
# - **Ground truth.** The floor and walls are not part of it, as the table is not in the other
#   environments. The paper does not say what its SUNCG ground truth contains.
#
# **Cost.** The cell below records this run in `figures/run_costs.csv` (notebook 08 lists every
# notebook's): its wall time, which data sets and trainings ran and for how long, and its peak memory.

# %% tags=[]
cost.finish_runs([s for s in run["seconds"].values() if s > 0] + [0.0] * len(generated),
                 len(caches) + len(run["seconds"]), what="data sets and trainings",
                 details=f"rooms {rcfg.n_train}/{rcfg.n_test}; training "
                         + ", ".join(f"{tables.TABLE2_LABELS[k]} {s:.0f} s" for k, s in run["seconds"].items()))
print(cost)
