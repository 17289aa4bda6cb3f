"""Benchmark: two ways to use the cores that one training does not, measured side by side.

Run: ``.venv/bin/python tests/benchmarks/bench_parallelism.py [--models grnn,lsm,lstm] [--steps 30]``.
Prints, asserts nothing. Each training step is a channels_last_3d forward in the workbook's precision
(``utils.autocast``: bf16 where native, fp32 elsewhere), occupancy
loss, backward and Adam, on a synthetic batch of the cpu profile (B=4, T=4), after warm-up steps.

1. **Threads.** One step on 1 thread against one on all threads, alternated in one process.
2. **Two lanes.** Two trainings of ``--steps`` steps each, one after the other on all threads,
   against the same two at once in two processes of one thread each (each process builds its
   model and warms up, then the two wait at a barrier and time their steps; process start and
   warm-up are not counted). ``sequential / lanes`` above 1 would mean that spreading notebook 03's
   independent runs over two processes saves time.
3. **Adam.** ``torch.optim.Adam``'s per-parameter loop (what ``garnet_lib.train`` uses) against
   ``foreach=True`` and ``fused=True``, whole steps alternated in one process. The fused kernel
   rounds differently, so adopting it would change every checkpoint's bytes.

Measured on 14 December on this 2-core machine, on a contended host (ours' step 0.44-0.50 s against
0.23 s quiet), ``--steps 40``:

- 1 thread is 1.5-1.8 times slower than 2 (grnn 1.79, LSM 1.50, 1D-LSTM 1.60);
- two lanes: grnn 1.28x, LSM 0.92x, 1D-LSTM 1.30x. An earlier run of the same comparison, with each
  lane's process start and warm-up counted, over 100 steps, gave grnn 0.88x and 1D-LSTM 0.99x. The
  host's noise is as large as the effect: no gain that would survive it, so the notebooks keep one
  training at a time (which also keeps one copy of the data in memory, and the bytes of every
  checkpoint: a training's bytes depend on its thread count);
- Adam: loop / fused 0.98x (grnn), 0.88x (LSM), 1.00x (1D-LSTM); an earlier run gave 1.01-1.06x.
  Adam's step takes 2-10% of a training step here (7.5-19 ms with the loop): little to gain.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time

import torch

from garnet_lib.config import get_profile
from garnet_lib.models import build_model, occupancy_loss, target_for
from garnet_lib.testing import synthetic_batch
from garnet_lib.utils import autocast


def make_step(name: str, profile: str = "cpu", adam: dict | None = None):
    """A closure running one training step of ``name`` (channels-last, the workbook's precision, synthetic batch)."""
    prof = get_profile(profile)
    batch = synthetic_batch(prof, 4, 4)
    torch.manual_seed(0)
    model = build_model(name, prof).to(memory_format=torch.channels_last_3d)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, **(adam or {}))
    target = target_for(model, batch)

    def step():
        opt.zero_grad(set_to_none=True)
        with autocast("cpu"):
            out = model(batch)
        occupancy_loss(out["occupancy_logits"], target, 2.0).backward()
        opt.step()

    return step


def _lane(name: str, steps: int, barrier, queue) -> None:
    torch.set_num_threads(1)
    step = make_step(name)
    step(), step()
    barrier.wait()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    queue.put(time.perf_counter() - t0)


def two_lanes(name: str, steps: int) -> float:
    """Wall seconds for two concurrent 1-thread processes to do ``steps`` steps each (after a barrier)."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_lane, args=(name, steps, barrier, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    times = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return max(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="grnn,lsm,lstm")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=6)
    args = ap.parse_args(argv)
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads; cpu profile, B=4, T=4, bf16 + channels_last_3d")
    print("1. threads: median s/step, alternated")
    for name in args.models.split(","):
        step = make_step(name)
        step()
        ts = {1: [], threads: []}
        for _ in range(args.repeats):
            for n in (threads, 1):
                torch.set_num_threads(n)
                t0 = time.perf_counter()
                step()
                ts[n].append(time.perf_counter() - t0)
        torch.set_num_threads(threads)
        one, many = statistics.median(ts[1]), statistics.median(ts[threads])
        print(f"   {name:<10} 1 thread {one:.3f}  {threads} threads {many:.3f}  ratio {one / many:.2f}", flush=True)
    print(f"2. two trainings of {args.steps} steps: sequential on {threads} threads vs two lanes of 1 thread")
    for name in args.models.split(","):
        step = make_step(name)
        step()
        t0 = time.perf_counter()
        for _ in range(2 * args.steps):
            step()
        seq = time.perf_counter() - t0
        lanes = two_lanes(name, args.steps)
        print(f"   {name:<10} sequential {seq:.1f} s  lanes {lanes:.1f} s  sequential / lanes {seq / lanes:.2f}x", flush=True)
    print("3. Adam: median s/step, alternated")
    for name in args.models.split(","):
        kinds = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}
        steps = {k: make_step(name, adam=kw) for k, kw in kinds.items()}
        for f in steps.values():
            f()
        ts = {k: [] for k in kinds}
        for _ in range(args.repeats):
            for k, f in steps.items():
                t0 = time.perf_counter()
                f()
                ts[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in ts.items()}
        print(f"   {name:<10} " + "  ".join(f"{k} {v:.3f}" for k, v in med.items())
              + f"  loop / fused {med['loop'] / med['fused']:.2f}x", flush=True)


if __name__ == "__main__":
    main()
