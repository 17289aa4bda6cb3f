"""Tables: every table the notebooks write, as CSV and Markdown, with the paper's numbers beside ours.

- :func:`write_table`: rows of dicts -> ``<name>.csv`` (full precision) and ``<name>.md``
  (formatted), both written atomically (temporary file, then rename);
- the paper's numbers (:func:`load_paper_tables`, :func:`paper_per_view` and one reader per table),
  shipped as package data (``garnet_lib/data_files/paper_tables.csv``);
- :func:`table1_rows` and notebook 03's other tables; Table 4 and notebook 04's tables; Table 3 and
  notebook 05's tables; Table 2 (notebook 07). Table 5 and notebook 06's tables are
  :mod:`garnet_lib.noise_study`'s, the claims tables :mod:`garnet_lib.claims`', the run costs
  :mod:`garnet_lib.runcost`'s;
- :func:`read_table` and :func:`cite`: a written table's numbers back, for the sentences a notebook
  prints about them (its prose types none).
"""
from __future__ import annotations

import csv
import io
import math
from importlib import resources
from pathlib import Path

import numpy as np

from .metrics import BOOTSTRAP, area_under_curve, bootstrap_ci, mean_per_view, per_category
from .utils import atomic_path

BOOTSTRAP_NOTE = f"{BOOTSTRAP['n_boot']} resamples, seed {BOOTSTRAP['seed']}"


#: model name -> the paper's row label in Table 1 (``carving`` has no paper row).
METHOD_LABELS = {
    "lstm": "1D-LSTM",
    "lsm": "LSM",
    "lsm_depth": "LSM+gt depth",
    "grnn": "ours+gt depth",
    "grnn_learnt_depth": "ours+learnt depth",
    "carving": "space carving (no learning)",
    "lsm@world": "LSM, scored in its world grid",
    "lsm_depth@world": "LSM+gt depth, scored in its world grid",
}


#: environment -> the ``setting`` column of ``paper_tables.csv``.
ENV_SETTINGS = {"single": "single_object", "multi": "multi_object"}


def label(method: str) -> str:
    """The paper's row label of a model name (the name itself when the paper has none)."""
    return METHOD_LABELS.get(method, method)


def fmt(x, digits: int = 2) -> str:
    """A number for a Markdown cell: ``-`` for None/NaN, ints as they are, floats with ``digits``."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else ""
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{digits}f}"
    return str(x)


def markdown_table(rows: list[dict], columns: list[str], headers: list[str] | None = None,
                   digits: int | dict = 2, title: str | None = None) -> str:
    """A Markdown table of ``rows`` (dicts) over ``columns``; ``digits`` per column or for all."""
    headers = headers or columns
    if len(headers) != len(columns):
        raise ValueError(f"{len(headers)} headers for {len(columns)} columns")
    dg = (lambda c: digits.get(c, 2)) if isinstance(digits, dict) else (lambda c: digits)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c), dg(c)) for c in columns) + " |")
    return ((f"{title}\n\n" if title else "") + "\n".join(lines)) + "\n"


def write_table(rows: list[dict], columns: list[str], out_dir, name: str, headers: list[str] | None = None,
                digits: int | dict = 2, title: str | None = None) -> tuple[Path, Path]:
    """Write ``<out_dir>/<name>.csv`` (full precision, NaN as empty) and ``<name>.md``, atomically.

    Returns the two paths. A column missing from a row is written empty.
    """
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None or (isinstance(r.get(k), float) and math.isnan(r[k])) else r[k])
                    for k in columns})
    csv_path, md_path = out_dir / f"{name}.csv", out_dir / f"{name}.md"
    with atomic_path(csv_path, suffix=".csv") as tmp:
        tmp.write_text(buf.getvalue())
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(markdown_table(rows, columns, headers, digits, title))
    return csv_path, md_path


def paper_tables_path() -> Path:
    """The paper's numbers, shipped as package data (``garnet_lib/data_files/paper_tables.csv``)."""
    return Path(str(resources.files("garnet_lib") / "data_files" / "paper_tables.csv"))


