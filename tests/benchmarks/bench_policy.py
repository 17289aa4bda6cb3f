"""Benchmark the active-vision loop: the exhaustive oracle with prefix sharing against brute force,
and the policy's training throughput.

Run: ``python tests/benchmarks/bench_policy.py [--profile cpu] [--env multi] [--episodes 32]``.
Prints, asserts nothing. Uses notebook 03's cached ``grnn`` of the profile (trained if missing)
and the first test scene.

- Oracle: :func:`garnet_lib.policy.search_tree` (one GRU step and one decode per tree node, nodes
  batched) against :func:`garnet_lib.testing.brute_force_final_iou` (every trajectory run from
  scratch by ``GRNN.forward``, 4 views each), measured side by side on the same scene and first
  views, one middle-ring and one bottom-ring first view; with their final IoUs compared.
- The search tree's GRU steps in chunks of :data:`garnet_lib.policy.env.ADVANCE_CHUNK` against
  chunks of 64 (the default before), side by side, with their IoUs compared.
- REINFORCE training: :func:`garnet_lib.policy.train_policy` for ``--episodes`` episodes (not
  saved), the notebook's groups of 4 episodes per (scene, first view), whose start is one shared GRU
  step and whose episodes that choose alike share their steps, against the same with one GRU step
  per episode (the loop before) and against groups of 2 (as many starts as episodes / 2), side by
  side: episodes per second.
- The tree policy (:mod:`garnet_lib.policy.exact`): tabulating the search trees (nodes per second)
  and its training by each objective on them (tree nodes per second of the exact objective).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from garnet_lib import policy as P
from garnet_lib.config import get_profile
from garnet_lib.testing import brute_force_final_iou


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--env", default="multi")
    ap.add_argument("--episodes", type=int, default=32)
    args = ap.parse_args(argv)
    prof = get_profile(args.profile)
    model, rid = P.reconstruction_model(prof, args.env)
    envs = P.make_envs(prof, model, args.env)
    test = envs["test"]
    print(f"profile {prof.name}, env {args.env}, grnn {rid}, IoU threshold {test.threshold}")
    P.search_tree(test, 0, 0)  # warm-up
    for first in (test.sphere.n_azim + 3, 3):
        t0 = time.perf_counter()
        tree = P.search_tree(test, 0, first)
        t_tree = time.perf_counter() - t0
        t0 = time.perf_counter()
        brute = brute_force_final_iou(test, tree)
        t_brute = time.perf_counter() - t0
        ring = test.sphere.view_coords(first)[0]
        print(f"first view {first} (ring {ring}): {len(tree.actions)} paths | prefix sharing {t_tree:.2f} s "
              f"({tree.gru_steps} GRU steps + decodes) | brute force {t_brute:.2f} s "
              f"({sum(len(set(v)) for v in tree.views)} GRU steps + decodes) | speed-up {t_brute / t_tree:.2f}x | "
              f"max |IoU difference| {np.abs(tree.ious[:, -1] - brute).max():.2e}")
    import garnet_lib.policy.env as E

    chunks = {}
    for chunk in (E.ADVANCE_CHUNK, 64, E.ADVANCE_CHUNK, 64):  # alternated, as below
        saved, E.ADVANCE_CHUNK = E.ADVANCE_CHUNK, chunk
        try:
            t0 = time.perf_counter()
            tree = P.search_tree(test, 0, test.sphere.n_azim + 3)
            chunks.setdefault(chunk, []).append((time.perf_counter() - t0, tree.ious))
        finally:
            E.ADVANCE_CHUNK = saved
    (small, a), (big, b) = [(c, v) for c, v in chunks.items()]
    same = all(np.array_equal(x[1], a[0][1]) for v in chunks.values() for x in v)
    print(f"search tree, GRU steps and decodes in chunks of {small}: {np.median([t for t, _ in a]):.2f} s, of {big}: "
          f"{np.median([t for t, _ in b]):.2f} s ({np.median([t for t, _ in b]) / np.median([t for t, _ in a]):.2f}x); "
          f"identical IoUs: {same}")
    rates = {}
    train = envs["train"]
    # alternated, so that a drift of the host's speed affects each alike: (group, share_paths)
    for group, share in ((4, True), (4, False), (2, True)) * 2:
        cfg = P.PolicyConfig(episodes=args.episodes, batch_episodes=16, group=group)
        train.share_paths = share
        t0 = time.perf_counter()
        _, hist = P.train_policy(train, prof, args.env, 0, rid, cfg, save=False, progress=False)
        rates.setdefault((group, share), []).append(args.episodes / (time.perf_counter() - t0))
    train.share_paths = True
    for (group, share), r in rates.items():
        print(f"REINFORCE, batches of 16 in groups of {group}, {'one GRU step per distinct path' if share else 'one GRU step per episode'}: "
              f"{np.median(r):.2f} episodes/s (runs: " + ", ".join(f"{x:.2f}" for x in r) + ")")
    print(f"groups of 4 over groups of 2: {np.median(rates[4, True]) / np.median(rates[2, True]):.2f}x the episodes per "
          f"second; shared paths over one step per episode: {np.median(rates[4, True]) / np.median(rates[4, False]):.2f}x")
    t0 = time.perf_counter()
    trees = P.tabulate_trees.uncached(envs["train"], [0, 1, 2, 3], [3, test.sphere.n_azim + 3, 40, 5], progress=False)
    dt = time.perf_counter() - t0
    nodes = sum(t.gru_steps for t in trees)
    print(f"tree tabulation: {len(trees)} trees, {nodes} nodes in {dt:.2f} s = {nodes / dt:.0f} nodes/s "
          f"({dt / len(trees):.2f} s per tree, {args.episodes * dt / len(trees) / 60:.1f} min for {args.episodes} trees)")
    decisions = sum(len(t.levels[d]["iou"]) for t in trees for d in range(len(t.levels) - 1))
    for obj in P.OBJECTIVES:
        cfg = P.TreePolicyConfig(objective=obj, steps=40, batch_trees=4, eval_every=40)
        t0 = time.perf_counter()
        P.fit_tree_policy(trees, trees, test.sphere, cfg, progress=False)
        dt = time.perf_counter() - t0
        print(f"tree policy, {obj}: 40 updates of 4 trees in {dt:.2f} s = {40 * 4 / dt:.0f} trees/s, "
              f"{40 * 4 * decisions / len(trees) / dt:.0f} decision nodes/s")


if __name__ == "__main__":
    main()
