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
BASELINES = ("random", "oneway", "open-loop", "greedy", "oracle", "oracle-100")
#: The pooled memory's side for the features of a search tree's nodes (:func:`memory_features`).
POOL = 4


def policy_chooser(policy: PolicyNet, amp: str = "off"):
    """Arg-max actions of ``policy`` (eval mode) among the valid moves: a ``choose`` for :func:`rollout`."""
    def choose(t, env, ep):
        policy.eval()
        with torch.no_grad(), autocast(env.device, amp):
            logits = policy(ep.rgb, env.memory(ep))
        logp, _ = masked_distribution(logits, env.action_masks(ep))
        return logp.argmax(1).cpu().numpy()
    return choose


#: The oneway directions (the paper's "horizontal or vertical"): indices of ACTIONS of the moves
#: along one axis, azimuth or elevation.
ONEWAY_DIRECTIONS = tuple(k for k, (de, da) in enumerate(ACTIONS) if (de == 0) != (da == 0))


def _fallbacks(action: int) -> list[int]:
    """The moves a fixed plan takes where ``action`` is masked, in order: its reverse in elevation
    (bouncing off the top or bottom ring), then +20 and -20 degrees of azimuth, then every move."""
    de, da = ACTIONS[int(action)]
    order = [ACTIONS.index((-de, da)), ACTIONS.index((0, 1)), ACTIONS.index((0, -1))]
    return list(dict.fromkeys(order + list(range(N_ACTIONS))))


def planned_actions(sphere: ViewSphere, first_view: int, plan, n_moves: int | None = None) -> list[int]:
    """The moves an open-loop ``plan`` (an action per step) makes from ``first_view``: each step its
    planned move where it is valid (on the sphere, to a view not yet visited), else the first valid
    move of :func:`_fallbacks`; a plan shorter than ``n_moves`` repeats its last move. Then every
    plan is a valid trajectory from every first view."""
    plan = [int(a) for a in plan]
    n_moves = len(plan) if n_moves is None else int(n_moves)
    if not plan or any(not 0 <= a < N_ACTIONS for a in plan):
        raise ValueError(f"plan must be a non-empty list of actions in 0..{N_ACTIONS - 1}, got {plan!r}")
    v, seen, out = int(first_view), [int(first_view)], []
    for t in range(n_moves):
        want = plan[min(t, len(plan) - 1)]
        valid = sphere.unvisited_moves(v, seen)
        a = next((a for a in [want] + _fallbacks(want) if valid[a]), None)
        if a is None:
            raise ValueError(f"no valid move from view {v} after {seen}")
        out.append(a)
        v = sphere.move(v, a)
        seen.append(v)
    return out


def oneway_actions(sphere: ViewSphere, first_view: int, action: int, n_moves: int) -> list[int]:
    """The *oneway* policy: ``action`` at every step (:func:`planned_actions` of a one-move plan):
    where it would leave the sphere or reach a visited view, its reverse in elevation (it bounces off
    the top or bottom ring), else a step of azimuth. A vertical direction on the three rings thus
    zigzags up and down while it steps in azimuth."""
    if not 0 <= int(action) < N_ACTIONS:
        raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {action!r}")
    return planned_actions(sphere, first_view, [int(action)], n_moves)


def best_open_loop(trees: list, sphere: ViewSphere) -> dict:
    """The best fixed (open-loop) plan of moves on ``trees`` (:func:`search_tree`): every plan of
    ``n_views - 1`` actions, played by :func:`planned_actions` from each tree's first view, scored by
    the mean final IoU over the trees. Returns ``{"plan": actions, "name", "final_iou": mean, "paths":
    the path index in each tree}`` (the first in action order among ties)."""
    if not trees:
        raise ValueError("best_open_loop needs at least one search tree")
    n_moves = trees[0].actions.shape[1]
    best = None
    for plan in np.ndindex(*(N_ACTIONS,) * n_moves):
        paths = [t.lookup(planned_actions(sphere, t.first_view, plan, n_moves)) for t in trees]
        score = float(np.mean([t.ious[i, -1] for t, i in zip(trees, paths)]))
        if best is None or score > best["final_iou"]:
            best = {"plan": [int(a) for a in plan], "final_iou": score, "paths": paths}
    best["name"] = " ".join(ACTION_NAMES[a] for a in best["plan"])
    return best


def fixed_chooser(actions: np.ndarray):
    """A ``choose`` playing the given ``actions (B, n_moves)``."""
    actions = np.asarray(actions, dtype=np.int64)
    return lambda t, env, ep: actions[:, t]