def load_paper_tables(path=None) -> list[dict]:
    with open(path or paper_tables_path(), newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["value"] = float(r["value"]) if r["value"] != "" else math.nan
        r["std"] = float(r["std"]) if r.get("std") not in (None, "") else math.nan
        r["view"] = int(r["view"]) if r["view"] != "" else None
    return rows


def paper_per_view(table: str, path=None, n_views: int = 4) -> dict:
    """``{(setting, method): ((n_views,) values, (n_views,) stds)}`` of the per-view rows of one of
    the paper's tables (``paper_tables.csv``'s ``table`` column); views it lacks are NaN."""
    out: dict = {}
    for r in load_paper_tables(path):
        if r["table"] == table and r["view"] is not None:
            vals, stds = out.setdefault((r["setting"], r["method"]), (np.full(n_views, np.nan), np.full(n_views, np.nan)))
            vals[r["view"] - 1], stds[r["view"] - 1] = r["value"], r["std"]
    return out


def paper_table1(path=None) -> dict:
    """``{env: {paper method label: (4,) IoU}}`` of Table 1 (``T1_iou_random_views``)."""
    out: dict = {}
    inv = {v: k for k, v in ENV_SETTINGS.items()}
    for (setting, method), (vals, _) in paper_per_view("T1_iou_random_views", path).items():
        out.setdefault(inv[setting], {})[method] = vals
    return out


def table1_rows(results: dict, out_dir=None, name: str = "table1", n_views: int = 4,
                paper_csv=None, include_paper: bool = True, histories: dict | None = None) -> list[dict]:
    """Table 1 of the paper with our numbers beside the paper's.

    ``results`` is ``{env: {method: evaluate-results or (T,) per-view IoU}}`` with ``env`` in
    ``single``/``multi`` and ``method`` a model name (``grnn``, ``lsm``, ... , ``carving``) or a
    free label. Rows: one per (method, source) with ``source`` ``paper`` or ``ours``, in the
    paper's row order, then methods the paper does not have. Columns ``single_view_1..4``,
    ``single_auc``, ``multi_view_1..4``, ``multi_auc`` (AUC: mean over views; for the paper rows
    it is computed from the paper's per-view numbers). Missing entries are NaN (``-`` in Markdown).
    Our rows computed from evaluate-results also carry 95% bootstrap intervals over test scenes
    (:func:`garnet_lib.metrics.bootstrap_ci`) as ``<column>_lo`` and ``<column>_hi``, and the
    occupancy threshold they were scored at (``<env>_threshold``).
    If ``out_dir`` is given, writes ``<name>.csv`` and ``<name>.md`` there; ``histories`` (``{env:
    {model: history}}``) adds a note under the Markdown naming every run that reached its cap with its
    held-out score still improving (:func:`garnet_lib.experiments.train_until_plateau`).
    """
    paper = paper_table1(paper_csv) if include_paper else {}
    envs = ("single", "multi")
    ours: dict = {}
    intervals: dict = {}
    thresholds: dict = {}
    for env, methods in results.items():
        if env not in envs:
            raise ValueError(f"unknown environment {env!r}; allowed: {envs}")
        for method, res in methods.items():
            label = METHOD_LABELS.get(method, method)
            pv = mean_per_view(res) if isinstance(res, dict) else np.asarray(res, dtype=np.float64)
            ours.setdefault(label, {})[env] = pv
            if isinstance(res, dict) and "threshold" in res:
                thresholds.setdefault(label, {})[env] = float(res["threshold"])
            if isinstance(res, dict) and "scene" in res:
                iou = np.asarray(res["iou"], dtype=np.float64)
                ci_view = bootstrap_ci(iou, res["scene"])
                ci_auc = bootstrap_ci(iou.mean(axis=1), res["scene"])
                intervals.setdefault(label, {})[env] = (ci_view, ci_auc)
    order = list(dict.fromkeys(list(paper.get("single", {})) + list(paper.get("multi", {}))))
    order += [m for m in ours if m not in order]
    rows = []
    for label in order:
        for source, src in (("paper", paper), ("ours", None)):
            if source == "paper":
                vals = {env: src.get(env, {}).get(label) for env in envs}
            else:
                vals = {env: ours.get(label, {}).get(env) for env in envs}
            if all(v is None for v in vals.values()):
                continue
            row = {"method": label, "source": source}
            for env in envs:
                pv = vals[env]
                pv = np.full(n_views, np.nan) if pv is None else np.asarray(pv, dtype=np.float64)
                for t in range(n_views):
                    row[f"{env}_view_{t + 1}"] = float(pv[t]) if t < len(pv) else math.nan
                row[f"{env}_auc"] = float(np.mean(pv[:n_views])) if len(pv) >= n_views else math.nan
                ci = intervals.get(label, {}).get(env) if source == "ours" else None
                for t in range(n_views):
                    for side in ("lo", "hi"):
                        row[f"{env}_view_{t + 1}_{side}"] = float(ci[0][side][t]) if ci and t < len(pv) else math.nan
                for side in ("lo", "hi"):
                    row[f"{env}_auc_{side}"] = float(ci[1][side]) if ci else math.nan
                row[f"{env}_threshold"] = thresholds.get(label, {}).get(env, math.nan) if source == "ours" else math.nan
            rows.append(row)
    if out_dir is not None:
        write_table1(rows, out_dir, name, n_views, notes=still_improving(histories or {}))
    return rows


def still_improving(histories: dict) -> list[str]:
    """One note per run of ``{env: {model: history}}`` that reached its cap with its held-out score
    still improving (its plateau record's reason says so)."""
    notes = []
    for env, hs in histories.items():
        for model, h in hs.items():
            pl = h.get("meta", {}).get("plateau")
            if pl and "still improving" in pl.get("reason", ""):
                what = "ended its fixed count" if pl.get("keep") == "last" else "reached its cap"
                notes.append(f"{label(model)} ({env}) {what} of {pl['rule']['max_iterations']} iterations "
                             f"with its held-out IoU still improving.")
    return notes


def table1_columns(n_views: int = 4) -> tuple[list[str], list[str]]:
    """Column keys and Markdown headers of :func:`table1_rows`."""
    cols = ["method", "source"] + [f"single_view_{t + 1}" for t in range(n_views)] + ["single_auc"] \
        + [f"multi_view_{t + 1}" for t in range(n_views)] + ["multi_auc"]
    head = ["method", "source"] + [f"single view-{t + 1}" for t in range(n_views)] + ["single AUC"] \
        + [f"multi view-{t + 1}" for t in range(n_views)] + ["multi AUC"]
    return cols, head


def with_intervals(row: dict, columns) -> dict:
    """A copy of ``row`` whose ``columns`` that have an interval (finite ``<c>_lo`` and ``<c>_hi``)
    read ``0.68 [0.66, 0.70]`` (for Markdown; the CSV keeps the three numbers)."""
    d = dict(row)
    for c in columns:
        lo, hi = row.get(f"{c}_lo"), row.get(f"{c}_hi")
        if c in row and lo is not None and hi is not None and not (math.isnan(lo) or math.isnan(hi)):
            d[c] = f"{fmt(row[c])} [{fmt(lo)}, {fmt(hi)}]"
    return d


def write_table1(rows: list[dict], out_dir, name: str = "table1", n_views: int = 4,
                 notes=()) -> tuple[Path, Path]:
    """Write Table-1 rows as ``<name>.csv`` (full precision, intervals as ``*_lo``/``*_hi``
    columns, each environment's threshold) and ``<name>.md`` (2 decimals; a number with an interval
    reads ``0.68 [0.66, 0.70]``; ``notes`` after the table)."""
    cols, head = table1_columns(n_views)
    ci_cols = [f"{c}_{side}" for c in cols[2:] for side in ("lo", "hi")]
    th_cols = ["single_threshold", "multi_threshold"]
    csv_path, md_path = write_table(rows, cols + ci_cols + th_cols, out_dir, name)
    shown = [with_intervals(r, cols[2:]) for r in rows]
    cols, head = cols + th_cols, head + ["single threshold", "multi threshold"]
    note = ("Mean IoU over the test sequences; in brackets, 95% bootstrap intervals over test scenes "
            f"({BOOTSTRAP_NOTE}). Each model is scored at its own threshold, chosen on the val split."
            + "".join(f" {n}" for n in notes))
    with atomic_path(md_path, suffix=".md") as tmp:
        tmp.write_text(markdown_table(shown, cols, head) + "\n" + note + "\n")
    return csv_path, md_path


def threshold_table(runs: dict, fixed: float, out_dir=None, name: str = "03_thresholds") -> str:
    """Each model's own occupancy threshold (chosen on the val split) against the fixed one:
    ``runs`` ``{env: run_reconstruction(...)}``. Per environment and model: the chosen threshold and
    the mean test IoU after the first and the last view at it and at ``fixed`` (the fixed-threshold
    scores are ``results[name + "@fixed"]``). Markdown returned (files if ``out_dir``)."""
    rows = []
    for env, run in runs.items():
        for model, th in run["thresholds"].items():
            own, at_fixed = run["results"][model], run["results"].get(model + "@fixed")
            if at_fixed is None:
                continue
            a, b = np.asarray(own["iou"], dtype=np.float64), np.asarray(at_fixed["iou"], dtype=np.float64)
            rows.append({"env": env, "model": label(model), "threshold": th, "own_first": a[:, 0].mean(),
                         "own_last": a[:, -1].mean(), "fixed_first": b[:, 0].mean(), "fixed_last": b[:, -1].mean(),
                         "gain_last": a[:, -1].mean() - b[:, -1].mean()})
    cols = ["env", "model", "threshold", "own_first", "own_last", "fixed_first", "fixed_last", "gain_last"]
    heads = ["env", "model", "own threshold (val)", "view 1, own", "last view, own", f"view 1, at {fixed:g}",
             f"last view, at {fixed:g}", "last view: own − fixed"]
    digits = {"threshold": 1, **{c: 3 for c in cols[3:]}}
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=digits)
    return markdown_table(rows, cols, heads, digits=digits)


