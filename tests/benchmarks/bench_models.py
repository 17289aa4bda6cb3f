"""Benchmark one training iteration of every model under each speed lever, side by side.

Run: ``python tests/benchmarks/bench_models.py [--profile cpu] [--batch 4] [--views 4] [--repeats 3]``.
Prints, asserts nothing. One iteration = forward + occupancy loss + backward + Adam step, at
``B x T`` views of the profile's image size and grid (default ``cpu``: 64x64 images, 32^3 grid),
on a synthetic batch (no data loading). Times are the median (and spread, half the interquartile
range) of ``--repeats`` iterations after one warm-up, the levers of a model timed round-robin
(:func:`time_interleaved`) so that the host's drift affects them alike; ratios are of medians.

The levers, one row each (model by model):

- ``fp32``: the default memory layout, float32;
- ``fp32 + CL``: ``channels_last_3d`` (the training default where bf16 is not native);
- ``fp32 + CL, 1 thread``: what the second core adds (``--threads`` is the default);
- ``fp32 + CL, no oneDNN``: ATen's own convolution kernels instead of oneDNN's
  (``torch.backends.mkldnn.flags(enabled=False)``); these two for the first model only unless
  ``--all-levers``;
- ``fp32 + CL, compiled GRU``: the ConvGRU's element-wise step compiled by ``torch.compile``
  (inductor; needs a C++ compiler; compile time not counted; models with a ConvGRU only);
- ``bf16 + CL``: bf16 autocast (the training default where bf16 is native: AMX / AVX512-BF16,
  :func:`garnet_lib.utils.bf16_supported`). Where bf16 is emulated (AVX2 only) it is many times
  slower than fp32 (minutes per model), so it is skipped unless ``--bf16`` asks for it.

``x default`` is each row's time over the training default's (``fp32 + CL`` or ``bf16 + CL``, as
the workbook chooses on this CPU): below 1 is faster. Each row also gives the conv3d rate (FLOPs of
the 3D convolutions of forward and backward, counted exactly by ``torch.utils.flop_counter`` over
one iteration, over the median time) and its share of the CPU's nominal fp32 peak
(:func:`nominal_fp32_peak`: cores x FLOP per cycle of two FMA pipes of the widest vector x the clock
that ``/proc/cpuinfo`` reports). The ``gauge`` line is the host speed gauge of the run records
(:func:`garnet_lib.runcost.host_speed_tflops`: one conv3d in the workbook's precision).

``--gru-split`` adds the split-input ConvGRU, ``--reference`` the straightforward formulation the
fused ConvGRU and folded unprojection replaced (:func:`use_reference`), timed alternately with the
default in the same process so that ``reference / fused`` is measured side by side even on a
machine whose speed drifts; both in the training default's precision.

``--memories`` times, for each model of ``--models`` that has a ConvGRU memory, the memory variants
of :data:`MEMORY_VARIANTS` side by side (round-robin, in the training default), each over the
profile's own: the cost side of the question "layer norm and 32 channels, as the original LSM?".

Last, notebook 03's caps for the baselines (:data:`garnet_lib.experiments.BASELINE_BUDGET`) as step
time over ours' in the training default (the model step alone: notebook 03's training table adds data
loading, a larger share of the 1D-LSTM's iteration).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import time
import types
import warnings

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from garnet_lib.config import get_profile
from garnet_lib.experiments import baseline_budget
from garnet_lib.models import GRNN, MODEL_NAMES, ConvGRU3d, build_model, occupancy_loss, target_for
from garnet_lib.runcost import host_speed_tflops
from garnet_lib.testing import Timing, synthetic_batch, time_call
from garnet_lib.unproject import unproject_sequence
from garnet_lib.utils import bf16_supported, cpu_kind

#: ``--memories``: model-config overrides of each memory variant, by model; ``{}`` is the profile's.
#: LSM's ``lsm_feature_channels`` sets both its unprojected 2D features and its ConvGRU (the original
#: LSM: 32 filters and layer norm); ours' ConvGRU width is ``gru_channels``.
MEMORY_VARIANTS = {
    "grnn": [{}, {"gru_norm": "layer"}],
    "lsm": [{}, {"gru_norm": "layer"}, {"lsm_feature_channels": 32}, {"lsm_feature_channels": 32, "gru_norm": "layer"}],
    "lsm_depth": [{}, {"lsm_feature_channels": 32, "gru_norm": "layer"}],
}


def variant_label(over: dict) -> str:
    """A memory variant's row label: its overrides, or ``profile`` for none."""
    return ", ".join(f"{k}={v}" for k, v in over.items()) or "profile"


