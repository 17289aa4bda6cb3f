"""Benchmark: ``train_model``'s loop against the bare training step, alternated in one process.

Run: ``.venv/bin/python tests/benchmarks/bench_train_loop.py [--model grnn] [--env single] [--rounds 4] [--steps 15]``.
Prints, asserts nothing. It answers whether notebook 03's training costs more per iteration than
``bench_models.py``'s step: a bare step (collate 4 random sequences of the cached training split,
channels_last_3d forward in the workbook's precision (``utils.autocast``: bf16 where native, else
fp32), occupancy loss, backward, Adam) is timed ``--steps`` times,
then :func:`garnet_lib.train.train_model` continues its run by ``--steps`` iterations (its per-iteration
``seconds``: the data stream, the loop's bookkeeping and the progress bar included, the checkpoint
save excluded), ``--rounds`` times in turn, so both see the same machine. ``train_model`` writes to a
temporary ``$GARNET_CACHE`` whose ``data`` links to the real one: no checkpoint of the workbook is
touched. Measured on 13 December (grnn, single): 0.922 s bare against 0.920 s in ``train_model``,
median over 4 rounds of 15 on a throttled host (round 0, less throttled: 0.41 and 0.30): the loop
adds nothing.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from garnet_lib.utils import autocast


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--model", default="grnn")
    ap.add_argument("--env", default="single")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=15)
    args = ap.parse_args()

    from garnet_lib.utils import cache_root

    real = cache_root()
    tmp = Path(tempfile.mkdtemp(prefix="bench_train_loop_"))
    (tmp / "data").symlink_to(real / "data", target_is_directory=True)
    os.environ["GARNET_CACHE"] = str(tmp)

    from garnet_lib.config import get_profile
    from garnet_lib.data import ViewSequenceDataset, collate, get_split
    from garnet_lib.models import build_model, occupancy_loss, target_for
    from garnet_lib.train import train_model

    p = get_profile(args.profile)
    arrays = get_split(p, args.env, "train", seed=0).load(progress=False)
    ds = ViewSequenceDataset(arrays, p.data, seq_len=p.data.seq_len, walks_per_scene=1, seed=0)
    torch.manual_seed(0)
    model = build_model(args.model, p).to(memory_format=torch.channels_last_3d)
    opt = torch.optim.Adam(model.parameters(), lr=p.train.lr)
    rng = np.random.default_rng(0)

    def bare(n: int) -> list[float]:
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            b = collate([ds[int(i)] for i in rng.integers(len(ds), size=p.train.batch_size)])
            opt.zero_grad(set_to_none=True)
            with autocast("cpu"):
                out = model(b)
            loss = occupancy_loss(out["occupancy_logits"].float(), target_for(model, b), p.train.pos_weight)
            loss.backward()
            opt.step()
            ts.append(time.perf_counter() - t0)
        return ts

    print(f"{args.model}/{args.env}, profile {p.name}, {torch.get_num_threads()} threads, cache {tmp}")
    try:
        bare(2)  # warm-up
        b_all, l_all = [], []
        for r in range(args.rounds):
            b_all += bare(args.steps)
            _, h = train_model(args.model, p, env=args.env, iterations=args.steps * (r + 1), progress=False,
                               arrays=arrays, extend=r > 0)  # continue the finished run on purpose
            l_all += h["seconds"][-args.steps:]
            print(f"round {r}: bare step {np.median(b_all[-args.steps:]):.3f} s, "
                  f"train_model {np.median(l_all[-args.steps:]):.3f} s")
        print(f"median: bare step {np.median(b_all):.3f} s, train_model {np.median(l_all):.3f} s, "
              f"ratio {np.median(l_all) / np.median(b_all):.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