def tuning_table(tuning: dict, out_dir=None, name: str = "03_tuning") -> str:
    """The baselines' tuning as Markdown (and files if ``out_dir``): ``{env: {"rows": [...], "best":
    {model: setting}}}``, each of :func:`garnet_lib.experiments.tune` (or ``run_reconstruction``'s
    ``"tuning"``): per setting, the tuning point, its best held-out check up to it (IoU after view 1
    and the last view at its best val threshold) and whether it was chosen."""
    rows = []
    for env, t in tuning.items():
        for r in t["rows"]:
            rows.append({"env": env, "model": label(r["model"]),
                         "setting": ", ".join(f"{k} {v:g}" for k, v in r["setting"].items()) or "profile's",
                         "iterations": int(r["iterations"]), "at": int(r["at"]), "threshold": r["threshold"],
                         "iou_view1": r["iou_view1"], "iou": r["iou"], "train_seconds": r["train_seconds"],
                         "chosen": "**yes**" if r["setting"] == t["best"][r["model"]] else ""})
    cols = ["env", "model", "setting", "iterations", "at", "threshold", "iou_view1", "iou", "train_seconds", "chosen"]
    heads = ["env", "model", "setting", "tuning point (it)", "best check (it)", "val threshold",
             "val IoU view 1", "val IoU last view", "training s to the point", "chosen"]
    digits = {"threshold": 1, "iou_view1": 3, "iou": 3, "train_seconds": 0}
    title = ("Tuning on each environment's own val split, at the first held-out check at or past a third of "
             "each baseline's cap (the winner's run goes on from there)")
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=digits, title=title)
    return markdown_table(rows, cols, heads, digits=digits, title=title)


