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
# # 05 · Active view selection with REINFORCE: Table 3, IoU curves and trajectories
#
# The paper's last experiment (Section 4, "Active view selection", Table 3): instead of walking at
# random, an observer *chooses* where to look next. From a given first view it makes 3 moves, each to
# an **adjacent** view of the 3 × 18 view sphere (the 8 moves of `garnet_lib.camera.ACTIONS`:
# ±20° of azimuth, ±20° of elevation and the 4 diagonals). Its policy is trained with REINFORCE. The
# reward is the *increase* of reconstruction IoU from each view to the next. Table 3 reports the
# percent increase of IoU over the single-view reconstruction after views 2, 3 and 4, for single
# objects and for two-object scenes.
#
# The rules here (all in the package `garnet_lib/policy/`; its docstring states them once):
#
# - **The reconstruction** is notebook 03's `grnn` (ours with ground-truth depth), trained on random
#   walks and *frozen*. It is fed one view at a time: unprojected into the first view's frame, one GRU
#   step from the previous memory, decoded. IoU is computed at the profile's threshold, in fp32 from
#   the logits, against the ground truth in the first view's frame.
# - **Moves off the sphere are masked.** From the top or bottom ring, the 3 moves whose elevation part
#   would leave the sphere cannot be chosen (5 valid moves there, 8 on the middle ring). The mask is
#   `ViewSphere.action_mask`; the environment refuses a masked move rather than clamping it into a
#   repeat.
# - **A revisit is allowed but earns nothing.** Moving back to a view already seen adds no
#   observation. The memory and the reconstruction stay as they are, so the reward is exactly 0, and
#   a policy has to learn to avoid it.
# - **REINFORCE** with a baseline: a running mean of the return of each step, the advantage divided by
#   a running standard deviation of the returns (no critic; the paper's "Monte Carlo baseline"). Plus
#   an entropy bonus; Adam; gradient norm clipped at 10. Actions are sampled in training and taken
#   by arg-max at test. Three seeds; every number of the active policy is a mean and standard
#   deviation over them.
# - **Baselines**, all on the same test scenes from the same first views:
#   - *random*: notebook 03's walks (`ViewSphere.random_walk`), averaged over 20 walks per first view;
#   - *oneway*: the same move at every step, bouncing off the top and bottom rings, with the
#     direction chosen on the val split;
#   - *1-step greedy*: the move with the largest immediate IoU gain (it sees the ground truth);
#   - *oracle*: the best final IoU over **all** valid trajectories, searched exhaustively, and the
#     paper's oracle, the best of 100 sampled walks.
#
#   The exhaustive search shares the GRU state of common prefixes: one GRU step and one decode per
#   node of the tree of action sequences. That is at most 1 + 8 + 64 + 512 nodes; with the mask, a
#   middle-ring first view has 296 valid trajectories and 273 nodes that see a new view, and a top or
#   bottom one 206 and 195. Running each trajectory from scratch costs about 4 steps and decodes per
#   trajectory instead (`tests/benchmarks/bench_policy.py` measures both). Every node is decoded, so
#   greedy, oneway, random and both oracles are look-ups in the same tree.

# %% tags=[]
import os
import platform

import numpy as np
import torch
from IPython.display import Markdown, display

from garnet_lib import claims, data, policy, runcost, tables, viz
from garnet_lib import config
from garnet_lib.config import get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0  # the seed of the test episodes' first views and of the random walks
POLICY_SEEDS = [0, 1, 2]  # the paper trains with three seeds
ENVS = ["single", "multi"]
N_VIEWS = 4  # the first view and 3 moves
BATCH_EPISODES = 8  # episodes per REINFORCE update
LR = 1e-3  # Adam
ENTROPY_WEIGHT = 0.01
GRAD_CLIP = 10.0
N_RANDOM = 20  # random walks averaged per test episode (the random baseline)
N_ORACLE_SAMPLES = 100  # the paper's sampled oracle
TRAJECTORY_EPISODES = 3  # test episodes (two-object scenes) whose trajectories are drawn

