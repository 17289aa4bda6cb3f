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
# # 03 · Recurrent 3D reconstruction: the geometry-aware GRU, learned depth and the baselines
#
# This notebook reproduces **Table 1** of the paper: 3D voxel-occupancy IoU after 1, 2, 3 and 4
# randomly selected *nearby* views, for single objects (chair, car, airplane; one model for all
# three) and for two-object scenes (helmet, mug, bowl, camera). A sequence visits 4 *distinct* views
# of the 3 × 18 view sphere, each a neighbour of the previous one, drawn uniformly among the
# unvisited neighbours (the rule is stated once, in `garnet_lib/camera.py`; the test sequences, the
# training sequences and notebook 05's random policy all use it).
#
# Models (all in `garnet_lib/models`, all trained by the same loop, `garnet_lib.train.train_model`):
#
# | row | model | what it sees | where it unprojects |
# |---|---|---|---|
# | ours + gt depth | `grnn` | RGB, depth, mask + *relative* egomotion | early: 7-channel unprojection, warped to the first view (fused warp) → 3D ConvGRU → 3D U-Net |
# | ours + learnt depth | `grnn_learnt_depth` | RGB only; a 2D U-Net predicts inverse depth and mask | same, trained end to end with the depth loss |
# | 1D-LSTM | `lstm` | RGB, depth, (elevation, azimuth relative to view 1) | none: a 2D encoder → vector → LSTM → 3D deconvolutions |
# | LSM | `lsm` | RGB + *absolute* poses | late: learned 2D features projected into a world-fixed grid → 3D GRU → 3D U-Net |
# | LSM + depth | `lsm_depth` | RGB, depth, mask + absolute poses | same, features from RGB-D |
# | space carving | learning-free | depth, mask | carves free space along each ray; knows the table (see below) |
#
# IoU uses **one fixed threshold, p ≥ 0.4** (as 3D-R2N2), on every model, against **the same ground
# truth**: the occupancy voxelized in the first view's frame. LSM predicts in a world-aligned grid; its
# probabilities are resampled into the first view's grid (trilinear) and scored there, which is what
# Table 1 shows. Its score against a world-aligned voxelization (a different discretization of the same
# objects) is kept as an extra row, *scored in its world grid*. All models see the *same* test
# sequences, so differences between rows are paired, and every number carries a 95% bootstrap interval
# over test scenes. What differs from the paper: the scale (32³ and 64×64 on the `cpu` profile,
# narrower layers, minutes of CPU training instead of ~10k GPU iterations) and the objects
# (procedural categories instead of ShapeNet, see notebook 01). The paper's numbers stand beside
# ours for orientation, not as a like-for-like comparison.

# %% tags=[]
import os
import platform

import torch
from IPython.display import Markdown, display

from garnet_lib import evalcache, evaluation, experiments, metrics, reports, viz
from garnet_lib.camera import Grid
from garnet_lib.carving import SpaceCarving
from garnet_lib.config import ENVIRONMENTS, get_profile
from garnet_lib.utils import bf16_supported, figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads(),
      "| bf16 autocast:", bf16_supported("cpu"), "| cuda:", torch.cuda.is_available())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
MODELS = ["grnn", "lstm", "lsm", "lsm_depth"]  # trained on both environments
MULTI_ONLY = ["grnn_learnt_depth"]  # the paper reports learnt depth on two-object scenes
ITERATIONS = None  # iterations of ours (None: the profile's train.iterations)
BASELINE_MAX_ITERATIONS = None  # {model: cap}: baselines train until their held-out loss stops improving, at most
                                # this (None: experiments.BASELINE_BUDGET, at least ours' wall-clock time each)
PRETRAIN_DEPTH = None  # depthnet iterations alone before ours + learnt depth (None: 16 x ITERATIONS; 0: none)
FREEZE_DEPTHNET = True  # ours + learnt depth: keep the pretrained depthnet fixed while the 3D part adapts
LEARNT_DEPTH_INIT = "ours"  # ours + learnt depth's 3D part starts from "ours" (trained on true depth, then
                            # ITERATIONS on predicted depth) or "depthnet" (2 x ITERATIONS on predicted depth)
TUNE = True  # search the baselines' settings on held-out training scenes first
TUNE_ENV = "multi"  # the environment tuned on; the chosen settings apply to both
TUNING_ITERATIONS = None  # {model: iterations} of the tuning runs (None: 1/3 x ITERATIONS for the LSTM, 1/6 for LSM)
EVAL_WALKS = 2  # random test sequences per test scene
RETRAIN = False  # True: ignore cached checkpoints