def learning_curve_rows(histories: dict) -> list[dict]:
    """The held-out checks of every run, ``{env: {model: history}}``, one row per check: ``env,
    model, iteration, seconds`` (training seconds to it, as recorded), ``iou_view1``, ``iou_last``
    (val IoU after view 1 and the last view at the check's best threshold) and ``threshold``. Runs
    without a held-out record (``history["meta"]["plateau"]``) are left out."""
    rows = []
    for env, hs in histories.items():
        for model, h in hs.items():
            pl = h.get("meta", {}).get("plateau")
            if not pl or not pl.get("seconds"):
                continue
            for it in sorted(pl["val_iou"]):
                rows.append({"env": env, "model": model, "iteration": int(it), "seconds": float(pl["seconds"][it]),
                             "iou_view1": float(pl["val_iou_view1"][it]), "iou_last": float(pl["val_iou"][it]),
                             "threshold": float(pl["val_threshold"][it])})
    return rows


def learning_curve_table(histories: dict, out_dir=None, name: str = "03_learning_curves") -> list[dict]:
    """:func:`learning_curve_rows` written as ``<name>.csv``/``.md`` (if ``out_dir``); returns the rows."""
    rows = learning_curve_rows(histories)
    cols = ["env", "model", "iteration", "seconds", "iou_view1", "iou_last", "threshold"]
    heads = ["env", "model", "iteration", "training s", "val IoU view 1", "val IoU last view", "val threshold"]
    if out_dir is not None:
        shown = [{**r, "model": label(r["model"])} for r in rows]
        write_table(shown, cols, out_dir, name, heads,
                    digits={"seconds": 0, "iou_view1": 4, "iou_last": 4, "threshold": 1})
    return rows


#: The columns of a side study's CSV (``tools/studies.py``) that :func:`study_table` shows.
STUDY_COLUMNS = ["model", "variant", "iterations", "cpu", "train_seconds", "threshold", "test_at_chosen_view1",
                 "test_at_chosen_last", "test_at_0.4_view1", "test_at_0.4_last", "note"]


def study_table(rows: list[dict]) -> str:
    """A side study of the recipe (rows of ``figures/studies/<study>.csv``, :func:`read_table`) as
    Markdown: each run's length, its recorded training seconds, its val threshold, and its test IoU
    after view 1 and the last view at that threshold and at 0.4."""
    rows = [{**r, "model": label(r["model"]), "note": r.get("note") if isinstance(r.get("note"), str) else ""}
            for r in rows]
    heads = ["model", "variant", "iterations", "CPU", "training s", "val threshold", "test IoU view 1",
             "test IoU last view", "view 1 at 0.4", "last view at 0.4", "note"]
    return markdown_table(rows, STUDY_COLUMNS, heads, digits={"iterations": 0, "train_seconds": 0, "threshold": 1,
                                                              **{c: 3 for c in STUDY_COLUMNS[6:-1]}})


def study_deltas(rows: list[dict], column: str = "test_at_chosen") -> list[str]:
    """For each model of a side study, each variant minus the model's first (its reference) after
    view 1 and the last view, ``column`` (``test_at_chosen`` or ``test_at_0.4``), as sentences."""
    out = []
    for model in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == model]
        ref = mine[0]
        for r in mine[1:]:
            out.append(f"{label(model)}, {r['variant']} − {ref['variant']}: view 1 "
                       f"{r[column + '_view1'] - ref[column + '_view1']:+.3f}, last view "
                       f"{r[column + '_last'] - ref[column + '_last']:+.3f} ({r['iterations']:.0f} against "
                       f"{ref['iterations']:.0f} iterations, {r['train_seconds']:.0f} against "
                       f"{ref['train_seconds']:.0f} s recorded)")
    return out


