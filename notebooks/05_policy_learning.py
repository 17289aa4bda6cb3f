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
# - **Visited views are masked too.** A move back to a view already seen would add no observation;
#   every policy and baseline plays by the rule the random walks follow: 4 distinct views.
# - **REINFORCE** (the paper's "active" row): episodes come in groups of `GROUP` that share a scene
#   and a first view, and each episode's baseline is the mean return of the other episodes of its
#   group (a Monte Carlo baseline without a critic that also removes how hard the scene and the
#   first view are). The advantages are IoU gains, not rescaled; an entropy bonus; Adam; gradient
#   norm clipped at 10. Actions are sampled in training and taken by arg-max at test. Three seeds.
# - **Beyond the paper, the tree policy**: the exhaustive search trees do not depend on any policy,
#   so they are tabulated once on training scenes and a small policy is trained on them without
#   sampling (`garnet_lib.policy.exact`): either on the exact expected final IoU over all of a tree's
#   paths under its own probabilities, or by imitating the tree's best move at every node, whichever
#   scores better on val trees. It reads the memory pooled to 4³ cells, its pose relative to the
#   first view, the step and the valid moves, not the image. Three seeds.
# - **Baselines**, all on the same test scenes from the same first views:
#   - *random*: notebook 03's walks (`ViewSphere.random_walk`), averaged over 20 walks per first view;
#   - *oneway*: the same move at every step, **horizontal or vertical** (the paper's), the direction
#     chosen on the val split; where the move would leave the sphere or reach a visited view it
#     bounces in elevation, else steps in azimuth (so a vertical oneway zigzags along azimuth);
#   - *open-loop*: the one fixed plan of 3 moves (with oneway's rule where a move is masked) that is
#     best on the test trees themselves: a diagnostic, the best any fixed sweep can do here, which
#     says whether a policy must read the scene to do better;
#   - *1-step greedy*: the move with the largest immediate IoU gain (it sees the ground truth);
#   - *oracle*: the best final IoU over **all** valid trajectories, searched exhaustively, and the
#     paper's oracle, the best of 100 sampled walks.
#
#   The exhaustive search shares the GRU state of common prefixes: one GRU step and one decode per
#   node of the tree of action sequences (the cell after the evaluation prints how many). Running
#   each trajectory from scratch costs about 4 steps and decodes per trajectory instead
#   (`tests/benchmarks/bench_policy.py` measures both). Every node is decoded, so greedy, oneway,
#   open-loop, random and both oracles are look-ups in the same tree.
#
# **What differs from the paper and the authors' code** (the paper's policy and reward are kept): the
# baseline of a group's other episodes instead of a running mean; unscaled advantages; the entropy
# weight and learning rate of the parameters cell (the paper states neither; the authors' notes give
# an entropy weight of 0.01 and learning rates of 1e-4 to 5e-4, and their code an entropy weight of
# 0.1, a penalty of 0.0005 per move and a discount of 0.99, which are not used here); batches of 16
# episodes (groups of 4) instead of 4; fc layers of `policy_fc` (512 on the cpu profile) instead of 4096;
# `budget.policy_episodes` episodes per policy instead of about 40k; visited views masked; and the
# tree policy, the open-loop row and the exhaustive oracle, which the paper does not have.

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
BATCH_EPISODES = 16  # episodes per REINFORCE update
GROUP = 4  # episodes per (scene, first view) in a batch: each one's baseline is the others' mean return
LR = 5e-4  # Adam
ENTROPY_WEIGHT = 0.005  # of the mean entropy, beside unscaled advantages (IoU gains)
GRAD_CLIP = 10.0
TREE_STEPS = None  # the tree policy's Adam updates, batches of 16 trees (None: the profile's budget)
N_RANDOM = 20  # random walks averaged per test episode (the random baseline)
N_ORACLE_SAMPLES = 100  # the paper's sampled oracle
TRAJECTORY_EPISODES = 3  # test episodes (two-object scenes) whose trajectories are drawn

# %% tags=[]
cost = runcost.RunCost("05_policy_learning", PROFILE)
profile = get_profile(PROFILE)
seed_everything(SEED)
budget = config.budget(profile.name)  # episodes, test and val scenes and first views
cfg = policy.PolicyConfig(episodes=budget.policy_episodes, batch_episodes=BATCH_EPISODES, group=GROUP, lr=LR,
                          entropy_weight=ENTROPY_WEIGHT, grad_clip=GRAD_CLIP, n_views=N_VIEWS)
