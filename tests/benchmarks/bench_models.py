"""Benchmark one training iteration of every model: fp32 default layout vs bf16 autocast + channels_last_3d.

Run: ``python tests/benchmarks/bench_models.py [--profile cpu] [--batch 4] [--views 4] [--repeats 3]``.
Prints, asserts nothing; last, notebook 03's caps for the baselines
(:data:`garnet_lib.experiments.BASELINE_BUDGET`) as step time over ours'. One iteration = forward
+ occupancy loss + backward + Adam step, at ``B x T`` views of the profile's image size and grid
(default ``cpu``: 64x64 images, 32^3 grid).
Times are the median (and spread, half the interquartile range) of ``--repeats`` iterations after
one warm-up (:func:`garnet_lib.testing.time_call`); ratios are of medians measured side by side.

It also counts the conv3d / conv-transpose3d FLOPs of one iteration with forward hooks (forward
FLOPs x 3 for forward + backward) and compares the achieved rate with a "peak": a large 3x3x3
conv3d 32 -> 32 at 32^3, batch 4, in bf16 channels_last_3d (forward only). Only module calls are
counted: :meth:`ConvGRU3d.first_step`'s convolution (``F.conv3d`` with the weights' input slices)
is not, so for grnn at the cpu profile the count (113.8 GFLOP) leaves out that convolution's 10.9
GFLOP, a third of the 32.7 of the first view's two full convolutions it replaced (146.5 before).

``--compile-gru`` adds bf16 + CL with the ConvGRU's step compiled by ``torch.compile`` (measured
here: grnn 0.271 against 0.288 s/it, 3.41x instead of 3.21x of fp32); ``--gru-split`` adds the
split-input ConvGRU in fp32 and bf16 + CL (no consistent gain here; see ``ConvGRU3d``).

``--reference`` adds bf16 + CL with the straightforward formulation the fused one replaced
(:func:`use_reference`: ``ConvGRU3d(elementwise="autograd")``, and for GRNN the batch-major
unprojection followed by the fold copy), timed *alternately* with the default in the same process
(``--repeats`` pairs), so that the ratio ``reference / fused`` is measured side by side even on a
machine whose speed drifts. Not covered: the unprojection's sigmoid clamp (``_SIGMOID_SATURATED``).
"""
from __future__ import annotations

import argparse
import time
import types

import numpy as np
import torch
import torch.nn as nn

from garnet_lib.config import get_profile
from garnet_lib.experiments import baseline_budget
from garnet_lib.models import GRNN, MODEL_NAMES, ConvGRU3d, build_model, occupancy_loss, target_for
from garnet_lib.reports import host_speed_tflops
from garnet_lib.testing import Timing, synthetic_batch, time_call
from garnet_lib.unproject import unproject_sequence


def conv_flops(model: nn.Module, batch: dict) -> dict:
    """Forward FLOPs (2 x multiply-adds) of the 3D and 2D convolutions of one forward pass."""
    counts = {"conv3d": 0, "conv2d": 0}

    def hook(mod, inp, out):
        k = int(np.prod(mod.kernel_size))
        if isinstance(mod, (nn.Conv3d, nn.Conv2d)):
            f = 2 * out.numel() * (mod.in_channels // mod.groups) * k
        else:  # transposed: every input element scatters into C_out * k outputs
            f = 2 * inp[0].numel() * (mod.out_channels // mod.groups) * k
        counts["conv3d" if isinstance(mod, (nn.Conv3d, nn.ConvTranspose3d)) else "conv2d"] += f

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d, nn.Conv2d, nn.ConvTranspose2d))]
    with torch.no_grad():
        model(batch)
    for h in handles:
        h.remove()
    return counts


