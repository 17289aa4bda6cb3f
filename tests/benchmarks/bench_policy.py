"""Benchmark the active-vision loop: the exhaustive oracle with prefix sharing against brute force,
and the policy's training throughput.

Run: ``python tests/benchmarks/bench_policy.py [--profile cpu] [--env multi] [--episodes 32]``.
Prints, asserts nothing. Uses notebook 03's cached ``grnn`` of the profile (trained if missing)
and the first test scene.

- Oracle: :func:`garnet_lib.policy.search_tree` (one GRU step and one decode per tree node, nodes
  batched) against :func:`garnet_lib.testing.brute_force_final_iou` (every trajectory run from
  scratch by ``GRNN.forward``, 4 views each), measured side by side on the same scene and first
  views, one middle-ring and one bottom-ring first view; with their final IoUs compared.
- Training: :func:`garnet_lib.policy.train_policy` for ``--episodes`` episodes (not saved):
  episodes per second, and seconds per update.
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
    cfg = P.PolicyConfig(episodes=args.episodes, batch_episodes=8)
    t0 = time.perf_counter()
    _, hist = P.train_policy(envs["train"], prof, args.env, 0, rid, cfg, save=False, progress=False)
    dt = time.perf_counter() - t0
    print(f"REINFORCE: {args.episodes} episodes in {dt:.2f} s = {args.episodes / dt:.1f} episodes/s "
          f"({np.median(hist['seconds']):.2f} s per update of {cfg.batch_episodes} episodes)")


if __name__ == "__main__":
    main()