tree_cfg = policy.TreePolicyConfig(steps=TREE_STEPS or budget.policy_tree_steps,
                                   eval_every=max(1, (TREE_STEPS or budget.policy_tree_steps) // 24))
print(f"{profile.name}: grid {profile.data.grid_size}^3, images {profile.data.image_size}^2, IoU threshold "
      f"p >= {profile.train.iou_threshold}; policy fc {profile.model.policy_fc}; {cfg}")
print(f"test: {budget.policy_test_scenes} scenes x {budget.policy_first_views} first views per environment; "
      f"val (oneway, the tree policy's check): {budget.policy_val_scenes} scenes x {budget.policy_val_first_views} "
      f"first views; tree policy: {budget.policy_tree_scenes} training scenes x {budget.policy_tree_first_views} "
      f"first views; {tree_cfg}")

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
# Three seeds per environment. Each group of `GROUP` episodes draws a train scene and a first view
# uniformly, then each episode samples 3 moves from the policy among the valid ones;
# `BATCH_EPISODES` episodes make one update. Each run is cached under its own hash, reused when it
# exists and is finished. An interrupted run resumes from its last checkpoint.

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
              f"entropy {np.mean(h['entropy'][:5]):.2f} -> {np.mean(h['entropy'][-5:]):.2f} nats")

# %% [markdown] tags=[]
# ### Reward and entropy during training
# The return of an episode is the IoU gained over its 3 moves. Below: the mean over the three seeds
# (moving average over 10 updates), with the range of the seeds shaded, and the entropy of the
# policy's move distribution (at most ln 8, about 2.08 nats, for a uniform choice among 8 moves). An
# entropy that collapses before the return levels off stops the exploration too early.

# %% tags=[]
viz.save(viz.reward_curves({env: {s: h for s, (_, h) in policies[env].items()} for env in ENVS}),
         "05_reward_curves.png")

# %% [markdown] tags=[]
# ## The tree policy (beyond the paper)
# The search trees of `budget.policy_tree_scenes` training scenes (from `budget.policy_tree_first_views`
# first views each) and of the val scenes are tabulated once (shared by every seed). Both
# objectives are fitted with the first seed and scored on the val trees (the mean final IoU of the
# policy's arg-max paths); the better one trains the three seeds. The fitted policies are kept in
# the run store beside the REINFORCE checkpoints (`policy.fit_tree_policies`): a later run reads them
# back without tabulating a training tree again. The training curves follow.

# %% tags=[]
tree_policies, tree_fit = {}, {}
for env in ENVS:
    tree_fit[env] = policy.fit_tree_policies(
        profile, recon[env][0], env, recon[env][1], envs[env]["val"], POLICY_SEEDS, tree_cfg,
        train_scenes=budget.policy_tree_scenes, train_first_views=budget.policy_tree_first_views,
        val_scenes=budget.policy_val_scenes, val_first_views=budget.policy_val_first_views, n_views=N_VIEWS, seed=SEED)
    tree_policies[env] = tree_fit[env]["policies"]
    print(f"{env}: {tree_fit[env]['trees']['train']} training trees, {tree_fit[env]['trees']['val']} val trees; "
          "val IoU of the first seed by objective: "
          + ", ".join(f"{o} {v:.4f}" for o, v in tree_fit[env]["val_iou"].items())
          + f"; chosen: {tree_fit[env]['objective']}")
viz.save(viz.tree_policy_curves({env: {s: h for s, (_, h) in tree_policies[env].items()} for env in ENVS}),
         "05_tree_policy_curves.png")

# %% [markdown] tags=[]
# ## The oneway direction, chosen on the val split
# The paper's *oneway* moves "along the same direction at each timestep", horizontal or vertical.
# Which direction is a choice, so it is made on held-out val scenes, never on test. Below: the val
# IoU after the last view of each of the 4 directions (the diagonals are not oneway directions).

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
                                     oneway[env]["best"], N_VIEWS, N_RANDOM, N_ORACLE_SAMPLES, SEED,
                                     tree_policies=tree_policies[env])
           for env in ENVS}
for env, res in results.items():
    print(f"{env}: {len(res['scene'])} episodes ({len(set(res['scene']))} scenes x {budget.policy_first_views} first "
          f"views), evaluated in {res['seconds']:.0f} s when computed; exhaustive search {res['gru_steps'].mean():.0f} "
          f"GRU steps and decodes per episode; the best open-loop plan on these episodes: {res['open_loop']['name']}")

# %% [markdown] tags=[]
# ## Table 3
# Percent increase of the mean IoU after views 2, 3 and 4 over the mean single-view IoU (a ratio of
# means), ours beside the paper's. The active and tree policies are a mean ± standard deviation over
# their three seeds; every row carries a 95% bootstrap interval over test scenes and, for the two
# trained policies, over their seeds as well. The paper's *oracle* row is its 100-sample oracle. The
# paper gives random and oneway only in its supplementary material (not available here), and has no
# exhaustive oracle, no open-loop row and no tree policy.