def per_category_table(results: dict, env: str, out_dir=None, name: str | None = None) -> str:
    """IoU after each view per category and method, ``results = {method: evaluate-results}``."""
    per = {k: per_category(v) for k, v in results.items()}
    cats = sorted({c for p in per.values() for c in p})
    rows = [{"method": label(k), **{c: " / ".join(f"{x:.2f}" for x in p[c]) if c in p else None for c in cats}}
            for k, p in per.items()]
    title = f"**{env}** (IoU after views 1 / 2 / 3 / 4)"
    if out_dir is not None:
        write_table(rows, ["method"] + cats, out_dir, name or f"table1_per_category_{env}", title=title)
    return markdown_table(rows, ["method"] + cats, title=title)


def depth_quality_table(quality: dict, out_dir=None, name: str = "03_depth_quality") -> str:
    """``{stage: metrics dict of garnet_lib.evaluation.depth_quality}`` as Markdown (and files)."""
    rows = [dict(q, stage=k) for k, q in quality.items()]
    cols = ["stage", "depth_abs_error", "depth_rel_error", "mask_iou", "n_views"]
    heads = ["depthnet", "depth error (world units)", "relative depth error", "mask IoU", "views"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=3)
    return markdown_table(rows, cols, heads, digits=3)


def learnt_input_table(ablation: dict, reference: dict | None = None, out_dir=None,
                       name: str = "03_learnt_inputs") -> str:
    """:func:`garnet_lib.evaluation.learnt_input_ablation` as Markdown (and files): mean IoU after
    each view and over the views per input variant; ``reference``: an ``evaluate`` result of the
    model trained on true depth, as a last row."""
    rows = []
    named = [(f"ours + learnt depth, {v} depth and mask" if v == "predicted" else f"ours + learnt depth, {v}", r)
             for v, r in ablation.items()]
    if reference is not None:
        named.append(("ours + gt depth (trained on true depth)", reference))
    T = 0
    for label, r in named:
        m = mean_per_view(r)
        T = len(m)
        rows.append({"inputs": label, **{f"view-{t + 1}": float(v) for t, v in enumerate(m)},
                     "mean": area_under_curve(m)})
    cols = ["inputs"] + [f"view-{t + 1}" for t in range(T)] + ["mean"]
    heads = ["what is unprojected"] + [f"IoU view {t + 1}" for t in range(T)] + ["mean"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits=3)
    return markdown_table(rows, cols, heads, digits=3)


def training_table(histories: dict, out_dir=None, name: str = "03_training") -> str:
    """How long each model trained, why it stopped and what was kept, for ``{env: {model: history}}``.

    Columns: iterations trained, training seconds (as recorded step by step in the checkpoint), those
    seconds over ours' (``grnn``'s in the same environment; ``-`` without it), the rule (a fixed
    count, or until the held-out IoU stopped improving: ``history["meta"]["plateau"]`` of
    :func:`garnet_lib.experiments.train_until_plateau`), the held-out IoU (and its threshold) at each
    check, the iteration whose model was kept, and the reason it stopped. Markdown returned;
    ``<name>.csv``/``.md`` written if ``out_dir``.
    """
    rows = []
    for env, hs in histories.items():
        ours = float(sum(hs["grnn"]["seconds"])) if "grnn" in hs else 0.0
        for model, h in hs.items():
            pl = h.get("meta", {}).get("plateau")
            seconds = float(sum(h["seconds"]))
            rows.append({"env": env, "model": label(model), "iterations": len(h["seconds"]),
                         "seconds": seconds, "vs_ours": f"{seconds / ours:.2f}x" if ours > 0 else "-",
                         "rule": ("fixed count" if not pl else
                                  f"fixed count (held-out IoU checked every {pl['rule']['chunk']})"
                                  if pl.get("keep") == "last" else
                                  f"until the held-out IoU stops improving (checked every {pl['rule']['chunk']}, "
                                  f"patience {pl['rule']['patience']}, at most {pl['rule']['max_iterations']})"),
                         "val_iou": ", ".join(f"{k}: {v:.4f} ({pl['val_threshold'][k]:.1f})"
                                              for k, v in pl["val_iou"].items()) if pl else "-",
                         "kept": pl["best_at"] if pl else len(h["seconds"]),
                         "reason": pl["reason"] if pl else "-"})
    cols = ["env", "model", "iterations", "seconds", "vs_ours", "rule", "val_iou", "kept", "reason"]
    heads = ["env", "model", "iterations", "training s", "time / ours'", "how long",
             "held-out IoU after the last view at iteration (its threshold)", "model kept", "stopped because"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits={"seconds": 0})
    return markdown_table(rows, cols, heads, digits={"seconds": 0})