def nominal_fp32_peak(cpuinfo: str = "/proc/cpuinfo") -> tuple[float, str]:
    """``(FLOP/s, how)``: cores this process may use x FLOP per cycle (2 FMA pipes x 2 FLOP x the
    fp32 lanes of the widest vector: 16 with AVX-512, 8 with AVX2) x the clock of ``cpuinfo``'s
    ``cpu MHz`` (on a virtual machine, the host's nominal clock). A nominal figure: turbo, AVX-512
    down-clocking and CPUs that split a 512-bit FMA in two (AMD Zen 4) move the real one."""
    with open(cpuinfo) as f:
        text = f.read()
    flags = set(next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), []))
    mhz = next((float(ln.split(":", 1)[1]) for ln in text.splitlines() if ln.startswith("cpu MHz")), float("nan"))
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags and "fma" in flags else 4
    cores = len(os.sched_getaffinity(0))
    return cores * 2 * 2 * lanes * mhz * 1e6, f"{cores} cores x {4 * lanes} FLOP/cycle x {mhz / 1000:.2f} GHz"


def train_step_fn(model, batch, bf16: bool, pos_weight: float = 2.0):
    """One training iteration (forward, occupancy loss, backward, Adam step) as a closure."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    target = target_for(model, batch)

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(batch)
        loss = occupancy_loss(out["occupancy_logits"], target, pos_weight)
        loss.backward()
        opt.step()

    return step


class Conv3dFlops(TorchDispatchMode):
    """Counts the FLOPs (2 x multiply-adds) of every 3D convolution run inside it, forward and
    backward, with ``torch.utils.flop_counter``'s formulas (functional calls included, e.g.
    :meth:`ConvGRU3d.first_step`'s ``F.conv3d``); 2D convolutions (image encoders) are left out."""

    OPS = (torch.ops.aten.convolution, torch.ops.aten.convolution_backward)

    def __init__(self):
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func._overloadpacket in self.OPS and args[1].dim() == 5:  # the input (forward) or input (backward)
            self.flops += int(flop_registry[func._overloadpacket](*args, **kwargs, out_val=out))
        return out


def conv3d_flops(model, batch) -> int:
    """The 3D convolutions' FLOPs of one fp32 training iteration of ``model`` on ``batch``."""
    counter = Conv3dFlops()
    with counter:
        train_step_fn(model, batch, bf16=False)()
    return counter.flops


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
    rounding): autograd through plain ops in every ConvGRU3d, GRNN's batch-major unprojection."""
    for g in model.modules():
        if isinstance(g, ConvGRU3d):
            g.elementwise = "autograd"
    if isinstance(model, GRNN):
        model.unproject = types.MethodType(_reference_unproject, model)
    return model


def time_alternately(fa, fb, repeats: int) -> tuple[Timing, Timing]:
    """:func:`time_interleaved` of two closures: ``fa`` and ``fb`` timed in alternation."""
    t = time_interleaved({"a": fa, "b": fb}, repeats)
    return t["a"], t["b"]


@contextlib.contextmanager
def threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def levers(name: str, args, native_bf16: bool, first: bool) -> list[tuple[str, dict]]:
    """The rows to time for model ``name``: ``(label, how)`` with ``how`` the keys of
    :func:`lever_step`. The thread and oneDNN levers only for the ``first`` model (their answer is
    the same for every model, and ATen's own convolutions take many seconds), unless ``--all-levers``."""
    rows = [("fp32", {}), ("fp32 + CL", {"cl": True})]
    if first or args.all_levers:
        rows += [("fp32 + CL, 1 thread", {"cl": True, "threads": 1}),
                 ("fp32 + CL, no oneDNN", {"cl": True, "mkldnn": False})]
    has_gru = any(isinstance(m, ConvGRU3d) for m in build_model(name, get_profile("smoke")).modules())
    if has_gru and not args.no_compile:
        rows.append(("fp32 + CL, compiled GRU", {"cl": True, "compile": True}))
    if native_bf16 or args.bf16:
        rows.append(("bf16 + CL", {"cl": True, "bf16": True}))
    return rows