# %% [markdown] tags=[]
# The parameters above are literals, so `papermill -p NAME VALUE` sets any of them; what follows
# from them is computed here. Each baseline's cap (`garnet_lib.experiments.BASELINE_BUDGET`) gives it
# at least ours' wall-clock time: an iteration of the 1D-LSTM costs 0.43-0.46 of ours', data loading
# included, so it may train 8/3 of ours' iterations; LSM's and LSM+depth's cost 1.27-1.57 times ours',
# so they may train as many as ours (the training table below gives each run's recorded time over
# ours'; `tests/benchmarks/bench_models.py` prints the same ratios for the model step alone). The depthnet's step (2D, 64x64, batches of 8) is about 5x
# cheaper than ours', so its 16x the iterations cost about three of ours' trainings (`03_training.md`:
# 643 s against 192 s).

# %% tags=[]
cost = reports.RunCost("03_recurrent_training", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
THRESHOLD = profile.train.iou_threshold
it = ITERATIONS or profile.train.iterations
iterations = {name: ITERATIONS for name in MODELS + MULTI_ONLY if ITERATIONS}
caps, chunks = experiments.baseline_budget(it)  # at most, and how often the held-out loss is checked
caps = BASELINE_MAX_ITERATIONS or caps
pretrain_depth = 16 * it if PRETRAIN_DEPTH is None else PRETRAIN_DEPTH
if LEARNT_DEPTH_INIT == "depthnet":  # as many 3D iterations as ours' two stages
    iterations["grnn_learnt_depth"] = 2 * it
tuning_iterations = TUNING_ITERATIONS or {"lstm": max(2, it // 3), "lsm": max(1, it // 6), "lsm_depth": max(1, it // 6)}
grid = Grid.from_config(profile.data)
print(f"{profile.name}: grid {grid.size}^3, images {profile.data.image_size}^2, T = {profile.data.seq_len} views, "
      f"batch {profile.train.batch_size}, lr {profile.train.lr}, amp {profile.train.amp}, IoU threshold p >= {THRESHOLD}")
print(f"iterations: ours {it}; baselines until the held-out loss stops improving, at most {caps} "
      f"(checked every {chunks}); depthnet pretraining {pretrain_depth}; "
      f"tuning {'on ' + TUNE_ENV + ' ' + str(tuning_iterations) if TUNE else 'off'}")

# %% [markdown] tags=[]
# ## A fair tuning of the baselines
# Occupied voxels are a few percent of the grid, and a model that pools a whole view into one vector
# (the 1D-LSTM) can settle on predicting empty space everywhere (the table below shows what the
# profile's default positive weight of 2 gives it on two-object scenes). So before the main runs, each baseline
# gets a small search, `garnet_lib.experiments.tune`: the occupancy loss's positive weight for all
# three, and the learning rate too for the 1D-LSTM. Each setting trains on 80% of the training scenes of
# `TUNE_ENV` for a shortened budget (`TUNING_ITERATIONS`) and is scored by its mean IoU over views
# 1-4 on the other 20%: the test split is never looked at. The winners train the baselines in both
# environments. Our model keeps the profile's defaults (it is not tuned).

# %% tags=[]
tuning = experiments.tune(profile, TUNE_ENV, iterations=tuning_iterations, seed=SEED) if TUNE else None
train_overrides = dict(tuning["best"]) if TUNE else {}
if FREEZE_DEPTHNET:
    train_overrides["grnn_learnt_depth"] = {"freeze": ["depthnet"]}
if TUNE:
    display(Markdown(reports.tuning_table(tuning, out_dir=figures_dir())))
    print(f"tuning: training time {sum(r['train_seconds'] for r in tuning['rows']):.0f} s as recorded in its checkpoints")
print("settings used:", train_overrides)

# %% [markdown] tags=[]
# ## Train and evaluate
# Each model is trained on random nearby-view sequences of the training split, with the occupancy
# cross-entropy at every view. **How long:** ours trains for the profile's fixed count (its recipe is
# not tuned: learning rate 1e-3, positive weight 2, batch 4). Each *baseline* trains until its loss on
# held-out scenes stops improving: the `val` split (scenes never trained or tested on) is scored every
# `chunks[name]` iterations, and training stops at the first check that is not 1% below the best
# before it, or at the cap `BASELINE_MAX_ITERATIONS` (`garnet_lib.experiments.train_until_plateau`;
# the table after the training says where each stopped and why). A baseline that reaches the cap
# was still improving: the budget, not the rule, stopped it, after at least ours' wall-clock time
# (the training table's `time / ours'`). Each baseline thus gets whichever comes first of two fair
# budgets: training until its held-out loss stops improving, or at least the wall-clock time ours gets. Checkpoints are cached by config hash (a rerun reuses them; an
# interrupted run resumes). *Ours + learnt depth* is trained in two stages, which the paper does not
# spell out: the depthnet first learns inverse depth and mask on its own (`PRETRAIN_DEPTH`
# iterations, the paper's L2 + cross-entropy loss), then the whole model starts from that depthnet and
# from the trained *ours + gt depth* and its 3D part is fine-tuned on the depthnet's predictions (the
# depthnet fixed, `FREEZE_DEPTHNET`; `LEARNT_DEPTH_INIT = "depthnet"` trains the 3D part on them from
# scratch instead). Trained from scratch end to end on this budget instead, depthnet included, the
# 3D network spends its iterations on depth maps that are still noise (pass `PRETRAIN_DEPTH = 0` to
# see it).
#
# Space carving needs no training: a view frees the voxels in front of the observed surface along each
# of its rays; a voxel behind the table top is free too (the objects stand on the table, a prior every
# learned model also picks up); voxels no view has seen stay occupied.

# %% tags=[]
runs = {}
for env in ENVIRONMENTS:
    run = runs[env] = experiments.run_reconstruction(
        profile, env, MODELS + (MULTI_ONLY if env == "multi" else []), seed=SEED, iterations=iterations,
        retrain=RETRAIN, eval_walks=EVAL_WALKS, extra_methods={"carving": SpaceCarving(profile.data, carve_behind_table=True)},
        train_overrides=train_overrides, pretrain_depth=pretrain_depth, plateau=caps, plateau_chunk=chunks,
        learnt_depth_init=LEARNT_DEPTH_INIT)
    # the sequences the later figures show; the test set itself (~0.4 GB of arrays) is released before
    # the next environment trains, except the two-object one, which the learnt-depth section scores
    test = run["test"]
    run["n_test"] = len(test)
    run["examples"] = {"sensitivity": experiments.example_batch(test, range(min(16, len(test)))),
                       "reconstructions": experiments.example_batch(test, [0, len(test) // 2])}
    if env != "multi":
        del run["test"]
    del test
for env, run in runs.items():  # training time as recorded step by step in each checkpoint's history
    print(f"{env}: {run['n_test']} test sequences; training time (s): "
          + ", ".join(f"{k} {sum(h['seconds']):.0f}" for k, h in run["histories"].items()))

# %% tags=[]
display(Markdown(reports.training_table({env: run["histories"] for env, run in runs.items()}, out_dir=figures_dir())))

# %% tags=[]
viz.save(viz.loss_curves({env: run["histories"] for env, run in runs.items()}), "03_loss_curves.png")

# %% [markdown] tags=[]
# ## Table 1
# Mean IoU over the test sequences after each view, ours beside the paper's; in brackets the 95%
# bootstrap interval over test scenes (`garnet_lib.metrics.bootstrap_ci`: 2000 resamples of the
# scenes, seeded; a scene's two walks are resampled together). `auc` is the mean over the four views
# (the area under the IoU-per-view curve), a summary the peers do not report.

# %% tags=[]
results = {env: runs[env]["results"] for env in ENVIRONMENTS}
rows = reports.table1_rows(results, out_dir=figures_dir(), name="table1")
display(Markdown((figures_dir() / "table1.md").read_text()))

# %% tags=[]
viz.save(viz.iou_per_view_figure({env: {reports.label(k): metrics.mean_per_view(r) for k, r in results[env].items()}
                                  for env in ENVIRONMENTS}, THRESHOLD), "03_iou_per_view.png")
for env in ENVIRONMENTS:
    pv = {k: metrics.mean_per_view(v) for k, v in results[env].items()}
    best = max(pv, key=lambda k: pv[k][-1])
    print(f"{env}: best after 4 views: {best} ({pv[best][-1]:.3f}); gain from view 1 to 4: "
          + ", ".join(f"{k} {v[-1] - v[0]:+.3f}" for k, v in pv.items()))

# %% [markdown] tags=[]
# ### The paper's claims, one by one
# The paper's text draws five conclusions from Table 1. Below, each is checked on our numbers: the
# IoU difference of the two rows it compares, per view, paired over the same test sequences, with a
# 95% bootstrap interval over scenes. *holds*: the interval is above 0; *reversed*: below 0;
# *not resolved*: it contains 0 (the test set cannot tell). The paper's own differences stand beside.

# %% tags=[]
display(Markdown(reports.table1_claims(results, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **What the claims table says, in the committed cpu run.** Four of the paper's five claims hold
# here, with intervals well clear of 0. Ours outperforms every baseline after views 2-4 in both
# environments. Ours with learnt depth outperforms LSM on two-object scenes. True depth beats learnt
# depth at every view. Depth input helps LSM at every view. The fifth claim, "LSM outperforms ours on
# the first view", is **reversed** here: on single objects LSM is 0.32 IoU *below* ours after view 1
# (the paper has it 0.08 above). How long LSM trained (the training table above): on two-object
# scenes it reached its cap, as many iterations as ours (750), with its held-out loss still falling,
# after 1.48 times ours' wall-clock time. On single objects the rule stopped it at the same 750 (284 s,
# 1.27 times ours), where its held-out loss rose 1.7% above the check before. The rule stops at the
# first check that does not improve, so it is sensitive to such a bump: an earlier run of the same
# recipe (before the GRU's fusion changed its rounding, and under the earlier cap of 1000) went on to
# 1000 iterations, to a held-out loss of 0.132 (this run: 0.178 at 750), and to 0.39 at view 1
# instead of 0.34. That is still 0.28 below ours: the claim is reversed either way. The earlier caps
# (1000 iterations for LSM and LSM+depth, 3000 for the 1D-LSTM, 1.4-2.1 times ours' time) scored
# the baselines 0.00-0.05 higher (LSM+depth on single objects: 0.53-0.60 against 0.48-0.56 here), and
# every claim came out the same; they cost this notebook 71 minutes from empty, over its budget of
# 65. The gaps are all larger than the paper's: at this scale the baselines are further behind, and ours gains less from views 2-4 than in the paper (+0.06 and +0.08 from view 1 to 4
# here, +0.18 and +0.17 there). Our first view is already much better than the paper's.

# %% [markdown] tags=[]
# ### Why the 1D-LSTM's curve is flat
# Its IoU barely moves from view 1 to view 4. A measurement on test sequences: how much its prediction
# changes after each later view, and how different its final prediction is from the one it makes when
# shown view 1 four times (images and pose), against the same numbers for ours and LSM + depth.

# %% tags=[]
sens = {}
for env in ENVIRONMENTS:
    batch = runs[env]["examples"]["sensitivity"]
    for name in ("lstm", "grnn", "lsm_depth"):
        if name in runs[env]["models"]:
            sens[env, name] = evaluation.view_sensitivity(runs[env]["models"][name], batch, THRESHOLD, grid=grid)
display(Markdown(reports.view_sensitivity_table(sens, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **The flat curve is not a defect of its inputs.** Its pose input does carry the view relative to the
# first (sin/cos of elevation, of the first elevation and of the relative azimuth), and its prediction
# does change from view to view. It changes about as much as ours does (last column: what views 2-4
# add at view 4). So the LSTM's memory does integrate the later views, but the change barely moves its
# IoU. A likely reason, not measured here, is what a single pooled vector can encode: the 1D-LSTM
# predicts a blurred, roughly category-shaped volume, and the small changes to that blur rarely cross
# the threshold where it would matter. The paper's 1D-LSTM gains +0.03 on single objects, and its single-object curve is
# nearly flat too. Its held-out loss was still falling at its cap of 2000 iterations (1.16-1.23
# times ours' wall-clock time), so it is under-trained on this budget as well. Under the earlier cap
# of 3000 its IoU was within 0.01 of this run's.

# %% [markdown] tags=[]
# ### Per category

# %% tags=[]
for env in ENVIRONMENTS:
    display(Markdown(reports.per_category_table(results[env], env, out_dir=figures_dir())))

# %% [markdown] tags=[]
# ### How good is the learnt depth?
# *Ours + learnt depth* can only be as good as the depth and masks it unprojects. Below, the depthnet
# on the two-object test views, after its pretraining alone and after the fine-tuning (the same when
# the depthnet is kept fixed): the mean absolute z-depth error on the true foreground (world units;
# the grid is 1 unit wide, a voxel 1/S), and the IoU of its mask with the true mask.
#
# The second table says which of the two errors costs the reconstruction: the very same trained
# network is scored with its own depth and mask, then with the true mask, with the true depth on the
# true foreground (its own mask), and with both true (`garnet_lib.evaluation.learnt_input_ablation`),
# beside ours trained on true depth.

# %% [markdown] tags=[]
# **What was tried for the learnt depth.** The aims: a depth error of at most one voxel (1/32 =
# 0.031 units), and ours + learnt depth at least 0.50 at view 4. Depth errors are on the two-object
# test views. The first two rows are earlier versions of this notebook (the first with the old walks,
# git commit `356b06d`); the last three are levers measured against this version and not adopted.
#
# | recipe | depthnet pretraining | then the 3D part | depth error (units) | mask IoU | IoU view 4 |
# |---|---|---|---|---|---|
# | `356b06d` | 3750 iterations | from ours, 750 iterations end to end | 0.055 | 0.905, 0.883 after | 0.37 |
# | next version | 6000, then fixed | from ours, 750 iterations | 0.045 | - | 0.44 |
# | **this version** | 12000, then fixed | from ours, 750 iterations | 0.040 | 0.954 | 0.454 |
# | twice the pretraining (`PRETRAIN_DEPTH = 24000`) | 24000, then fixed | from ours, 750 iterations | 0.037 | 0.967 | 0.474 |
# | mirrored images (`DepthNetPretrain(flip=True)`) | 6000 | - | 0.0445 | - | - |
# | 3D part on predicted depth from the start (`LEARNT_DEPTH_INIT = "depthnet"`) | 12000, then fixed | from scratch, 1500 iterations | 0.040 | 0.954 | 0.464 |
#
# - Pretraining longer helps, mostly at the first view (0.37 → 0.40 from 6000 to 12000). The
#   depthnet's loss was still falling at 12000 (0.039 at 8000, 0.026 at 12000, averaged over the last 25).
#   Doubling it again to 24000 (its training loss 0.013) cuts the depth error by less each time:
#   0.045, 0.040, 0.037 at 6000, 12000, 24000. At that rate one voxel (0.031) is about two more
#   doublings away. It lifts view 4 to 0.474, still short of 0.50, for 12000 more iterations, about
#   9 minutes of this notebook on a quiet host (0.045 s each), which the budget does not have (61.0
#   of its 65 minutes are spent). (It
#   was run in a separate `GARNET_CACHE`: more iterations continue the cached 12000-iteration run in
#   place, and this notebook would then warn and reuse the longer one.)
# - Mirroring half the training images (with their depth and mask) did not help. Its training loss
#   was the plain run's at the same iterations (0.080 against 0.080 at 3000, 0.049 against 0.046 at
#   6000), and so was its test error. Likely because the test scenes hold unseen object instances,
#   which mirrored training objects do not stand in for. Its docstring says how to repeat it.
# - Training the 3D part on predicted depth from the start, for as many iterations as the two
#   stages, gives 0.404 / 0.433 / 0.452 / 0.464 over views 1-4. On the same test sequences that is
#   0.010 [0.007, 0.013] above this recipe at view 4 (per-sequence differences, `metrics.bootstrap_ci`).
#   A real gain, but far from 0.50, and it would cost this notebook 750 more iterations, about 3.5
#   minutes (ours + learnt depth's 750 took 203 s): 64.5 of the 65, too close to the budget for a
#   host that varies by 5% from run to run, so the default stays.
#
# **What holds it below 0.50 is the depth, not the mask** (the second table). Given the true mask,
# the same network gains only 0.009 at view 4 (0.454 → 0.463). Given the true depth on the true
# foreground, it gains 0.084 (0.538) and clears 0.50 from view 2 on. Given both, it reaches 0.548, still
# below ours trained on true depth (0.614): fine-tuning on predicted depth cost the 3D part some of
# what it did with exact input. So the IoU aim goes through the depth aim: a better depthnet is the lever.

# %% tags=[]
models_multi, test_multi = runs["multi"]["models"], runs["multi"].pop("test")  # its last use: released below
if "grnn_learnt_depth" in models_multi:
    quality = {}
    if "depthnet" in models_multi:
        quality["pretrained alone"] = evaluation.depth_quality(models_multi["depthnet"].depthnet, test_multi)
    tuned = "after fine-tuning" + (" (depthnet fixed)" if FREEZE_DEPTHNET else " (end to end)")
    quality[tuned] = evaluation.depth_quality(models_multi["grnn_learnt_depth"].depthnet, test_multi)
    display(Markdown(reports.depth_quality_table(quality, out_dir=figures_dir())))
    # what its depth and mask errors cost: the same network fed the true mask, the true depth, both
    # (its own depth and mask: Table 1's score, already at hand)
    ablation = {"predicted": runs["multi"]["results"]["grnn_learnt_depth"],
                **evaluation.learnt_input_ablation(models_multi["grnn_learnt_depth"], test_multi, THRESHOLD, grid,
                                                   variants=evaluation.LEARNT_INPUT_VARIANTS[1:],
                                                   batch_size=profile.train.batch_size)}
    display(Markdown(reports.learnt_input_table(ablation, reference=runs["multi"]["results"]["grnn"],
                                                out_dir=figures_dir())))
    viz.save(viz.learnt_depth_figure(models_multi["grnn_learnt_depth"].depthnet,
                                     experiments.example_batch(test_multi, [0, len(test_multi) // 2])),
             "03_learnt_depth.png", dpi=90)
else:
    print("ours + learnt depth was not trained in this run")
del test_multi

# %% [markdown] tags=[]
# ## Reconstructions
# The paper's reconstruction figure: input views, then the 1D-LSTM, LSM + depth and ours after each
# view, and the ground truth (LSM's world-grid prediction is resampled into the first view's frame
# for display).

# %% tags=[]
show = {"1D-LSTM": "lstm", "LSM+depth": "lsm_depth", "ours": "grnn"}
for env in ENVIRONMENTS:
    batch = runs[env]["examples"]["reconstructions"]
    preds = {label: evaluation.reference_frame_probs(runs[env]["models"][name], batch, grid)
             for label, name in show.items() if name in runs[env]["models"]}
    viz.save(viz.reconstruction_figure(batch, preds, items=[0, 1], threshold=THRESHOLD),
             f"03_reconstructions_{env}.png", dpi=80)

# %% [markdown] tags=[]
# Reconstructions export as meshes (marching cubes at the IoU threshold, PLY, in the first view's
# frame) for any viewer:

# %% tags=[]
example = preds["ours"][0, -1, 0].numpy()
if (example >= THRESHOLD).any():
    ply = experiments.export_mesh(example, figures_dir() / "03_ours_multi_example.ply", threshold=THRESHOLD,
                                  extent=grid.extent)
    print(ply.name, ply.stat().st_size // 1024, "KiB")
else:
    print("the example reconstruction has no voxel above the threshold: nothing to export")

# %% [markdown] tags=[]
# **How the committed run was made.** This execution trained every model from empty checkpoints
# (14 December, 04:47-05:48 UTC, the line below and `run_costs.csv`): an empty `$GARNET_CACHE`
# with notebook 01's cached data linked in, on a quiet host (0.2% steal, the gauge at 2.18 TFLOP/s).
# It took 3663 s, 61.0 minutes, of which 3296 s of training, the tuning included: under the
# notebook's budget of 65 minutes. It peaked at 3.2 GB resident. Models are scored in bf16 as they
# were trained, and LSM once per test batch for both of its scores.
#
# **Against the previous committed run** (the fresh-clone `make reproduce` of the same morning, under
# the earlier caps: 71.0 minutes): the 13 trainings whose recipe did not change came out bit for bit
# the same (same seed, same bytes; compared parameter by parameter): ours in both environments, ours
# + learnt depth and its depthnet, LSM on single objects (the rule stopped it at 750 both times) and
# the 8 tuning runs. So did every number they score. The other five are the baselines whose cap is
# now lower: the 1D-LSTM (2000 iterations instead of 3000), LSM on two-object scenes and LSM+depth in
# both environments (750 instead of 1000). Each took the earlier run's path and stopped sooner: its
# held-out losses at the checks both runs made are the same to every printed digit. That saved 534 s
# of training and 7 of the 27 held-out checks.

# %% tags=[]
trained = [sum(h["seconds"]) for run in runs.values() for h in run["histories"].values() if not h.get("meta", {}).get("reused")]
trained += [r["seconds"] for r in (tuning["rows"] if TUNE else []) if r["seconds"] > 0]
n_runs = sum(len(run["histories"]) for run in runs.values()) + (len(tuning["rows"]) if TUNE else 0)
cost.finish(details=f"{len(trained)} of {n_runs} trainings ran ({sum(trained):.0f} s), the others reused cached checkpoints; "
                    + evalcache.summary(), caches=reports.cache_state(len(trained), n_runs, evalcache.stats()))
print(cost)