def view_sensitivity_table(sens: dict, out_dir=None, name: str = "03_view_sensitivity") -> str:
    """``{(env, model): garnet_lib.evaluation.view_sensitivity(...)}`` as Markdown (files if ``out_dir``)."""
    rows = []
    for (env, model), s in sens.items():
        rows.append({"env": env, "model": label(model),
                     "change": " / ".join(f"{x:.4f}" for x in s["change"][1:]),
                     "flipped": " / ".join(f"{100 * x:.2f}%" for x in s["flipped"][1:]),
                     "later": s["later_views"]})
    cols = ["env", "model", "change", "flipped", "later"]
    heads = ["env", "model", "mean abs change of p from view 1, after views 2 / 3 / 4",
             "voxels flipped from view 1's prediction", "what views 2-4 add at view 4: mean abs(p - p_repeat)"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads, digits={"later": 4})
    return markdown_table(rows, cols, heads, digits={"later": 4})


#: our result key -> (row label, the paper's ``method`` of ``T4_seg_cls`` or None)
TABLE4_ROWS = {
    "occupancy_iou": ("3D voxel occupancy IoU", "3D voxel occupancy IoU"),
    "seg_iou_known": ("3D segmentation IoU, k known", "3D segmentation IoU"),
    "seg_iou_estimated": ("3D segmentation IoU, k estimated (oversegment and merge)", None),
    "accuracy_known": ("classification accuracy, k known", "classification accuracy"),
    "accuracy_estimated": ("classification accuracy, k estimated", None),
}


def paper_table4(path=None) -> dict:
    """``{paper method: (4,) values}`` of Table 4, and ``"majority-class accuracy"``: a float."""
    out = {method: vals for (_, method), (vals, _) in paper_per_view("T4_seg_cls", path).items()}
    out.update({r["method"]: r["value"] for r in load_paper_tables(path) if r["table"] == "T4_seg_cls" and r["view"] is None})
    return out


def _ci_cell(ci: dict, t: int) -> str:
    return f"{ci['mean'][t]:.2f} [{ci['lo'][t]:.2f}, {ci['hi'][t]:.2f}]"


def table4_rows(results: dict, majority: dict, out_dir=None, name: str = "table4", paper_csv=None) -> str:
    """Table 4 beside the paper's: our rows (with 95% bootstrap intervals over test scenes) and the
    paper's, after views 1..T, plus the majority-class floor. ``results``:
    :func:`garnet_lib.segmentation.evaluate_segmentation`; ``majority``:
    :func:`garnet_lib.segmentation.majority_class_accuracy`. Markdown returned (files if ``out_dir``:
    the CSV has ``view_t``, ``view_t_lo``, ``view_t_hi``)."""
    paper = paper_table4(paper_csv)
    T = results["occupancy_iou"].shape[1]
    rows = []
    for key, (lab, paper_key) in TABLE4_ROWS.items():
        if key.endswith("_estimated") and "merge_threshold" in results:
            lab = f"{lab}, R >= {results['merge_threshold']:g}"
        ci = bootstrap_ci(results[key], results["scene"])
        row = {"metric": lab, "source": "ours"}
        for t in range(T):
            row[f"view_{t + 1}"] = float(ci["mean"][t])
            row[f"view_{t + 1}_lo"], row[f"view_{t + 1}_hi"] = float(ci["lo"][t]), float(ci["hi"][t])
            row[f"cell_{t + 1}"] = _ci_cell(ci, t)
        rows.append(row)
        if paper_key is not None and paper_key in paper:
            prow = {"metric": lab, "source": "paper"}
            for t in range(T):
                prow[f"view_{t + 1}"] = prow[f"cell_{t + 1}"] = float(paper[paper_key][t]) if t < 4 else math.nan
            rows.append(prow)
    maj = {"metric": "majority-class accuracy (always the commonest training class)", "source": "ours"}
    pmaj = {"metric": maj["metric"], "source": "paper"}
    for t in range(T):
        maj[f"view_{t + 1}"] = maj[f"cell_{t + 1}"] = majority["accuracy"]
        pmaj[f"view_{t + 1}"] = pmaj[f"cell_{t + 1}"] = paper.get("majority-class accuracy", math.nan)
    rows += [maj, pmaj]
    cols = ["metric", "source"] + [f"cell_{t + 1}" for t in range(T)]
    heads = ["metric", "source"] + [f"view {t + 1}" for t in range(T)]
    note = (f"\n95% bootstrap intervals over test scenes ({BOOTSTRAP_NOTE}); {len(results['scene'])} test sequences "
            f"of {len(np.unique(results['scene']))} scenes.\n")
    if out_dir is not None:
        csv_cols = ["metric", "source"] + [f"view_{t + 1}{s}" for t in range(T) for s in ("", "_lo", "_hi")]
        write_table(rows, csv_cols, out_dir, name)
        md = Path(out_dir) / f"{name}.md"
        with atomic_path(md, suffix=".md") as tmp:
            tmp.write_text(markdown_table(rows, cols, heads) + note)
    return markdown_table(rows, cols, heads) + note


