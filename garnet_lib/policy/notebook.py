"""Notebook 05's experiment, one call per step: models, environments, trainings, the oneway choice, the test.

See :mod:`garnet_lib.policy` for the method as a whole."""
from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import torch

from ..checkpoints import TREE_POLICY_FILE, load_checkpoint, run_file, save_state
from ..config import config_hash
from ..data import ViewSequenceDataset, dataset_dir

from .env import ActiveEnv
from .exact import OBJECTIVES, TreePolicyConfig, TreePolicyNet, fit_tree_policy
from .reinforce import PolicyConfig, reconstruction_id, train_policy
from .search import POOL, choose_oneway, evaluate_policies, first_views, tabulate_trees

#: Bump when the tree policy's training or its trees change in a way its stored identity would not show.
TREE_POLICY_VERSION = 1

#: What every stored set of tree policies (:func:`fit_tree_policies`) holds.
_TREE_POLICY_KEYS = frozenset({"config", "hash", "done", "objective", "val_iou", "trees", "n_features", "n_pose",
                               "policies", "history", "seconds"})


def reconstruction_model(profile, env_name: str) -> tuple[torch.nn.Module, str]:
    """Notebook 03's frozen ``grnn`` of ``env_name`` (``train_model("grnn", profile, env, seed=0)``,
    no overrides: its cached checkpoint is reused) and its identity ``"<hash>@<iterations>"``."""
    from ..train import train_model

    model, hist = train_model("grnn", profile, env_name, seed=0, progress=False)
    return model.eval(), reconstruction_id(hist)


def make_envs(profile, model, env_name: str, amp: str = "auto", splits=("train", "val", "test")) -> dict:
    """``{split: ActiveEnv}`` for the ``splits`` of ``env_name`` (the cached data of the profile;
    the test split is :func:`garnet_lib.experiments.test_dataset`'s, the val split
    :func:`garnet_lib.experiments.val_dataset`'s). Each split's arrays stay in memory while its
    environment lives (a cpu training split is about 1-1.5 GB): ask only for the splits needed now."""
    from ..data import get_split
    from ..experiments import test_dataset, val_dataset

    bad = [x for x in splits if x not in ("train", "val", "test")]
    if bad or not splits:
        raise ValueError(f"make_envs: splits must be some of train, val, test; got {splits!r}")
    thr = profile.train.iou_threshold
    build = {"train": lambda: ViewSequenceDataset(get_split(profile, env_name, "train").load(progress=False), profile.data),
             "val": lambda: val_dataset(profile, env_name), "test": lambda: test_dataset(profile, env_name)}
    return {x: ActiveEnv(model, build[x](), thr, amp) for x in splits}


def train_policies(env: ActiveEnv, profile, env_name: str, seeds, recon_id: str, cfg: PolicyConfig,
                   progress: bool = True) -> dict:
    """``{seed: (policy, history)}``: :func:`train_policy` for each seed (reused when cached)."""
    return {int(s): train_policy(env, profile, env_name, int(s), recon_id, cfg, progress=progress) for s in seeds}


def val_oneway(env: ActiveEnv, n_scenes: int, per_scene: int, n_views: int = 4, seed: int = 0) -> dict:
    """:func:`choose_oneway` on the first ``n_scenes`` scenes of ``env``'s split (val), from
    ``per_scene`` seeded first views each."""
    n = min(int(n_scenes), env.dataset.n_scenes)
    fv = first_views(n, per_scene, env.sphere.n_views, seed + 1)
    return choose_oneway(env, np.repeat(np.arange(n), fv.shape[1]), fv.reshape(-1), n_views)


def split_trees(env: ActiveEnv, n_scenes: int, per_scene: int, n_views: int = 4, seed: int = 0,
                progress: bool = True) -> list:
    """:func:`tabulate_trees` of the first ``n_scenes`` scenes of ``env``'s split from ``per_scene``
    seeded first views each (cached)."""
    n = min(int(n_scenes), env.dataset.n_scenes)
    fv = first_views(n, per_scene, env.sphere.n_views, seed)
    return tabulate_trees(env, np.repeat(np.arange(n), fv.shape[1]), fv.reshape(-1), n_views, progress=progress)