def train_step_fn(model, batch, optimized: bool, pos_weight: float = 2.0):
    """One training iteration (forward, occupancy loss, backward, Adam step) as a closure."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    target = target_for(model, batch)

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=optimized):
            out = model(batch)
        loss = occupancy_loss(out["occupancy_logits"], target, pos_weight)
        loss.backward()
        opt.step()

    return step


def time_train_step(model, batch, optimized: bool, repeats: int, pos_weight: float = 2.0) -> Timing:
    step = train_step_fn(model, batch, optimized, pos_weight)
    return time_call(step, repeats=repeats, warmup=1)  # warm-up: oneDNN primitive creation


def _reference_unproject(self, batch, depth, mask):
    """GRNN.unproject before ``folded=True``: batch-major ``(B, T, 7, S^3)`` contiguous, which
    :func:`garnet_lib.models.grnn.fold_time_major` then copies into time-major channels_last_3d."""
    with torch.autocast("cpu", enabled=False):
        noise = batch.get("angle_noise")
        return unproject_sequence(batch["rgb"].float(), depth.float(), mask.float(), batch["angles"].float(),
                                  self.sphere, self.grid, method=self.unproject_method,
                                  noise=None if noise is None else noise.float())


def use_reference(model):
    """Switch ``model`` to the straightforward formulation (same parameters, same values up to
    bf16 rounding): autograd through plain ops in every ConvGRU3d, GRNN's batch-major unprojection."""
    for g in model.modules():
        if isinstance(g, ConvGRU3d):
            g.elementwise = "autograd"
    if isinstance(model, GRNN):
        model.unproject = types.MethodType(_reference_unproject, model)
    return model


