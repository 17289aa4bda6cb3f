"""Active view selection (Sec. 3.3, Table 3): the environment, REINFORCE, the baselines, the oracle.

Modules, in the order they import one another: :mod:`.env` (the environment), :mod:`.reinforce`
(the policy's training), :mod:`.search` (the baselines, the exhaustive search, the evaluation),
:mod:`.notebook` (notebook 05's steps), :mod:`.tables` (notebook 05's tables and Table 3's claims).
Every public name is importable from ``garnet_lib.policy``.

Environment (:class:`ActiveEnv`)
    An episode visits ``n_views`` (4) views of the 3 x 18 view sphere of one scene: the first view
    is given, then ``n_views - 1`` moves among :data:`garnet_lib.camera.ACTIONS`. A move whose
    elevation part would leave the sphere is *masked* (:meth:`ViewSphere.action_mask`): it can
    never be chosen, by training, by test or by any baseline, and :meth:`ActiveEnv.step` refuses it
    (``ValueError``) rather than clamping it into a repeat. A move back to an already visited view
    is allowed, but it adds no observation: the GRU memory and the reconstruction stay exactly as
    they were, so its reward is exactly 0.
Reconstruction
    The frozen ``grnn`` of notebook 03 (gt depth), fed one view at a time:
    :meth:`GRNN.unproject` (here :func:`unproject_to_reference`, the same fused unprojection, in the
    first view's frame, float32 outside autocast), :meth:`GRNN.aggregate` continuing from the GRU
    state, :meth:`GRNN.decode`. IoU is :func:`garnet_lib.metrics.iou` of the fp32 sigmoid of the
    logits at the profile's threshold against ``occupancy`` of the first view's frame.
Reward
    ``r_t = IoU_{t+1} - IoU_t`` (the paper's); the return of step ``t`` is the undiscounted sum of
    the rewards from ``t`` on (the horizon is 3 moves).
REINFORCE (:func:`reinforce_loss`)
    ``-mean(log pi(a_t) A_t) - entropy_weight * mean(H_t)`` with ``A_t = (G_t - b_t) / s``: ``b_t``
    a running (exponential) mean of the return of step ``t`` and ``s`` a running standard deviation
    of the returns (:class:`RunningBaseline`; the paper's "Monte Carlo baseline", no critic). Adam,
    gradient norm clipped. Actions are sampled in training, arg-max at test.
Baselines (on the same scenes and first views)
    ``random``: walks by :meth:`ViewSphere.random_walk` (uniform among the distinct unvisited
    neighbours, notebook 03's rule), averaged over ``n_random`` seeded walks per first view;
    ``oneway``: the same action at every step (bouncing off the top or bottom ring, see
    :func:`oneway_actions`), the direction chosen on the val split (:func:`choose_oneway`);
    ``greedy``: the move of largest immediate IoU gain (it sees the ground truth); ``oracle``: the
    best final IoU over *all* valid 4-view trajectories, exhaustively (:func:`search_tree`);
    ``oracle-100``: the best of 100 random walks (the paper's sampled oracle).
Exhaustive search (:func:`search_tree`)
    A tree over action sequences: the root (first view) is one GRU step, its children share it, and
    so on: at most ``1 + 8 + 64 + 512`` GRU steps and decodes without the mask. With it (3 rings),
    a middle-ring first view has 296 valid 4-view trajectories and 273 tree nodes that see a new view,
    a top or bottom one 206 and 195 (a revisit copies its parent and costs nothing). Running every
    trajectory from scratch (:func:`garnet_lib.testing.brute_force_final_iou`) costs about 4 steps
    and 4 decodes per trajectory instead. Every node is decoded (in batches), so the tree holds the IoU after every
    prefix: greedy, oneway, random and both oracles are then look-ups in it.
Checkpoints (:func:`train_policy`)
    In the run store (:mod:`garnet_lib.checkpoints`):
    ``cache_root()/checkpoints/<profile>-<env>-policy-<hash>/policy.pt``; the hash is of
    :func:`policy_run_config` (profile, env, seed, the reconstruction checkpoint's hash and
    iterations, :class:`PolicyConfig`, :data:`POLICY_VERSION`). Written every ``checkpoint_every``
    updates and at the end, atomically, with everything a resumed training needs to give the very
    same bytes; loaded with ``weights_only=True``; reused only when finished and its stored identity
    and length equal the request (:class:`garnet_lib.checkpoints.CheckpointMismatchError` otherwise).
"""
from .env import MASKED_LOGIT, N_ACTIONS, ActiveEnv, Episodes, masked_distribution, rollout
from .reinforce import (POLICY_CHECKPOINT_EVERY, POLICY_VERSION, PolicyConfig, RunningBaseline,
                        policy_checkpoint_path, policy_run_config, reconstruction_id, reinforce_loss, returns_of,
                        train_policy)
from .search import (BASELINES, SearchTree, category_of, choose_oneway, evaluate_policies, first_views,
                     fixed_chooser, oneway_actions, percent_increase, policy_chooser, search_tree, worst_first_view)
from .notebook import evaluate_test, make_envs, reconstruction_model, train_policies, val_oneway
from .tables import (TABLE3_LABELS, TABLE3_METHODS, oneway_table, paper_table3, table3_claims, table3_markdown,
                     table3_rows, worst_first_view_table)

__all__ = ["MASKED_LOGIT", "N_ACTIONS", "ActiveEnv", "Episodes", "masked_distribution", "rollout",
           "POLICY_CHECKPOINT_EVERY", "POLICY_VERSION", "PolicyConfig", "RunningBaseline",
           "policy_checkpoint_path", "policy_run_config", "reconstruction_id", "reinforce_loss", "returns_of",
           "train_policy", "BASELINES", "SearchTree", "category_of", "choose_oneway", "evaluate_policies",
           "first_views", "fixed_chooser", "oneway_actions", "percent_increase", "policy_chooser",
           "search_tree", "worst_first_view", "evaluate_test", "make_envs", "reconstruction_model",
           "train_policies", "val_oneway", "TABLE3_LABELS", "TABLE3_METHODS", "oneway_table", "paper_table3",
           "table3_claims", "table3_markdown", "table3_rows", "worst_first_view_table"]
