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
# # 04 · 3D instance segmentation and classification in the memory
#
# This notebook reproduces **Table 4** of the paper on the two-object scenes (helmet, mug, bowl,
# camera): 3D occupancy IoU, 3D segmentation IoU and classification accuracy after 1, 2, 3 and 4
# views, and the paper's figures of segmented voxels, of the oversegmentation and its merging, and of
# amodal boxes and masks on heavily occluded views.
#
# The procedure (Sec. 3.2 of the paper; the code is `garnet_lib/segmentation.py`, whose docstring
# states every rule once):
#
# 1. The 3D U-Net of the geometry-aware model gets a head at half resolution: per-voxel
#    **embeddings** (16-d here, 28 in the authors' code) and **class logits** (4 classes).
# 2. Training adds a **contrastive loss** on the embeddings, with the same number of voxels sampled
#    from each object and from empty space (push apart at margin 1, pull together at margin 0.1, total
#    push + 2 pull), and a **classification loss**: the logits averaged over each ground-truth object's
#    voxels, cross-entropy against its category.
# 3. At test time, voxels with predicted occupancy below 0.5 are discarded. **k-means** (scikit-learn)
#    clusters the rest by their embeddings, with k the number of objects. When that number is unknown,
#    the scene is **oversegmented** with k = 8 and clusters are **merged**.
# 4. Segments are matched one-to-one to the ground-truth objects by the optimal assignment of IoU
#    (scipy's `linear_sum_assignment`). A scene scores the mean IoU over its objects. Each segment is
#    classified by the arg-max of its averaged logits.
#
# **What differs from the paper, and why.**
# - The segmentation model (`grnn_seg`) is *fine-tuned from notebook 03's trained model*
#   (ours + gt depth on two-object scenes, `init_from`) rather than trained from scratch with all
#   losses. This keeps the notebook within its budget. Its occupancy IoU is therefore that of a second
#   model, and it is reported here beside Table 1's.
# - The paper trains the classifier on the averaged logits of each predicted *cluster*, labelled by the
#   ground-truth shape it overlaps most. Here the averaging is over each *ground-truth object's* voxels,
#   which needs no clustering inside the training loop. At test time it is over predicted clusters, as
#   in the paper.
# - The paper's merge rule ("the ratio R of the number of adjacent voxels to the volume of the larger of
#   the two clusters", stop when R < 1.5) leaves "adjacent" undefined. Here R counts pairs of
#   26-neighbouring voxels across the two clusters. Below, a sweep shows how the result depends on the
#   threshold.
# - The scale: 32³ grids, 16³ embeddings, 64×64 images and minutes of CPU training (see notebook 03).

# %% tags=[]
import os
import platform

import numpy as np
import torch
from IPython.display import Markdown, display

from garnet_lib import claims, experiments, runcost, segmentation, tables, viz
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.config import MULTI_CATEGORIES, budget, get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
ITERATIONS = None  # fine-tuning iterations of the segmentation model (None: the profile's budget)
MERGE_THRESHOLD = None  # merge clusters while the largest adjacency ratio R is at least this (the paper: 1.5);
                        # None: the threshold with the best segmentation IoU on the held-out val scenes
EVAL_WALKS = 2  # random test sequences per test scene (the same walks as notebook 03)
AMODAL_ITEMS = None  # test sequences whose amodal masks are scored (None: all)
FIGURE_ITEMS = [0, 1, 2]  # test sequences drawn in the figures
LR = None  # fine-tuning learning rate (None: the profile's train.lr)
RETRAIN = False  # True: ignore the cached checkpoint

# %% [markdown] tags=[]
# The parameters are literals (`papermill -p NAME VALUE` sets any of them); what follows from them is
# computed here.

