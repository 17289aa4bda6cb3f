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
# IoU uses **each model's own threshold**, chosen on the val split (the fixed p ≥ 0.4 of 3D-R2N2 is
# shown beside it, below Table 1), on every model, against **the same ground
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

from garnet_lib import claims, evaluation, experiments, metrics, runcost, tables, viz
from garnet_lib.camera import Grid
from garnet_lib.carving import SpaceCarving
from garnet_lib.config import ENVIRONMENTS, budget, get_profile
from garnet_lib.utils import STUDIES_DIR, bf16_supported, figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads(),
      "| bf16 autocast:", bf16_supported("cpu"), "| cuda:", torch.cuda.is_available())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
MODELS = ["grnn", "lstm", "lsm", "lsm_depth"]  # trained on both environments
MULTI_ONLY = ["grnn_learnt_depth"]  # the paper reports learnt depth on two-object scenes
ITERATIONS = None  # iterations of ours (None: the profile's train.iterations)
BASELINE_MAX_ITERATIONS = None  # {model: cap}: baselines train until their held-out IoU stops improving, at most
                                # this (None: experiments.BASELINE_BUDGET, at least ours' wall-clock time each)
PRETRAIN_DEPTH = None  # depthnet iterations alone before ours + learnt depth (None: the profile's budget; 0: none)
FREEZE_DEPTHNET = True  # ours + learnt depth: keep the pretrained depthnet fixed while the 3D part adapts
LEARNT_DEPTH_INIT = "ours"  # ours + learnt depth's 3D part starts from "ours" (trained on true depth, then
                            # ITERATIONS on predicted depth) or "depthnet" (2 x ITERATIONS on predicted depth)
TUNE = True  # choose the baselines' settings on each environment's val split first (experiments.TUNING_GRID)
EVAL_WALKS = 2  # random test sequences per test scene
RETRAIN = False  # True: ignore cached checkpoints

# %% [markdown] tags=[]
# The parameters above are literals, so `papermill -p NAME VALUE` sets any of them; what follows
# from them is computed here. Each baseline's cap (`garnet_lib.experiments.BASELINE_BUDGET`) is meant
# to give it at least ours' wall-clock time: the 1D-LSTM, whose iteration is cheaper than ours', may
# train 8/3 of ours' iterations; LSM and LSM+depth, whose iterations cost more, as many as ours. The
# training table below gives each run's recorded time over ours', and the cell after it each model's
# cost per iteration over ours', data loading included (`tests/benchmarks/bench_models.py` prints the
# same ratios for the model step alone). The depthnet's step is 2D (64x64 images, batches of 8), so
# its many pretraining iterations (`PRETRAIN_DEPTH`) cost far less than as many of ours'.

