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
# # 06 · Sensitivity to egomotion errors: Table 5 and IoU against noise
#
# Our model warps every view into the first view's frame with the *relative* camera pose. The paper
# assumes that pose known, and then asks (Section 4, Table 5): what if the egomotion is wrong? It adds
# normal noise, zero mean, **sigma 5 degrees, to azimuth and elevation**. The noise is either
# **independent** per view, or **accumulating** (the error at view *i* is the error at view *i − 1*
# plus a fresh draw, as integrated odometry drifts). It tests two variants of the model on chairs:
# one trained without noise, one trained with independent noise.
#
# How the noise enters here (`garnet_lib.unproject.noise_angles`, `garnet_lib.noise_study`): only
# through the pose a model is *given*, as the batch key `angle_noise`, degrees per view. Our model
# warps view *t* with the rotation from the exact first view to the perturbed view *t*. The images,
# the depth, the masks, the ground truth and the first view (which defines the memory frame) stay
# exact, and every model is scored in the exact first view's frame. Test noise is fixed: each test
# sequence always gets the same standard-normal draws, scaled by sigma (and summed for accumulating
# noise). So every model, sigma and noise kind is compared on the same sequences with paired noise.
#
# Beyond the paper, IoU is plotted against sigma from 0 to 15 degrees for both variants and both
# noise kinds, with 95% intervals over test scenes. The same curve is drawn for **LSM** (notebook 03's
# model), which unprojects with *absolute* poses: for LSM the noise perturbs the absolute pose of views
# 2..T. The question is which architecture degrades more gracefully. Its world grid is resampled into
# the exact first view's frame, as in notebook 03.

# %% tags=[]
import os
import platform

import torch
from IPython.display import Markdown, display

from garnet_lib import claims, experiments, noise_study, runcost, viz
from garnet_lib.camera import Grid
from garnet_lib.config import budget, get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
CATEGORY = "chair"  # Table 5 is on chairs: the test sequences of the single-object scenes that show one
SIGMA = 5.0  # Table 5's noise, degrees on elevation and azimuth, for testing and for training
TRAIN_NOISE_MODE = "independent"  # the paper trains with independent noise
NOISE_ITERATIONS = None  # fine-tuning steps with noise from notebook 03's model (None: the profile's budget)
SIGMAS = [0.0, 2.5, 5.0, 10.0, 15.0]  # the sigma curves, degrees
EVAL_WALKS = 2  # random test sequences per test scene (notebook 03's test sequences)
WITH_LSM = True  # draw LSM's curve too
LSM_ITERATIONS = None  # None: the model notebook 03's held-out rule kept for its LSM (its cap if it has not run)
EXAMPLE_ITEM = 0  # the test sequence reconstructed under growing noise
RECON_SIGMAS = [0.0, 5.0, 10.0, 15.0]