def time_alternately(fa, fb, repeats: int) -> tuple[Timing, Timing]:
    """Median and spread of ``fa`` and ``fb`` timed in alternation (a, b, a, b, ...) after one
    warm-up call of each: a drift in machine speed then affects both alike."""
    fa(), fb()
    ts = ([], [])
    for _ in range(repeats):
        for f, out in ((fa, ts[0]), (fb, ts[1])):
            t0 = time.perf_counter()
            f()
            out.append(time.perf_counter() - t0)

    def timing(v):
        q1, q3 = np.percentile(v, [25, 75])
        return Timing(float(np.median(v)), float((q3 - q1) / 2), float(min(v)), len(v))

    return timing(ts[0]), timing(ts[1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", default=",".join(MODEL_NAMES))
    ap.add_argument("--compile-gru", action="store_true",
                    help="also time bf16 + CL with the ConvGRU's step compiled by torch.compile (inductor "
                         "fuses its element-wise work); needs a C++ compiler, compile time not counted")
    ap.add_argument("--gru-split", action="store_true",
                    help="also time bf16 + CL with the split-input ConvGRU (ConvGRU3d.split_input: the "
                         "views' input convolutions batched, per view only the state's)")
    ap.add_argument("--reference", action="store_true",
                    help="also time bf16 + CL with the reference formulation (use_reference), alternating "
                         "with the default in the same process, and print reference / default")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    profile = get_profile(args.profile)
    batch = synthetic_batch(profile, args.batch, args.views)
    peak = host_speed_tflops(max(args.repeats, 1)) * 1e12  # the run-cost records' host speed gauge
    print(f"profile {profile.name}: B={args.batch} T={args.views} images {profile.data.image_size}^2 "
          f"grid {profile.data.grid_size}^3, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"peak: 3x3x3 conv3d 32->32 at 32^3 B=4 bf16 channels_last_3d forward: {peak / 1e12:.2f} TFLOP/s")
    print("s/it: median +- spread (half the interquartile range); speedups and rates from the medians")
    w = 16  # "0.271 +- 0.003" columns
    header = (f"{'model':<20}{'fp32 s/it':>{w}}{'bf16+CL s/it':>{w}}{'speedup':>9}{'conv3d GFLOP/it':>17}"
              f"{'conv3d TFLOP/s (bf16)':>23}{'% peak':>8}"
              + (f"{'+compiled GRU s/it':>{w + 4}}{'speedup':>9}" if args.compile_gru else "")
              + (f"{'split GRU fp32':>{w}}{'split GRU bf16+CL':>{w + 3}}{'fp32/split':>11}{'split fp32/bf16':>16}"
                 if args.gru_split else "")
              + (f"{'reference bf16+CL':>{w + 2}}{'fused (alt.)':>{w}}{'ref/fused':>10}{'fp32/fused':>11}"
                 if args.reference else ""))
    print(header)

    def sit(t: Timing | None, width: int = w) -> str:  # seconds per iteration, median +- spread
        return ("n/a" if t is None else f"{t.median:.3f} +- {t.spread:.3f}").rjust(width)

    def ratio(a: Timing | None, b: Timing | None, width: int) -> str:
        return ("n/a" if a is None or b is None else f"{a.median / b.median:.2f}x").rjust(width)

    bf16 = {}  # model -> bf16 + CL median s/it
    for name in args.models.split(","):
        torch.manual_seed(0)
        model = build_model(name, profile)
        flops = conv_flops(model, batch)
        t32 = time_train_step(model, batch, optimized=False, repeats=args.repeats)
        torch.manual_seed(0)
        model = build_model(name, profile).to(memory_format=torch.channels_last_3d)
        t16 = time_train_step(model, batch, optimized=True, repeats=args.repeats)
        f3 = 3 * flops["conv3d"]  # forward + backward (input and weight gradients)
        rate = f3 / t16.median
        extra = ""
        if args.compile_gru:
            grus = [m for m in model.modules() if isinstance(m, ConvGRU3d)]
            for g in grus:
                g.step = torch.compile(g.step, dynamic=False)
            tc = time_train_step(model, batch, optimized=True, repeats=args.repeats) if grus else None
            extra = f"{sit(tc, w + 4)}{ratio(t32, tc, 9)}"
        if args.gru_split:
            times = []
            for optimized in (False, True):
                torch.manual_seed(0)
                m2 = build_model(name, profile)
                if optimized:
                    m2 = m2.to(memory_format=torch.channels_last_3d)
                grus = [g for g in m2.modules() if isinstance(g, ConvGRU3d)]
                for g in grus:
                    g.split_input = True
                times.append(time_train_step(m2, batch, optimized=optimized, repeats=args.repeats)
                             if grus else None)
            s32, s16 = times
            extra += f"{sit(s32)}{sit(s16, w + 3)}{ratio(t32, s16, 11)}{ratio(s32, s16, 16)}"
        if args.reference:
            torch.manual_seed(0)
            ref = use_reference(build_model(name, profile).to(memory_format=torch.channels_last_3d))
            torch.manual_seed(0)
            new = build_model(name, profile).to(memory_format=torch.channels_last_3d)  # not --compile-gru's
            tr, tf = time_alternately(train_step_fn(ref, batch, True), train_step_fn(new, batch, True), args.repeats)
            extra += f"{sit(tr, w + 2)}{sit(tf)}{ratio(tr, tf, 10)}{ratio(t32, tf, 11)}"
            del ref, new
        print(f"{name:<20}{sit(t32)}{sit(t16)}{ratio(t32, t16, 9)}{f3 / 1e9:>17.1f}{rate / 1e12:>23.3f}"
              f"{100 * rate / peak:>7.1f}%" + extra, flush=True)
        bf16[name] = t16.median
        del model
    if "grnn" in bf16:  # notebook 03's caps (experiments.BASELINE_BUDGET) in wall-clock, over ours' fixed count
        caps, _ = baseline_budget(profile.train.iterations)
        ours = profile.train.iterations * bf16["grnn"]
        print(f"baselines' caps for ours' {profile.train.iterations} iterations, as bf16 + CL step time over ours' "
              "(the model step alone: notebook 03's training table adds data loading, a larger share of the "
              "1D-LSTM's iteration): "
              + ", ".join(f"{n} {caps[n]} it {caps[n] * bf16[n] / ours:.2f}x" for n in caps if n in bf16))


if __name__ == "__main__":
    main()
