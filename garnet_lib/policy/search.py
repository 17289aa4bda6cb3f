"""The baselines and the evaluation: choosers, the prefix-sharing exhaustive search, every policy on the same episodes.

See :mod:`garnet_lib.policy` for the method as a whole."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import ACTIONS, ACTION_NAMES, ViewSphere
from ..config import CATEGORIES
from ..evalcache import memoize
from ..models.policy import PolicyNet
from ..progress import progress_bar
from ..utils import autocast

from .env import ActiveEnv, N_ACTIONS, masked_distribution, rollout


#: The baselines of Table 3 (the active policies are named ``active`` / ``active_seed<k>``).
BASELINES = ("random", "oneway", "greedy", "oracle", "oracle-100")


def policy_chooser(policy: PolicyNet, amp: str = "off"):
    """Arg-max actions of ``policy`` (eval mode) among the valid moves: a ``choose`` for :func:`rollout`."""
    def choose(t, env, ep):
        policy.eval()
        with torch.no_grad(), autocast(env.device, amp):
            logits = policy(ep.rgb, env.memory(ep))
        logp, _ = masked_distribution(logits, env.action_masks(ep))
        return logp.argmax(1).cpu().numpy()
    return choose


def oneway_actions(sphere: ViewSphere, first_view: int, action: int, n_moves: int) -> list[int]:
    """The *oneway* policy: ``action`` at every step; where it would leave the sphere its elevation
    part is reversed (it bounces off the top or bottom ring) and keeps the reversed direction."""
    if not 0 <= int(action) < N_ACTIONS:
        raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {action!r}")
    a, v, out = int(action), int(first_view), []
    for _ in range(int(n_moves)):
        if not sphere.action_mask(v)[a]:
            de, da = ACTIONS[a]
            a = ACTIONS.index((-de, da))
        out.append(a)
        v = sphere.move(v, a)
    return out


def fixed_chooser(actions: np.ndarray):
    """A ``choose`` playing the given ``actions (B, n_moves)``."""
    actions = np.asarray(actions, dtype=np.int64)
    return lambda t, env, ep: actions[:, t]


@memoize("oneway")
def choose_oneway(env: ActiveEnv, scenes, first_views, n_views: int = 4) -> dict:
    """Score the 8 oneway directions on ``(scenes, first_views)`` (the val split's): returns
    ``{"final_iou": (8,) mean IoU after the last view, "best": index of ACTIONS, "name": ...}``."""
    finals = []
    for a in progress_bar(range(N_ACTIONS), desc="oneway directions (val)"):
        acts = np.array([oneway_actions(env.sphere, v, a, n_views - 1) for v in first_views])
        finals.append(rollout(env, scenes, first_views, fixed_chooser(acts), n_views)["ious"][:, -1].mean())
    finals = np.array(finals)
    best = int(np.argmax(finals))
    return {"final_iou": finals, "best": best, "name": ACTION_NAMES[best]}


@dataclass
class SearchTree:
    """Every valid trajectory of ``n_views`` views from one first view of one scene.

    ``views (P, n_views)``, ``actions (P, n_views - 1)`` (in action order, depth first),
    ``ious (P, n_views)`` float64 (the IoU after each view along each path); ``gru_steps`` and
    ``decodes``: the work the search did.
    """

    scene: int
    first_view: int
    views: np.ndarray
    actions: np.ndarray
    ious: np.ndarray
    gru_steps: int
    decodes: int
    _index: dict = field(default_factory=dict, repr=False)

    def lookup(self, actions) -> int:
        """The path index of an action sequence (``ValueError`` if it is not a valid path)."""
        if not self._index:
            self._index = {tuple(int(x) for x in a): i for i, a in enumerate(self.actions)}
        key = tuple(int(x) for x in actions)
        if key not in self._index:
            raise ValueError(f"actions {key} are not a valid trajectory from view {self.first_view}")
        return self._index[key]

    def lookup_views(self, views) -> int:
        """The path index of a view sequence (each step one move)."""
        for i, v in enumerate(self.views):
            if tuple(int(x) for x in v) == tuple(int(x) for x in views):
                return i
        raise ValueError(f"views {list(views)} are not a trajectory of this tree")

    def oracle(self) -> int:
        """The path of largest final IoU (the first in action order among ties)."""
        return int(np.argmax(self.ious[:, -1]))

    def greedy(self) -> int:
        """The 1-step greedy path: at each step the move of largest IoU after it (first among ties)."""
        idx = np.arange(len(self.actions))
        for t in range(self.actions.shape[1]):
            best = self.ious[idx, t + 1].max()
            a = self.actions[idx[self.ious[idx, t + 1] == best], t].min()
            idx = idx[self.actions[idx, t] == a]
        return int(idx[0])


def search_tree(env: ActiveEnv, scene: int, first_view: int, n_views: int = 4, chunk: int = 64) -> SearchTree:
    """Exhaustive search over the valid trajectories from ``first_view``, sharing GRU states of
    common prefixes: one GRU step and one decode per tree node that sees a new view (a revisit
    copies its parent); nodes of a level go through the GRU and decoder ``chunk`` at a time, and
    the states of the last level are not kept."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    env._check_episode(scene, first_view)
    ep = env.reset([scene], [first_view])
    # per level: lists of nodes (parent, action, view, path views, iou, state)
    paths_v, paths_a, paths_i = [[int(first_view)]], [[]], [[ep.ious[0][0]]]
    states = [ep.state[0]]
    steps, decodes = 1, 1
    cache: dict = {}
    for depth in range(1, n_views):
        last = depth == n_views - 1
        nv, na, ni, parents, fresh = [], [], [], [], []
        for p, pv in enumerate(paths_v):
            v = pv[-1]
            for a in np.flatnonzero(env.masks[v]):
                w = int(env.moves[v, a])
                nv.append(pv + [w])
                na.append(paths_a[p] + [int(a)])
                parents.append(p)
                ni.append(list(paths_i[p]))
                fresh.append(w not in pv)
        need = sorted({pv[-1] for pv, f in zip(nv, fresh) if f} - set(cache))
        if need:
            x, _ = env.view_inputs(scene, need, first_view)
            cache.update({w: x[k] for k, w in enumerate(need)})
        new_states = [None] * len(nv)
        rows = [k for k, f in enumerate(fresh) if f]
        for s in range(0, len(rows), chunk):
            part = rows[s:s + chunk]
            x = torch.stack([cache[nv[k][-1]] for k in part])
            st = torch.stack([states[parents[k]] for k in part])
            new, logits = env.advance(x, st)
            scores = env.score(logits, ep.occupancy.expand(len(part), *ep.occupancy.shape[1:]))
            for j, k in enumerate(part):
                ni[k].append(float(scores[j]))
                if not last:
                    new_states[k] = new[j]
            steps += len(part)
            decodes += len(part)
        for k, f in enumerate(fresh):
            if not f:
                ni[k].append(ni[k][-1])
                new_states[k] = states[parents[k]]
        paths_v, paths_a, paths_i, states = nv, na, ni, ([] if last else new_states)
    return SearchTree(int(scene), int(first_view), np.array(paths_v, np.int64), np.array(paths_a, np.int64),
                      np.array(paths_i, np.float64), steps, decodes)


def first_views(n_scenes: int, per_scene: int, n_views: int, seed: int = 0) -> np.ndarray:
    """``(n_scenes, per_scene)`` distinct first views per scene, uniform over the sphere, seeded."""
    if not 1 <= int(per_scene) <= int(n_views):
        raise ValueError(f"per_scene must be in 1..{n_views}, got {per_scene!r}")
    rng = np.random.default_rng([int(seed), 404])
    return np.stack([rng.choice(int(n_views), size=int(per_scene), replace=False) for _ in range(int(n_scenes))])


@memoize("policies", skip=("progress",))
def evaluate_policies(env: ActiveEnv, scenes, views_per_scene: np.ndarray, policies: dict, oneway: int,
                      n_views: int = 4, n_random: int = 20, n_oracle_samples: int = 100, seed: int = 0,
                      chunk: int = 64, progress: bool = True) -> dict:
    """Score every policy on the same episodes: scene ``scenes[i]`` from each first view of
    ``views_per_scene[i]``.

    ``policies``: ``{name: PolicyNet}`` (arg-max rollouts); ``oneway``: the action index chosen on
    val. Returns ``{"scene": (N,), "first_view": (N,), "categories": (N, 2), "iou": {name: (N,
    n_views)}, "views": {name: (N, n_views)}, "gru_steps": (N,), "seconds": float}`` where ``N`` is
    the number of episodes; ``random`` is the mean over ``n_random`` walks per episode (its
    ``views`` the first walk), ``oracle-100`` the best of ``n_oracle_samples`` walks.
    """
    scenes = np.asarray(scenes, dtype=np.int64)
    views_per_scene = np.asarray(views_per_scene, dtype=np.int64)
    if views_per_scene.ndim != 2 or len(views_per_scene) != len(scenes):
        raise ValueError(f"views_per_scene must be (n_scenes, k) for {len(scenes)} scenes, got {views_per_scene.shape}")
    ep_scene = np.repeat(scenes, views_per_scene.shape[1])
    ep_first = views_per_scene.reshape(-1)
    t0 = time.perf_counter()
    res = {"scene": ep_scene, "first_view": ep_first, "categories": env.dataset.a["categories"][ep_scene],
           "iou": {k: [] for k in BASELINES}, "views": {k: [] for k in BASELINES}, "gru_steps": []}
    rng = np.random.default_rng([int(seed), 606])
    for s, v in progress_bar(list(zip(ep_scene, ep_first)), desc="exhaustive search"):
        tree = search_tree(env, int(s), int(v), n_views, chunk)
        res["gru_steps"].append(tree.gru_steps)
        walks = [tree.lookup_views(env.sphere.random_walk(rng, n_views, start=int(v)))
                 for _ in range(max(n_random, n_oracle_samples))]
        rand = walks[:n_random]
        best = max(walks[:n_oracle_samples], key=lambda i: (tree.ious[i, -1], -i))
        picks = {"oneway": tree.lookup(oneway_actions(env.sphere, v, oneway, n_views - 1)),
                 "greedy": tree.greedy(), "oracle": tree.oracle(), "oracle-100": best}
        res["iou"]["random"].append(tree.ious[rand].mean(0))
        res["views"]["random"].append(tree.views[rand[0]])
        for k, i in picks.items():
            res["iou"][k].append(tree.ious[i])
            res["views"][k].append(tree.views[i])
    for name, pol in policies.items():
        out = [rollout(env, ep_scene[i:i + 16], ep_first[i:i + 16], policy_chooser(pol), n_views)
               for i in range(0, len(ep_scene), 16)]
        res["iou"][name] = np.concatenate([o["ious"] for o in out])
        res["views"][name] = np.concatenate([o["views"] for o in out])
    res["iou"] = {k: np.asarray(v, dtype=np.float64) for k, v in res["iou"].items()}
    res["views"] = {k: np.asarray(v, dtype=np.int64) for k, v in res["views"].items()}
    res["gru_steps"] = np.asarray(res["gru_steps"])
    res["seconds"] = time.perf_counter() - t0
    return res


def percent_increase(ious: np.ndarray) -> np.ndarray:
    """``ious (N, T)`` -> ``(T,)`` percent increase of the mean IoU after each view over the mean
    single-view IoU: ``100 (mean_t / mean_1 - 1)`` (a ratio of means, so a tiny first-view IoU of
    one episode cannot dominate)."""
    m = np.asarray(ious, dtype=np.float64).mean(0)
    return 100.0 * (m / m[0] - 1.0)


def worst_first_view(ious: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """``(T,)``: per scene the first view whose final IoU is lowest, its IoU curve; mean over scenes."""
    ious, scene = np.asarray(ious), np.asarray(scene)
    rows = []
    for s in np.unique(scene):
        sel = np.flatnonzero(scene == s)
        rows.append(ious[sel[np.argmin(ious[sel, -1])]])
    return np.mean(rows, axis=0)


def category_of(categories: np.ndarray) -> list[str]:
    """Scene category label: the single object's category, or ``"two objects"``."""
    out = []
    for c in np.asarray(categories):
        names = [CATEGORIES[i] for i in c if i >= 0]
        out.append(names[0] if len(names) == 1 else "two objects")
    return out