def merge_threshold_table(results: dict, out_dir=None, name: str = "04_merge_threshold", val_results=None) -> str:
    """How the oversegment-and-merge result after the last view depends on the merge threshold, on
    the test sequences: segmentation IoU (with its interval), mean number of segments found, and the
    share of sequences where it equals the true number of objects; with ``val_results``, the
    held-out scenes' segmentation IoU too (what the threshold is chosen on)."""
    th = results["sweep_thresholds"]
    iou, found = results["sweep_seg_iou"][:, -1], results["sweep_n_found"][:, -1]
    ci = bootstrap_ci(iou, results["scene"])
    rows = [{"threshold": float(x), "seg_iou": _ci_cell(ci, k), "seg_iou_mean": float(ci["mean"][k]),
             "found": float(found[:, k].mean()), "exact": float((found[:, k] == results["n_objects"]).mean())}
            for k, x in enumerate(th)]
    cols = ["threshold", "seg_iou", "found", "exact"]
    heads = ["merge threshold on R", "test: segmentation IoU after the last view [95%]", "test: segments found (mean)",
             "test: share with the true number"]
    if val_results is not None:
        if not np.array_equal(val_results["sweep_thresholds"], th):
            raise ValueError("val_results were swept over other thresholds than results")
        for k, r in enumerate(rows):
            r["val_seg_iou"] = float(val_results["sweep_seg_iou"][:, -1, k].mean())
        cols, heads = cols + ["val_seg_iou"], heads + ["held-out (val): segmentation IoU"]
    if out_dir is not None:
        write_table(rows, ["threshold", "seg_iou_mean", "found", "exact"] + cols[4:], out_dir, name)
    return markdown_table(rows, cols, heads)


def amodal_table(amodal: dict, subsets: dict, out_dir=None, name: str = "04_amodal") -> str:
    """Mean amodal and visible mask / box IoU over ``subsets`` ``{label: bool (R,) rows}`` of
    :func:`garnet_lib.segmentation.evaluate_amodal`'s rows, with 95% intervals over scenes."""
    rows = []
    metrics_ = ["amodal_mask_iou", "amodal_box_iou", "visible_mask_iou", "visible_box_iou"]
    for lab, keep in subsets.items():
        keep = np.asarray(keep, dtype=bool)
        if not keep.any():
            continue
        vals = np.stack([amodal[m][keep] for m in metrics_], axis=1)
        ci = bootstrap_ci(vals, amodal["scene"][keep])
        row = {"subset": lab, "n": int(keep.sum()), "occlusion": float(amodal["occlusion"][keep].mean())}
        for j, m in enumerate(metrics_):
            row[m] = _ci_cell(ci, j)
            row[m + "_mean"] = float(ci["mean"][j])
        rows.append(row)
    cols = ["subset", "n", "occlusion"] + metrics_
    heads = ["views", "object-views", "mean occlusion", "amodal mask IoU", "amodal box IoU", "visible mask IoU",
             "visible box IoU"]
    if out_dir is not None:
        write_table(rows, ["subset", "n", "occlusion"] + [m + "_mean" for m in metrics_], out_dir, name)
    return markdown_table(rows, cols, heads)


#: model name -> the paper's row label in Table 2.
TABLE2_LABELS = {"lstm": "1D-LSTM", "grnn": "ours"}


TABLE2_NOTE = ("The paper's rows are SUNCG sub-scenes; ours are the workbook's procedural rooms "
               "(`garnet_lib.rooms`), since SUNCG has been withdrawn: the two are not the same data.")


def paper_table2(path=None) -> dict:
    """``{paper method label: (4,) IoU}`` of Table 2 (``T2_iou_suncg``)."""
    return {method: vals for (_, method), (vals, _) in paper_per_view("T2_iou_suncg", path).items()}