def train_tree_policies(train_trees: list, val_trees: list, sphere, seeds, cfg: TreePolicyConfig | None = None,
                        progress: bool = True) -> dict:
    """The beyond-paper policy (:mod:`garnet_lib.policy.exact`): each objective of :data:`OBJECTIVES`
    is fitted with the first seed and scored on ``val_trees`` (the mean final IoU of its arg-max
    paths at its best check); the better one (the earlier on a tie) trains every seed. Returns
    ``{"policies": {seed: (policy, history)}, "objective": chosen, "val_iou": {objective: score}}``."""
    import dataclasses

    cfg = cfg or TreePolicyConfig()
    seeds = [int(s) for s in seeds]
    fitted, scores = {}, {}
    for obj in OBJECTIVES:
        c = dataclasses.replace(cfg, objective=obj)
        fitted[obj] = fit_tree_policy(train_trees, val_trees, sphere, c, seeds[0], progress)
        h = fitted[obj][1]
        scores[obj] = float(max(h["val_iou"]))
    chosen = max(OBJECTIVES, key=lambda o: (scores[o], -OBJECTIVES.index(o)))
    c = dataclasses.replace(cfg, objective=chosen)
    out = {seeds[0]: fitted[chosen]}
    for s in seeds[1:]:
        out[s] = fit_tree_policy(train_trees, val_trees, sphere, c, s, progress)
    return {"policies": out, "objective": chosen, "val_iou": scores}


def tree_policy_run_config(profile, env_name: str, recon_id: str, cfg: TreePolicyConfig, seeds, threshold: float,
                           episodes: dict) -> dict:
    """The identity of the tree policies of :func:`fit_tree_policies` (hashed into their folder's
    name): the profile, the environment, the reconstruction checkpoint (``"<hash>@<iterations>"``),
    the data, the IoU threshold, :class:`TreePolicyConfig`, the seeds, the episodes of the training
    and val trees (``episodes``: ``{"train": [scenes, first views per scene, seed], "val": [...],
    "n_views": n}``), :data:`garnet_lib.policy.POOL` and :data:`TREE_POLICY_VERSION`."""
    return json.loads(json.dumps({
        "kind": "tree-policy", "version": TREE_POLICY_VERSION, "profile": profile.to_dict(), "env": env_name,
        "reconstruction": str(recon_id), "data": dataset_dir(profile.name, profile.data, 0).name,
        "threshold": float(threshold), "tree_policy": dataclasses.asdict(cfg), "seeds": [int(s) for s in seeds],
        "episodes": episodes, "pool": int(POOL)}, sort_keys=True, default=str))


def tree_policy_path(run: dict):
    """The file of the tree policies ``run`` (:func:`tree_policy_run_config`) in the run store:
    ``cache_root()/checkpoints/<profile>-<env>-tree-policy-<hash>/tree_policy.pt``."""
    return run_file(run, TREE_POLICY_FILE)