def lever_step(name, profile, batch, cl=False, bf16=False, threads_=None, mkldnn=True, compile=False):
    """A closure running one training iteration of ``name`` under one lever (see :func:`levers`)."""
    torch.manual_seed(0)
    model = build_model(name, profile)
    if cl:
        model = model.to(memory_format=torch.channels_last_3d)
    if compile:
        for g in model.modules():
            if isinstance(g, ConvGRU3d):
                g.step = torch.compile(g.step, dynamic=False)
    step = train_step_fn(model, batch, bf16)

    def run():
        with torch.backends.mkldnn.flags(enabled=mkldnn), threads(threads_ or torch.get_num_threads()):
            step()

    return run


def time_interleaved(fns: dict, repeats: int) -> dict:
    """Median and spread of each closure of ``fns``, timed round-robin (a, b, c, a, b, c, ...) after
    one warm-up call of each (oneDNN primitive creation, compilation): a drift of the machine's
    speed, common on a shared host, then affects every lever alike."""
    for f in fns.values():
        f()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)

    def timing(v):
        q1, q3 = np.percentile(v, [25, 75])
        return Timing(float(np.median(v)), float((q3 - q1) / 2), float(min(v)), len(v))

    return {k: timing(v) for k, v in ts.items()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", default="grnn,lsm,lstm", help=f"comma-separated, or all ({','.join(MODEL_NAMES)})")
    ap.add_argument("--all-levers", action="store_true", help="the thread and oneDNN levers for every model, not the first only")
    ap.add_argument("--bf16", action="store_true",
                    help="also time bf16 + CL where bf16 is emulated (minutes per model on AVX2)")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile lever")
    ap.add_argument("--gru-split", action="store_true",
                    help="also time the split-input ConvGRU (ConvGRU3d.split_input) in the training default")
    ap.add_argument("--memories", action="store_true",
                    help="also time the memory variants of MEMORY_VARIANTS (layer norm, 32 channels) side by side")
    ap.add_argument("--reference", action="store_true",
                    help="also time the reference formulation (use_reference), alternating with the default")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="TF32 acceleration on top of oneDNN")  # mkldnn.flags() on CPU
    torch.set_num_threads(args.threads)
    profile = get_profile(args.profile)
    batch = synthetic_batch(profile, args.batch, args.views)
    native = bf16_supported("cpu")
    default_label = "bf16 + CL" if native else "fp32 + CL"
    if args.no_compile is False and shutil.which(os.environ.get("CXX", "c++")) is None:
        args.no_compile = True
        print("no C++ compiler: the torch.compile lever is skipped")
    peak, how = nominal_fp32_peak()
    print(f"profile {profile.name}: B={args.batch} T={args.views} images {profile.data.image_size}^2 "
          f"grid {profile.data.grid_size}^3, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"CPU {cpu_kind()}")
    print(f"nominal fp32 peak: {peak / 1e9:.0f} GFLOP/s ({how}); gauge (one conv3d 32->32 at 32^3, B=4, "
          f"{'bf16' if native else 'fp32'}): {host_speed_tflops(max(args.repeats, 1)) * 1e3:.0f} GFLOP/s")
    print(f"training default here: {default_label}"
          + ("" if native or args.bf16 else " (bf16 is emulated on this CPU: its rows are skipped, --bf16 forces them)"))
    print("s/it: median +- spread (half the interquartile range); ratios and rates from the medians")
    print(f"{'model':<19}{'lever':<26}{'s/it':>16}{'x fp32':>8}{'x default':>11}{'conv3d GFLOP/it':>17}"
          f"{'conv3d GFLOP/s':>16}{'% fp32 peak':>13}")
    default_s = {}
    models = MODEL_NAMES if args.models == "all" else args.models.split(",")
    for name in models:
        flops = conv3d_flops(build_model(name, profile), batch)
        fns = {}
        for label, how_ in levers(name, args, native, first=name == models[0]):
            kw = dict(how_)
            kw["threads_"] = kw.pop("threads", None)
            fns[label] = lever_step(name, profile, batch, **kw)
        try:
            times = time_interleaved(fns, args.repeats)
        except Exception as e:  # a lever this machine cannot run (inductor without a working compiler)
            print(f"{name:<19}{'(compiled GRU failed)':<26}{type(e).__name__}: {str(e).splitlines()[0][:80]}")
            fns.pop("fp32 + CL, compiled GRU", None)
            times = time_interleaved(fns, args.repeats)
        del fns
        base, dflt = times.get("fp32"), times.get(default_label)
        for label, t in times.items():
            rate = flops / t.median
            print(f"{name:<19}{label:<26}{f'{t.median:.3f} +- {t.spread:.3f}':>16}"
                  f"{(f'{t.median / base.median:.2f}' if base else 'n/a'):>8}"
                  f"{(f'{t.median / dflt.median:.2f}' if dflt else 'n/a'):>11}"
                  f"{flops / 1e9:>17.1f}{rate / 1e9:>16.1f}{100 * rate / peak:>12.0f}%", flush=True)
        if dflt is not None:
            default_s[name] = dflt.median
        if args.gru_split:
            torch.manual_seed(0)
            m2 = build_model(name, profile).to(memory_format=torch.channels_last_3d)
            grus = [g for g in m2.modules() if isinstance(g, ConvGRU3d)]
            for g in grus:
                g.split_input = True
            if grus:
                t = time_call(train_step_fn(m2, batch, native), repeats=args.repeats, warmup=1)
                print(f"{name:<19}{'split-input GRU':<26}{f'{t.median:.3f} +- {t.spread:.3f}':>16}{'':>8}"
                      f"{(f'{t.median / dflt.median:.2f}' if dflt else 'n/a'):>11}", flush=True)
        if args.reference:
            torch.manual_seed(0)
            ref = use_reference(build_model(name, profile).to(memory_format=torch.channels_last_3d))
            torch.manual_seed(0)
            new = build_model(name, profile).to(memory_format=torch.channels_last_3d)
            tr, tf = time_alternately(train_step_fn(ref, batch, native), train_step_fn(new, batch, native),
                                      args.repeats)
            print(f"{name:<19}{'reference (alternated)':<26}{f'{tr.median:.3f} +- {tr.spread:.3f}':>16}"
                  f"  fused (alternated) {tf.median:.3f} +- {tf.spread:.3f}, reference / fused "
                  f"{tr.median / tf.median:.2f}", flush=True)
        if args.memories and name in MEMORY_VARIANTS:
            fns = {}
            for over in MEMORY_VARIANTS[name]:
                torch.manual_seed(0)
                m = build_model(name, profile.with_overrides(model=over)).to(memory_format=torch.channels_last_3d)
                fns[variant_label(over)] = train_step_fn(m, batch, native)
            times = time_interleaved(fns, args.repeats)
            own = times["profile"].median
            for label, t in times.items():
                print(f"{name:<19}{'memory: ' + label:<60}{f'{t.median:.3f} +- {t.spread:.3f}':>16}"
                      f"  x profile's {t.median / own:.2f}", flush=True)
            del fns
    if "grnn" in default_s:  # notebook 03's caps (experiments.BASELINE_BUDGET) in wall-clock, over ours' fixed count
        caps, _ = baseline_budget(profile.train.iterations)
        ours = profile.train.iterations * default_s["grnn"]
        print(f"baselines' caps for ours' {profile.train.iterations} iterations, as {default_label} step time over "
              "ours' (the model step alone: notebook 03's training table adds data loading, a larger share "
              "of the 1D-LSTM's iteration): "
              + ", ".join(f"{n} {caps[n]} it {caps[n] * default_s[n] / ours:.2f}x" for n in caps if n in default_s))


if __name__ == "__main__":
    main()
