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
# # 08 · Results at a glance: every table, the paper's claims, what it cost
#
# This notebook trains nothing. It reads back the tables that notebooks 03-07 wrote under `figures/`,
# each with our numbers, their 95% bootstrap intervals over test scenes and the paper's numbers, and
# the claims each of those notebooks decided on its own results (`<table>_claims.csv`). Then it lists
# what every notebook's run cost.
#
# Every claim of the paper's text is defined once (`garnet_lib.claims.CLAIMS`) and decided once, by
# one rule, in the notebook that has its per-sequence results: the difference the claim makes is taken
# per test sequence (both sides scored on the same sequences), and its mean gets a 95% bootstrap
# interval over test scenes. *holds* means the interval lies above 0 (above the claim's margin, for
# "by a wide margin"), *reversed* below 0, *not resolved* that it contains 0. This notebook only
# gathers those verdicts: *partly* means a claim's comparisons disagree (the evidence column says
# which is which), and *not run* that its notebook has not written its claims yet.

# %% tags=[]
import os

from IPython.display import Markdown, display

from garnet_lib import claims, crosskind, runcost, viz
from garnet_lib.utils import figures_dir

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # the profile whose run costs are listed
TABLES = ["table1", "table2", "table3", "table4", "table5"]  # the paper's tables, in its order
KEY_FIGURES = ["03_iou_per_view.png", "07_iou_per_view.png", "05_iou_curves.png", "04_table4.png",
               "06_sigma_curves.png"]
NOTEBOOK_ORDER = ["01_data_rendering", "02_unprojection_walkthrough", "03_recurrent_training",
                  "04_segmentation_clustering", "05_policy_learning", "06_noise_ablations", "07_room_scenes",
                  "08_results"]

# %% tags=[]
cost = runcost.RunCost("08_results", PROFILE)
found = [name for name in TABLES if (figures_dir() / f"{name}.csv").exists()]
print(f"tables found in {figures_dir().name}/: {', '.join(found) or 'none'}")
for name in TABLES:
    if name not in found:
        print(f"{name}: not written yet ({claims.TABLE_SOURCES[name]})")

# %% [markdown] tags=[]
# ## The paper's claims

# %% tags=[]
display(Markdown(claims.summary_table(figures_dir(), out_dir=figures_dir())))

# %% [markdown] tags=[]
# ## The paper's eight claims, before and after the last round of changes
# The summary above names each comparison; the workbook has always reported the paper's claims as
# eight (C1 to C8, `garnet_lib.claims.CLAIM_GROUPS`). Below, each one's verdict from this run beside
# the verdict of an earlier run: `figures/before/results_claims.csv` is a copy of the summary that
# run's notebook 08 wrote, with the commit its notebooks were executed at (before the held-out rule
# that can stop a run, each model's own threshold, tuning at a third of the cap, and the active
# policy's masked revisits and leave-one-out baseline). The full file, `figures/results_changes.csv`,
# also holds each comparison's difference with its interval, the paper's difference beside it, and
# the earlier run's evidence.

# %% tags=[]
display(Markdown(claims.change_table(figures_dir(), out_dir=figures_dir())))

# %% [markdown] tags=[]
# ## The same tables on another CPU kind
# On the same CPU kind, the same seed gives the same bytes. Across kinds it cannot: trainings round
# differently (bf16 where the CPU has it, fp32 on AVX2 alone) and Open3D's ray casting differs in
# the last bits, so the checkpoints differ and so do the numbers. What a reader may expect is
# agreement within the tables' 95% intervals, and the same verdicts. Before the figures folder was
# given over to a run on another kind, that run's tables were kept under `figures/kinds/<kind>/`
# (`python -m garnet_lib.crosskind snapshot`, with its `run_costs.csv`, which names its commits).
# Below, per table: how many of the numbers that have an interval in both runs have overlapping
# intervals, how many lie each within the other's interval, the largest difference, and how many of
# the claims' comparisons reach the same verdict (`figures/cross_kind_cells.csv` and
# `figures/cross_kind_claims.csv` hold every one).

# %% tags=[]
display(Markdown(crosskind.agreement(figures_dir(), out_dir=figures_dir(), profile=PROFILE)))

# %% [markdown] tags=[]
# ## The tables, ours beside the paper's
# Table 1 (notebook 03): IoU after 1-4 views. Table 2 (notebook 07): the room sub-scenes, the stand-in
# for SUNCG (the paper's rows are SUNCG, ours procedural rooms). Table 3
# (notebook 05): the active policy. Table 4 (notebook 04): segmentation and classification. Table 5
# (notebook 06): egomotion noise.