# %% tags=[]
cost = runcost.RunCost("03_recurrent_training", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
THRESHOLD = profile.train.iou_threshold
it = ITERATIONS or profile.train.iterations
iterations = {name: ITERATIONS for name in MODELS + MULTI_ONLY if ITERATIONS}
caps, chunks = experiments.baseline_budget(it)  # at most, and how often the held-out IoU is checked
caps = BASELINE_MAX_ITERATIONS or caps
pretrain_depth = budget(profile.name).pretrain_depth(it) if PRETRAIN_DEPTH is None else PRETRAIN_DEPTH
if LEARNT_DEPTH_INIT == "depthnet":  # as many 3D iterations as ours' two stages
    iterations["grnn_learnt_depth"] = 2 * it
tuning = experiments.TUNING_GRID if TUNE else None
tuning_points = {n: experiments.tuning_point(caps[n], chunks[n]) for n in caps}
train_overrides = {"grnn_learnt_depth": {"freeze": ["depthnet"]}} if FREEZE_DEPTHNET else {}
grid = Grid.from_config(profile.data)
print(f"{profile.name}: grid {grid.size}^3, images {profile.data.image_size}^2, T = {profile.data.seq_len} views, "
      f"batch {profile.train.batch_size}, lr {profile.train.lr}, amp {profile.train.amp}, IoU threshold p >= {THRESHOLD}")
print(f"iterations: ours {it} (held-out IoU checked every {experiments.ours_checks(it)}); baselines until the "
      f"held-out IoU stops improving, at most {caps} (checked every {chunks}); depthnet pretraining {pretrain_depth}; "
      f"tuning {'at ' + str(tuning_points) if TUNE else 'off'}")

# %% [markdown] tags=[]
# ## A fair tuning of the baselines
# Occupied voxels are a few percent of the grid, and a model that pools a whole view into one vector
# (the 1D-LSTM) can settle on predicting empty space everywhere. So each baseline gets a small search
# (`garnet_lib.experiments.TUNING_GRID`): the occupancy loss's positive weight for all three, and the
# learning rate too for the 1D-LSTM. The search is part of each environment's training
# (`garnet_lib.experiments.tune`, called by `run_reconstruction`): every setting starts the very run
# it would train in full, under the held-out rule below, up to the first check at or past a third of
# its cap (`tuning_points` above). The setting with the best held-out IoU so far (on that
# environment's own val split, at its own best threshold, so the positive weight is judged together
# with the threshold it is scored at) goes on to the end of its run; the others stop there. Nothing
# is trained twice, and the test split is never looked at. Our model keeps the profile's defaults
# (it is not tuned). The tuning table follows the training below.

# %% [markdown] tags=[]
# ## Train and evaluate
# Each model is trained on random nearby-view sequences of the training split, with the occupancy
# cross-entropy at every view. **How long:** ours trains for the profile's fixed count (its recipe is
# not tuned: learning rate 1e-3, positive weight 2, batch 4; its held-out IoU is measured along the
# way for the learning curves, `garnet_lib.experiments.train_with_checks`, and the last model is
# kept, the very run the later notebooks reuse). Each *baseline* trains until its IoU on
# held-out scenes stops improving: the `val` split (scenes never trained or tested on, 4 walks each)
# is scored every `chunks[name]` iterations, at the model's best threshold, and training stops after
# two checks in a row that are not 1% above the best before them, or at the cap
# `BASELINE_MAX_ITERATIONS`; the best model measured is kept (`garnet_lib.experiments.train_until_plateau`;
# the table after the training says where each stopped, which iteration it kept, and why). A
# baseline that reaches the cap still improving was stopped by the budget, not the rule, after at
# least ours' wall-clock time (the training table's `time / ours'`; Table 1's note names it). Each
# baseline thus gets whichever comes first of two fair budgets: training until its held-out IoU
# stops improving, or at least the wall-clock time ours gets. Checkpoints are cached by config hash (a rerun reuses them; an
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
        learnt_depth_init=LEARNT_DEPTH_INIT, tuning=tuning)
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
if TUNE:
    display(Markdown(tables.tuning_table({env: run["tuning"] for env, run in runs.items()}, out_dir=figures_dir())))
    print("settings chosen:", {env: run["tuning"]["best"] for env, run in runs.items()})

# %% tags=[]
display(Markdown(tables.training_table({env: run["histories"] for env, run in runs.items()}, out_dir=figures_dir())))

# %% tags=[]
for env, run in runs.items():  # recorded seconds per iteration over ours' (what the baselines' caps rest on)
    per_it = {k: sum(h["seconds"]) / len(h["seconds"]) for k, h in run["histories"].items() if len(h["seconds"])}
    if per_it.get("grnn"):
        print(f"{env}: cost of an iteration over ours': "
              + ", ".join(f"{tables.label(k)} {s / per_it['grnn']:.2f}" for k, s in per_it.items() if k != "grnn"))

# %% tags=[]
viz.save(viz.loss_curves({env: run["histories"] for env, run in runs.items()}), "03_loss_curves.png")

# %% [markdown] tags=[]
# ### Learning curves: which method leads at each budget
# Every run's held-out checks (ours' too: its fixed count is checked every sixth of it, without being
# stopped), as IoU after view 1 and after the last view on the val split, at each check's best
# threshold, against the training wall-clock time recorded up to the check. A curve still rising at
# its right end was stopped by its budget, not by a plateau (the training table's last column).

# %% tags=[]
curves = tables.learning_curve_table({env: run["histories"] for env, run in runs.items()}, out_dir=figures_dir())
viz.save(viz.learning_curves(curves, last_view=profile.data.seq_len), "03_learning_curves.png")
for env in ENVIRONMENTS:  # who leads at the end of ours' time, and at the end of every run
    pts = [r for r in curves if r["env"] == env]
    ours_s = max((r["seconds"] for r in pts if r["model"] == "grnn"), default=None)
    if ours_s is not None:
        at = {m: max((r for r in pts if r["model"] == m and r["seconds"] <= ours_s), key=lambda r: r["seconds"],
                     default=None) for m in dict.fromkeys(r["model"] for r in pts)}
        print(f"{env}: within ours' {ours_s:.0f} s, val IoU view 1 / last: "
              + ", ".join(f"{tables.label(m)} {r['iou_view1']:.3f} / {r['iou_last']:.3f}" for m, r in at.items() if r))