def fit_tree_policies(profile, model, env_name: str, recon_id: str, val_env: ActiveEnv, seeds,
                      cfg: TreePolicyConfig | None = None, *, train_scenes: int, train_first_views: int,
                      val_scenes: int, val_first_views: int, n_views: int = 4, seed: int = 0,
                      retrain: bool = False, progress: bool = True) -> dict:
    """Notebook 05's tree policies of ``env_name``, kept in the run store like any trained run.

    When :func:`tree_policy_path` holds a finished set for this identity
    (:func:`tree_policy_run_config`), it is read back (``weights_only``) and neither the training
    split nor a search tree is touched. Otherwise: the search trees of the first ``train_scenes``
    training scenes from ``train_first_views`` first views each (seed ``seed``; the training split
    of ``model``'s data is loaded for it, then freed) and of ``val_scenes`` scenes of ``val_env``'s
    split (seed ``seed + 1``), :func:`train_tree_policies` on them, and the result is written
    atomically. A stored set of another identity raises
    :class:`garnet_lib.checkpoints.CheckpointMismatchError`; ``retrain`` overwrites it.

    Returns :func:`train_tree_policies`' dict plus ``"trees": {"train": n, "val": n}`` (how many
    trees trained and checked it), ``"seconds"`` (the fit's, trees included, when it ran) and
    ``"reused"``."""
    cfg = cfg or TreePolicyConfig()
    seeds = [int(s) for s in seeds]
    episodes = {"train": [int(train_scenes), int(train_first_views), int(seed)],
                "val": [int(val_scenes), int(val_first_views), int(seed) + 1], "n_views": int(n_views)}
    run = tree_policy_run_config(profile, env_name, recon_id, cfg, seeds, val_env.threshold, episodes)
    h = config_hash(run)
    path = tree_policy_path(run)
    state = None if retrain else load_checkpoint(path, run, h, required=_TREE_POLICY_KEYS, what="tree policies")
    if state is not None and state["done"]:
        pols = {}
        for s in seeds:
            net = TreePolicyNet(int(state["n_features"]), int(state["n_pose"]), cfg.hidden)
            net.load_state_dict(state["policies"][str(s)])
            pols[s] = (net.eval(), state["history"][str(s)])
        return {"policies": pols, "objective": state["objective"], "val_iou": dict(state["val_iou"]),
                "trees": dict(state["trees"]), "seconds": float(state["seconds"]), "reused": True}
    t0 = time.perf_counter()
    train_env = make_envs(profile, model, env_name, val_env.amp, splits=("train",))["train"]
    train_trees = split_trees(train_env, train_scenes, train_first_views, n_views, seed, progress)
    del train_env
    val_trees = split_trees(val_env, val_scenes, val_first_views, n_views, seed + 1, progress)
    out = train_tree_policies(train_trees, val_trees, val_env.sphere, seeds, cfg, progress)
    out["trees"] = {"train": len(train_trees), "val": len(val_trees)}
    out["seconds"] = time.perf_counter() - t0
    net = out["policies"][seeds[0]][0]
    save_state(path, {"format": 1, "config": run, "hash": h, "done": True, "objective": out["objective"],
                      "val_iou": out["val_iou"], "trees": out["trees"], "n_features": int(net.mean.shape[0]),
                      "n_pose": int(net.net[0].in_features - net.mean.shape[0]),
                      "policies": {str(s): p.state_dict() for s, (p, _) in out["policies"].items()},
                      "history": {str(s): h_ for s, (_, h_) in out["policies"].items()}, "seconds": out["seconds"]})
    out["reused"] = False
    return out


def evaluate_test(env: ActiveEnv, n_scenes: int, per_scene: int, policies: dict, oneway: int, n_views: int = 4,
                  n_random: int = 20, n_oracle_samples: int = 100, seed: int = 0, tree_policies: dict | None = None) -> dict:
    """:func:`evaluate_policies` on the first ``n_scenes`` test scenes from ``per_scene`` seeded
    first views each; ``policies``: ``{seed: (policy, history)}`` (named ``active_seed<k>``),
    ``tree_policies`` the same of :func:`train_tree_policies`' (named ``tree_seed<k>``)."""
    n = min(int(n_scenes), env.dataset.n_scenes)
    fv = first_views(n, per_scene, env.sphere.n_views, seed)
    pols = {f"active_seed{s}": p for s, (p, _) in policies.items()}
    trees = {f"tree_seed{s}": p for s, (p, _) in (tree_policies or {}).items()}
    res = evaluate_policies(env, np.arange(n), fv, pols, oneway, n_views, n_random, n_oracle_samples, seed,
                            tree_policies=trees)
    res["active"] = sorted(pols)
    res["tree"] = sorted(trees)
    return res
