"""Notebook 05's tables: Table 3 beside the paper's, its claims, each scene's worst first view, the
oneway directions on the val split."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..camera import ACTION_NAMES
from ..claims import Series, claims_table, column_at
from ..metrics import BOOTSTRAP, bootstrap_means
from ..tables import ENV_SETTINGS, markdown_table, paper_per_view, write_table
from ..utils import atomic_path
from .search import percent_increase, worst_first_view


#: Table 3's rows: our method key -> the paper's label (``None``: a row the paper does not report).
TABLE3_METHODS = {"random": None, "oneway": None, "open-loop": None, "greedy": "1-step greedy", "active": "active",
                  "tree": None, "oracle-100": "oracle", "oracle": None}
#: The methods trained with several seeds: their keys in ``results[env]`` list the seeds' series.
SEEDED = ("active", "tree")


TABLE3_LABELS = {"random": "random (notebook 03's walks)", "oneway": "oneway (horizontal or vertical, best on val)",
                 "open-loop": "open-loop, best fixed plan on the test trees (a diagnostic)",
                 "greedy": "1-step greedy", "active": "active (the paper's REINFORCE)",
                 "tree": "tree policy (beyond the paper: trained on search trees)",
                 "oracle-100": "oracle, best of 100 walks (the paper's)", "oracle": "oracle, exhaustive"}


def paper_table3(path=None) -> dict:
    """``{env: {paper method: ((4,) percent, (4,) std)}}`` of Table 3 (``T3_pct_iou_increase``)."""
    out: dict = {}
    inv = {v: k for k, v in ENV_SETTINGS.items()}
    for (setting, method), pair in paper_per_view("T3_pct_iou_increase", path).items():
        out.setdefault(inv[setting], {})[method] = pair
    return out


def _stacked(res: dict, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(values (S N, T), scene (S N,), runs (S N,) or None)`` of a method: a seeded one's seeds
    stacked, a baseline as it is."""
    scene = np.asarray(res["scene"])
    if key in SEEDED:
        keys = res[key]
        return (np.concatenate([res["iou"][k] for k in keys]).astype(np.float64), np.tile(scene, len(keys)),
                np.repeat(np.arange(len(keys)), len(scene)))
    return np.asarray(res["iou"][key], np.float64), scene, None


def _table3_method(res: dict, key: str) -> dict:
    """Percent increase ``(T,)`` of a method, its std over seeds (NaN for a baseline) and its 95%
    interval, resampling scenes and, for a seeded method, seeds (:func:`garnet_lib.metrics.bootstrap_means`)."""
    values, scene, runs = _stacked(res, key)
    if key in SEEDED:
        per_seed = np.stack([percent_increase(res["iou"][k]) for k in res[key]])
        mean = per_seed.mean(0)
        std = per_seed.std(0, ddof=1) if len(per_seed) > 1 else np.full(per_seed.shape[1], np.nan)
    else:
        mean = percent_increase(values)
        std = np.full(len(mean), np.nan)
    draws = bootstrap_means(values, scene, runs=runs)
    pct = 100.0 * (draws / draws[:, :1] - 1.0)
    lo, hi = np.quantile(pct, [(1 - BOOTSTRAP["level"]) / 2, (1 + BOOTSTRAP["level"]) / 2], axis=0)
    return {"mean": mean, "std": std, "lo": lo, "hi": hi}


