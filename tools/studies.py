"""Side studies of notebook 03's training recipe (issue 30), each trained through the run store.

Two studies, each a list of runs ``(model, label, train overrides, model overrides, iterations)``:

- ``lr_schedule``: a constant learning rate against warm-up + cosine decay over the run, at the same
  budget (ours' 750 iterations, LSM's cap), for ours and for LSM;
- ``memory``: layer normalization in the ConvGRU (ours; LSM), and LSM's memory as the original LSM's
  (32 channels and layer norm), **at equal wall-clock time**: each variant trains as many iterations
  as the profile's model trains in its 750 iterations' time, from the step-time ratios that
  ``tests/benchmarks/bench_models.py --memories`` printed (fp32 on an AMD EPYC with AVX2 only: ours +
  layer norm 1.18x ours' step, LSM + layer norm 1.15x, LSM with 32 channels and layer norm 3.49x).
  Each run's recorded training seconds are in the CSV, so the equal-time premise is checked there.

Every run is scored on the val split (4 walks per val scene) and on the test split at every threshold
of ``evaluation.THRESHOLD_GRID``; the CSV (``<study>.csv`` in ``--out``) gives per run its training
seconds, the IoU after view 1 and after the last view at the fixed threshold (``train.iou_threshold``)
and at the threshold chosen on val (the best mean IoU after the last view), on val and on test.
Checkpoints are reused on a rerun, so a rerun only scores.

Run: ``python tools/studies.py {lr_schedule,memory} [--profile cpu] [--env single] [--out figures/studies]``.
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from garnet_lib.config import get_profile
from garnet_lib.evaluation import best_threshold, threshold_sweep
from garnet_lib.experiments import test_dataset, val_dataset
from garnet_lib.train import train_model
from garnet_lib.utils import cpu_kind

#: LSM's setting in notebook 03's committed run (the tuned positive weight).
LSM = {"pos_weight": 5.0}
COSINE = {"lr_schedule": "cosine", "lr_warmup": 50, "lr_final": 0.05}
BASE = 750  # ours' iterations on the cpu profile, and LSM's cap

#: ``{study: [(model, label, train overrides, model overrides, iterations)]}``.
STUDIES = {
    "lr_schedule": [("grnn", "constant", {}, {}, BASE), ("grnn", "cosine", COSINE, {}, BASE),
                    ("lsm", "constant", LSM, {}, BASE), ("lsm", "cosine", {**LSM, **COSINE}, {}, BASE)],
    "memory": [("grnn", "profile (16 ch, no norm)", {}, {}, BASE),
               ("grnn", "layer norm", {}, {"gru_norm": "layer"}, round(BASE / 1.18)),
               ("lsm", "profile (16 ch, no norm)", LSM, {}, BASE),
               ("lsm", "layer norm", LSM, {"gru_norm": "layer"}, round(BASE / 1.15)),
               ("lsm", "32 ch + layer norm (original LSM)", LSM, {"lsm_feature_channels": 32, "gru_norm": "layer"},
                round(BASE / 3.49))],
}


#: Runs whose recorded training seconds are not their cost, by ``(model, label)`` of :data:`STUDIES`:
#: ours' plain 750-iteration run was trained while another training shared the 2 cores (17 December,
#: AMD EPYC, AVX2), about 3x slower than alone; the cosine run, the same model and length trained
#: alone, is its cost.
NOTES = {("grnn", "constant"): "trained while another training shared the cores: its seconds overstate its cost "
                               "(the cosine run's are its cost)",
         ("grnn", "profile (16 ch, no norm)"): "trained while another training shared the cores: its seconds "
                                               "overstate its cost (see lr_schedule.csv's cosine run)"}


def score(net, val, test, fixed: float) -> dict:
    """IoU after view 1 and the last view, on val and test, at ``fixed`` and at val's best threshold."""
    sv, st = threshold_sweep(net, val), threshold_sweep(net, test)
    chosen = best_threshold(sv)
    ks = {f"at_{fixed}": list(sv["thresholds"]).index(fixed), "at_chosen": list(sv["thresholds"]).index(chosen)}
    row = {"threshold": chosen}
    for split, sw in (("val", sv), ("test", st)):
        for label, k in ks.items():
            row[f"{split}_{label}_view1"] = round(float(sw["iou"][k, :, 0].mean()), 4)
            row[f"{split}_{label}_last"] = round(float(sw["iou"][k, :, -1].mean()), 4)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", choices=list(STUDIES))
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--env", default="single")
    ap.add_argument("--only", nargs="*", default=None, help="labels of the runs to do (default all)")
    ap.add_argument("--out", default="figures/studies")
    args = ap.parse_args(argv)
    prof = get_profile(args.profile)
    val, test = val_dataset(prof, args.env), test_dataset(prof, args.env)
    scale = prof.train.iterations / BASE
    rows = []
    for model, label, train_over, model_over, iterations in STUDIES[args.study]:
        if args.only and label not in args.only:
            continue
        n = max(1, round(iterations * scale))
        t0 = time.perf_counter()
        net, hist = train_model(model, prof, args.env, iterations=n,
                                overrides={"train": dict(train_over), "model": dict(model_over)})
        row = {"model": model, "variant": label, "iterations": n, "cpu": cpu_kind(),
               "train_seconds": round(sum(hist["seconds"]), 1), "reused": bool(hist["meta"].get("reused")),
               "wall_seconds": round(time.perf_counter() - t0, 1), **score(net, val, test, prof.train.iou_threshold),
               "note": NOTES.get((model, label), "")}
        rows.append(row)
        print(row, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{args.study}.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
