"""A constant learning rate against warm-up + cosine decay, at the same budget, for ours and LSM.

Trains each model of ``--models`` with each schedule for ``--iterations`` (default: the profile's,
ours' budget and LSM's cap in notebook 03) on ``--env``'s training split, through the run store
(checkpoints are reused on a rerun), then scores every run on the val split (160 sequences: 4 walks
per val scene) and on the test split at every threshold of ``evaluation.THRESHOLD_GRID``. It
prints and writes ``lr_schedule.csv`` (to ``--out``): per run, its training seconds, the IoU after
view 1 and the last view at the fixed threshold (``train.iou_threshold``) and at the threshold
chosen on val (the best mean IoU after the last view), on val and on test.

Run: ``python tools/study_lr_schedule.py [--profile cpu] [--env single] [--out build/studies]``.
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

#: Each model's settings in notebook 03's committed run (LSM: the tuned positive weight).
SETTINGS = {"grnn": {}, "lsm": {"pos_weight": 5.0}}
SCHEDULES = {"constant": {}, "cosine": {"lr_schedule": "cosine", "lr_warmup": 50, "lr_final": 0.05}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--env", default="single")
    ap.add_argument("--models", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--out", default="build/studies")
    args = ap.parse_args(argv)
    prof = get_profile(args.profile)
    iterations = args.iterations or prof.train.iterations
    val, test = val_dataset(prof, args.env, walks_per_scene=4), test_dataset(prof, args.env)
    fixed = prof.train.iou_threshold
    rows = []
    for model in args.models:
        for sched, extra in SCHEDULES.items():
            t0 = time.perf_counter()
            net, hist = train_model(model, prof, args.env, iterations=iterations,
                                    overrides={"train": {**SETTINGS[model], **extra}})
            row = {"model": model, "schedule": sched, "iterations": iterations, "cpu": cpu_kind(),
                   "train_seconds": round(sum(hist["seconds"]), 1), "reused": bool(hist["meta"].get("reused")),
                   "wall_seconds": round(time.perf_counter() - t0, 1)}
            sv, st = threshold_sweep(net, val), threshold_sweep(net, test)
            chosen = best_threshold(sv)
            row["threshold"] = chosen
            k_fixed = list(sv["thresholds"]).index(fixed)
            k_best = list(sv["thresholds"]).index(chosen)
            for split, sw in (("val", sv), ("test", st)):
                for label, k in ((f"at_{fixed}", k_fixed), ("at_chosen", k_best)):
                    row[f"{split}_{label}_view1"] = round(float(sw["iou"][k, :, 0].mean()), 4)
                    row[f"{split}_{label}_last"] = round(float(sw["iou"][k, :, -1].mean()), 4)
            rows.append(row)
            print(row, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "lr_schedule.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out / 'lr_schedule.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