def table3_rows(results: dict, out_dir=None, name: str = "table3", paper_csv=None) -> list[dict]:
    """Table 3 beside the paper's: ``results`` ``{env: evaluate_test(...)}``. Percent increase of the
    mean IoU after views 2..T over the single-view IoU; a seeded method (:data:`SEEDED`) as the mean
    ± std (sample std, ddof 1) over its seeds; every row with its 95% interval (``view<t>_lo``,
    ``view<t>_hi``), over scenes and seeds. Writes ``<name>.csv`` (numbers) and ``<name>.md``;
    returns the rows."""
    paper = paper_table3(paper_csv)
    rows, md = [], []
    for env, res in results.items():
        T = next(iter(res["iou"].values())).shape[1]
        for key, pk in TABLE3_METHODS.items():
            if (key in SEEDED and not res.get(key)) or (key not in SEEDED and key not in res["iou"]):
                continue
            m = _table3_method(res, key)
            pm, ps = paper.get(env, {}).get(pk, (np.full(4, np.nan), np.full(4, np.nan))) if pk else (
                np.full(4, np.nan), np.full(4, np.nan))
            row = {"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key]}
            cells = {"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key]}
            for t in range(1, T):
                row[f"view{t + 1}"], row[f"view{t + 1}_std"] = float(m["mean"][t]), float(m["std"][t])
                row[f"view{t + 1}_lo"], row[f"view{t + 1}_hi"] = float(m["lo"][t]), float(m["hi"][t])
                row[f"paper_view{t + 1}"] = float(pm[t]) if t < 4 else math.nan
                row[f"paper_view{t + 1}_std"] = float(ps[t]) if t < 4 else math.nan
                cells[f"v{t + 1}"] = (f"{m['mean'][t]:.1f}%" + ("" if math.isnan(m["std"][t]) else f" ± {m['std'][t]:.1f}")
                                      + f" [{m['lo'][t]:.1f}, {m['hi'][t]:.1f}]")
                cells[f"p{t + 1}"] = "-" if t >= 4 or math.isnan(pm[t]) else (
                    f"{pm[t]:.1f}%" + ("" if math.isnan(ps[t]) else f" ± {ps[t]:.1f}"))
            rows.append(row)
            md.append(cells)
    T = max(int(k[4:]) for r in rows for k in r if k.startswith("view") and k[4:].isdigit())
    if out_dir is not None:
        cols = ["setting", "method"] + [f"{p}view{t}{s}" for t in range(2, T + 1) for p in ("", "paper_")
                                        for s in ("", "_std")] + [f"view{t}_{e}" for t in range(2, T + 1)
                                                                  for e in ("lo", "hi")]
        write_table(rows, cols, out_dir, name)
        mcols = ["setting", "method"] + [f"v{t}" for t in range(2, T + 1)] + [f"p{t}" for t in range(2, T + 1)]
        heads = ["setting", "method"] + [f"view {t} (ours)" for t in range(2, T + 1)] + [
            f"view {t} (paper)" for t in range(2, T + 1)]
        note = ("\nOurs: the mean (± the std over seeds, for a seeded policy) and, in brackets, the 95% interval "
                "over test scenes and, for a seeded policy, over its seeds too.\n")
        with atomic_path(Path(out_dir) / f"{name}.md", suffix=".md") as tmp:
            tmp.write_text(markdown_table(md, mcols, heads) + note)
    return rows


def table3_markdown(out_dir, name: str = "table3") -> str:
    """The Markdown of a written Table 3."""
    return (Path(out_dir) / f"{name}.md").read_text()


def worst_first_view_table(results: dict, out_dir=None, name: str = "05_worst_first_view") -> str:
    """Mean IoU after the last view per method: averaged over all first views, and over each
    scene's worst first view (the one whose final IoU is lowest for that method); active: mean ±
    std over seeds."""
    rows = []
    for env, res in results.items():
        for key in TABLE3_METHODS:
            keys = res.get(key, []) if key in SEEDED else [key] if key in res["iou"] else []
            if not keys:
                continue
            mean = np.array([res["iou"][k][:, -1].mean() for k in keys])
            worst = np.array([worst_first_view(res["iou"][k], res["scene"])[-1] for k in keys])
            sd = (lambda a: f" ± {a.std(ddof=1):.3f}" if len(a) > 1 else "")
            rows.append({"setting": ENV_SETTINGS[env], "method": TABLE3_LABELS[key],
                         "mean": f"{mean.mean():.3f}{sd(mean)}", "worst": f"{worst.mean():.3f}{sd(worst)}"})
    cols = ["setting", "method", "mean", "worst"]
    heads = ["setting", "method", "IoU after the last view, mean over first views",
             "IoU after the last view, each scene's worst first view"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, heads)
    return markdown_table(rows, cols, heads)


def oneway_table(choices: dict, out_dir=None, name: str = "05_oneway_val") -> str:
    """The val-split IoU after the last view of each oneway direction, per environment."""
    rows = [{"setting": ENV_SETTINGS[env], **{n: float(c["final_iou"][k]) for k, n in enumerate(ACTION_NAMES)},
             "chosen": c["name"]} for env, c in choices.items()]
    cols = ["setting", *ACTION_NAMES, "chosen"]
    if out_dir is not None:
        write_table(rows, cols, out_dir, name, digits=3)
    return markdown_table(rows, cols, digits=3)


def table3_claims(results: dict, out_dir=None) -> str:
    """Table 3's claims per environment: ``results`` ``{env: {"iou": {method: (N, T)}, "active":
    [seed keys of "iou"], "scene": (N,)}}``. ``active`` is the policy over its seeds: every series
    is laid out seed by seed (a baseline repeated for each seed, so each difference is paired within
    a seed), and the intervals resample seeds as well as scenes; the note says on how many seeds
    alone the mean difference has the claimed sign."""
    series, per_seed = {}, {}
    for env, res in results.items():
        scene = np.asarray(res["scene"])
        S, N = len(res["active"]), len(scene)
        rep = dict(scene=np.tile(scene, S), item=np.tile(np.arange(N), S), runs=np.repeat(np.arange(S), N))
        seeded = set(res["active"]) | set(res.get("tree", []))
        by = {k: Series(np.tile(np.asarray(v, dtype=np.float64), (S, 1)), **rep)
              for k, v in res["iou"].items() if k not in seeded}
        by["active"] = Series(np.concatenate([res["iou"][k] for k in res["active"]]).astype(np.float64), **rep)
        series[env] = by
        per_seed[env] = [Series(np.asarray(res["iou"][k], dtype=np.float64), scene) for k in res["active"]]

    def note(claim, c):
        if "active" not in (c.a.series, c.b.series) or c.setting not in per_seed:
            return ""
        n = 0
        base = {k: Series(v.values[:len(per_seed[c.setting][0].scene)], per_seed[c.setting][0].scene)
                for k, v in series[c.setting].items()}
        for s in per_seed[c.setting]:
            by = dict(base, active=s)
            n += float((column_at(by[c.a.series], c.a.view) - column_at(by[c.b.series], c.b.view)).mean()) > 0
        return f"{n}/{len(per_seed[c.setting])} seeds agree"

    return claims_table("table3", series, out_dir, TABLE3_LABELS, note=note, digits=3)