@memoize("oneway")
def choose_oneway(env: ActiveEnv, scenes, first_views, n_views: int = 4) -> dict:
    """Score the oneway directions (:data:`ONEWAY_DIRECTIONS`, horizontal or vertical) on ``(scenes,
    first_views)`` (the val split's): returns ``{"final_iou": (8,) mean IoU after the last view (NaN
    for a diagonal, not a oneway direction), "best": index of ACTIONS, "name": ...}``."""
    finals = np.full(N_ACTIONS, np.nan)
    for a in progress_bar(ONEWAY_DIRECTIONS, desc="oneway directions (val)"):
        acts = np.array([oneway_actions(env.sphere, v, a, n_views - 1) for v in first_views])
        finals[a] = rollout(env, scenes, first_views, fixed_chooser(acts), n_views)["ious"][:, -1].mean()
    best = int(np.nanargmax(finals))
    return {"final_iou": finals, "best": best, "name": ACTION_NAMES[best]}


@dataclass
class SearchTree:
    """Every valid trajectory of ``n_views`` views from one first view of one scene.

    ``views (P, n_views)``, ``actions (P, n_views - 1)`` (in action order, depth first),
    ``ious (P, n_views)`` float64 (the IoU after each view along each path); ``gru_steps`` and
    ``decodes``: the work the search did. ``levels``: the nodes of each depth ``d`` (0: the root),
    ``{"parent": (n_d,) index into level d - 1, "action": (n_d,), "iou": (n_d,), "views": (n_d, d + 1)}``;
    ``features``: per decision level (0 .. n_views - 2), what ``features`` gave for its nodes'
    memories (``None`` when none was asked), e.g. :func:`garnet_lib.policy.exact.memory_features`.
    """

    scene: int
    first_view: int
    views: np.ndarray
    actions: np.ndarray
    ious: np.ndarray
    gru_steps: int
    decodes: int
    levels: list = field(default_factory=list, repr=False)
    features: list | None = field(default=None, repr=False)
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


