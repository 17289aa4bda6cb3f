"""Beyond the paper: a policy trained on exhaustive search trees, without sampling.

The search trees of :func:`garnet_lib.policy.search_tree` do not depend on any policy: every
trajectory's IoU after every view is in them. So they are tabulated once on training scenes
(:func:`garnet_lib.policy.tabulate_trees`, cached and shared by every seed), and a policy is trained on them
directly, with one of two objectives (:data:`OBJECTIVES`, chosen by measurement on val trees):

- ``exact``: the expected final IoU over all the tree's paths under the policy's own probabilities,
  ``V(root)``, computed from the leaves up, ``V(node) = sum_a pi(a | node) V(child_a)``: the
  objective REINFORCE estimates by sampling, here with no sampling noise and no baseline;
- ``imitate``: the cross-entropy of the policy at every decision node against the move that leads
  to the best final IoU below it (what the exhaustive oracle would do from there).

The policy (:class:`TreePolicyNet`) is small, so that the inputs of every decision node can be
stored with the tree: the GRU memory average-pooled to ``POOL^3`` cells
(:func:`garnet_lib.policy.memory_features`), the current view's pose relative to the first (sines and cosines of the
relative azimuth and of the two elevations), the step (one-hot) and the valid moves (the mask, which
also marks the visited neighbours). It reads neither the image nor the full-resolution memory: the
paper's policy does both (:class:`garnet_lib.models.policy.PolicyNet`). At test it plays arg-max
moves, from the features of the test trees' nodes (:func:`tree_choice`), which are those a rollout
would compute (the same memory at the same node).

Frames and units: IoU in the first view's frame at the profile's threshold; angles in radians
inside the inputs; features float32.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from ..camera import ViewSphere
from ..progress import progress_bar
from .env import N_ACTIONS, masked_distribution

#: The two objectives of :func:`fit_tree_policy`.
OBJECTIVES = ("exact", "imitate")


def pose_inputs(sphere: ViewSphere, paths: np.ndarray, n_moves: int) -> tuple[np.ndarray, np.ndarray]:
    """``paths (n, d + 1)`` views visited so far (the last one current) -> ``(inputs (n, 5 +
    n_moves + 8) float32, valid (n, 8) bool)``: sin and cos of the current azimuth relative to the
    first, of the current elevation and of the first one; the step ``d`` one-hot; the valid moves
    (on the sphere, to a view not visited)."""
    paths = np.asarray(paths, dtype=np.int64)
    n, d1 = paths.shape
    ang = np.deg2rad(sphere.all_angles())  # (V, 2): elevation, azimuth
    cur, first = ang[paths[:, -1]], ang[paths[:, 0]]
    rel = cur[:, 1] - first[:, 1]
    pose = np.stack([np.sin(rel), np.cos(rel), np.sin(cur[:, 0]), np.cos(cur[:, 0]), np.sin(first[:, 0])], 1)
    step = np.zeros((n, n_moves), np.float32)
    step[:, min(d1 - 1, n_moves - 1)] = 1
    valid = np.stack([sphere.unvisited_moves(p[-1], p) for p in paths]).reshape(n, N_ACTIONS)
    return np.concatenate([pose, step, valid], 1).astype(np.float32), valid


class TreePolicyNet(nn.Module):
    """``forward(features (n, F), pose (n, P)) -> logits (n, 8)``: standardized pooled memory and
    pose inputs, two hidden layers of ``hidden`` (leaky ReLU), 8 logits over
    :data:`garnet_lib.camera.ACTIONS`. ``mean``/``std``: the features' standardization, buffers set
    from the training trees (:func:`fit_tree_policy`)."""

    def __init__(self, n_features: int, n_pose: int, hidden: int = 256):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))
        self.net = nn.Sequential(nn.Linear(n_features + n_pose, hidden), nn.LeakyReLU(0.2),
                                 nn.Linear(hidden, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, N_ACTIONS))

    def forward(self, features: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        x = (features - self.mean) / self.std
        return self.net(torch.cat([x, pose], 1))

    def choose_path(self, tree, sphere: ViewSphere) -> int:
        """The path of ``tree`` this policy plays by arg-max (:func:`tree_choice`), the way
        :func:`garnet_lib.policy.evaluate_policies` scores a tree policy."""
        return tree_choice(self, tree, sphere)


def _level_inputs(tree, sphere: ViewSphere) -> list:
    """Per decision level of ``tree``: ``(features, pose, valid)`` tensors of its nodes."""
    n_moves = len(tree.levels) - 1
    out = []
    for d in range(n_moves):
        pose, valid = pose_inputs(sphere, tree.levels[d]["views"], n_moves)
        out.append((torch.from_numpy(np.asarray(tree.features[d], np.float32)), torch.from_numpy(pose),
                    torch.from_numpy(valid)))
    return out


def tree_value(policy: TreePolicyNet, tree, sphere: ViewSphere, inputs=None) -> torch.Tensor:
    """The expected final IoU of ``tree`` under ``policy``'s probabilities (a scalar tensor, with
    its gradient): ``V(leaf)`` its final IoU, ``V(node) = sum_a pi(a | node) V(child_a)``."""
    inputs = inputs or _level_inputs(tree, sphere)
    value = torch.as_tensor(tree.levels[-1]["iou"], dtype=torch.float32)
    for d in range(len(inputs) - 1, -1, -1):
        feats, pose, valid = inputs[d]
        logp, _ = masked_distribution(policy(feats, pose), valid)
        child = tree.levels[d + 1]
        parent, action = torch.from_numpy(child["parent"]), torch.from_numpy(child["action"])
        prob = logp[parent, action].exp()
        value = torch.zeros(len(feats)).index_add(0, parent, prob * value)
    return value[0]


def best_moves(tree) -> list[np.ndarray]:
    """Per decision level, each node's move towards the best final IoU below it (the first among ties)."""
    best = np.asarray(tree.levels[-1]["iou"], np.float64)
    out = []
    for d in range(len(tree.levels) - 2, -1, -1):
        child = tree.levels[d + 1]
        n = len(tree.levels[d]["iou"])
        top, move = np.full(n, -np.inf), np.zeros(n, np.int64)
        for c in np.lexsort((child["action"], child["parent"])):  # by parent, then action: ties keep the first
            p = child["parent"][c]
            if best[c] > top[p]:
                top[p], move[p] = best[c], child["action"][c]
        best = top
        out.insert(0, move)
    return out


