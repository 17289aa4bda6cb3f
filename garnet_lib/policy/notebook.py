"""Notebook 05's experiment, one call per step: models, environments, trainings, the oneway choice, the test.

See :mod:`garnet_lib.policy` for the method as a whole."""
from __future__ import annotations

import numpy as np
import torch

from ..data import ViewSequenceDataset

from .env import ActiveEnv
from .exact import OBJECTIVES, TreePolicyConfig, fit_tree_policy
from .reinforce import PolicyConfig, reconstruction_id, train_policy
from .search import choose_oneway, evaluate_policies, first_views, tabulate_trees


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