# %% tags=[]
cost = runcost.RunCost("04_segmentation_clustering", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
iterations = ITERATIONS or budget(profile.name).segmentation_iterations(profile.train.iterations)
sphere, grid = ViewSphere.from_config(profile.data), Grid.from_config(profile.data)
print(f"{profile.name}: grid {grid.size}^3 (embeddings {grid.size // 2}^3, {profile.model.embed_dim}-d), "
      f"images {profile.data.image_size}^2, T = {profile.data.seq_len} views; fine-tuning {iterations} iterations; "
      f"segmentation keeps p >= {segmentation.OCCUPIED}, occupancy IoU at p >= {profile.train.iou_threshold}; "
      f"merge threshold {'chosen on the val scenes' if MERGE_THRESHOLD is None else MERGE_THRESHOLD}")

# %% [markdown] tags=[]
# ## Train
# `run_segmentation` reuses notebook 03's trained model on two-object scenes (its cached checkpoint;
# it is trained here first if notebook 03 has not run). It then fine-tunes `grnn_seg` from it with the
# three losses, on the same random nearby-view sequences, and scores it on notebook 03's test
# sequences. The embedding and classification terms are weighted 0.1 against the occupancy loss
# (`GRNNSeg.LOSS`): weighted 1, they start far larger than the occupancy term of the trained model
# and pull the shared decoder away from occupancy (the docstring of `GRNNSeg` records that
# measurement; the cell after the training prints the size of each term here). The contrastive loss
# samples at most a sixteenth of the half-resolution grid per region (256 voxels at 32³; the
# authors: 1024 at 64³): an object has only a few hundred voxels at half resolution, and the
# pairwise terms cost the square of the sample count.

# %% tags=[]
run = experiments.run_segmentation(profile, seed=SEED, iterations=iterations, retrain=RETRAIN, eval_walks=EVAL_WALKS,
                                   amodal_items=AMODAL_ITEMS, merge_threshold=MERGE_THRESHOLD, lr=LR)
results, history, merge_threshold = run["results"], run["history"], run["merge_threshold"]
print(f"merge threshold {merge_threshold:g}" + (" (chosen on the val scenes)" if run["val_results"] is not None else ""))
print(f"{len(results['scene'])} test sequences of {len(np.unique(results['scene']))} scenes; training "
      f"{sum(history['seconds']):.0f} s as recorded in the checkpoint ({len(history['seconds'])} iterations), "
      f"evaluation {run['seconds']['evaluate']:.0f} s")

# %% tags=[]
viz.save(viz.loss_curves({"multi": {"grnn_seg (total)": history}}, title="fine-tuning loss"), "04_loss_curves.png")
print("loss terms, first 25 and last 50 iterations:",
      {k: f"{np.mean(v[:25]):.3f} -> {np.mean(v[-50:]):.3f}" for k, v in
       {"occupancy": history["occupancy_loss"], **history["aux"]}.items()})

# %% [markdown] tags=[]
# ## Table 4
# Mean over test sequences after each view, with the 95% bootstrap interval over test scenes, and the
# paper's numbers below ours. *k known* clusters with k = the true number of objects, as the paper's
# Table 4. *k estimated* oversegments with k = 8 and merges at the threshold chosen on the held-out
# val scenes (below: how the result depends on it, the paper's 1.5 included). The majority-class
# floor always guesses the commonest category of the training objects.

# %% tags=[]
display(Markdown(tables.table4_rows(results, run["majority"], out_dir=figures_dir())))

# %% tags=[]
viz.save(viz.table4_figure(results, tables.paper_table4(), tables.TABLE4_ROWS), "04_table4.png")

# %% [markdown] tags=[]
# ### The paper's claims
# The paper's text about Table 4: "both reconstruction and segmentation IoU increase with more views",
# and classification is far above the 32% of always guessing the commonest category. Each claim is
# checked below on paired per-sequence differences, with a 95% bootstrap interval over scenes.

# %% tags=[]
display(Markdown(claims.table4_claims(results, run["majority"], out_dir=figures_dir())))

# %% [markdown] tags=[]
# **How to read Table 4.**
# - **Occupancy.** The segmentation model is notebook 03's two-object model fine-tuned further, so its
#   occupancy IoU is that of a second model: compare it with the paper's row and with Table 1's
#   *ours + gt depth* on two-object scenes, the model it started from.
# - **Segmentation.** The gap between segmentation IoU (k known) and occupancy IoU is what the
#   clusters cost beyond the occupancy itself. The paper's segmentation IoU is *above* its occupancy
#   IoU, which a per-object IoU of a segmentation of the same voxels can exceed only when the objects
#   differ in size. We do not know how the paper's numbers were computed, so only the trend is compared.
# - **Classification** depends on how much the categories differ in shape: notebook 01's procedural
#   categories are not ShapeNet's helmets, mugs, bowls and cameras, so neither its level nor its gain
#   from more views need match the paper's.
# - **The majority-class floor** depends on the splits: the commonest *training* class need not be
#   common among the test objects.
#
# The cell below prints each row after the first and the last view beside the paper's, the model it
# started from, each claim's verdict and the floor's test count.

# %% tags=[]
paper4 = tables.paper_table4()
for key, (lab, paper_key) in tables.TABLE4_ROWS.items():
    m, p = results[key].mean(axis=0), paper4.get(paper_key)
    print(f"{lab}: view 1 {m[0]:.2f}, view {len(m)} {m[-1]:.2f} ({m[-1] - m[0]:+.2f})"
          + (f"; paper {p[0]:.2f}, {p[min(len(m), len(p)) - 1]:.2f}" if p is not None else ""))
t1 = tables.read_table(figures_dir(), "table1")  # notebook 03's
print("notebook 03's ours + gt depth, two-object scenes: view 1 "
      + tables.cite(t1, {"method": tables.label("grnn"), "source": "ours"}, "multi_view_1")
      + ", view 4 " + tables.cite(t1, {"method": tables.label("grnn"), "source": "ours"}, "multi_view_4"))
for r in claims.summary_rows(claims.read_claims(figures_dir()), claims.claims_of("table4")):
    print(f"{r['verdict']}: {r['claim']}")
test_classes = results["object_classes"][results["object_classes"] >= 0]
print(f"majority-class floor {run['majority']['accuracy']:.2f} (paper {paper4.get('majority-class accuracy', float('nan')):.2f}): "
      f"always {MULTI_CATEGORIES[run['majority']['class']]}, {int((test_classes == run['majority']['class']).sum())} "
      f"of the {len(test_classes)} test objects scored")

# %% [markdown] tags=[]
# ## Segmented voxels
# As in the paper's figure: the input views, then after the last view the segments (k known) coloured
# by segment and by predicted class, and the ground truth coloured by object and by category.

# %% tags=[]
batch = experiments.example_batch(run["test"], FIGURE_ITEMS)
segs = segmentation.segment_batch(run["model"], batch, threshold=merge_threshold)
viz.save(viz.segmentation_figure(batch, segs, range(len(FIGURE_ITEMS)), MULTI_CATEGORIES), "04_segmentation.png", dpi=80)

# %% [markdown] tags=[]
# ## An unknown number of objects: oversegment, then merge
# The paper's Figure 5: k-means with k = 8, then the pair of adjacent clusters with the largest ratio
# R = (26-neighbour voxel pairs across them) / (volume of the larger) is merged, until no R reaches the
# threshold. Two halves of one blob of side n share about 18/n times the volume of either half in
# pairs, while two objects separated by free space share none.

# %% tags=[]
viz.save(viz.oversegmentation_figure(segs, range(len(FIGURE_ITEMS)), merge_threshold), "04_oversegmentation.png",
         dpi=80)

# %% [markdown] tags=[]
# How the merged result after the last view depends on the threshold, on the test sequences and on the
# held-out val scenes the threshold is chosen on. The merges happen in the same order for every
# threshold, so the whole sweep replays one merge sequence per scene.

# %% tags=[]
display(Markdown(tables.merge_threshold_table(results, out_dir=figures_dir(), val_results=run["val_results"])))
viz.save(viz.merge_threshold_figure(results, merge_threshold, run["val_results"]), "04_merge_threshold.png")

# %% [markdown] tags=[]
# **How to read the sweep.** Compare the paper's threshold, 1.5, with the one the held-out scenes
# choose, and the segments found with the true number of objects (two). The rule normalizes by the
# *larger* cluster: once a few pieces of an object have merged into one large segment, the remaining
# pieces share a border that is small next to that segment's volume, their R falls below the
# threshold, and they stay apart. Such leftover pieces are small, so the per-object IoU after
# matching suffers less than the count of segments suggests. At threshold 0 every adjacent pair
# merges, and two objects that touch in the prediction become one segment. A rule normalized by the
# smaller cluster, or a learned merge, might do better; the paper's rule is kept, as it is stated.
# The cell below prints the sweep at threshold 0, at the paper's and at the chosen one, beside k known.

# %% tags=[]
sweep = tables.read_table(figures_dir(), "04_merge_threshold")
for what, th in (("every adjacent pair", 0.0), ("the paper's", segmentation.MERGE_THRESHOLD),
                 ("chosen on val", merge_threshold)):
    print(f"R >= {th:g} ({what}): segmentation IoU after the last view {tables.cite(sweep, {'threshold': th}, 'seg_iou_mean')}, "
          f"segments found {tables.cite(sweep, {'threshold': th}, 'found', 1)}, share with the true number "
          f"{tables.cite(sweep, {'threshold': th}, 'exact')}")
print(f"k known: segmentation IoU after the last view {results['seg_iou_known'][:, -1].mean():.2f}")

# %% [markdown] tags=[]
# ## Amodal boxes and masks from the 3D segments
# Each segment (k known, after the last view) is cast into every input view as cubes (exact ray-box
# intersection with Open3D's `RaycastingScene`). Its **amodal** mask covers the parts hidden by the
# other object too. It is scored against the ground-truth voxels of its matched object, cast the same
# way. Its **visible** mask (where the segment is met first along the ray) is scored against the
# rendered instance mask. *Occlusion* is the share of an object's true amodal mask that the rendering
# does not show. The rows: every (sequence, view, object); each object's most occluded view of its
# sequence; and views where more than half of the object is hidden.

# %% tags=[]
am = run["amodal"]
subsets = {"all input views": np.ones(len(am["item"]), bool),
           "each object's most occluded view": segmentation.most_occluded(am),
           "more than half hidden": am["occlusion"] > 0.5}
display(Markdown(tables.amodal_table(am, subsets, out_dir=figures_dir())))

# %% tags=[]
examples = segmentation.amodal_examples(batch, segs, sphere, grid, range(len(FIGURE_ITEMS)))
viz.save(viz.amodal_figure(examples), "04_amodal.png", dpi=100)

# %% [markdown] tags=[]
# Red: the predicted amodal mask and its box; yellow: the true amodal outline and its box (dashed).
# The view shown is, for each sequence, the one where an object is most hidden.
#
# **How to read the amodal table.** The amodal mask comes from the 3D segment alone, so it need not
# suffer when a view shows little of the object; the visible mask is the part met first along each
# ray, which on a heavily occluded view is a thin sliver that a one-voxel error at 32³ can miss.
# So compare the amodal and the visible columns as occlusion grows, and mind the *object-views*
# column: a row that rests on few cases has a wide interval. The cell below prints each row's count,
# mean occlusion and mask IoUs (rows with no object-view are left out of the table).

# %% tags=[]
for r in tables.read_table(figures_dir(), "04_amodal"):
    print(f"{r['subset']}: {r['n']:.0f} of {len(am['item'])} object-views, mean occlusion {100 * r['occlusion']:.0f}%; "
          f"mask IoU amodal {r['amodal_mask_iou_mean']:.2f}, visible {r['visible_mask_iou_mean']:.2f}; "
          f"box IoU amodal {r['amodal_box_iou_mean']:.2f}, visible {r['visible_box_iou_mean']:.2f}")

# %% tags=[]
cost.finish_runs(runcost.ran_seconds([history]), 1, what="fine-tunings",
                 details=f"evaluation {run['seconds']['evaluate']:.0f} s")
print(cost)