# %% tags=[]
cost = runcost.RunCost("06_noise_ablations", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
THRESHOLD = profile.train.iou_threshold
grid = Grid.from_config(profile.data)
noise_iterations = NOISE_ITERATIONS or budget(profile.name).noise_iterations(profile.train.iterations)
train_noise = {"sigma_deg": SIGMA, "mode": TRAIN_NOISE_MODE}
# LSM's setting: the one notebook 03's tuning chose on single objects, read back from its runs' records
# (tuned here, as there, when notebook 03 has not run; figures/03_tuning.md)
lsm_setting = experiments.tune(profile, "single", {"lsm": experiments.TUNING_GRID["lsm"]}, seed=SEED)["best"]["lsm"] \
    if WITH_LSM else None
lsm = {"overrides": lsm_setting, "iterations": LSM_ITERATIONS} if WITH_LSM else None
print(f"{profile.name}: grid {grid.size}^3, images {profile.data.image_size}^2, T = {profile.data.seq_len} views, "
      f"IoU threshold p >= {THRESHOLD}; training noise {train_noise}, {noise_iterations} fine-tuning steps; "
      f"sigmas {SIGMAS} deg; LSM: {lsm_setting if WITH_LSM else 'not drawn'}")

# %% [markdown] tags=[]
# ## The two variants of our model
# **Trained without noise** is notebook 03's `grnn` on single objects, the very run
# (`train_model("grnn", profile, "single", seed=0)` reuses its cached checkpoint). **Trained with
# noise** is a design choice the paper does not spell out: here it is *fine-tuned from that
# checkpoint* (`init_from`) for `NOISE_ITERATIONS` more steps, with fresh independent noise of sigma
# 5° on every training sequence. Training it from scratch would cost another full training of
# notebook 03's model (its time is in notebook 03's training table); the fine-tuning keeps this
# notebook's budget small. The noise of a training sequence is a pure function of the run's seed and
# of the stream's (epoch, dataset index), so an interrupted run resumes with the same noise. The noise setting is part of the run's identity:
# a noisy run never reuses a clean checkpoint, and the clean runs keep their hashes. One caveat of the
# fine-tuning: the noise-trained model has seen `NOISE_ITERATIONS` more steps than the clean one, so
# the *exact-egomotion* row of Table 5 is where to see whether those steps alone changed it. LSM is
# notebook 03's run with the tuned setting (reused from the cache).

# %% tags=[]
models = noise_study.train_models(profile, "single", seed=SEED, iterations=noise_iterations, train_noise=train_noise,
                                  lsm=lsm)
for key, (model, hist) in models.items():
    meta = hist["meta"]
    print(f"{key}: {len(hist['seconds'])} iterations, {'reused' if meta.get('reused') else 'trained'} "
          f"({sum(hist['seconds']):.0f} s recorded), pose noise {meta.get('pose_noise')}, "
          f"init {meta.get('init')}, checkpoint {os.path.basename(os.path.dirname(meta['checkpoint']))}")

# %% [markdown] tags=[]
# ## The test sequences
# Notebook 03's fixed test sequences of the single-object test scenes, restricted to those that show
# a chair. Every model and every noise setting is scored on exactly these sequences.

# %% tags=[]
test = noise_study.category_subset(experiments.test_dataset(profile, "single", seed=SEED, walks_per_scene=EVAL_WALKS),
                                   CATEGORY)
print(f"{len(test)} {CATEGORY} test sequences of {len(set(i % test.base.n_scenes for i in test.items))} scenes")

# %% [markdown] tags=[]
# ## Every model under every noise
# Each model is evaluated once per (noise kind, sigma), on the same sequences with paired noise;
# sigma 0 is exact egomotion, shared by the two kinds. Table 5 is the column at sigma 5.

# %% tags=[]
sweep = noise_study.noise_sweep({k: m for k, (m, _) in models.items()}, test, SIGMAS, THRESHOLD, grid,
                                batch_size=profile.train.batch_size)

# %% [markdown] tags=[]
# ## Table 5
# IoU after the last view (4 views on this profile), ours beside the paper's. In brackets the 95%
# bootstrap interval over test scenes (`garnet_lib.metrics.bootstrap_ci`, a scene's sequences
# resampled together). LSM has no column in the paper; it stands here for comparison.

# %% tags=[]
table5 = noise_study.table5_results(sweep, SIGMA)
rows = noise_study.table5_rows(table5, out_dir=figures_dir(), name="table5")
display(Markdown((figures_dir() / "table5.md").read_text()))

# %% [markdown] tags=[]
# ### The paper's claims, checked
# The paper reads two things from Table 5. The model "degrades gracefully with noise in egomotion
# estimation". And "when trained with such noise, it becomes more resistant to such errors". Each is
# checked below as a paired IoU difference after the last view, with its 95% interval over scenes:
# *holds* when the interval is above 0, *reversed* below 0, *not resolved* when it contains 0.
# *Degrades* compares exact with noisy egomotion. *Gracefully* is made testable this way: with noisy
# poses, do the later views still add, i.e. is IoU after the last noisy view above IoU after the
# first view (which no noise touches)? A model that degrades gracefully keeps some benefit from
# integrating views. *Retains* is the noisy IoU as a fraction of the exact one. *Recovers* is the
# gain from training with noise as a fraction of the loss the noise caused the clean model.

# %% tags=[]
display(Markdown(noise_study.table5_claims(table5, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **How to read Table 5.** In one column, a noisy row against the exact one is what the noise costs;
# in one noisy row, the two columns are what training with noise recovers; the paper's numbers stand
# beside. Under accumulating noise the error at the last view is the sum of T − 1 draws, a standard
# deviation of √(T − 1) × sigma, and views that far out of alignment can hurt more than they add:
# *gracefully* asks whether they still add. The exact-egomotion row shows what the fine-tuning alone
# did to the noise-trained model: below the clean one there, it traded accuracy with exact poses for
# robustness, and the sigma curves below show where the trade pays. The cell below prints each
# recorded comparison with its note, and that last view's standard deviation.

# %% tags=[]
for r in claims.read_claims(figures_dir()).get("table5", []):
    print(f"{r['verdict']}: {r['claim']} | {r['setting']}: {r['comparison']} {r['mean']:+.3f} "
          f"[{r['lo']:+.3f}, {r['hi']:+.3f}]" + (f"; {r['note']}" if r["note"] else ""))
T_views = profile.data.seq_len
print(f"accumulating noise: the error at view {T_views} is the sum of {T_views - 1} draws of sigma {SIGMA:g}°, "
      f"a standard deviation of {(T_views - 1) ** 0.5 * SIGMA:.1f}°")

# %% [markdown] tags=[]
# ## IoU against the noise sigma
# The curves below go beyond the paper: IoU after the last view for sigma 0 to 15 degrees, both noise
# kinds, our two variants and LSM, with 95% intervals shaded; the crosses are the paper's Table 5.
# The table gives each point's paired drop from sigma 0 and the fraction of IoU retained. Its last
# column compares a model's drop with that of ours trained without noise (paired, same sequences and
# noise): above 0, the model loses more than ours does.

# %% tags=[]
curves = noise_study.degradation_rows(sweep, reference="grnn")
display(Markdown(noise_study.noise_curve_table(curves, out_dir=figures_dir(), name="06_sigma_curves")))

# %% tags=[]
viz.save(viz.noise_curves_figure(curves, paper=noise_study.paper_curve_points(noise_study.paper_table5(), SIGMA)),
         "06_sigma_curves.png")

# %% [markdown] tags=[]
# **How to read the curves.** A curve without a cliff degrades smoothly; a flatter curve keeps more
# of its exact-egomotion IoU (*retained*); where the noise-trained curve crosses the clean one,
# training with noise starts to pay, and below the crossing the clean model is the better one. LSM
# unprojects with absolute poses, so its curve asks which architecture degrades more gracefully. Read
# its level with its slope: a model that gains little from views 2-4 in the first place (notebook
# 03's Table 1) has little to lose when they are misaligned. The cell below prints each curve at
# sigma 0 and at the largest sigma (IoU, retained, and its drop minus ours' where paired), and the
# sigmas at which the noise-trained model is above the clean one.

# %% tags=[]
label = noise_study.NOISE_MODEL_LABELS
for r in curves:
    if r["sigma"] in (0.0, max(SIGMAS)):
        print(f"{label.get(r['model'], r['model'])}, {r['mode']} noise, sigma {r['sigma']:g}°: IoU {r['iou']:.2f}, "
              f"retained {r['retained']:.0%}" + (f", drop minus ours' {r['vs_reference']:+.3f} "
                                                 f"[{r['vs_reference_lo']:+.3f}, {r['vs_reference_hi']:+.3f}]"
                                                 if r["sigma"] > 0 and "vs_reference" in r else ""))
by = {(r["model"], r["mode"], r["sigma"]): r["iou"] for r in curves}
for mode in dict.fromkeys(r["mode"] for r in curves):
    above = [s for s in SIGMAS if ("grnn_noise", mode, s) in by and by["grnn_noise", mode, s] > by["grnn", mode, s]]
    print(f"{mode} noise: {label['grnn_noise']} above {label['grnn']} at sigma "
          + (", ".join(f"{s:g}°" for s in above) or "none tested"))

# %% [markdown] tags=[]
# ## One reconstruction under growing noise
# One chair test sequence, reconstructed by ours trained without noise after all its views, under
# growing noise of each kind: the same fixed noise the sweep used for this sequence, scaled by sigma.

# %% tags=[]
recon = noise_study.reconstructions_under_noise(models["grnn"][0], test, EXAMPLE_ITEM, RECON_SIGMAS, grid=grid)
viz.save(viz.noise_reconstruction_figure(recon, THRESHOLD), "06_reconstruction_noise.png", dpi=80)

# %% tags=[]
# this notebook owns the noise fine-tuning; ours and LSM are notebook 03's, counted only if trained here
owned = 1 + sum(not models[k][1]["meta"].get("reused") for k in ("grnn", "lsm") if k in models)
cost.finish_runs(runcost.ran_seconds(h for _, h in models.values()), owned,
                 details=f"{len(test)} test sequences, {len(SIGMAS)} sigmas x 2 noise kinds x {len(models)} models")
print(cost)