# %% tags=[]
for name in TABLES:
    path = figures_dir() / f"{name}.md"
    display(Markdown(f"### {name}\n\n" + (path.read_text() if path.exists() else
                                          f"*not written yet ({claims.TABLE_SOURCES[name]})*")))

# %% [markdown] tags=[]
# ## Key figures
# The figures as the notebooks saved them: IoU per view (notebook 03, the rooms of notebook 07, and the
# policies of notebook 05),
# Table 4 against the number of views (notebook 04), and IoU against the egomotion noise (notebook 06).

# %% tags=[]
missing = viz.show_saved(KEY_FIGURES)
print("not drawn yet:", ", ".join(missing) if missing else "none")

# %% [markdown] tags=[]
# ## What it cost
# Each notebook records its wall time and its peak resident memory in `figures/run_costs.csv` when it
# finishes (`garnet_lib.runcost.RunCost`), with the state of the caches it owns (its data sets or
# checkpoints): *empty* when it computed every one, *cached* when it reused every one (and computed
# its evaluations), *results* when it also read every evaluation back from the evaluation cache
# (`garnet_lib.evalcache`: results keyed by the networks' weights, the test data, `EVAL_VERSION` and
# the library versions, so any change of these recomputes them), *partial* when it did some of each. The table
# keeps each notebook's last run of each kind side by side; a notebook that owns no cache (02, 08)
# fills every kind, and one that evaluates nothing (01) has its *cached* run as its *results* one. A
# run from empty caches that took several sittings (`tools/sittings.py`: each resumed from the
# checkpoints the one before had written, so the last records *partial*) counts as one run from empty
# caches: the wall times of its sittings summed (`figures/run_segments.csv`), the memory and steal of
# the last, the only one that recorded them (`garnet_lib.runcost.recorded_runs`). The *total* row adds up the
# notebooks that have a row of that kind, so it is not one fresh-clone measurement, and a `-` marks a
# kind not recorded with this column yet. The aims are the whole `cpu` profile under 120 minutes
# from a fresh clone, under 10 with checkpoints cached, and every notebook under 4 GB. This machine is
# a virtual machine on a shared host, and its speed drifts: when the host is oversubscribed, part of
# its CPU time is *stolen* (given to other guests), and the same work takes longer. So each run also
# records the host's steal time over the run (`steal_pct`, from `/proc/stat`; `-` for runs recorded
# before it was), and a time measured at more than 10% steal says more about the host than about the
# notebook. The host can also slow this machine down with no steal showing at all, so each run also
# records a *host speed gauge* (`host_tflops`,
# `garnet_lib.runcost.host_speed_tflops`): the TFLOP/s of one bf16 conv3d, the workbook's main kernel,
# measured at the start and the end of the run (a fraction of a second). Compare a row's gauge with
# the others: half the gauge means about twice the time for the same work.

# %% tags=[]
runs = runcost.recorded_runs()  # run_costs.csv, a run over several sittings as one (run_segments.csv)
display(Markdown(runcost.costs_table(runs, PROFILE, order=NOTEBOOK_ORDER, out_dir=figures_dir())))
total = runcost.cost_rows([r for r in runs if r["profile"] == PROFILE], NOTEBOOK_ORDER)[-1]
n_nb = len(NOTEBOOK_ORDER)
for kind, aim, what in (("empty", 120, "from empty caches"), ("cached", 10, "checkpoints cached, evaluations computed"),
                        ("results", 10, "checkpoints and evaluations cached")):
    if total.get(kind + "_min") is None:
        print(f"{what}: no run recorded")
        continue
    done = total[kind + "_count"] == n_nb
    print(f"{what}: {total[kind + '_min']:.1f} min over "
          f"{total[kind + '_count']} of {n_nb} notebooks, peak {total[kind + '_gb']:.1f} GB; aim under {aim} min: "
          + ("met" if done and total[kind + "_min"] < aim else "not met" if total[kind + "_min"] >= aim
             else "not known yet (notebooks missing)")
          + (f" (measured with up to {total[kind + '_steal']:.0f}% host steal)"
             if (total.get(kind + "_steal") or 0) > 10 else "")
          + (f"; slowest host gauge among them {total[kind + '_tflops']:.2f} TFLOP/s"
             if total.get(kind + "_tflops") is not None else ""))

# %% tags=[]
cost.finish(details=f"{len(found)} tables read")
print(cost)
