from nbbuild import build

cells = [
("md", """
# 03 · Recurrent 3D reconstruction: the geometry-aware GRU, learned depth and the baselines

This notebook reproduces **Table 1** of the paper: 3D voxel-occupancy IoU after 1, 2, 3 and 4
randomly selected *nearby* views (random adjacent moves on the 3 × 18 view sphere), for single
objects (chair, car, airplane; one model for all three) and for two-object scenes (helmet, mug,
bowl, camera).

Models (all in `garnet_lib/models`, all trained by the same loop, `garnet_lib.train.train_model`):

| row | model | what it sees | where it unprojects |
|---|---|---|---|
| ours + gt depth | `grnn` | RGB, depth, mask + *relative* egomotion | early: 7-channel unprojection, warped to the first view (fused warp) → 3D ConvGRU → 3D U-Net |
| ours + learnt depth | `grnn_learnt_depth` | RGB only; a 2D U-Net predicts inverse depth and mask | same, trained end to end with the depth loss |
| 1D-LSTM | `lstm` | RGB, depth, (elevation, azimuth relative to view 1) | none: a 2D encoder → vector → LSTM → 3D deconvolutions |
| LSM | `lsm` | RGB + *absolute* poses | late: learned 2D features projected into a world-fixed grid → 3D GRU → 3D U-Net |
| LSM + depth | `lsm_depth` | RGB, depth, mask + absolute poses | same, features from RGB-D |
| space carving | learning-free | depth, mask | carves free space along each ray; knows the table (see below) |

IoU uses **one fixed threshold, p ≥ 0.4** (as 3D-R2N2), on every model, against ground truth in the
model's own output frame (the first view's frame; LSM's world-aligned grid). All models see the
*same* test sequences. What differs from the paper: the scale (32³ and 64×64 on the `cpu` profile,
narrower layers, minutes of CPU training instead of ~10k GPU iterations) and the objects
(procedural categories instead of ShapeNet, see notebook 01). The paper's numbers stand beside
ours for orientation, not as a like-for-like comparison.
"""),
("code", """
import os, time, platform
import numpy as np, torch
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
import garnet_lib
from garnet_lib.config import get_profile, ENVIRONMENTS
from garnet_lib import experiments, metrics, viz
from garnet_lib.carving import SpaceCarving
from garnet_lib.train import plot_history
from garnet_lib.utils import seed_everything, bf16_supported, figures_dir
print("python", platform.python_version(), "| torch", torch.__version__, "| threads", torch.get_num_threads(),
      "| bf16 autocast:", bf16_supported("cpu"), "| cuda:", torch.cuda.is_available())
"""),
("params", """
PROFILE = os.environ.get("GARNET_PROFILE", "cpu")  # smoke | cpu | paper
SEED = 0
MODELS = ["grnn", "lstm", "lsm", "lsm_depth"]        # trained on both environments
MULTI_ONLY = ["grnn_learnt_depth"]                   # the paper reports learnt depth on two-object scenes
_it = get_profile(PROFILE).train.iterations
# None: the profile's train.iterations for every model. The 1D-LSTM's step is about 4x cheaper than
# the others' (tests/benchmarks/bench_models.py), so it gets 4x the iterations: equal wall-clock budgets.
ITERATIONS = {"lstm": 4 * _it}
# depthnet iterations on its own before ours + learnt depth is fine-tuned: its step (2D, 64x64) is
# about 7x cheaper than a 3D model's, so 5x the iterations cost less than one 3D model's training
PRETRAIN_DEPTH = 5 * _it
TUNE = True             # search the baselines' settings on held-out training scenes first
TUNE_ENV = "multi"      # the environment tuned on; the chosen settings apply to both
TUNING_ITERATIONS = {"lstm": max(2, 2 * _it // 3), "lsm": max(1, _it // 4), "lsm_depth": max(1, _it // 4)}
EVAL_WALKS = 2          # random test sequences per test scene
RETRAIN = False         # True: ignore cached checkpoints
"""),
("code", """
profile = get_profile(PROFILE)
seed_everything(SEED)
THRESHOLD = profile.train.iou_threshold
print(f"{profile.name}: grid {profile.data.grid_size}^3, images {profile.data.image_size}^2, T = {profile.data.seq_len} views, "
      f"batch {profile.train.batch_size}, {profile.train.iterations} iterations (overrides: {ITERATIONS}), lr {profile.train.lr}, "
      f"amp {profile.train.amp}, IoU threshold p >= {THRESHOLD}")
"""),
("md", """
## A fair tuning of the baselines
Occupied voxels are a few percent of the grid, and a model that pools a whole view into one vector
(the 1D-LSTM) can settle on predicting empty space everywhere (the table below shows what the
profile's default positive weight of 2 gives it on two-object scenes). So before the main runs, each baseline
gets a small search, `garnet_lib.experiments.tune`: the occupancy loss's positive weight for all
three, and the learning rate too for the 1D-LSTM. Each setting trains on 80% of the training scenes of
`TUNE_ENV` for a shortened budget (`TUNING_ITERATIONS`) and is scored by its mean IoU over views
1-4 on the other 20%: the test split is never looked at. The winners train the baselines in both
environments. Our model keeps the profile's defaults (it is not tuned).
"""),
("code", """
t0 = time.perf_counter()
if TUNE:
    tuning = experiments.tune(profile, TUNE_ENV, iterations=TUNING_ITERATIONS, seed=SEED)
    TRAIN_OVERRIDES = tuning["best"]
    lines = ["| model | setting | iterations | IoU view 1 / 2 / 3 / 4 | mean | chosen |", "|---|---|---|---|---|---|"]
    for r in tuning["rows"]:
        chosen = "**yes**" if r["setting"] == tuning["best"][r["model"]] else ""
        setting = ", ".join(f"{k} {v:g}" for k, v in r["setting"].items())
        lines.append(f"| {metrics.METHOD_LABELS.get(r['model'], r['model'])} | {setting} | {r['iterations']} | "
                     + " / ".join(f"{x:.2f}" for x in r["iou"]) + f" | {r['auc']:.3f} | {chosen} |")
    md = (f"Tuning on `{TUNE_ENV}`: {tuning['n_fit']} fitting scenes, {tuning['n_val']} held-out scenes\\n\\n"
          + "\\n".join(lines))
    (figures_dir() / "03_tuning.md").write_text(md + "\\n")
    display(Markdown(md))
else:
    TRAIN_OVERRIDES = {}
print("settings used:", TRAIN_OVERRIDES)
if TUNE:
    print(f"tuning: training time {sum(r['train_seconds'] for r in tuning['rows']):.0f} s as recorded in its checkpoints; "
          f"this cell {time.perf_counter() - t0:.0f} s")
"""),
("md", """
## Train and evaluate
Each model is trained on random adjacent-view sequences of the training split, with the occupancy
cross-entropy at every view. Checkpoints are cached by config hash (a rerun reuses them; an
interrupted run resumes). *Ours + learnt depth* is trained in two stages, which the paper does not
spell out: the depthnet first learns inverse depth and mask on its own (`PRETRAIN_DEPTH`
iterations, the paper's L2 + cross-entropy loss), then the whole model starts from that depthnet and
from the trained *ours + gt depth* and is fine-tuned end to end, depth loss included. Trained from
scratch end to end on this budget instead, the 3D network spends its iterations on depth maps that
are still noise (pass `PRETRAIN_DEPTH = 0` to see it).

Space carving needs no training: a view frees the voxels in front of the observed surface along each
of its rays; a voxel behind the table top is free too (the objects stand on the table, a prior every
learned model also picks up); voxels no view has seen stay occupied.
"""),
("code", """
runs = {}
for env in ENVIRONMENTS:
    names = MODELS + (MULTI_ONLY if env == "multi" else [])
    carving = SpaceCarving(profile.data, carve_behind_table=True)
    t0 = time.perf_counter()
    runs[env] = experiments.run_reconstruction(profile, env, names, seed=SEED, iterations=ITERATIONS, retrain=RETRAIN,
                                               eval_walks=EVAL_WALKS, extra_methods={"carving": carving},
                                               train_overrides=TRAIN_OVERRIDES, pretrain_depth=PRETRAIN_DEPTH)
    # training time as recorded step by step in each checkpoint's history (also when it was reused)
    secs = {k: sum(h["seconds"]) for k, h in runs[env]["histories"].items()}
    print(f"{env}: {len(runs[env]['test'])} test sequences; training time (s): "
          + ", ".join(f"{k} {v:.0f}" for k, v in secs.items()) + f"; this cell {time.perf_counter() - t0:.0f} s")
"""),
("code", """
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
for ax, env in zip(axes, ENVIRONMENTS):
    for name, hist in runs[env]["histories"].items():
        plot_history(hist, ax=ax, label=name)
    ax.set_title(f"training loss, {env}")
viz.save(fig, "03_loss_curves.png");
"""),
("md", """
## Table 1
Mean IoU over the test sequences after each view, ours beside the paper's. `auc` is the mean over
the four views (the area under the IoU-per-view curve), a summary the peers do not report.
"""),
("code", """
results = {env: runs[env]["results"] for env in ENVIRONMENTS}
rows = metrics.table1_rows(results, out_dir=figures_dir(), name="table1")
display(Markdown((figures_dir() / "table1.md").read_text()))
"""),
("code", """
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
for ax, env in zip(axes, ENVIRONMENTS):
    viz.iou_curves({metrics.METHOD_LABELS.get(k, k): metrics.mean_per_view(r) for k, r in results[env].items()},
                   title=f"{env}: IoU after t views (p >= {THRESHOLD})", ax=ax)
viz.save(fig, "03_iou_per_view.png");
for env in ENVIRONMENTS:
    r = results[env]
    gain = {k: metrics.mean_per_view(v)[-1] - metrics.mean_per_view(v)[0] for k, v in r.items()}
    best = max(r, key=lambda k: metrics.mean_per_view(r[k])[-1])
    print(f"{env}: best after 4 views: {best} ({metrics.mean_per_view(r[best])[-1]:.3f}); gain from view 1 to 4: "
          + ", ".join(f"{k} {g:+.3f}" for k, g in gain.items()))
"""),
("md", "### Per category"),
("code", """
for env in ENVIRONMENTS:
    per = {k: metrics.per_category(v) for k, v in results[env].items()}
    cats = sorted({c for p in per.values() for c in p})
    lines = ["| method | " + " | ".join(cats) + " |", "|---" * (len(cats) + 1) + "|"]
    for k, p in per.items():
        lines.append(f"| {metrics.METHOD_LABELS.get(k, k)} | " + " | ".join(
            " / ".join(f"{x:.2f}" for x in p[c]) if c in p else "-" for c in cats) + " |")
    md = f"**{env}** (IoU after views 1 / 2 / 3 / 4)\\n\\n" + "\\n".join(lines)
    (figures_dir() / f"table1_per_category_{env}.md").write_text(md + "\\n")
    display(Markdown(md))
"""),
("md", """
### How good is the learnt depth?
*Ours + learnt depth* can only be as good as the depth and masks it unprojects. Below, the depthnet
on the two-object test views, after its pretraining alone and after the end-to-end fine-tuning:
the mean absolute z-depth error on the true foreground (world units; the grid is 1 unit wide, a
voxel 1/S), and the IoU of its mask with the true mask.
"""),
("code", """
models_multi = runs["multi"]["models"]
if "grnn_learnt_depth" in models_multi:
    test = runs["multi"]["test"]
    quality = {}
    if "depthnet" in models_multi:
        quality["pretrained alone"] = metrics.depth_quality(models_multi["depthnet"].depthnet, test)
    quality["after end-to-end fine-tuning"] = metrics.depth_quality(models_multi["grnn_learnt_depth"].depthnet, test)
    lines = ["| depthnet | depth error (world units) | relative depth error | mask IoU | views |", "|---|---|---|---|---|"]
    for k, q in quality.items():
        lines.append(f"| {k} | {q['depth_abs_error']:.3f} | {q['depth_rel_error']:.3f} | {q['mask_iou']:.3f} | {q['n_views']} |")
    display(Markdown("\\n".join(lines)))
    batch = experiments.example_batch(test, [0, len(test) // 2])
    with torch.no_grad():
        rgb = batch["rgb"][:, 0]
        pred = models_multi["grnn_learnt_depth"].depthnet(rgb.float())
    fig, axes = plt.subplots(2, 5, figsize=(10, 4.2))
    for r in range(2):
        gt_d = batch["depth"][r, 0, 0].numpy()
        fg = batch["mask"][r, 0, 0].numpy() > 0.5
        pd = (1.0 / pred["inv_depth"][r, 0]).numpy()
        pm = torch.sigmoid(pred["mask_logits"][r, 0]).numpy()
        lo, hi = gt_d[fg].min(), gt_d[fg].max()
        panels = [(rgb[r].permute(1, 2, 0).numpy(), None, "RGB"), (np.where(fg, gt_d, np.nan), "viridis", "true depth"),
                  (np.where(pm >= 0.5, pd, np.nan), "viridis", "learnt depth"), (pm, "gray", "learnt mask"),
                  (np.where(fg, np.abs(pd - gt_d), np.nan), "magma", "|depth error|")]
        for ax, (img, cmap, title) in zip(axes[r], panels):
            kw = {"vmin": lo, "vmax": hi} if title in ("true depth", "learnt depth") else {}
            im = ax.imshow(img, cmap=cmap, **kw)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        fig.colorbar(im, ax=axes[r, -1], fraction=0.046)
    viz.save(fig, "03_learnt_depth.png", dpi=90)
else:
    print("ours + learnt depth was not trained in this run")
"""),
("md", """
## Reconstructions
The paper's reconstruction figure: input views, then the 1D-LSTM, LSM + depth and ours after each
view, and the ground truth (LSM's world-grid prediction is resampled into the first view's frame
for display).
"""),
("code", """
show = {"1D-LSTM": "lstm", "LSM+depth": "lsm_depth", "ours": "grnn"}
for env in ENVIRONMENTS:
    test = runs[env]["test"]
    items = [0, len(test) // 2]
    batch = experiments.example_batch(test, items)
    preds = {label: experiments.reference_frame_probs(runs[env]["models"][name], batch, profile.data.grid_extent)
             for label, name in show.items() if name in runs[env]["models"]}
    fig = viz.reconstruction_figure(batch, preds, items=[0, 1], threshold=THRESHOLD)
    viz.save(fig, f"03_reconstructions_{env}.png", dpi=80)
"""),
("md", """
Reconstructions export as meshes (marching cubes at the IoU threshold, PLY, in the first view's
frame) for any viewer:
"""),
("code", """
example = preds["ours"][0, -1, 0].numpy()
if (example >= THRESHOLD).any():
    ply = experiments.export_mesh(example, figures_dir() / "03_ours_multi_example.ply",
                                  threshold=THRESHOLD, extent=profile.data.grid_extent)
    print(ply.name, ply.stat().st_size // 1024, "KiB")
else:
    print("the example reconstruction has no voxel above the threshold: nothing to export")
"""),
]
build("notebooks/03_recurrent_training.ipynb", cells)
