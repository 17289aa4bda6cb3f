"""Active view selection (Sec. 3.3, Table 3): the environment, REINFORCE, the baselines, the oracle,
and a policy trained on the exhaustive search trees.

Modules, in the order they import one another: :mod:`.env` (the environment), :mod:`.reinforce`
(the paper's policy's training), :mod:`.search` (the baselines, the exhaustive search, the
evaluation), :mod:`.exact` (the tree policy, beyond the paper), :mod:`.notebook` (notebook 05's
steps), :mod:`.tables` (notebook 05's tables and Table 3's claims). Every public name is importable
from ``garnet_lib.policy``.

Environment (:class:`ActiveEnv`)
    An episode visits ``n_views`` (4) distinct views of the 3 x 18 view sphere of one scene: the
    first view is given, then ``n_views - 1`` moves among :data:`garnet_lib.camera.ACTIONS`. A move
    whose elevation part would leave the sphere, or that reaches a view already visited, is *masked*
    (:meth:`ActiveEnv.valid_moves`): it can never be chosen, by training, by test or by any baseline
    (the rule the random walks follow), and :meth:`ActiveEnv.step` refuses it (``ValueError``).
Reconstruction
    The frozen ``grnn`` of notebook 03 (gt depth), fed one view at a time:
    :meth:`GRNN.unproject` (here :func:`unproject_to_reference`, the same fused unprojection, in the
    first view's frame, float32 outside autocast), :meth:`GRNN.aggregate` continuing from the GRU
    state, :meth:`GRNN.decode`. IoU is :func:`garnet_lib.metrics.iou` of the fp32 sigmoid of the
    logits at the profile's threshold against ``occupancy`` of the first view's frame.
Reward
    ``r_t = IoU_{t+1} - IoU_t`` (the paper's); the return of step ``t`` is the undiscounted sum of
    the rewards from ``t`` on (the horizon is 3 moves).
REINFORCE (:func:`reinforce_loss`, the paper's "active" row)
    ``-mean(log pi(a_t) A_t) - entropy_weight * mean(H_t)`` with ``A_t = G_t - b_t``, ``b_t`` the
    mean return of step ``t`` over the other episodes of the episode's group: a batch holds groups
    of ``PolicyConfig.group`` episodes that share one scene and first view (:func:`leave_one_out`;
    a Monte Carlo baseline without a critic, which removes the scene's difficulty). Adam, gradient
    norm clipped. Actions are sampled in training, arg-max at test.
Tree policy (:mod:`.exact`, beyond the paper)
    Trained on the search trees of training scenes (:func:`tabulate_trees`), by the exact expected
    final IoU under its probabilities or by imitating each node's best move
    (:data:`OBJECTIVES`, chosen on val trees); a small network on the memory pooled to ``POOL^3``
    cells, the pose relative to the first view, the step and the valid moves.
Baselines (on the same scenes and first views)
    ``random``: walks by :meth:`ViewSphere.random_walk` (uniform among the distinct unvisited
    neighbours, notebook 03's rule), averaged over ``n_random`` seeded walks per first view;
    ``oneway``: the same move at every step, horizontal or vertical (:data:`ONEWAY_DIRECTIONS`),
    bouncing in elevation or stepping in azimuth where it is masked (:func:`oneway_actions`), the
    direction chosen on the val split (:func:`choose_oneway`); ``open-loop``: the best fixed plan of
    moves on the test trees themselves (:func:`best_open_loop`, a diagnostic); ``greedy``: the move
    of largest immediate IoU gain (it sees the ground truth); ``oracle``: the best final IoU over
    *all* valid 4-view trajectories, exhaustively (:func:`search_tree`); ``oracle-100``: the best of
    100 random walks (the paper's sampled oracle).
Exhaustive search (:func:`search_tree`)
    A tree over action sequences: the root (first view) is one GRU step, its children share it, and
    so on: one GRU step and one decode per node, in batches. Running every trajectory from scratch
    (:func:`garnet_lib.testing.brute_force_final_iou`) costs about 4 steps and 4 decodes per
    trajectory instead. Every node is decoded, so the tree holds the IoU after every prefix:
    greedy, oneway, open-loop, random and both oracles are then look-ups in it; with
    ``features`` it also keeps what the tree policy reads at each decision node.
Checkpoints (:func:`train_policy`)
    In the run store (:mod:`garnet_lib.checkpoints`):
    ``cache_root()/checkpoints/<profile>-<env>-policy-<hash>/policy.pt``; the hash is of
    :func:`policy_run_config` (profile, env, seed, the reconstruction checkpoint's hash and
    iterations, :class:`PolicyConfig`, :data:`POLICY_VERSION`). Written every ``checkpoint_every``
    updates and at the end, atomically, with everything a resumed training needs to give the very
    same bytes; loaded with ``weights_only=True``; reused only when finished and its stored identity
    and length equal the request (:class:`garnet_lib.checkpoints.CheckpointMismatchError` otherwise).
    The tree policies of one reconstruction (every seed, both objectives' choice, their histories)
    are stored the same way by :func:`fit_tree_policies`:
    ``cache_root()/checkpoints/<profile>-<env>-tree-policy-<hash>/tree_policy.pt``, the hash of
    :func:`tree_policy_run_config` (also the episodes of the training and val trees); once stored,
    neither the training split nor a training search tree is touched again.
"""
from .env import MASKED_LOGIT, N_ACTIONS, ActiveEnv, Episodes, masked_distribution, rollout
from .reinforce import (POLICY_CHECKPOINT_EVERY, POLICY_VERSION, PolicyConfig, leave_one_out,
                        policy_checkpoint_path, policy_run_config, reconstruction_id, reinforce_loss, returns_of,
                        train_policy)