# %% [markdown] tags=[]
# ### The recipe: learning-rate schedule and memories
# Two side studies of the recipe on single objects (cpu profile, `tools/studies.py`, its CSVs in
# `figures/studies/`; each run scored on val and test at every threshold), whatever profile this
# notebook runs:
# - **learning-rate schedule**: the constant rate against a warm-up of 50 iterations and a cosine decay
#   over the run, at the same budget, for ours and for LSM. One schedule serves every model.
# - **memories**: layer normalization in ours' ConvGRU (the authors' code has it), and in LSM's, and
#   LSM's memory as the original LSM's (32 channels and layer norm), each at equal wall-clock time: it
#   trains as many iterations as the profile's model does in its budget, from the step-time ratios
#   of `tests/benchmarks/bench_models.py --memories`.
#
# The cell after the tables prints each variant's difference from the recipe this notebook uses
# (the first row of each model), at each run's own val threshold.

# %% tags=[]
for study in ("lr_schedule", "memory"):
    found = tables.read_table(STUDIES_DIR, study)
    if found:
        display(Markdown(f"**{study}** (`figures/studies/{study}.csv`)\n\n" + tables.study_table(found)))
        for line in tables.study_deltas(found):
            print(line)
    else:
        print(f"{study}: not run (python tools/studies.py {study})")

# %% [markdown] tags=[]
# **What the workbook keeps.** The schedule stays *constant*: the cosine decay helps LSM and costs ours
# about as much (the differences above), so neither schedule wins for every model; and the held-out
# rule needs a rate that does not depend on where the run will stop (a cosine spans a known cap,
# while the rule, and notebook 09, stop where the held-out IoU plateaus). The memories stay as the
# paper's equations (16 channels, no normalization): at equal wall-clock time, layer norm leaves ours
# and LSM slightly lower, and the original LSM's memory, whose step costs several times LSM's here
# (`bench_models.py --memories`), gets so few iterations in that time that it ends far lower (the
# differences above). One caveat the table's note gives: the recorded seconds of ours' plain run are
# not its cost, as another training shared the cores then.

# %% [markdown] tags=[]
# ## Table 1
# Mean IoU over the test sequences after each view, ours beside the paper's; in brackets the 95%
# bootstrap interval over test scenes (`garnet_lib.metrics.bootstrap_ci`: 2000 resamples of the
# scenes, seeded; a scene's two walks are resampled together). `auc` is the mean over the four views
# (the area under the IoU-per-view curve), a summary the peers do not report.

# %% tags=[]
results = {env: {k: v for k, v in runs[env]["results"].items() if not k.endswith(experiments.FIXED)}
           for env in ENVIRONMENTS}
rows = tables.table1_rows(results, out_dir=figures_dir(), name="table1",
                          histories={env: runs[env]["histories"] for env in ENVIRONMENTS})
display(Markdown((figures_dir() / "table1.md").read_text()))

# %% [markdown] tags=[]
# Every model is scored at its own occupancy threshold: the one of 0.1, 0.2, ..., 0.9 with the best
# mean IoU after the last view on the val split (`garnet_lib.experiments.run_reconstruction`). A
# positive weight w in the training loss moves a model's calibrated probability p of a voxel whose
# true occupancy probability is q to wq / (wq + 1 - q), so one fixed threshold would score each model
# at a different effective threshold. The table below sets each model's own threshold beside the
# fixed one of the profile (`train.iou_threshold`, as 3D-R2N2).

# %% tags=[]
display(Markdown(tables.threshold_table(runs, THRESHOLD, out_dir=figures_dir())))

