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
# The rules here (all in `garnet_lib/policy.py`; its docstring states them once):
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

from garnet_lib import data, evalcache, policy, reports, viz
from garnet_lib.config import get_profile
from garnet_lib.utils import figures_dir, seed_everything

print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads())

# %% tags=["parameters"]
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0  # the seed of the test episodes' first views and of the random walks
POLICY_SEEDS = [0, 1, 2]  # the paper trains with three seeds
ENVS = ["single", "multi"]
N_VIEWS = 4  # the first view and 3 moves
# per profile: training episodes per policy, test scenes and first views per scene, val scenes and
# first views (to choose the oneway direction); sized for the 20-minute budget of the cpu profile
BUDGET = {"smoke": {"episodes": 16, "test_scenes": 2, "first_views": 2, "val_scenes": 2, "val_first_views": 1},
          "cpu": {"episodes": 640, "test_scenes": 12, "first_views": 3, "val_scenes": 8, "val_first_views": 2},
          "paper": {"episodes": 40000, "test_scenes": 100, "first_views": 5, "val_scenes": 40, "val_first_views": 3}}
BATCH_EPISODES = 8  # episodes per REINFORCE update
LR = 1e-3  # Adam
ENTROPY_WEIGHT = 0.01
GRAD_CLIP = 10.0
N_RANDOM = 20  # random walks averaged per test episode (the random baseline)
N_ORACLE_SAMPLES = 100  # the paper's sampled oracle
TRAJECTORY_EPISODES = 3  # test episodes (two-object scenes) whose trajectories are drawn