def tree_choice(policy: TreePolicyNet, tree, sphere: ViewSphere, inputs=None) -> int:
    """The path of ``tree`` that ``policy`` plays by arg-max from its root (its index in ``tree.views``);
    ``inputs``: the tree's node inputs, when already computed."""
    inputs = inputs or _level_inputs(tree, sphere)
    node = 0
    with torch.no_grad():
        for d, (feats, pose, valid) in enumerate(inputs):
            logp, _ = masked_distribution(policy(feats[node:node + 1], pose[node:node + 1]), valid[node:node + 1])
            a = int(logp.argmax(1))
            child = tree.levels[d + 1]
            node = int(np.flatnonzero((child["parent"] == node) & (child["action"] == a))[0])
    return tree.lookup_views(tree.levels[-1]["views"][node])


@dataclass(frozen=True)
class TreePolicyConfig:
    """How :func:`fit_tree_policy` trains: ``objective`` (:data:`OBJECTIVES`), ``steps`` Adam updates
    of ``batch_trees`` trees each, ``lr``, ``weight_decay``, ``hidden`` width, and every
    ``eval_every`` steps the val trees' mean final IoU of the arg-max path (the best step is kept)."""

    objective: str = "exact"
    steps: int = 600
    batch_trees: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 256
    eval_every: int = 25

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"TreePolicyConfig.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        for name in ("steps", "batch_trees", "hidden", "eval_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TreePolicyConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0 < self.lr < math.inf or not 0 <= self.weight_decay < math.inf:
            raise ValueError(f"TreePolicyConfig: lr must be > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")