def table2_rows(results: dict, out_dir=None, name: str = "table2", paper_csv=None, n_views: int = 4) -> list[dict]:
    """Table 2 with our numbers beside the paper's: ``results = {model: evaluate-results}`` (``lstm``,
    ``grnn``). Rows ``(method, source)``, source ``paper`` (SUNCG) or ``ours`` (rooms), columns
    ``view_1..view_n`` and ``auc`` with 95% bootstrap intervals over test scenes (``*_lo``/``*_hi``)
    on our rows. Writes ``<name>.csv`` and ``<name>.md`` if ``out_dir``."""
    paper = paper_table2(paper_csv)
    rows = []
    for model, method in TABLE2_LABELS.items():
        if method in paper:
            pv = np.asarray(paper[method], dtype=np.float64)
            row = {"method": method, "source": "paper", **{f"view_{t + 1}": float(pv[t]) for t in range(n_views)},
                   "auc": float(pv[:n_views].mean())}
            rows.append(row)
        res = results.get(model)
        if res is None:
            continue
        iou = np.asarray(res["iou"], dtype=np.float64)
        ci, ci_auc = bootstrap_ci(iou, res["scene"]), bootstrap_ci(iou.mean(axis=1), res["scene"])
        row = {"method": method, "source": "ours"}
        for t in range(n_views):
            row.update({f"view_{t + 1}": float(iou[:, t].mean()), f"view_{t + 1}_lo": float(ci["lo"][t]),
                        f"view_{t + 1}_hi": float(ci["hi"][t])})
        row.update(auc=float(iou[:, :n_views].mean()), auc_lo=float(ci_auc["lo"]), auc_hi=float(ci_auc["hi"]))
        rows.append(row)
    if out_dir is not None:
        cols = ["method", "source"] + [f"view_{t + 1}" for t in range(n_views)] + ["auc"]
        ci_cols = [f"{c}_{side}" for c in cols[2:] for side in ("lo", "hi")]
        _, md_path = write_table(rows, cols + ci_cols, out_dir, name)
        with atomic_path(md_path, suffix=".md") as tmp:
            tmp.write_text(table2_markdown(rows, n_views))
    return rows


def table2_markdown(rows: list[dict], n_views: int = 4) -> str:
    """Markdown of :func:`table2_rows`: a number with an interval reads ``0.32 [0.30, 0.34]``."""
    cols = ["method", "source"] + [f"view_{t + 1}" for t in range(n_views)] + ["auc"]
    heads = ["method", "source"] + [f"view-{t + 1}" for t in range(n_views)] + ["AUC"]
    shown = [dict(with_intervals(r, cols[2:]), source="paper (SUNCG)" if r["source"] == "paper" else "ours (rooms)")
             for r in rows]
    return (markdown_table(shown, cols, heads) + "\nMean IoU over the test sequences; in brackets, 95% bootstrap "
            f"intervals over test scenes ({BOOTSTRAP_NOTE}). {TABLE2_NOTE}\n")


# ---------------------------------------------------------------------------------------------
# A table's numbers in a sentence: notebooks print the numbers their prose speaks of, never type them
# ---------------------------------------------------------------------------------------------

def _number(x):
    """A CSV cell as a number where it is one (empty: NaN); anything else as it is."""
    if isinstance(x, str):
        try:
            return float(x) if x.strip() else math.nan
        except ValueError:
            return x
    return x


def _same(a, b) -> bool:
    """Cell ``a`` equals ``b``: numerically when both are numbers (``"1.5"`` is ``1.5``), else as text."""
    a, b = _number(a), _number(b)
    if isinstance(a, (int, float, np.integer, np.floating)) and isinstance(b, (int, float, np.integer, np.floating)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return str(a) == str(b)


def read_table(out_dir, name: str) -> list[dict]:
    """The rows of ``<out_dir>/<name>.csv`` as :func:`write_table` wrote them, numbers as floats
    (empty cells NaN) and text as it is; ``[]`` when the table has not been written."""
    path = Path(out_dir) / f"{name}.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in r.items()} for r in csv.DictReader(f)]


def cite(rows: list[dict], match: dict, column: str, digits: int = 2, signed: bool = False, interval=False) -> str:
    """One number of a table, for a sentence a notebook prints.

    ``column`` of the first row of ``rows`` whose cells equal every item of ``match`` (numbers
    compared as numbers), formatted with ``digits`` decimals (``signed``: with its sign, ``+0.32``).
    ``interval``: append the 95% interval ``[lo, hi]``, from the columns ``<column>_lo`` and
    ``<column>_hi`` (``True``) or from the two columns named (a pair). ``rows`` are dicts as the
    table functions return them or as :func:`read_table` reads them back. ``-`` when no row matches
    or the number is missing (a smoke run's table may lack rows), so a printed sentence never fails.
    """
    row = next((r for r in rows if all(k in r and _same(r[k], v) for k, v in match.items())), None)
    if row is None:
        return "-"

    def one(key):
        x = _number(row.get(key))
        if signed and isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_)) \
                and not math.isnan(float(x)):
            return f"{float(x):+.{digits}f}"
        return fmt(float(x) if isinstance(x, (np.floating, np.integer)) else x, digits)

    text = one(column)
    if interval and text != "-":
        lo, hi = (f"{column}_lo", f"{column}_hi") if interval is True else interval
        if one(lo) != "-" and one(hi) != "-":
            text += f" [{one(lo)}, {one(hi)}]"
    return text