# %% tags=[]
cost = reports.RunCost("05_policy_learning", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
budget = BUDGET[profile.name]
cfg = policy.PolicyConfig(episodes=budget["episodes"], batch_episodes=BATCH_EPISODES, lr=LR,
                          entropy_weight=ENTROPY_WEIGHT, grad_clip=GRAD_CLIP, n_views=N_VIEWS)
print(f"{profile.name}: grid {profile.data.grid_size}^3, images {profile.data.image_size}^2, IoU threshold "
      f"p >= {profile.train.iou_threshold}; policy fc {profile.model.policy_fc}; {cfg}")
print(f"test: {budget['test_scenes']} scenes x {budget['first_views']} first views per environment; "
      f"val (oneway): {budget['val_scenes']} scenes x {budget['val_first_views']} first views")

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
oneway = {env: policy.val_oneway(envs[env]["val"], budget["val_scenes"], budget["val_first_views"], N_VIEWS, SEED)
          for env in ENVS}
display(Markdown(reports.oneway_table(oneway, out_dir=figures_dir(), name="05_oneway_val")))

# %% [markdown] tags=[]
# ## Every policy on the same test episodes
# For each test scene and each of its first views, drawn uniformly from the 54 with a fixed seed: one
# exhaustive search (the tree gives random, oneway, greedy and both oracles), and one arg-max
# rollout of each trained policy.

# %% tags=[]
results = {env: policy.evaluate_test(envs[env]["test"], budget["test_scenes"], budget["first_views"], policies[env],
                                     oneway[env]["best"], N_VIEWS, N_RANDOM, N_ORACLE_SAMPLES, SEED)
           for env in ENVS}
for env, res in results.items():
    print(f"{env}: {len(res['scene'])} episodes ({len(set(res['scene']))} scenes x {budget['first_views']} first "
          f"views), evaluated in {res['seconds']:.0f} s when computed; exhaustive search {res['gru_steps'].mean():.0f} GRU steps per episode "
          f"(at most 8 + 64 + 512 + 1)")

# %% [markdown] tags=[]
# ## Table 3
# Percent increase of the mean IoU after views 2, 3 and 4 over the mean single-view IoU (a ratio of
# means), ours beside the paper's. The active policy is a mean ± standard deviation over its three
# seeds. The paper's *oracle* row is its 100-sample oracle. The paper gives random and oneway only in
# its supplementary material (not available here), and has no exhaustive oracle.

# %% tags=[]
table3 = reports.table3_rows(results, out_dir=figures_dir(), name="table3")
display(Markdown(reports.table3_markdown(figures_dir(), "table3")))

# %% [markdown] tags=[]
# ### The paper's claims, checked
# The paper reads Table 3 this way: the learned policy beats the baselines, it stays below the
# oracle, and it is "worse than 1-step greedy policy in the first view, but outperforms it as more
# views become available". Each claim is checked as a paired IoU difference on the same episodes
# (the active policy averaged over seeds), with its 95% bootstrap interval over test scenes:
# *holds* when the interval is above 0, *reversed* below 0, *not resolved* when it contains 0. The
# column *seeds agreeing* counts the seeds whose own mean difference has the claimed sign.

# %% tags=[]
display(Markdown(reports.table3_claims(results, out_dir=figures_dir(), name="table3_claims")))

# %% [markdown] tags=[]
# **What Table 3 says, in the committed cpu run.** Our gains are a quarter to a half of the paper's for
# every method. Most of the gap comes from the frozen reconstruction, not the policies: notebook 03's `grnn`
# already reaches IoU 0.65 (single objects) and 0.54 (two objects) from the first view at 32³. So even the
# exhaustive oracle adds only 14.9% and 20.8% by view 4; the paper's 100-walk oracle adds 38.1% and
# 44.7%. Our 100-walk oracle comes within 0.3 and 0.9 points of the exhaustive one at view 4
# (14.6% and 19.9%). For these 4-view episodes, then, sampling 100 walks is a good stand-in for the
# full search.
#
# The claims, on 12 test scenes × 3 first views per environment:
#
# - **active > random** holds in both settings: +0.008 IoU after view 4 on single objects (interval
#   [+0.004, +0.012], all 3 seeds above random; 10.4% against 9.1%), +0.010 on two-object scenes
#   ([+0.008, +0.013], 2 of 3 seeds; 13.3% against 11.3%).
# - **active > oneway** is not resolved in either setting. On single objects the sign is reversed:
#   −0.002, interval [−0.007, +0.006], 1 seed of 3 above it (10.4% against 10.6%). On two-object
#   scenes active is slightly ahead, +0.002 [−0.009, +0.012], 2 seeds of 3 (13.3% against 12.9%). The val-chosen oneway (up-left for single
#   objects, down-right for two) is a strong baseline on this sphere: a constant diagonal sweeps both
#   azimuth and elevation.
# - **active < oracle** holds against both oracles: the exhaustive one is 0.029 and 0.041 above.
# - **active below 1-step greedy at view 2** holds (greedy is 0.016 and 0.014 ahead).
# - **active above greedy by view 4** is **reversed**: greedy stays ahead, by 0.019 (single) and 0.032
#   (two objects), with every seed below it. Here greedy does almost as well as the oracle (13.3%
#   against 14.9%, 19.1% against 20.8%). The paper's reading, that a policy trained for the
#   cumulative reward overtakes the myopic one, needs a policy that plans better than ours does.
#
# Why ours falls short: each policy had only 640 training episodes (80 updates; the paper used about
# 10k iterations). Its entropy fell from about 1.6 to 0.25-0.43 nats within those updates (history
# `entropy`, the first and the last 3 updates). Five of the six policies learned to stop revisiting
# views (revisits fell from 7-13% of moves to 3-6%, the training log above); the sixth, two-object seed
# 0, revisits more at the end (12% to 28%). The return rose in every run (0.051-0.085 to 0.059-0.100
# per episode). A policy settles into a nearly fixed sweep, which is why it ends near oneway. The
# seeds agree on single objects (std 0.5 points at view 4); on two-object scenes the revisiting seed
# makes the std 1.9 points. What limits the policy is the training budget.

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
display(Markdown(reports.worst_first_view_table(results, out_dir=figures_dir(), name="05_worst_first_view")))

# %% [markdown] tags=[]
# **The worst first view** ranks the methods about as the mean does, except that on two-object scenes
# oneway falls below random from each scene's worst first view (0.562 against 0.567). Starting from
# each scene's worst first view costs every policy 0.016-0.048 IoU after view 4. It costs the active
# policy (0.698 and 0.573) about as much as random and oneway. No policy here makes a bad start good,
# and the exhaustive oracle loses 0.020 (single) and 0.032 (two objects) too. Three first views per scene
# is what fit the budget: each costs one exhaustive search, about 5 s at the cpu profile.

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
# In these three two-object episodes (the first test scene from three first views), oneway's val
# direction is down-right: it bounces between the rings while it sweeps azimuth. Active (seed 0)
# stays between the middle and the top ring (60°). From the two middle-ring starts it ends below
# oneway (0.67 against 0.71, and 0.61 against 0.65). From the top ring it ends at 0.68 against
# oneway's 0.64.

# %% tags=[]
trained = [sum(h["seconds"]) for env in ENVS for _, h in policies[env].values() if not h["meta"]["reused"]]
cost.finish(details=f"{len(trained)} policies trained ({sum(trained):.0f} s, {cfg.episodes} episodes each), "
                    f"{sum(len(r['scene']) for r in results.values())} test episodes "
                    f"({budget['test_scenes']} scenes x {budget['first_views']} first views x {len(ENVS)} envs); "
                    + evalcache.summary(),
            caches=reports.cache_state(len(trained), sum(len(policies[env]) for env in ENVS), evalcache.stats()))
print(cost)