from .search import (BASELINES, ONEWAY_DIRECTIONS, POOL, SearchTree, best_open_loop, category_of, choose_oneway,
                     evaluate_policies, first_views, fixed_chooser, memory_features, oneway_actions, percent_increase,
                     planned_actions, policy_chooser, search_tree, tabulate_trees, worst_first_view)
from .exact import (OBJECTIVES, TreePolicyConfig, TreePolicyNet, best_moves, fit_tree_policy, mean_final_iou,
                    pose_inputs, tree_choice, tree_value)
from .notebook import (TREE_POLICY_VERSION, evaluate_test, fit_tree_policies, make_envs, reconstruction_model,
                       split_trees, train_policies, train_tree_policies, tree_policy_path, tree_policy_run_config,
                       val_oneway)
from .tables import (SEEDED, TABLE3_LABELS, TABLE3_METHODS, oneway_table, paper_table3, table3_claims,
                     table3_markdown, table3_rows, worst_first_view_table)

__all__ = ["MASKED_LOGIT", "N_ACTIONS", "ActiveEnv", "Episodes", "masked_distribution", "rollout",
           "POLICY_CHECKPOINT_EVERY", "POLICY_VERSION", "PolicyConfig", "leave_one_out",
           "policy_checkpoint_path", "policy_run_config", "reconstruction_id", "reinforce_loss", "returns_of",
           "train_policy", "BASELINES", "ONEWAY_DIRECTIONS", "POOL", "SearchTree", "best_open_loop", "category_of",
           "choose_oneway", "evaluate_policies", "first_views", "fixed_chooser", "memory_features", "oneway_actions",
           "percent_increase", "planned_actions", "policy_chooser", "search_tree", "tabulate_trees",
           "worst_first_view", "OBJECTIVES", "TreePolicyConfig", "TreePolicyNet", "best_moves", "fit_tree_policy",
           "mean_final_iou", "pose_inputs", "tree_choice", "tree_value", "TREE_POLICY_VERSION", "evaluate_test",
           "fit_tree_policies", "make_envs", "tree_policy_path", "tree_policy_run_config",
           "reconstruction_model", "split_trees", "train_policies", "train_tree_policies", "val_oneway", "SEEDED",
           "TABLE3_LABELS", "TABLE3_METHODS", "oneway_table", "paper_table3", "table3_claims", "table3_markdown",
           "table3_rows", "worst_first_view_table"]
