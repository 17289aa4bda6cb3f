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
# # 09 · With more training: does Table 1 change?
#
# Notebook 03 gives every model of Table 1 about the same wall-clock budget: ours a fixed count, each
# baseline at most a cap of at least ours' time. On that budget, two of the paper's readings come out
# differently from the paper: LSM does not outperform ours after the first view, and each method's
# gain from view 1 to view 4 is small. Either could be the budget rather than the method: the
# original LSM trained 100k iterations, ours here a few hundred.
#
# This notebook trains **ours, LSM and LSM + depth on single objects** until their held-out IoU
# plateaus, or for 8 times notebook 03's length, whichever comes first (`garnet_lib.longer`). The
# rule is notebook 03's (IoU after the last view on the val split at each check's best threshold;
# stop after two checks without a 1% gain; keep the best), with a longer chunk: a check every half of
# ours' count. Every model keeps notebook 03's setting (ours its recipe, a baseline the setting
# notebook 03's tuning chose). The runs live in a folder of their own, so notebook 03's are never
# touched, and they train round-robin a chunk at a time: `SECONDS` limits one execution, and the next
# execution goes on from the last check, so several shorter executions complete the study.
#
# It is **not** part of `make reproduce` (its budget is hours, not minutes): `make longer` executes
# it in place on the cpu profile. It needs notebook 03's runs (its second budget, and the tuned
# settings). The answers, both on the same test sequences as Table 1, paired:
# 1. With enough training, does LSM (or LSM + depth) overtake ours after view 1?
# 2. How far does each method's gain from view 1 to view 4 grow with it?

# %% tags=[]
import os
import platform

import torch
from IPython.display import Markdown, display

from garnet_lib import claims, experiments, longer, runcost, tables, viz
from garnet_lib.camera import Grid
from garnet_lib.config import get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads(),
      "| cuda:", torch.cuda.is_available())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
ENV = "single"  # the environment of the study
SECONDS = None  # wall-clock seconds of training for this execution (None: until every run stops)
EVAL_WALKS = 2  # random test sequences per test scene (Table 1's)

# %% tags=[]
cost = runcost.RunCost("09_longer_training", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
grid = Grid.from_config(profile.data)
plan = longer.plan(profile)
over = longer.settings(profile, ENV, seed=SEED)
for m, p in plan.items():
    print(f"{tables.label(m)}: at most {p['cap']} iterations ({longer.FACTOR} x notebook 03's {p['notebook03_cap']}), "
          f"held-out IoU checked every {p['chunk']}; setting {over[m] or 'the profile recipe'}")

# %% [markdown] tags=[]
# ## Train
# One chunk of each unfinished run in turn, until each stops or `SECONDS` run out. The table after it
# gives each run's checks so far and why it stopped.

# %% tags=[]
val = experiments.val_dataset(profile, ENV, seed=SEED)
runs = longer.train(profile, ENV, val, seed=SEED, seconds=SECONDS, over=over)
finished = all(r["finished"] for r in runs.values())
print("every run finished" if finished else
      "not finished: " + ", ".join(tables.label(m) for m, r in runs.items() if not r["finished"])
      + " (execute again to go on from the last check)")
short = longer.notebook03_models(profile, ENV, seed=SEED, over=over)
missing = [m for m, mh in short.items() if mh is None]
print("notebook 03's runs:", "all found" if not missing else f"missing {missing}: execute notebook 03 first")

# %% tags=[]
histories = {"longer": {m: r["history"] for m, r in runs.items() if r["history"] is not None},
             "notebook 03": {m: mh[1] for m, mh in short.items() if mh is not None}}
display(Markdown(tables.training_table({f"{ENV}, {b}": hs for b, hs in histories.items()},
                                       out_dir=figures_dir(), name="09_training")))

# %% [markdown] tags=[]
# ## Learning curves
# Held-out IoU after view 1 and after the last view against training time, every check of the longer
# runs (the notebook 03 runs are the first part of the same curves: the same recipe, the same data).

# %% tags=[]
curves = tables.learning_curve_table({ENV: histories["longer"]}, out_dir=figures_dir(), name="09_learning_curves")
viz.save(viz.learning_curves(curves, last_view=profile.data.seq_len), "09_learning_curves.png")

# %% [markdown] tags=[]
# ## Test IoU at both budgets
# Every model at its own val threshold (that of its kept check), on Table 1's test sequences.

# %% tags=[]
test = experiments.test_dataset(profile, ENV, seed=SEED, walks_per_scene=EVAL_WALKS)
results = longer.evaluate({"notebook 03": short, "longer": {m: (r["model"], r["history"]) for m, r in runs.items()}},
                          test, grid, batch_size=profile.train.batch_size)
rows = longer.summary_rows(results, histories)
display(Markdown(longer.summary_table(rows, profile.data.seq_len, out_dir=figures_dir())))

# %% [markdown] tags=[]
# ## The answers
# Each difference per test sequence, paired, with a 95% bootstrap interval over scenes: *holds* when
# the interval is above 0, *reversed* below, *not resolved* when it contains 0.

# %% tags=[]
answers = longer.questions(results, ENV)
display(Markdown(claims.claims_markdown(answers, digits=3)))
tables.write_table(answers, claims.CLAIM_COLUMNS, figures_dir(), "09_answers")
for r in answers:
    print(f"{r['verdict']}: {r['comparison']} ({r['view']}) {r['mean']:+.3f} [{r['lo']:+.3f}, {r['hi']:+.3f}]"
          + ("" if finished else " (runs not finished)"))

# %% tags=[]
cost.finish_runs([r["seconds"] for r in runs.values() if r["seconds"] > 0], len(runs),
                 details="every run finished" if finished else "not finished: execute again to go on")
print(cost)