# %% tags=[]
table3 = policy.table3_rows(results, out_dir=figures_dir(), name="table3")
display(Markdown(policy.table3_markdown(figures_dir(), "table3")))

# %% [markdown] tags=[]
# ### The paper's claims, checked
# The paper reads Table 3 this way: the learned policy beats the baselines, it stays below the
# oracle, and it is "worse than 1-step greedy policy in the first view, but outperforms it as more
# views become available". Each claim is checked as a paired IoU difference on the same episodes,
# seed by seed, with its 95% bootstrap interval over test scenes and the policy's seeds:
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
# verdict rests on every seed or only on their mean. The open-loop row is the best fixed sweep,
# chosen on the test episodes themselves: a policy above it reads the scene, one at it has learned a
# sweep. Greedy sees the ground truth, so a policy trained for the cumulative reward overtakes it
# only if it plans better than one step ahead.
#
# The aims: the active policy above random and oneway at view 4, and at 1-step greedy by view 4;
# the tree policy half the way from greedy to the exhaustive oracle. What limits the REINFORCE
# policy shows in its training: its budget (`cfg.episodes` episodes per policy; the paper trained
# for about 10k iterations), how far its entropy fell and whether its return still rose (the curves
# above). The cell below prints the shared first-view IoU, both oracles at the last view, each
# claim's verdict, where each trained policy stands between greedy and the oracle, and each
# policy's entropy over its first and last updates.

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
for env, res in results.items():  # the aims: where each trained policy ends between random, greedy and the oracle
    final = {k: float(res["iou"][k][:, -1].mean()) for k in ("random", "open-loop", "greedy", "oracle") if k in res["iou"]}
    for key in policy.SEEDED:
        if res.get(key):
            f = float(np.mean([res["iou"][k][:, -1].mean() for k in res[key]]))
            gap = final["oracle"] - final["greedy"]
            print(f"{env}: {key} after the last view {f:.4f} (random {final['random']:.4f}, open-loop "
                  f"{final['open-loop']:.4f}, greedy {final['greedy']:.4f}, oracle {final['oracle']:.4f}); "
                  + (f"{(f - final['greedy']) / gap:+.0%} of the way from greedy to the oracle" if gap > 0 else
                     "greedy already reaches the oracle"))
for env in ENVS:
    for s, (_, h) in policies[env].items():
        k = min(3, len(h["entropy"]))
        print(f"{env} seed {s}: entropy {np.mean(h['entropy'][:k]):.2f} -> {np.mean(h['entropy'][-k:]):.2f} nats "
              f"(first and last {k} of {len(h['entropy'])} updates)")

# %% [markdown] tags=[]
# ## IoU after each view, per policy
# Every episode of each environment, then each category with at least 10 test scenes on its own
# (the same one policy serves all three single-object categories). The active and tree lines are the
# mean over seeds, with the seeds' range shaded.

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
        keys = res.get(key, []) if key in policy.SEEDED else [key] if key in res["iou"] else []
        if not keys:
            continue
        gap[policy.TABLE3_LABELS[key]] = np.mean([res["iou"][k][:, -1].mean() - policy.worst_first_view(res["iou"][k], res["scene"])[-1]
                                                  for k in keys])
    print(f"{env}: mean over first views minus each scene's worst, after the last view: "
          + ", ".join(f"{lab} {g:.3f}" for lab, g in gap.items()))

# %% [markdown] tags=[]
# ## Trajectories on the view sphere
# The paper's trajectory figure: oneway against active (seed 0) and the tree policy (seed 0), for a
# few two-object test episodes.
# Left: the 3 × 18 views (azimuth across, elevation up), each path from its first view (square). Right:
# the 4 views each policy saw, with the IoU after each.

# %% tags=[]
viz.save(viz.trajectories_figure(results["multi"], envs["multi"]["test"].dataset,
                                 range(min(TRAJECTORY_EPISODES, len(results["multi"]["scene"]))),
                                 policies=("oneway", results["multi"]["active"][0]) + tuple(results["multi"]["tree"][:1])),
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
        + f", IoU {res_m['iou'][name][i, -1]:.2f}" for name in ["oneway", res_m["active"][0]] + res_m["tree"][:1]))

# %% tags=[]
cost.finish_runs(runcost.ran_seconds(h for env in ENVS for _, h in policies[env].values())
                 + [tree_fit[env]["seconds"] for env in ENVS if not tree_fit[env]["reused"]],
                 sum(len(policies[env]) for env in ENVS) + len(ENVS), what="policies and tree-policy fits",
                 details=f"{cfg.episodes} episodes each, {sum(len(r['scene']) for r in results.values())} test episodes "
                         f"({budget.policy_test_scenes} scenes x {budget.policy_first_views} first views x {len(ENVS)} envs)")
print(cost)