# %% tags=[]
viz.save(viz.iou_per_view_figure({env: {tables.label(k): metrics.mean_per_view(r) for k, r in results[env].items()}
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
display(Markdown(claims.table1_claims(results, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **Reading the claims.** A claim that does not hold here may say as much about the budget as about
# the models, so read it beside the training table: a baseline stopped at its cap was still
# improving, and the held-out rule stops after two checks without a gain, keeping the best model. The scale matters too: where ours starts higher after
# view 1 than the paper's, or gains less from the later views, every "after more views" gap moves
# with it. The cell below prints each claim's verdict, how LSM's training ended
# in each environment (the first claim is about LSM), and ours' IoU after view 1 and its gain from
# view 1 to 4 beside the paper's.

# %% tags=[]
for r in claims.summary_rows(claims.read_claims(figures_dir()), claims.claims_of("table1")):
    print(f"{r['verdict']}: {r['claim']}")
paper1 = tables.paper_table1()
for env in ENVIRONMENTS:
    lsm_h = runs[env]["histories"].get("lsm", {})
    if lsm_h.get("meta", {}).get("plateau"):
        print(f"{env}: LSM trained {len(lsm_h['seconds'])} iterations; {lsm_h['meta']['plateau']['reason']}")
    ours, paper = results[env].get("grnn"), paper1.get(env, {}).get(tables.label("grnn"))
    if ours is not None and paper is not None:
        pv = metrics.mean_per_view(ours)
        print(f"{env}: ours+gt depth after view 1 {pv[0]:.2f} (paper {paper[0]:.2f}), "
              f"from view 1 to 4 {pv[-1] - pv[0]:+.2f} (paper {paper[-1] - paper[0]:+.2f})")

# %% [markdown] tags=[]
# **With more training.** Whether these verdicts are the budget's or the methods' is the question of
# notebook 09 (`make longer`, hours, so not part of `make reproduce`): ours, LSM and LSM + depth on
# single objects, each with the setting above, trained until their held-out IoU plateaus or for 8
# times the lengths of this notebook. It asks whether LSM overtakes ours after view 1, and how far each
# method's gain from view 1 to view 4 grows. Its executed notebook is `notebooks/09_longer_training.ipynb`,
# its answers `figures/09_answers.csv` (with intervals, paired on this notebook's test sequences) and its
# table `figures/09_longer_training.md`; the README's results section quotes the answers.

# %% [markdown] tags=[]
# ### How much the later views change the 1D-LSTM's prediction
# In Table 1, compare the 1D-LSTM's IoU across the four views with ours'. A measurement on test
# sequences: how much its prediction changes after each later view, and how different its final
# prediction is from the one it makes when shown view 1 four times (images and pose), against the
# same numbers for ours and LSM + depth.

# %% tags=[]
sens = {}
for env in ENVIRONMENTS:
    batch = runs[env]["examples"]["sensitivity"]
    for name in ("lstm", "grnn", "lsm_depth"):
        if name in runs[env]["models"]:
            sens[env, name] = evaluation.view_sensitivity(runs[env]["models"][name], batch, THRESHOLD, grid=grid)
display(Markdown(tables.view_sensitivity_table(sens, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **How to read it.** The 1D-LSTM's pose input carries the view relative to the first (sin/cos of
# elevation, of the first elevation and of the relative azimuth), so a flat IoU curve is not a
# missing input. If its prediction changes from view to view about as much as ours does (last
# column: what views 2-4 add at view 4) while its IoU barely moves, its memory does integrate the
# later views but the change rarely matters. A likely reason, not measured here, is what a single
# pooled vector can encode: a blurred, roughly category-shaped volume, whose small changes rarely
# cross the threshold. The paper's own single-object 1D-LSTM curve is nearly flat too. The cell
# below prints the 1D-LSTM's gain from view 1 to 4 beside ours' and the paper's, the last column for
# both, and how its training ended (a cap reached means it was still improving).

# %% tags=[]
for env in ENVIRONMENTS:
    gains = {k: metrics.mean_per_view(results[env][k]) for k in ("lstm", "grnn") if k in results[env]}
    paper = paper1.get(env, {}).get(tables.label("lstm"))
    lstm_h = runs[env]["histories"].get("lstm", {})
    print(f"{env}: from view 1 to 4: " + ", ".join(f"{tables.label(k)} {v[-1] - v[0]:+.3f}" for k, v in gains.items())
          + (f", the paper's 1D-LSTM {paper[-1] - paper[0]:+.2f}" if paper is not None else "")
          + "; what views 2-4 add at view 4: "
          + ", ".join(f"{tables.label(k)} {sens[env, k]['later_views']:.4f}" for k in ("lstm", "grnn") if (env, k) in sens)
          + (f"; 1D-LSTM: {len(lstm_h['seconds'])} iterations, {lstm_h['meta']['plateau']['reason']}"
             if lstm_h.get("meta", {}).get("plateau") else ""))

# %% [markdown] tags=[]
# ### Per category

# %% tags=[]
for env in ENVIRONMENTS:
    display(Markdown(tables.per_category_table(results[env], env, out_dir=figures_dir())))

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
# **The aims, and the levers.** A depth error of at most one voxel, and ours + learnt depth at an IoU
# of at least 0.50 after view 4 (`AIMS` in the cell after the tables, which prints where this run
# stands). In the second table, the step from *predicted* to *true mask* is what the mask errors
# cost, the step to *true depth* what the depth errors cost, and the gap between *true both* and ours
# trained on true depth what fine-tuning on predicted depth cost the 3D part. The levers this notebook
# exposes: a longer depthnet pretraining (`PRETRAIN_DEPTH`; more iterations continue the cached run
# in place, so try it under a separate `GARNET_CACHE`), training the 3D part on predicted depth from
# the start (`LEARNT_DEPTH_INIT = "depthnet"`, for as many iterations as the two stages), and mirrored
# training images for the depthnet (`DepthNetPretrain(flip=True)`, whose docstring says how to run it).

# %% tags=[]
models_multi, test_multi = runs["multi"]["models"], runs["multi"].pop("test")  # its last use: released below
if "grnn_learnt_depth" in models_multi:
    quality = {}
    if "depthnet" in models_multi:
        quality["pretrained alone"] = evaluation.depth_quality(models_multi["depthnet"].depthnet, test_multi)
    tuned = "after fine-tuning" + (" (depthnet fixed)" if FREEZE_DEPTHNET else " (end to end)")
    quality[tuned] = evaluation.depth_quality(models_multi["grnn_learnt_depth"].depthnet, test_multi)
    display(Markdown(tables.depth_quality_table(quality, out_dir=figures_dir())))
    # what its depth and mask errors cost: the same network fed the true mask, the true depth, both
    # (its own depth and mask, at the fixed threshold: scored with Table 1's, already at hand)
    ablation = {"predicted": runs["multi"]["results"]["grnn_learnt_depth" + experiments.FIXED],
                **evaluation.learnt_input_ablation(models_multi["grnn_learnt_depth"], test_multi, THRESHOLD, grid,
                                                   variants=evaluation.LEARNT_INPUT_VARIANTS[1:],
                                                   batch_size=profile.train.batch_size)}
    display(Markdown(tables.learnt_input_table(ablation, reference=runs["multi"]["results"]["grnn" + experiments.FIXED],
                                                out_dir=figures_dir())))
    batch = experiments.example_batch(test_multi, [0, len(test_multi) // 2])
    depth = evaluation.first_view_depth(models_multi["grnn_learnt_depth"].depthnet, batch)
    viz.save(viz.learnt_depth_figure(batch, depth), "03_learnt_depth.png", dpi=90)
else:
    print("ours + learnt depth was not trained in this run")
del test_multi

# %% tags=[]
AIMS = {"depth error (voxels)": 1.0, "IoU after view 4": 0.50}  # the aims stated above
if "grnn_learnt_depth" in models_multi:
    for stage, q in quality.items():
        print(f"depthnet, {stage}: depth error {q['depth_abs_error']:.3f} units = {q['depth_abs_error'] / grid.voxel:.2f} "
              f"voxels (aim: at most {AIMS['depth error (voxels)']:g}), mask IoU {q['mask_iou']:.3f}")
    last = {v: float(metrics.mean_per_view(r)[-1]) for v, r in ablation.items()}
    print(f"ours + learnt depth after view 4: {last['predicted']:.3f} (aim: at least {AIMS['IoU after view 4']:.2f}); "
          + ", ".join(f"{v}: {x - last['predicted']:+.3f}" for v, x in last.items() if v != "predicted")
          + f"; ours + gt depth: {float(metrics.mean_per_view(runs['multi']['results']['grnn'])[-1]):.3f}")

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
# **What this run cost.** The cell below records this execution in `figures/run_costs.csv`, where
# notebook 08 gathers every notebook's: its wall time, the state of its caches (*empty* when every
# model was trained here), how many of its trainings ran and their recorded seconds (the tuning
# included) while the others reused cached checkpoints, the host's steal time and speed gauge over
# the run, and its peak memory. Models are scored in bf16 as they were trained, and LSM once per test
# batch for both of its scores.

# %% tags=[]
trained = runcost.ran_seconds(h for run in runs.values() for h in run["histories"].values())
losers = [r for run in runs.values() for r in run["tuning"]["rows"]  # tuning runs that stopped at the tuning point
          if r["setting"] != run["tuning"]["best"][r["model"]]]
trained += [r["seconds"] for r in losers if r["seconds"] > 0]
n_runs = sum(len(run["histories"]) for run in runs.values()) + len(losers)
cost.finish_runs(trained, n_runs, details="the others reused cached checkpoints")
print(cost)
