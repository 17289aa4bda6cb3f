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

from garnet_lib import evalcache, experiments, noise_study, reports, viz
from garnet_lib.camera import Grid
from garnet_lib.config import get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
CATEGORY = "chair"  # Table 5 is on chairs: the test sequences of the single-object scenes that show one
SIGMA = 5.0  # Table 5's noise, degrees on elevation and azimuth, for testing and for training
TRAIN_NOISE_MODE = "independent"  # the paper trains with independent noise
NOISE_ITERATIONS = None  # fine-tuning steps with noise from notebook 03's model (None: 1/3 of the profile's)
SIGMAS = [0.0, 2.5, 5.0, 10.0, 15.0]  # the sigma curves, degrees
EVAL_WALKS = 2  # random test sequences per test scene (notebook 03's test sequences)
WITH_LSM = True  # draw LSM's curve too
LSM_POS_WEIGHT = 5.0  # the setting notebook 03's tuning chose for LSM (figures/03_tuning.md)
LSM_ITERATIONS = None  # None: where notebook 03's held-out rule stopped its LSM (its cap if it has not run)
EXAMPLE_ITEM = 0  # the test sequence reconstructed under growing noise
RECON_SIGMAS = [0.0, 5.0, 10.0, 15.0]

# %% tags=[]
cost = reports.RunCost("06_noise_ablations", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
THRESHOLD = profile.train.iou_threshold
grid = Grid.from_config(profile.data)
noise_iterations = NOISE_ITERATIONS or max(1, profile.train.iterations // 3)
train_noise = {"sigma_deg": SIGMA, "mode": TRAIN_NOISE_MODE}
lsm = {"overrides": {"pos_weight": LSM_POS_WEIGHT},
       "iterations": LSM_ITERATIONS} if WITH_LSM else None
print(f"{profile.name}: grid {grid.size}^3, images {profile.data.image_size}^2, T = {profile.data.seq_len} views, "
      f"IoU threshold p >= {THRESHOLD}; training noise {train_noise}, {noise_iterations} fine-tuning steps; "
      f"sigmas {SIGMAS} deg")

# %% [markdown] tags=[]
# ## The two variants of our model
# **Trained without noise** is notebook 03's `grnn` on single objects, the very run
# (`train_model("grnn", profile, "single", seed=0)` reuses its cached checkpoint). **Trained with
# noise** is a design choice the paper does not spell out: here it is *fine-tuned from that
# checkpoint* (`init_from`) for `NOISE_ITERATIONS` more steps, with fresh independent noise of sigma
# 5° on every training sequence. Training it from scratch would cost another full training (about 6
# minutes of CPU on this profile, against the 8-minute budget of this notebook). The noise of a
# training sequence is a pure function of the run's seed and of the stream's (epoch, dataset index),
# so an interrupted run resumes with the same noise. The noise setting is part of the run's identity:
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
rows = reports.table5_rows(table5, out_dir=figures_dir(), name="table5")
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
claims = noise_study.table5_claims(table5, reports.paper_table5())
display(Markdown(reports.table5_claims_table(claims, out_dir=figures_dir(), name="table5_claims")))

# %% [markdown] tags=[]
# **What Table 5 says, in the committed cpu run.** Trained without noise, ours loses 0.06 IoU under
# independent noise of 5° (0.66 to 0.60, 91% retained) and 0.10 under accumulating noise (to 0.56, 84%).
# The paper loses 0.08 under both, from 0.64. *Degrades* holds for both kinds. *Gracefully* holds for
# independent noise: the noisy later views still add 0.025 over the first view. It is **reversed** for
# accumulating noise: after four views with drifting poses the clean model is 0.02 *below* its own
# first view. The error at view 4 is the sum of three draws, a standard deviation of √3 × 5° ≈ 8.7°,
# and views that far out of alignment hurt more than they add.
#
# Training with noise: under accumulating noise the noise-trained model is 0.04 better than the clean
# one (it recovers 38% of the loss), so the claim holds. Under independent noise its gain, +0.006, is
# not resolved. Part of the reason is visible in the first row: with exact poses the noise-trained
# model is 0.03 below the clean one (0.63 against 0.66; the paper has 0.63 against 0.64). The
# fine-tuning traded accuracy with exact poses for robustness, and at 5° independent noise the two
# effects cancel. The sigma curves below show where the trade pays.

# %% [markdown] tags=[]
# ## IoU against the noise sigma
# The curves below go beyond the paper: IoU after the last view for sigma 0 to 15 degrees, both noise
# kinds, our two variants and LSM, with 95% intervals shaded; the crosses are the paper's Table 5.
# The table gives each point's paired drop from sigma 0 and the fraction of IoU retained. Its last
# column compares a model's drop with that of ours trained without noise (paired, same sequences and
# noise): above 0, the model loses more than ours does.

# %% tags=[]
curves = noise_study.degradation_rows(sweep, reference="grnn")
display(Markdown(reports.noise_curve_table(curves, out_dir=figures_dir(), name="06_sigma_curves")))

# %% tags=[]
viz.save(viz.noise_curves_figure(curves, paper=noise_study.paper_curve_points(reports.paper_table5(), SIGMA)),
         "06_sigma_curves.png")

# %% [markdown] tags=[]
# **What the curves say.** Ours trained without noise degrades smoothly, without a cliff. At 15° it
# keeps 75% of its exact-egomotion IoU under independent noise (0.49) and 69% under accumulating noise
# (0.46). Trained with 5° noise, its curves are much flatter: 90% and 88% retained at 15°. They cross
# the clean model's between 2.5° and 5° for independent noise and by 2.5° for accumulating noise. Beyond the
# crossing the noise-trained model is the better one; with exact or nearly exact poses the clean one
# is.
#
# LSM degrades least in relative terms: 95% and 94% retained at 15°. Its drop is 0.15 and 0.19 smaller
# than ours' there, with intervals clear of 0. But it starts much lower: 0.27 on chairs with exact
# poses, below ours at 15° of accumulating noise (0.46). Its flat curve says as much about how little
# LSM gains from views 2-4 at this scale (notebook 03: +0.04 on single objects) as about absolute
# poses. A model that leans less on the later views has less to lose when they are misaligned. At
# this scale, then, LSM degrades more gracefully, and ours stays far more accurate at every sigma
# tested.

# %% [markdown] tags=[]
# ## One reconstruction under growing noise
# One chair test sequence, reconstructed by ours trained without noise after all its views, under
# growing noise of each kind: the same fixed noise the sweep used for this sequence, scaled by sigma.

# %% tags=[]
recon = noise_study.reconstructions_under_noise(models["grnn"][0], test, EXAMPLE_ITEM, RECON_SIGMAS, grid=grid)
viz.save(viz.noise_reconstruction_figure(recon, THRESHOLD), "06_reconstruction_noise.png", dpi=80)

# %% tags=[]
trained = [sum(h["seconds"]) for _, h in models.values() if not h["meta"].get("reused")]
# this notebook owns the noise fine-tuning; ours and LSM are notebook 03's, counted only if trained here
owned = 1 + sum(not models[k][1]["meta"].get("reused") for k in ("grnn", "lsm") if k in models)
cost.finish(details=f"{len(trained)} trainings ran ({sum(trained):.0f} s), {len(test)} test sequences, "
                    f"{len(SIGMAS)} sigmas x 2 noise kinds x {len(models)} models; " + evalcache.summary(),
            caches=reports.cache_state(len(trained), owned, evalcache.stats()))
print(cost)