# %% tags=[]
cost = runcost.RunCost("05_policy_learning", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
budget = config.budget(profile.name)  # episodes, test and val scenes and first views
cfg = policy.PolicyConfig(episodes=budget.policy_episodes, batch_episodes=BATCH_EPISODES, lr=LR,
                          entropy_weight=ENTROPY_WEIGHT, grad_clip=GRAD_CLIP, n_views=N_VIEWS)
print(f"{profile.name}: grid {profile.data.grid_size}^3, images {profile.data.image_size}^2, IoU threshold "
      f"p >= {profile.train.iou_threshold}; policy fc {profile.model.policy_fc}; {cfg}")
print(f"test: {budget.policy_test_scenes} scenes x {budget.policy_first_views} first views per environment; "
      f"val (oneway): {budget.policy_val_scenes} scenes x {budget.policy_val_first_views} first views")

# %% [markdown] tags=[]
# ## The frozen reconstruction and the three splits
# `train_model("grnn", profile, env, seed=0)` without overrides: notebook 03's run, whose cached
# checkpoint is loaded, never retrained. Its hash and iteration count enter the identity of every
# policy trained on it, so a new reconstruction never reuses an old policy. The policies train on
# the train split's scenes, the oneway direction is chosen on the val split's, and everything is
# scored on the test split's.

# %% tags=[]
recon = {env: policy.reconstruction_model(profile, env) for env in ENVS}
envs = {env: policy.make_envs(profile, recon[env][0], env, splits=("val", "test")) for env in ENVS}
for env in ENVS:
    print(f"{env}: grnn {recon[env][1]}; scenes train {data.get_split(profile, env, 'train').n_scenes}, "
          f"val {envs[env]['val'].dataset.n_scenes}, test {envs[env]['test'].dataset.n_scenes}")

# %% [markdown] tags=[]
# ## Training the policies
# Three seeds per environment. Each episode draws a train scene and a first view uniformly, then
# samples 3 moves from the policy among the valid ones; `BATCH_EPISODES` episodes make one update.
# Each run is cached under its own hash, reused when it exists and is finished. An interrupted run
# leaves no file under the real name.

# %% tags=[]
policies = {}
for env in ENVS:  # one environment's training scenes in memory at a time
    train_env = policy.make_envs(profile, recon[env][0], env, splits=("train",))["train"]
    policies[env] = policy.train_policies(train_env, profile, env, POLICY_SEEDS, recon[env][1], cfg)
    del train_env
for env in ENVS:
    for s, (_, h) in policies[env].items():
        print(f"{env} seed {s}: {h['episodes'][-1]} episodes, {'reused' if h['meta']['reused'] else 'trained'} "
              f"({sum(h['seconds']):.0f} s, {h['episodes'][-1] / max(sum(h['seconds']), 1e-9):.1f} episodes/s), "
              f"return {np.mean(h['return'][:5]):.3f} -> {np.mean(h['return'][-5:]):.3f}, "
              f"revisits {np.mean(h['revisits'][:5]):.2f} -> {np.mean(h['revisits'][-5:]):.2f}")

# %% [markdown] tags=[]
# ### Reward during training
# The return of an episode is the IoU gained over its 3 moves. Below: the mean over the three seeds
# (moving average over 10 updates), with the range of the seeds shaded.

# %% tags=[]
viz.save(viz.reward_curves({env: {s: h for s, (_, h) in policies[env].items()} for env in ENVS}),
         "05_reward_curves.png")

# %% [markdown] tags=[]
# ## The oneway direction, chosen on the val split
# The paper's *oneway* moves "along the same direction at each timestep". Which direction is a choice,
# so it is made on held-out val scenes, never on test. Below: the val IoU after the last view of each
# of the 8 directions. A direction with an elevation part bounces off the top or bottom ring.

# %% tags=[]
oneway = {env: policy.val_oneway(envs[env]["val"], budget.policy_val_scenes, budget.policy_val_first_views, N_VIEWS, SEED)
          for env in ENVS}
display(Markdown(policy.oneway_table(oneway, out_dir=figures_dir(), name="05_oneway_val")))

# %% [markdown] tags=[]
# ## Every policy on the same test episodes
# For each test scene and each of its first views, drawn uniformly from the 54 with a fixed seed: one
# exhaustive search (the tree gives random, oneway, greedy and both oracles), and one arg-max
# rollout of each trained policy.

# %% tags=[]
results = {env: policy.evaluate_test(envs[env]["test"], budget.policy_test_scenes, budget.policy_first_views, policies[env],
                                     oneway[env]["best"], N_VIEWS, N_RANDOM, N_ORACLE_SAMPLES, SEED)
           for env in ENVS}
for env, res in results.items():
    print(f"{env}: {len(res['scene'])} episodes ({len(set(res['scene']))} scenes x {budget.policy_first_views} first "
          f"views), evaluated in {res['seconds']:.0f} s when computed; exhaustive search {res['gru_steps'].mean():.0f} GRU steps per episode "
          f"(at most 8 + 64 + 512 + 1)")

# %% [markdown] tags=[]
# ## Table 3
# Percent increase of the mean IoU after views 2, 3 and 4 over the mean single-view IoU (a ratio of
# means), ours beside the paper's. The active policy is a mean ± standard deviation over its three
# seeds. The paper's *oracle* row is its 100-sample oracle. The paper gives random and oneway only in
# its supplementary material (not available here), and has no exhaustive oracle.

# %% tags=[]
table3 = policy.table3_rows(results, out_dir=figures_dir(), name="table3")
display(Markdown(policy.table3_markdown(figures_dir(), "table3")))

# %% [markdown] tags=[]
# ### The paper's claims, checked
# The paper reads Table 3 this way: the learned policy beats the baselines, it stays below the
# oracle, and it is "worse than 1-step greedy policy in the first view, but outperforms it as more
# views become available". Each claim is checked as a paired IoU difference on the same episodes
# (the active policy averaged over seeds), with its 95% bootstrap interval over test scenes:
# *holds* when the interval is above 0, *reversed* below 0, *not resolved* when it contains 0. The
# column *seeds agreeing* counts the seeds whose own mean difference has the claimed sign.

# %% tags=[]
display(Markdown(policy.table3_claims(results, out_dir=figures_dir())))

# %% [markdown] tags=[]
# **How to read Table 3.** The percentages are relative to the frozen reconstruction's single-view
# IoU, which every method shares: the higher it starts, the less any policy can add, the exhaustive
# oracle included. So read each method against the oracle as well as against the paper. The 100-walk
# oracle (the paper's) beside the exhaustive one says whether sampling 100 walks is a good stand-in
# for the full search on these 4-view episodes. In the claims table, *seeds agreeing* says whether a
# verdict rests on every seed or only on their mean. A val-chosen oneway that moves diagonally sweeps
# both azimuth and elevation, which can make it a strong baseline on this sphere; greedy sees the
# ground truth, so a policy trained for the cumulative reward overtakes it only if it plans better
# than one step ahead.
#
# What limits the policy shows in its training: its budget (`cfg.episodes` episodes per policy; the
# paper trained for about 10k iterations), how far its entropy fell, whether it learned to stop
# revisiting views and whether its return still rose (the training log above). The cell below prints
# the shared first-view IoU, both oracles at the last view, each claim's verdict, and each policy's
# entropy over its first and last updates.

# %% tags=[]
for env, res in results.items():
    pct = {r["method"]: r for r in table3 if r["setting"] == tables.ENV_SETTINGS[env]}
    T = next(iter(res["iou"].values())).shape[1]
    o, o100 = (pct.get(policy.TABLE3_LABELS[k], {}).get(f"view{T}") for k in ("oracle", "oracle-100"))
    print(f"{env}: IoU after the first view {next(iter(res['iou'].values()))[:, 0].mean():.2f}"
          + (f"; at view {T}: exhaustive oracle {o:+.1f}%, 100-walk oracle {o100:+.1f}% ({o100 - o:+.1f} points)"
             if o is not None and o100 is not None else ""))
for r in claims.summary_rows(claims.read_claims(figures_dir()), claims.claims_of("table3")):
    print(f"{r['verdict']}: {r['claim']}")
for env in ENVS:
    for s, (_, h) in policies[env].items():
        k = min(3, len(h["entropy"]))
        print(f"{env} seed {s}: entropy {np.mean(h['entropy'][:k]):.2f} -> {np.mean(h['entropy'][-k:]):.2f} nats "
              f"(first and last {k} of {len(h['entropy'])} updates)")

# %% [markdown] tags=[]
# ## IoU after each view, per policy
# Two-object scenes, and each single-object category on its own (the same one policy serves all three
# categories). The active line is the mean over seeds, with the seeds' range shaded.

# %% tags=[]
viz.save(viz.policy_iou_curves(results), "05_iou_curves.png")

# %% [markdown] tags=[]
# ### The worst first view
# Beyond the paper, following the look-around literature: the mean over all first views hides how
# a policy does from a bad start. For each scene, the first view (among the ones tried) after which
# a policy ends lowest.

# %% tags=[]
display(Markdown(policy.worst_first_view_table(results, out_dir=figures_dir(), name="05_worst_first_view")))

# %% [markdown] tags=[]
# **How to read it.** The gap between a method's two columns is what a bad start costs it; a method
# that ranks differently in the two columns depends more on where it starts. A policy that makes a
# bad start good would close its gap, and the exhaustive oracle's gap is the part no choice of moves
# can recover. The number of first views per scene (`budget.policy_first_views`) is what fits the
# budget: each costs one exhaustive search (the evaluation time is printed above). The cell below
# prints each method's gap after the last view.

# %% tags=[]
for env, res in results.items():
    gap = {}
    for key in policy.TABLE3_METHODS:
        keys = res["active"] if key == "active" else [key]
        gap[policy.TABLE3_LABELS[key]] = np.mean([res["iou"][k][:, -1].mean() - policy.worst_first_view(res["iou"][k], res["scene"])[-1]
                                                  for k in keys])
    print(f"{env}: mean over first views minus each scene's worst, after the last view: "
          + ", ".join(f"{lab} {g:.3f}" for lab, g in gap.items()))

# %% [markdown] tags=[]
# ## Trajectories on the view sphere
# The paper's trajectory figure: oneway against active (seed 0), for a few two-object test episodes.
# Left: the 3 × 18 views (azimuth across, elevation up), each path from its first view (square). Right:
# the 4 views each policy saw, with the IoU after each.

# %% tags=[]
viz.save(viz.trajectories_figure(results["multi"], envs["multi"]["test"].dataset,
                                 range(min(TRAJECTORY_EPISODES, len(results["multi"]["scene"])))),
         "05_trajectories.png", dpi=90)

# %% [markdown] tags=[]
# In these two-object episodes (the first test scene from its first views), oneway repeats its val
# direction, bouncing off the top and bottom rings while it sweeps azimuth; the active policy's path
# shows what it learned, and where it starts matters. The cell below prints each path, as (elevation,
# azimuth) per view, and its IoU after the last view.

# %% tags=[]
res_m, sphere_m = results["multi"], envs["multi"]["test"].dataset.sphere
print(f"oneway's direction, chosen on val: {oneway['multi']['name']}")
for i in range(min(TRAJECTORY_EPISODES, len(res_m["scene"]))):
    print(f"episode {i}: " + "; ".join(
        f"{name} " + " ".join(f"({e:.0f}°, {a:.0f}°)" for e, a in sphere_m.all_angles()[res_m["views"][name][i]])
        + f", IoU {res_m['iou'][name][i, -1]:.2f}" for name in ("oneway", res_m["active"][0])))

# %% tags=[]
cost.finish_runs(runcost.ran_seconds(h for env in ENVS for _, h in policies[env].values()),
                 sum(len(policies[env]) for env in ENVS), what="policies",
                 details=f"{cfg.episodes} episodes each, {sum(len(r['scene']) for r in results.values())} test episodes "
                         f"({budget.policy_test_scenes} scenes x {budget.policy_first_views} first views x {len(ENVS)} envs)")
print(cost)