def search_tree(env: ActiveEnv, scene: int, first_view: int, n_views: int = 4, chunk: int = 64,
                features=None) -> SearchTree:
    """Exhaustive search over the valid trajectories from ``first_view`` (no view visited twice),
    sharing GRU states of common prefixes: one GRU step and one decode per tree node; nodes of a
    level are gathered ``chunk`` at a time (which bounds the stacked inputs and states; the model
    itself takes :data:`garnet_lib.policy.env.ADVANCE_CHUNK` rows a call), and the states of the
    last level are not kept. ``features(memory (n, C, S, S, S) float32) -> (n, F)``: recorded for the nodes where a
    move is decided (:attr:`SearchTree.features`)."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    env._check_episode(scene, first_view)
    ep = env.reset([scene], [first_view])
    paths_v, paths_a, paths_i = [[int(first_view)]], [[]], [[ep.ious[0][0]]]
    states = [ep.state[0]]
    levels = [{"parent": np.zeros(1, np.int64) - 1, "action": np.zeros(1, np.int64) - 1,
               "iou": np.array([ep.ious[0][0]]), "views": np.array(paths_v, np.int64)}]
    feats = [] if features is not None else None
    steps, decodes = 1, 1
    cache: dict = {}
    for depth in range(1, n_views):
        last = depth == n_views - 1
        if feats is not None:
            with torch.no_grad():
                feats.append(np.asarray(features(env.model.memory.read(torch.stack(states)).float())))
        nv, na, ni, parents = [], [], [], []
        for p, pv in enumerate(paths_v):
            v = pv[-1]
            for a in np.flatnonzero(env.valid_moves(v, pv)):
                nv.append(pv + [int(env.moves[v, a])])
                na.append(paths_a[p] + [int(a)])
                parents.append(p)
                ni.append(list(paths_i[p]))
        need = sorted({pv[-1] for pv in nv} - set(cache))
        if need:
            x, _ = env.view_inputs(scene, need, first_view)
            cache.update({w: x[k] for k, w in enumerate(need)})
        new_states = [None] * len(nv)
        for s in range(0, len(nv), chunk):
            part = range(s, min(s + chunk, len(nv)))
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
        levels.append({"parent": np.array(parents, np.int64), "action": np.array([a[-1] for a in na], np.int64),
                       "iou": np.array([i[-1] for i in ni]), "views": np.array(nv, np.int64)})
        paths_v, paths_a, paths_i, states = nv, na, ni, ([] if last else new_states)
    return SearchTree(int(scene), int(first_view), np.array(paths_v, np.int64), np.array(paths_a, np.int64),
                      np.array(paths_i, np.float64), steps, decodes, levels, feats)


def memory_features(memory: torch.Tensor) -> np.ndarray:
    """``memory (n, C, S, S, S)`` float32 -> ``(n, C * POOL^3)`` float32: the mean over each of the
    ``POOL^3`` blocks of the grid (``adaptive_avg_pool3d``), channel-major: what the tree policy of
    :mod:`garnet_lib.policy.exact` reads at a node."""
    if memory.dim() != 5:
        raise ValueError(f"memory must be (n, C, S, S, S), got {tuple(memory.shape)}")
    return torch.nn.functional.adaptive_avg_pool3d(memory.float(), POOL).flatten(1).numpy().astype(np.float32)


@memoize("trees", skip=("progress",))
def tabulate_trees(env: ActiveEnv, scenes, first_views, n_views: int = 4, progress: bool = True) -> list:
    """The search trees (:func:`search_tree`, with :func:`memory_features` at every decision node)
    of the episodes ``(scenes[i], first_views[i])`` of ``env``'s split; cached: they depend on the
    reconstruction and the data, never on a policy, so every seed and every policy shares them."""
    scenes, first_views = np.asarray(scenes, np.int64).reshape(-1), np.asarray(first_views, np.int64).reshape(-1)
    if scenes.shape != first_views.shape:
        raise ValueError(f"scenes and first_views must have one entry per episode, got {scenes.shape} and "
                         f"{first_views.shape}")
    return [search_tree(env, int(s), int(v), n_views, features=memory_features)
            for s, v in progress_bar(list(zip(scenes, first_views)), desc="search trees", disable=not progress)]


def first_views(n_scenes: int, per_scene: int, n_views: int, seed: int = 0) -> np.ndarray:
    """``(n_scenes, per_scene)`` distinct first views per scene, uniform over the sphere, seeded."""
    if not 1 <= int(per_scene) <= int(n_views):
        raise ValueError(f"per_scene must be in 1..{n_views}, got {per_scene!r}")
    rng = np.random.default_rng([int(seed), 404])
    return np.stack([rng.choice(int(n_views), size=int(per_scene), replace=False) for _ in range(int(n_scenes))])


@memoize("policies", skip=("progress",))
def evaluate_policies(env: ActiveEnv, scenes, views_per_scene: np.ndarray, policies: dict, oneway: int,
                      n_views: int = 4, n_random: int = 20, n_oracle_samples: int = 100, seed: int = 0,
                      progress: bool = True, tree_policies: dict | None = None) -> dict:
    """Score every policy on the same episodes: scene ``scenes[i]`` from each first view of
    ``views_per_scene[i]``.

    ``policies``: ``{name: PolicyNet}`` (arg-max rollouts); ``oneway``: the action index chosen on
    val; ``tree_policies``: ``{name: policy}`` played down each episode's tree by its
    ``choose_path(tree, sphere)`` (:class:`garnet_lib.policy.TreePolicyNet`: its inputs are stored in
    the tree). The trees are :func:`tabulate_trees`' (cached apart: a later call for the same
    episodes reads them back). Returns ``{"scene": (N,), "first_view": (N,), "categories": (N, 2), "iou":
    {name: (N, n_views)}, "views": {name: (N, n_views)}, "gru_steps": (N,), "open_loop": the best
    fixed plan (:func:`best_open_loop`, without its paths), "seconds": float}`` where ``N`` is the
    number of episodes; ``random`` is the mean over ``n_random`` walks per episode (its ``views``
    the first walk), ``oracle-100`` the best of ``n_oracle_samples`` walks, ``open-loop`` the one
    plan of moves best on these very episodes (a diagnostic: what a fixed sweep can reach at best).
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
    trees = tabulate_trees(env, ep_scene, ep_first, n_views, progress=progress)
    for s, v, tree in zip(ep_scene, ep_first, trees):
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
    plan = best_open_loop(trees, env.sphere)
    res["iou"]["open-loop"] = np.array([t.ious[i] for t, i in zip(trees, plan["paths"])])
    res["views"]["open-loop"] = np.array([t.views[i] for t, i in zip(trees, plan["paths"])])
    res["open_loop"] = {k: v for k, v in plan.items() if k != "paths"}
    for name, pol in (tree_policies or {}).items():
        paths = [pol.choose_path(t, env.sphere) for t in trees]
        res["iou"][name] = np.array([t.ious[i] for t, i in zip(trees, paths)])
        res["views"][name] = np.array([t.views[i] for t, i in zip(trees, paths)])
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