def mean_final_iou(policy: TreePolicyNet, trees: list, sphere: ViewSphere, inputs=None) -> float:
    """The mean over ``trees`` of the final IoU of ``policy``'s arg-max path (``inputs``: each tree's
    node inputs, when already computed)."""
    inputs = inputs or [None] * len(trees)
    return float(np.mean([t.ious[tree_choice(policy, t, sphere, x), -1] for t, x in zip(trees, inputs)]))


def fit_tree_policy(train_trees: list, val_trees: list, sphere: ViewSphere, cfg: TreePolicyConfig | None = None,
                    seed: int = 0, progress: bool = True) -> tuple[TreePolicyNet, dict]:
    """Train a :class:`TreePolicyNet` on ``train_trees`` (with features, :func:`~garnet_lib.policy.tabulate_trees`) by
    ``cfg.objective``; the model of the best val check is returned (the mean final IoU of its arg-max
    paths on ``val_trees``). Seeded. Returns ``(policy in eval mode, history)``: per step ``loss``
    and ``seconds``; per check ``check_step``, ``val_iou`` and ``train_value`` (the expected final
    IoU under the policy's probabilities, mean over the batch); ``best_step``."""
    cfg = cfg or TreePolicyConfig()
    if not train_trees or not val_trees or any(t.features is None for t in train_trees + val_trees):
        raise ValueError("fit_tree_policy needs train and val trees tabulated with features (tabulate_trees)")
    torch.manual_seed(int(seed))
    rng = np.random.default_rng([int(seed), 707])
    n_moves = len(train_trees[0].levels) - 1
    inputs = [_level_inputs(t, sphere) for t in train_trees]
    val_inputs = [_level_inputs(t, sphere) for t in val_trees]  # once: every check reads them
    feats = torch.cat([x[0] for per in inputs for x in per])
    policy = TreePolicyNet(feats.shape[1], inputs[0][0][1].shape[1], cfg.hidden)
    policy.mean.copy_(feats.mean(0))
    policy.std.copy_(feats.std(0).clamp_min(1e-4))
    targets = [best_moves(t) for t in train_trees] if cfg.objective == "imitate" else None
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    hist = {"loss": [], "seconds": [], "check_step": [], "val_iou": [], "train_value": []}
    best, best_state = -1.0, None
    for step in progress_bar(range(1, cfg.steps + 1), desc=f"tree policy ({cfg.objective})", disable=not progress):
        t0 = time.perf_counter()
        pick = rng.choice(len(train_trees), size=min(cfg.batch_trees, len(train_trees)), replace=False)
        policy.train()
        if cfg.objective == "exact":
            values = torch.stack([tree_value(policy, train_trees[i], sphere, inputs[i]) for i in pick])
            loss = -values.mean()
        else:
            losses = []
            for i in pick:
                for d in range(n_moves):
                    f, p, valid = inputs[i][d]
                    logp, _ = masked_distribution(policy(f, p), valid)
                    losses.append(-logp.gather(1, torch.from_numpy(targets[i][d])[:, None]).mean())
            loss = torch.stack(losses).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        hist["loss"].append(float(loss.detach()))
        hist["seconds"].append(time.perf_counter() - t0)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            policy.eval()
            score = mean_final_iou(policy, val_trees, sphere, val_inputs)
            with torch.no_grad():
                value = float(np.mean([float(tree_value(policy, train_trees[i], sphere, inputs[i])) for i in pick]))
            hist["check_step"].append(step)
            hist["val_iou"].append(score)
            hist["train_value"].append(value)
            if score > best:
                best, best_state = score, {k: v.clone() for k, v in policy.state_dict().items()}
                hist["best_step"] = step
    policy.load_state_dict(best_state)
    return policy.eval(), hist

