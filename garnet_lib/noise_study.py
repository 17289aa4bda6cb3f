"""Notebook 06: sensitivity to egomotion errors (the paper's Table 5) and IoU against noise sigma.

The paper perturbs the azimuth and elevation of the views with normal noise (zero mean, sigma 5
degrees), *independent* per view or *accumulating* across views (the error at view ``i`` is the
error at view ``i - 1`` plus a fresh draw), and tests the geometry-aware model trained without and
with (independent) noise. Here:

- The noise is :func:`garnet_lib.unproject.noise_angles`, ``(B, T, 2)`` degrees (elevation,
  azimuth), zero at the first view. It enters a model only as ``batch["angle_noise"]``, the error of
  the pose the model is *given*: ``grnn`` warps view ``t`` with the relative rotation from the
  exact first view to the perturbed view ``t``; LSM projects its world grid with the perturbed
  absolute pose of views ``2..T``. Images, depth, masks, the ground truth and the first view stay
  exact, and every model is scored in the exact first view's frame.
- Test noise is fixed: item ``i`` of a test set gets the standard-normal steps of
  ``SeedSequence([TEST_NOISE_SEED, i])``, scaled by sigma (and summed for accumulating noise), so
  every model, sigma and noise kind sees paired noise on the same sequences (:class:`NoisyPoses`).
- Training noise is :func:`garnet_lib.train.training_pose_noise` (fresh for every sequence drawn,
  seeded by the run's position): ``train_model(..., pose_noise={"sigma_deg", "mode"})``, which is
  part of the run's identity.

Functions: :func:`train_models` (the clean model of notebook 03, the noise-trained model fine-tuned
from it, and notebook 03's LSM), :func:`category_subset`, :func:`noise_sweep` (every model under
every sigma and kind), :func:`table5_results`, :func:`table5_claims`, :func:`degradation_rows`,
:func:`reconstructions_under_noise`, and the tables: :func:`table5_rows`, :func:`table5_claims`,
:func:`noise_curve_table`. Figures are :mod:`garnet_lib.viz`'s (``# Notebook 06``).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import Dataset

from .camera import Grid
from .config import CATEGORIES
from .data import collate
from .evaluation import evaluate_reference, reference_frame_probs
from .claims import Series, claims_table
from .metrics import bootstrap_ci
from .progress import progress_bar
from .tables import BOOTSTRAP_NOTE, load_paper_tables, markdown_table, with_intervals, write_table
from .unproject import NOISE_MODES, check_noise, noise_angles
from .utils import atomic_path

#: Seed of the fixed test noise (one stream per test item).
TEST_NOISE_SEED = 6000
#: The paper's Table 5: sigma (degrees) of the test noise and of the training noise, and its kind.
TABLE5_SIGMA = 5.0
TRAIN_NOISE = {"sigma_deg": TABLE5_SIGMA, "mode": "independent"}
#: Table 5's test conditions, ``(row label, noise kind or None for exact egomotion)``.
TABLE5_CONDITIONS = (("groundtruth egomotion", None), ("independent egomotion noise", "independent"),
                     ("accumulating egomotion noise", "accumulating"))
#: Model keys of :func:`train_models`, and the paper's column of each (LSM has none).
PAPER_COLUMNS = {"grnn": "trained without noise", "grnn_noise": "trained with noise"}


# ---------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------

def train_models(profile, env: str = "single", seed: int = 0, iterations: int | None = None,
                 train_noise: dict | None = None, lsm: dict | None = None, progress: bool = True) -> dict:
    """The models of notebook 06: ``{"grnn": ..., "grnn_noise": ..., "lsm": ...}``, each ``(model, history)``.

    - ``grnn``: notebook 03's run, ``train_model("grnn", profile, env, seed=seed)`` (reused from the
      cache when notebook 03 ran; trained here otherwise);
    - ``grnn_noise``: the same architecture fine-tuned from that checkpoint (``init_from``) for
      ``iterations`` more steps (default the profile's ``train.iterations // 3``) with egomotion noise
      ``train_noise`` (default :data:`TRAIN_NOISE`, the paper's: independent, 5 degrees);
    - ``lsm`` (only when ``lsm`` is given): ``train_model("lsm", profile, env, seed=seed,
      iterations=lsm["iterations"], overrides={"train": lsm["overrides"]})``, notebook 03's run when
      the settings match. ``iterations`` None: the model notebook 03's held-out rule kept for that
      run (:func:`~garnet_lib.experiments.plateau_model`, reused as it is, never continued); when
      notebook 03 has not trained it, ``lsm["cap"]`` iterations (default LSM's cap in notebook 03,
      :func:`~garnet_lib.experiments.baseline_budget`).
    """
    from .experiments import baseline_budget, plateau_model
    from .train import train_model

    train_noise = dict(TRAIN_NOISE if train_noise is None else train_noise)
    check_noise(train_noise.get("sigma_deg"), train_noise.get("mode", "independent"))
    if train_noise["sigma_deg"] == 0:
        raise ValueError("train_noise needs sigma_deg > 0 (the model trained without noise is 'grnn')")
    prof = profile
    it = max(1, prof.train.iterations // 3) if iterations is None else int(iterations)
    out = {"grnn": train_model("grnn", prof, env, seed=seed, progress=progress)}
    out["grnn_noise"] = train_model("grnn", prof, env, seed=seed, iterations=it, progress=progress,
                                    init_from=[out["grnn"][1]["meta"]["checkpoint"]], pose_noise=train_noise)
    if lsm is not None:
        over = lsm.get("overrides") or None
        n_lsm = lsm.get("iterations")
        kept = plateau_model("lsm", prof, env, seed, over, progress) if n_lsm is None else None
        if kept is not None:  # notebook 03's run, as its held-out rule kept it
            out["lsm"] = kept
        else:
            cap = lsm.get("cap") or baseline_budget(prof.train.iterations)[0]["lsm"]
            out["lsm"] = train_model("lsm", prof, env, seed=seed, iterations=cap if n_lsm is None else n_lsm,
                                     progress=progress, overrides={"train": dict(over)} if over else None)
    for model, _ in out.values():
        model.eval()
    return out


# ---------------------------------------------------------------------------------------------
# Test sets with fixed noise
# ---------------------------------------------------------------------------------------------

class ItemSubset(Dataset):
    """The items ``items`` of a :class:`~garnet_lib.data.ViewSequenceDataset`, in that order
    (``.items``: their indices in ``base``; ``.T`` its sequence length)."""

    def __init__(self, base, items):
        self.base, self.items = base, [int(i) for i in items]
        self.T = base.T

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self.base[self.items[i]]


def category_subset(dataset, category: str) -> ItemSubset:
    """The sequences of ``dataset`` whose scene holds an object of ``category`` (a name of
    :data:`garnet_lib.config.CATEGORIES`), e.g. the chair test sequences of Table 5."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    ci = CATEGORIES.index(category)
    cats = np.asarray(dataset.a["categories"])
    items = [i for i in range(len(dataset)) if np.any(cats[i % dataset.n_scenes] == ci)]
    if not items:
        raise ValueError(f"no sequence of the dataset shows a {category}")
    return ItemSubset(dataset, items)


def test_noise(item: int, T: int, sigma_deg: float, mode: str, seed: int = TEST_NOISE_SEED) -> torch.Tensor:
    """``(T, 2)`` float32 degrees (elevation, azimuth) of the fixed test noise of item ``item``: the
    steps of ``SeedSequence([seed, item])`` scaled by ``sigma_deg`` (:func:`noise_angles`), zero at
    the first view. The same steps for every sigma and kind: the noise is paired across them."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(item)]))
    return noise_angles(rng, 1, int(T), sigma_deg, mode)[0]


class NoisyPoses(Dataset):
    """``dataset`` with ``angle_noise (T, 2)`` degrees added to every item (:func:`test_noise` of the
    item's position); everything else, the true ``angles`` included, unchanged."""

    def __init__(self, dataset, sigma_deg: float, mode: str, seed: int = TEST_NOISE_SEED):
        check_noise(sigma_deg, mode)
        self.dataset, self.sigma, self.mode, self.seed = dataset, float(sigma_deg), mode, int(seed)
        self.T = dataset.T

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        item = dict(self.dataset[i])
        item["angle_noise"] = test_noise(i, self.T, self.sigma, self.mode, self.seed)
        return item


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------

def evaluate_noisy(model, dataset, sigma_deg: float, mode: str, threshold: float, grid: Grid,
                   batch_size: int = 4, seed: int = TEST_NOISE_SEED) -> dict:
    """:func:`garnet_lib.evaluation.evaluate` of ``model`` on ``dataset`` under the fixed test noise
    ``(sigma_deg, mode)`` (:class:`NoisyPoses`), scored in the exact first view's frame (a
    world-grid model, LSM, is resampled there with the true first pose: :func:`reference_frame_probs`)."""
    return evaluate_reference(model, NoisyPoses(dataset, sigma_deg, mode, seed), threshold, grid, batch_size=batch_size)


def noise_sweep(models: dict, dataset, sigmas, threshold: float, grid: Grid, modes=NOISE_MODES,
                batch_size: int = 4, seed: int = TEST_NOISE_SEED, progress: bool = True) -> dict:
    """Every model under every noise sigma and kind, on the same sequences with paired noise.

    Args:
        models: ``{key: model}`` (or ``{key: (model, history)}`` as :func:`train_models` returns).
        dataset: the test sequences (e.g. :func:`category_subset` of the test set).
        sigmas: noise standard deviations in degrees (``>= 0``); 0 (exact egomotion) is evaluated
            once per model and shared by the kinds.
    Returns ``{key: {mode: {sigma: evaluate-results}}}`` (``iou (N, T)``, ``scene (N,)``, ...).
    """
    sigmas, modes = list(sigmas), tuple(modes)
    if not sigmas or not modes:
        raise ValueError("noise_sweep needs at least one sigma and one noise kind")
    for s in sigmas:
        check_noise(s, modes[0])
    for m in modes:
        check_noise(0.0, m)
    sigmas = [float(s) for s in sigmas]
    jobs = [(k, m, s) for k in models for m in modes for s in sigmas if not (s == 0 and m != modes[0])]
    out = {k: {m: {} for m in modes} for k in models}
    for k, m, s in progress_bar(jobs, desc="noise sweep", disable=not progress):
        model = models[k][0] if isinstance(models[k], tuple) else models[k]
        out[k][m][s] = evaluate_noisy(model, dataset, s, m, threshold, grid, batch_size, seed)
    for k in models:
        for m in modes[1:]:
            if 0.0 in sigmas:
                out[k][m][0.0] = out[k][modes[0]][0.0]
            out[k][m] = dict(sorted(out[k][m].items()))
    return out


def table5_results(sweep: dict, sigma: float = TABLE5_SIGMA) -> dict:
    """``{model key: {Table 5 row label: evaluate-results}}`` from a :func:`noise_sweep` that
    holds sigma 0 and ``sigma``, for the rows of :data:`TABLE5_CONDITIONS`."""
    out = {}
    for k, by_mode in sweep.items():
        rows = {}
        for label, mode in TABLE5_CONDITIONS:
            s = 0.0 if mode is None else float(sigma)
            m = mode or next(iter(by_mode))
            if m not in by_mode or s not in by_mode[m]:
                raise ValueError(f"the sweep has no result for {k}, {m}, sigma {s}: include 0 and {sigma} in sigmas")
            rows[label] = by_mode[m][s]
        out[k] = rows
    return out


def _paired(a: dict, b: dict, view: int) -> tuple[np.ndarray, np.ndarray]:
    if not np.array_equal(a["views"], b["views"]) or not np.array_equal(a["scene"], b["scene"]):
        raise ValueError("the two results were not scored on the same test sequences")
    return np.asarray(a["iou"])[:, view] - np.asarray(b["iou"])[:, view], np.asarray(a["scene"])


def table5_claims(table5: dict, out_dir=None, paper_csv=None) -> str:
    """Table 5's claims (:data:`garnet_lib.claims.CLAIMS`, table ``table5``) on ours after the last
    view: ``table5`` :func:`table5_results` (keys ``grnn`` and ``grnn_noise``). Each comparison is a
    paired IoU difference over the same sequences (:func:`garnet_lib.claims.decide`). Notes: the
    share of the exact-egomotion IoU a noisy test retains (trained without noise), and the share of
    that loss training with noise recovers. Returns the Markdown (files if ``out_dir``)."""
    if "grnn" not in table5 or "grnn_noise" not in table5:
        raise ValueError("table5_claims needs results of 'grnn' and 'grnn_noise'")
    conditions = [c for c, _ in TABLE5_CONDITIONS]
    series = {c: {k: Series.of(table5[k][c]) for k in table5 if c in table5[k]} for c in conditions}
    paper = paper_table5(paper_csv)
    last = series[conditions[0]]["grnn"].values.shape[1]
    p = {c: {k: {last: paper[col][c]} for k, col in PAPER_COLUMNS.items() if c in paper.get(col, {})}
         for c in conditions}
    mean = {c: {k: float(s.values[:, -1].mean()) for k, s in by.items()} for c, by in series.items()}
    exact = mean[conditions[0]]["grnn"]

    def note(claim, c):
        if claim.key == "noise_degrades":
            return f"retains {mean[c.setting]['grnn'] / exact:.0%} of the exact-egomotion IoU" if exact else ""
        if claim.key == "noise_training":
            loss = exact - mean[c.setting]["grnn"]
            gain = mean[c.setting]["grnn_noise"] - mean[c.setting]["grnn"]
            return f"recovers {gain / loss:.0%} of the loss" if loss > 0 else ""
        return ""

    return claims_table("table5", series, out_dir, NOISE_MODEL_LABELS, p, note, digits=3)


def degradation_rows(sweep: dict, view: int | None = None, reference: str | None = "grnn") -> list[dict]:
    """The sigma curves as rows: per model, noise kind and sigma, the mean IoU after ``view``
    (1-based; default the last) with its 95% interval over scenes, the drop from sigma 0 (paired)
    with its interval, and ``retained`` = IoU / IoU at sigma 0. With ``reference`` (a model key of
    the sweep), ``vs_reference`` is this model's drop minus the reference's, paired, with interval:
    > 0 means it degrades more than the reference."""
    rows = []
    for k, by_mode in sweep.items():
        for mode, by_sigma in by_mode.items():
            if 0.0 not in by_sigma:
                raise ValueError("degradation_rows needs sigma 0 in the sweep")
            base = by_sigma[0.0]
            v = (np.asarray(base["iou"]).shape[1] if view is None else int(view)) - 1
            for s, res in by_sigma.items():
                iou = np.asarray(res["iou"])[:, v]
                ci = bootstrap_ci(iou, res["scene"])
                drop, sc = _paired(base, res, v)
                dci = bootstrap_ci(drop, sc)
                base_mean = float(np.mean(np.asarray(base["iou"])[:, v]))
                r = {"model": k, "mode": mode, "sigma": s, "view": v + 1, "iou": ci["mean"], "iou_lo": ci["lo"],
                     "iou_hi": ci["hi"], "drop": dci["mean"], "drop_lo": dci["lo"], "drop_hi": dci["hi"],
                     "retained": ci["mean"] / base_mean if base_mean > 0 else math.nan}
                if reference in sweep and k != reference:
                    ref = sweep[reference][mode]
                    if s in ref:
                        ref_drop, _ = _paired(ref[0.0], ref[s], v)
                        vci = bootstrap_ci(drop - ref_drop, sc)
                        r.update(vs_reference=vci["mean"], vs_reference_lo=vci["lo"], vs_reference_hi=vci["hi"])
                rows.append(r)
    return rows


# ---------------------------------------------------------------------------------------------
# One reconstruction under growing noise
# ---------------------------------------------------------------------------------------------

def reconstructions_under_noise(model, dataset, item: int, sigmas, modes=NOISE_MODES, grid: Grid | None = None,
                                seed: int = TEST_NOISE_SEED) -> dict:
    """Occupancy probabilities of one test sequence under growing noise.

    Returns ``{"batch": the collated item (B = 1), "probs": {mode: {sigma: (T, S, S, S)}}}``: the
    prediction after each view, in the exact first view's frame, under the same fixed noise
    (:func:`test_noise` of ``item``) that :func:`noise_sweep` used for that item.
    """
    if not 0 <= int(item) < len(dataset):
        raise ValueError(f"item must be in 0..{len(dataset) - 1}, got {item!r}")
    batch = collate([dataset[int(item)]])
    probs = {}
    with torch.no_grad():
        for mode in modes:
            for s in sigmas:
                b = dict(batch, angle_noise=test_noise(int(item), dataset.T, float(s), mode, seed)[None])
                if grid is not None:
                    p = reference_frame_probs(model, b, grid)
                else:
                    out = model(b)
                    p = torch.sigmoid(out["occupancy_logits"].float())
                probs.setdefault(mode, {})[float(s)] = p[0, :, 0].cpu()
    return {"batch": batch, "probs": probs}


def paper_curve_points(paper: dict, sigma: float = TABLE5_SIGMA) -> dict:
    """The paper's Table 5 (``{column: {row label: IoU}}``, :func:`paper_table5`)
    as points of the sigma curves: ``{model key: {mode: [(0, exact IoU), (sigma, noisy IoU)]}}``."""
    out = {}
    for key, column in PAPER_COLUMNS.items():
        col = paper.get(column, {})
        gt = col.get(TABLE5_CONDITIONS[0][0])
        out[key] = {mode: [(0.0, gt), (float(sigma), col[label])] for label, mode in TABLE5_CONDITIONS[1:]
                    if gt is not None and label in col}
    return out


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------

#: Model keys of notebook 06 -> row / column labels.
NOISE_MODEL_LABELS = {"grnn": "trained without noise", "grnn_noise": "trained with noise", "lsm": "LSM"}


def paper_table5(path=None) -> dict:
    """``{column: {row: IoU}}`` of the paper's Table 5 (``T5_egomotion_noise``, chair): columns
    ``trained without noise`` / ``trained with noise``, rows ``groundtruth egomotion``,
    ``independent egomotion noise``, ``accumulating egomotion noise``."""
    out: dict = {}
    for r in load_paper_tables(path):
        if r["table"] == "T5_egomotion_noise":
            column, row = (s.strip() for s in r["method"].split("/", 1))
            out.setdefault(column, {})[row] = r["value"]
    return out


def table5_rows(table5: dict, out_dir=None, name: str = "table5", paper_csv=None) -> list[dict]:
    """The paper's Table 5 with our numbers beside the paper's.

    ``table5``: ``{model key: {row label: evaluate-results}}``
    (:func:`garnet_lib.noise_study.table5_results`; keys of :data:`NOISE_MODEL_LABELS`). One row per
    test condition, in the paper's order; columns per model: ours after the last view (``<key>``,
    with the 95% interval over test scenes ``<key>_lo``/``<key>_hi``, :func:`bootstrap_ci`), the
    mean over views (``<key>_auc``), and the paper's number (``<key>_paper``, NaN where the paper
    has none). Writes ``<name>.csv`` (full precision) and ``<name>.md`` if ``out_dir``.
    """
    paper = paper_table5(paper_csv)
    keys = list(table5)
    conditions = list(dict.fromkeys(c for k in keys for c in table5[k]))
    rows, n = [], None
    for cond in conditions:
        row = {"test": cond}
        for k in keys:
            res = table5[k].get(cond)
            if res is None:
                continue
            iou = np.asarray(res["iou"], dtype=np.float64)
            n = len(iou)
            ci = bootstrap_ci(iou[:, -1], res["scene"])
            row.update({k: ci["mean"], f"{k}_lo": ci["lo"], f"{k}_hi": ci["hi"], f"{k}_auc": float(iou.mean()),
                        f"{k}_paper": paper.get(NOISE_MODEL_LABELS.get(k, k), {}).get(cond, math.nan)})
        rows.append(row)
    if out_dir is not None:
        write_table5(rows, keys, out_dir, name, n)
    return rows


def table5_markdown(rows: list[dict], keys, n_sequences: int | None = None) -> str:
    """Table-5 rows (:func:`table5_rows`) as Markdown: per model, ours ``0.62 [0.60, 0.65]`` after
    the last view, then the paper's number where it has one."""
    cols, heads = ["test"], ["test egomotion"]
    for k in keys:
        cols.append(k)
        heads.append(f"{NOISE_MODEL_LABELS.get(k, k)}: ours")
        if any(not math.isnan(r.get(f"{k}_paper", math.nan)) for r in rows):
            cols.append(f"{k}_paper")
            heads.append(f"{NOISE_MODEL_LABELS.get(k, k)}: paper")
    shown = [with_intervals(r, keys) for r in rows]
    note = ("IoU after the last view, chair test sequences" + (f" ({n_sequences})" if n_sequences else "")
            + f"; in brackets, 95% bootstrap intervals over test scenes ({BOOTSTRAP_NOTE}). The noise is "
            "normal, zero mean, on elevation and azimuth, zero at the first view.")
    return markdown_table(shown, cols, heads) + "\n" + note + "\n"


def write_table5(rows: list[dict], keys, out_dir, name: str = "table5", n_sequences: int | None = None):
    """``<name>.csv`` (every column of :func:`table5_rows`) and ``<name>.md`` (:func:`table5_markdown`)."""
    cols = ["test"] + [f"{k}{s}" for k in keys for s in ("", "_lo", "_hi", "_auc", "_paper")]
    csv_path, md_path = write_table(rows, cols, out_dir, name)
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(table5_markdown(rows, keys, n_sequences))
    return csv_path, md_path


def noise_curve_table(rows: list[dict], out_dir=None, name: str = "06_sigma_curves") -> str:
    """:func:`garnet_lib.noise_study.degradation_rows` as Markdown (and files if ``out_dir``): IoU
    with its interval, the paired drop from sigma 0, the fraction retained and, for models other
    than the reference, how much more they drop than it (> 0: they degrade more)."""
    shown = []
    for r in rows:
        d = {"model": NOISE_MODEL_LABELS.get(r["model"], r["model"]), "mode": r["mode"], "sigma": r["sigma"],
             "iou": f"{r['iou']:.3f} [{r['iou_lo']:.3f}, {r['iou_hi']:.3f}]",
             "drop": f"{r['drop']:+.3f} [{r['drop_lo']:+.3f}, {r['drop_hi']:+.3f}]",
             "retained": "-" if math.isnan(r["retained"]) else f"{r['retained']:.0%}",
             "vs": (f"{r['vs_reference']:+.3f} [{r['vs_reference_lo']:+.3f}, {r['vs_reference_hi']:+.3f}]"
                    if "vs_reference" in r else "-")}
        shown.append(d)
    cols = ["model", "mode", "sigma", "iou", "drop", "retained", "vs"]
    heads = ["model", "noise", "sigma (deg)", "IoU, last view [95%]", "drop from sigma 0 [95%]", "retained",
             "drop minus ours' (trained without noise) [95%]"]
    if out_dir is not None:
        full = ["model", "mode", "sigma", "view", "iou", "iou_lo", "iou_hi", "drop", "drop_lo", "drop_hi", "retained",
                "vs_reference", "vs_reference_lo", "vs_reference_hi"]
        _, md = write_table(rows, full, out_dir, name)
        with atomic_path(md, suffix=".md") as tmp:
            tmp.write_text(markdown_table(shown, cols, heads, digits={"sigma": 1}))
    return markdown_table(shown, cols, heads, digits={"sigma": 1})
