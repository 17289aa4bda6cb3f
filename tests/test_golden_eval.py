"""Golden evaluations: ``evalcache.EVAL_VERSION`` must follow what the cached evaluations return.

The evaluation cache (:mod:`garnet_lib.evalcache`) keys a result by its arguments, the library
versions and ``EVAL_VERSION``, not by the library's source, so that a refactor keeps every cached
result. This test is what makes that safe: with the cache off, it runs the cached evaluations of
:mod:`garnet_lib.evaluation` (``score`` through :func:`~garnet_lib.evaluation.evaluate_reference`
and :func:`~garnet_lib.evaluation.learnt_input_ablation`, ``depth_quality``) and of
:mod:`garnet_lib.segmentation` (``segmentation``, ``amodal``) on tiny fixed inputs and compares every
returned value with the references committed beside it (``tests/golden/eval_results.json``),
recorded together with the ``EVAL_VERSION`` they belong to. It also compares a summary of the
models' probabilities (their mean and quantiles): a network is keyed by its weights, not its code,
so a change of a forward pass is an evaluation change too, and these show it where no voxel of
the tiny inputs happens to cross a threshold.

The inputs (:func:`inputs`): three two-object scenes in the smoke profile's sizes (16^3 grid, 32x32
images, no rendering), one walk of three views each; every reconstruction model of
:data:`garnet_lib.models.MODEL_NAMES` and the depthnet, randomly initialized from fixed seeds; for
the segmentation, :class:`NoisyOracle`, the ground truth with fixed noise, so that k-means,
merging, matching and classification all make some errors (an untrained ``grnn_seg`` predicts no
voxel occupied).

Tolerances (:data:`ATOL`, :data:`RTOL`, on floats; integers and names exact): convolutions and
float sums differ in their last bits between CPU kinds (AVX2 against AVX-512 / AMX kernels). An
IoU is a ratio of voxel counts and moves only when a probability crosses the threshold, so each
model's threshold is the middle of the widest gap between its probabilities
(:func:`gap_threshold`, chosen when recording; ``margin`` in the references: no probability is
nearer than that, at least 1e-4). The oracle's occupancy logits are odd multiples of 1/8 (never
near either threshold) and its embeddings are computed element-wise, exactly on every CPU; k-means
runs in float64. The amodal masks are the exception (:data:`AMODAL_FLIPS`): a pixel ray that
grazes a voxel's edge may flip. Measured on an AMD CPU with AVX2 (where the references were
recorded), running again with torch's element-wise kernels held to their baseline
(``ATEN_CPU_CAPABILITY=default``), oneDNN's to SSE4.1 (``ONEDNN_MAX_CPU_ISA=SSE41``) and
OpenBLAS's, numpy's and scipy's, to Sandy Bridge instead of Haswell (``OPENBLAS_CORETYPE``): the
probabilities moved by up to 2.1e-7, ``depth_quality`` by 1.4e-8, ``score`` and
``segmentation`` not at all, and one amodal row of 18 by one pixel (0.0026 of a mask IoU; the first
view, whose rotation, the identity, comes out of float32 sines and cosines). ``python
tests/test_golden_eval.py --compare`` prints how far this machine's values are from the references.

When a cached evaluation changes on purpose (or a library upgrade changes it), bump
``garnet_lib.evalcache.EVAL_VERSION`` and record new references:
``python tests/test_golden_eval.py --record``.
"""
from __future__ import annotations

import json

from pathlib import Path

import numpy as np
import pytest
import torch

from garnet_lib import evalcache
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.config import CATEGORIES, MULTI_CATEGORIES, get_profile

REFERENCE = Path(__file__).parent / "golden" / "eval_results.json"
PROFILE = get_profile("smoke")
#: Floats may differ by ``ATOL + RTOL * |reference|`` (last bits of fp32 sums on another CPU kind).
ATOL, RTOL = 1e-5, 1e-5
#: The amodal rows (one per sequence, view and object) whose values may move further: at most
#: ``rows`` of them, each value by at most ``value``. A pixel ray that grazes a voxel's edge flips
#: between hit and miss with the last bits of the view's rotation (float32 sine and cosine, whose
#: kernels differ between CPU kinds): one pixel moves a mask IoU by about 0.003 and its box IoU, when
#: the pixel widens the box by a column of a box about 15 pixels wide, by up to about 0.1.
AMODAL_FLIPS = {"rows": 2, "value": 0.1}
#: The smallest margin (between a threshold and the nearest probability) :func:`record` accepts.
MIN_MARGIN = 1e-5
#: The groups of results, one test each: the cache kinds they come from, and ``probabilities``,
#: what the models' forward passes give before any threshold (:func:`probability_summary`).
GROUPS = ("probabilities", "score", "depth_quality", "segmentation", "amodal")
#: The quantiles of each model's probabilities kept in the references.
QUANTILES = (0.0, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 1.0)
BUMP = ("evaluation changed: bump EVAL_VERSION and re-record with `python tests/test_golden_eval.py --record`"
        " (garnet_lib.evalcache.EVAL_VERSION, now {version})")


# ---------------------------------------------------------------------------------------------
# The fixed inputs
# ---------------------------------------------------------------------------------------------

def two_object_arrays(n: int = 3, seed: int = 0) -> dict:
    """Arrays in the layout of :meth:`garnet_lib.data.SplitCache.load`, no rendering: two balls of
    voxels per scene (labels 1 and 2, the same in every view's frame), two discs of instance pixels
    per view (the second drawn over the first), depths in [1.6, 2.4] on them, random RGB, two
    categories of :data:`~garnet_lib.config.MULTI_CATEGORIES`."""
    rng = np.random.default_rng(seed)
    d = PROFILE.data
    H, S, V = d.image_size, d.grid_size, ViewSphere.from_config(d).n_views
    c = np.linspace(-1, 1, S)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    labels = np.zeros((n, S, S, S), np.uint8)
    for i in range(n):
        for o in (1, 2):
            cx, cy, cz = rng.uniform(-0.45, 0.45, 3)
            ball = (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2 < rng.uniform(0.3, 0.45) ** 2
            labels[i][ball & (labels[i] == 0)] = o
    u = np.arange(H)
    uu, vv = np.meshgrid(u, u, indexing="xy")
    inst = np.zeros((n, V, H, H), np.uint8)
    for i in range(n):
        for v in range(V):
            for o in (1, 2):
                cu, cv = rng.uniform(H / 4, 3 * H / 4, 2)
                inst[i, v][(uu - cu) ** 2 + (vv - cv) ** 2 < (rng.uniform(H / 8, H / 4)) ** 2] = o
    cats = np.array([[CATEGORIES.index(MULTI_CATEGORIES[(i + k) % len(MULTI_CATEGORIES)]) for k in (0, 1)]
                     for i in range(n)], np.int8)
    return {"rgb": rng.integers(0, 256, (n, V, H, H, 3), dtype=np.uint8),
            "depth": np.where(inst > 0, rng.uniform(1.6, 2.4, inst.shape), 0.0).astype(np.float16),
            "instance": inst, "labels": np.broadcast_to(labels[:, None], (n, V, S, S, S)).copy(),
            "labels_world": labels, "categories": cats}


class NoisyOracle(torch.nn.Module):
    """A segmentation 'model' (``grnn_seg``'s outputs) made from the ground truth and fixed noise,
    computed element-wise (the same bits on every CPU), the noise drawn per (scene, view) so that
    it does not depend on the batching.

    Occupancy logits ``(2 * occupied - 1) * 2.5`` plus noise, rounded to odd multiples of 1/8;
    embeddings ``(4, S, S, S)``: 2.5 times the one-hot instance label (background, 1, 2) and a
    fourth channel of noise, plus noise of standard deviation ``noise``; class logits: 0.3 times the
    one-hot class of each voxel's object plus noise of standard deviation 2."""

    output_frame = "reference"

    def __init__(self, seed: int = 0, noise: float = 0.9):
        super().__init__()
        self.seed, self.noise = int(seed), float(noise)

    def forward(self, batch: dict) -> dict:
        from garnet_lib.config import multi_class_index

        B, T = batch["rgb"].shape[:2]
        S = batch["occupancy"].shape[-1]
        lab = batch["instance_grid"].long()
        cls = multi_class_index(batch["object_categories"])
        lut = torch.cat([torch.zeros(B, 1, dtype=torch.long), cls.clamp(min=0) + 1], 1)  # 0: background
        per_voxel = torch.gather(lut, 1, lab.reshape(B, -1)).reshape(lab.shape)
        occ, emb, logits = [], [], []
        for b in range(B):
            rows = [[], [], []]
            for t in range(T):
                rng = np.random.default_rng([self.seed, int(batch["scene"][b]), int(batch["views"][b, t])])
                noise = torch.from_numpy(rng.standard_normal((9, S, S, S), dtype=np.float32))
                raw = (2 * batch["occupancy"][b, 0] - 1) * 2.5 + noise[0]
                rows[0].append((torch.round(raw * 4 - 0.5) + 0.5) / 4)
                one_hot = torch.nn.functional.one_hot(lab[b], 3).permute(3, 0, 1, 2).float() * 2.5
                rows[1].append(torch.cat([one_hot, torch.zeros(1, S, S, S)]) + self.noise * noise[1:5])
                c = torch.nn.functional.one_hot(per_voxel[b], 5)[..., 1:].permute(3, 0, 1, 2).float()
                rows[2].append(0.3 * c + 2.0 * noise[5:9])
            for out, r in zip((occ, emb, logits), rows):
                out.append(torch.stack(r))
        return {"occupancy_logits": torch.stack(occ)[:, :, None], "embeddings": torch.stack(emb),
                "class_logits": torch.stack(logits)}


def inputs() -> dict:
    """The fixed inputs: ``data`` (a :class:`~garnet_lib.data.ViewSequenceDataset` of 3 sequences
    of 3 views), ``grid``, ``sphere``, ``models`` (``{name: network}`` of every reconstruction model,
    eval mode, seeded 0, 1, ...), ``depthnet`` (seeded 10) and ``oracle`` (:class:`NoisyOracle`)."""
    from garnet_lib.data import ViewSequenceDataset
    from garnet_lib.models import MODEL_NAMES, build_model

    data = ViewSequenceDataset(two_object_arrays(), PROFILE.data, seq_len=3, walks_per_scene=1, seed=7)
    models = {}
    for i, name in enumerate(MODEL_NAMES):
        torch.manual_seed(i)
        models[name] = build_model(name, PROFILE).eval()
    torch.manual_seed(10)
    depthnet = build_model("depthnet", PROFILE).depthnet.eval()
    return {"data": data, "grid": Grid.from_config(PROFILE.data), "sphere": ViewSphere.from_config(PROFILE.data),
            "models": models, "depthnet": depthnet, "oracle": NoisyOracle()}


#: The learnt-input variants scored besides the model's own ("predicted" is the score of ``grnn_learnt_depth``;
#: "true both" combines the two substitutions).
ABLATION = ("true mask", "true depth")


def probabilities(inp: dict) -> dict:
    """The probabilities each thresholded result compares with its threshold: ``{name: (n,)
    float64}`` for every model (in the first view's frame, and a world-grid model's own too;
    ``grnn_learnt_depth`` also with each :data:`ABLATION` substitution) and ``depthnet`` (its
    foreground probabilities)."""
    from garnet_lib.data import collate
    from garnet_lib.evaluation import predict_probs, reference_frame_probs, true_inputs

    batch = collate([inp["data"][i] for i in range(len(inp["data"]))])
    out = {}
    with torch.no_grad():
        for name, net in inp["models"].items():
            got = [reference_frame_probs(net, batch, inp["grid"]), predict_probs(net, batch)]
            if name == "grnn_learnt_depth":
                for v in ABLATION:
                    with true_inputs(net, depth=v in ("true depth", "true both"), mask=v in ("true mask", "true both")):
                        got.append(reference_frame_probs(net, batch, inp["grid"]))
            out[name] = np.concatenate([g.double().reshape(-1).numpy() for g in got])
        rgb = batch["rgb"].float()
        pred = inp["depthnet"](rgb.reshape((-1,) + tuple(rgb.shape[2:])))
        out["depthnet"] = torch.sigmoid(pred["mask_logits"].float()).double().reshape(-1).numpy()
    return out


def gap_threshold(p: np.ndarray, lo: float = 0.9, hi: float = 0.995) -> tuple[float, float]:
    """``(threshold, margin)``: the middle of the widest gap between consecutive distinct values of
    ``p`` between its ``lo`` and ``hi`` quantiles, and half that gap (no value of ``p`` is nearer).
    The upper tail, where probabilities are sparse: the gaps of an untrained smoke model's 74k
    probabilities are about 1e-4 there (1e-5 between the 0.3 and 0.7 quantiles)."""
    q = np.unique(p[(p >= np.quantile(p, lo)) & (p <= np.quantile(p, hi))])
    if len(q) < 2:
        raise ValueError(f"no gap: {len(q)} distinct values between the {lo} and {hi} quantiles")
    i = int(np.argmax(np.diff(q)))
    return float((q[i] + q[i + 1]) / 2), float((q[i + 1] - q[i]) / 2)


def choose_thresholds(inp: dict) -> dict:
    """``{name: {"threshold": t, "margin": m}}`` for every model and the depthnet (:func:`gap_threshold`)."""
    return {k: dict(zip(("threshold", "margin"), gap_threshold(p))) for k, p in probabilities(inp).items()}


def probability_summary(inp: dict, thresholds: dict) -> dict:
    """``{name: {"mean", "quantiles" (of :data:`QUANTILES`), "margin"}}`` of :func:`probabilities`:
    any change of a forward pass beyond the last bits moves these, also where no voxel crosses a
    threshold; ``margin`` is the distance from the threshold to the nearest probability (here)."""
    return {k: {"mean": float(p.mean()), "quantiles": np.quantile(p, QUANTILES),
                "margin": float(np.abs(p - thresholds[k]["threshold"]).min())}
            for k, p in probabilities(inp).items()}


# ---------------------------------------------------------------------------------------------
# The evaluations and their flat values
# ---------------------------------------------------------------------------------------------

def flatten(prefix: str, obj, out: dict) -> dict:
    """``out["<prefix>/<key>/..."] = value`` for every leaf of the nested dicts (and pairs) ``obj``."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            flatten(f"{prefix}/{k}", v, out)
    elif isinstance(obj, tuple):
        for i, v in enumerate(obj):
            flatten(f"{prefix}/{i}", v, out)
    else:
        out[prefix] = obj
    return out


def evaluate(group: str, inp: dict, thresholds: dict) -> dict:
    """The flat results (:func:`flatten`) of one of :data:`GROUPS` on ``inp``, with the cache off."""
    from garnet_lib import evaluation as ev
    from garnet_lib import segmentation as sg

    data, grid = inp["data"], inp["grid"]
    out: dict = {}
    if group == "probabilities":
        flatten("probabilities", probability_summary(inp, thresholds), out)
    elif group == "score":
        for name, net in inp["models"].items():
            t = thresholds[name]["threshold"]
            ref, world = ev.evaluate_reference(net, data, t, grid, also_world=True, batch_size=2, amp="off")
            flatten(f"score/{name}", {"reference": ref} if world is None else {"reference": ref, "world": world}, out)
            if name == "grnn_learnt_depth":
                flatten(f"score/{name}/ablation", ev.learnt_input_ablation(net, data, t, grid, variants=ABLATION,
                                                                           batch_size=2, amp="off"), out)
    elif group == "depth_quality":
        flatten("depth_quality", ev.depth_quality(inp["depthnet"], data, batch_size=2,
                                                  threshold=thresholds["depthnet"]["threshold"]), out)
    elif group == "segmentation":
        flatten("segmentation", sg.evaluate_segmentation(inp["oracle"], data, 0.4, batch_size=2), out)
    elif group == "amodal":
        flatten("amodal", sg.evaluate_amodal(inp["oracle"], data, inp["sphere"], grid, batch_size=2), out)
    else:
        raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")
    return out


def encode(value) -> dict:
    """A JSON form of one value: ``{"dtype", "shape", "values"}`` (floats as Python's shortest repr,
    which reads back to the same double)."""
    a = np.asarray(value)
    kind = "str" if a.dtype.kind in "US" else str(a.dtype)
    return {"dtype": kind, "shape": list(a.shape), "values": a.reshape(-1).tolist()}


def decode(d: dict) -> np.ndarray:
    return np.array(d["values"], dtype=str if d["dtype"] == "str" else d["dtype"]).reshape(d["shape"])


def differences(got: dict, ref: dict) -> dict:
    """``{key: reason}`` for every value of ``got`` (flat, as :func:`evaluate` returns) that is not
    its reference (``ref``: encoded, as in the JSON file), and every key of one missing in the
    other: dtype kind or shape changed, an integer, bool or name changed, or a float further than
    ``ATOL + RTOL * |reference|`` (the reason gives the largest difference and how many values),
    except for the amodal rows :data:`AMODAL_FLIPS` allows."""
    bad = {k: "missing from the results" for k in ref if k not in got}
    bad.update({k: "not in the references" for k in got if k not in ref})
    moved = {}  # key -> (indices beyond ATOL/RTOL, their differences)
    for k in sorted(set(got) & set(ref)):
        g, r = np.asarray(got[k]), decode(ref[k])
        gk = "str" if g.dtype.kind in "US" else g.dtype.kind
        rk = "str" if r.dtype.kind in "US" else r.dtype.kind
        if gk != rk or g.shape != r.shape:
            bad[k] = f"{g.dtype} {g.shape}, reference {r.dtype} {r.shape}"
        elif gk == "f":
            diff = np.abs(g.astype(np.float64) - r.astype(np.float64))
            outside = ~(diff <= ATOL + RTOL * np.abs(r))  # NaN against a number counts
            outside &= ~(np.isnan(g) & np.isnan(r))
            if outside.any():
                moved[k] = (np.flatnonzero(outside), diff.reshape(-1)[outside.reshape(-1)])
                bad[k] = f"{int(outside.sum())} of {g.size} values moved, by up to {float(np.nanmax(diff)):.3g}"
        elif not np.array_equal(g, r):
            bad[k] = f"{int((g != r).sum())} of {g.size} values differ"
    flips = {k: v for k, v in moved.items() if k.startswith("amodal/")}
    if flips and not any(k.startswith("amodal/") and k not in flips for k in bad):
        rows = set().union(*(set(i.tolist()) for i, _ in flips.values()))
        largest = max(float(np.nanmax(d)) for _, d in flips.values())
        if len(rows) <= AMODAL_FLIPS["rows"] and largest <= AMODAL_FLIPS["value"]:
            for k in flips:
                del bad[k]
    return bad


def load_reference() -> dict:
    """The committed references: ``EVAL_VERSION``, ``recorded_with`` (CPU kind, library versions),
    ``thresholds`` (:func:`choose_thresholds`) and ``results`` (encoded flat values by key)."""
    with open(REFERENCE) as f:
        return json.load(f)


def check(group: str, got: dict, ref: dict) -> None:
    """Fail (``AssertionError``, saying to bump ``EVAL_VERSION``) when ``got`` (one group's flat
    results) differs from the references ``ref`` (:func:`load_reference`) beyond the tolerances."""
    want = {k: v for k, v in ref["results"].items() if k.split("/")[0] == group}
    bad = differences(got, want)
    if bad:
        lines = "\n".join(f"  {k}: {why}" for k, why in list(bad.items())[:20])
        env = evalcache.environment()
        moved = {k: (v, env.get(k)) for k, v in ref["recorded_with"].items()
                 if k in env and env[k] != v and k != "threads"}  # the results do not depend on threads
        raise AssertionError(
            BUMP.format(version=evalcache.EVAL_VERSION) + f".\n{len(bad)} values of {group!r} differ from "
            f"{REFERENCE.name} beyond atol {ATOL} + rtol {RTOL}:\n{lines}"
            + (f"\nrecorded with / here: {moved}" if moved else ""))


# ---------------------------------------------------------------------------------------------
# The tests
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fixed():
    """:func:`inputs`, evaluated with one torch thread: the results are the same with two (checked
    on this machine) and two threads on two busy cores wait on each other many times longer."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield inputs()
    finally:
        torch.set_num_threads(threads)


def test_references_belong_to_the_current_version():
    ref = load_reference()
    assert ref["EVAL_VERSION"] == evalcache.EVAL_VERSION, (
        f"garnet_lib.evalcache.EVAL_VERSION is {evalcache.EVAL_VERSION} but {REFERENCE} was recorded with "
        f"{ref['EVAL_VERSION']}: record new references with `python tests/test_golden_eval.py --record`")
    assert {k.split("/")[0] for k in ref["results"]} == set(GROUPS)


@pytest.mark.parametrize("group", GROUPS)
def test_cached_evaluations_match_the_references(group, fixed):
    ref = load_reference()
    if ref["EVAL_VERSION"] != evalcache.EVAL_VERSION:
        pytest.skip("references of another EVAL_VERSION (test_references_belong_to_the_current_version fails)")
    got = evaluate(group, fixed, ref["thresholds"])
    if group == "probabilities":  # a fixture problem, not an evaluation change
        near = {k[len("probabilities/"):-len("/margin")]: v for k, v in got.items()
                if k.endswith("/margin") and v < MIN_MARGIN}
        assert not near, (f"on this machine, probabilities lie within {MIN_MARGIN} of their threshold: {near}; "
                          "the last bits of another CPU could flip a voxel. Change the inputs and record.")
    check(group, got, ref)


def test_the_inputs_are_not_trivial():
    """Every group's results vary, so that a change of the computation shows: each model's IoUs
    differ between views and sequences (small: its threshold keeps its 0.5% to 10% most probable
    voxels, :func:`gap_threshold`), segmentation and classification err, the amodal masks and the
    depthnet's mask and depths are imperfect."""
    from garnet_lib.models import MODEL_NAMES

    res = load_reference()["results"]
    for name in MODEL_NAMES:
        iou = decode(res[f"score/{name}/reference/iou"])
        assert iou.max() > 0 and np.ptp(iou) > 0.005, (name, iou)
        q = decode(res[f"probabilities/{name}/quantiles"])  # LSM's world grid has exact zeros
        assert np.all(np.diff(q) >= 0) and len(np.unique(q)) >= len(QUANTILES) - 2, (name, q)
    for k in ("seg_iou_known", "seg_iou_estimated", "accuracy_known", "accuracy_estimated", "sweep_seg_iou"):
        v = decode(res[f"segmentation/{k}"])
        assert 0.05 < v.mean() < 0.99 and np.ptp(v) > 0.01, (k, v)
    assert len(np.unique(decode(res["segmentation/sweep_n_found"]))) >= 3
    for k in ("amodal_mask_iou", "visible_mask_iou"):
        v = decode(res[f"amodal/{k}"])
        assert 0.05 < v.mean() < 0.99 and np.ptp(v) > 0.05, (k, v)
    assert 0 < decode(res["depth_quality/mask_iou"]) < 1 and decode(res["depth_quality/depth_abs_error"]) > 0.01


def test_a_perturbed_result_fails_the_guard():
    """The comparison catches a float moved by 3e-5, a changed count, shape or name, a missing
    value, and accepts a float moved by 1e-6 (the last bits of another CPU kind); of the amodal
    rows, it accepts pixel flips in two rows (:data:`AMODAL_FLIPS`), not in three, nor a larger move,
    nor a flip beside a changed integer."""
    ref = load_reference()
    group = {k: v for k, v in ref["results"].items() if k.startswith("segmentation/")}
    same = {k: decode(v) for k, v in group.items()}
    check("segmentation", same, ref)
    near = dict(same, **{"segmentation/seg_iou_known": same["segmentation/seg_iou_known"] + 1e-6})
    check("segmentation", near, ref)
    for change in ("float", "int", "shape", "missing"):
        bad = dict(same)
        if change == "float":
            v = same["segmentation/seg_iou_estimated"].copy()
            v.flat[4] += 3e-5
            bad["segmentation/seg_iou_estimated"] = v
        elif change == "int":
            v = same["segmentation/n_objects"].copy()
            v[0] += 1
            bad["segmentation/n_objects"] = v
        elif change == "shape":
            bad["segmentation/scene"] = same["segmentation/scene"][:-1]
        else:
            del bad["segmentation/occupancy_iou"]
        with pytest.raises(AssertionError, match=r"evaluation changed: bump EVAL_VERSION and re-record with "
                                                 r"`python tests/test_golden_eval.py --record`"):
            check("segmentation", bad, ref)
    amodal = {k: v for k, v in ref["results"].items() if k.startswith("amodal/")}
    rows = {k: decode(v) for k, v in amodal.items()}

    def moved(changes):
        out = {k: v.copy() for k, v in rows.items()}
        for key, row, by in changes:
            out[f"amodal/{key}"][row] += by
        return differences(out, amodal)

    assert not moved([("amodal_mask_iou", 6, 0.003), ("amodal_box_iou", 6, 0.07), ("occlusion", 2, 0.01)])  # 2 rows
    assert set(moved([("amodal_mask_iou", r, 0.003) for r in (1, 6, 9)])) == {"amodal/amodal_mask_iou"}  # 3 rows
    assert set(moved([("visible_box_iou", 6, 0.2)])) == {"amodal/visible_box_iou"}  # more than a pixel
    rows["amodal/view"] = rows["amodal/view"] + 1
    assert set(moved([("amodal_mask_iou", 6, 0.003)])) == {"amodal/amodal_mask_iou", "amodal/view"}  # an int moved
    score = {k: v for k, v in ref["results"].items() if k.startswith("score/")}
    names = {k: decode(v) for k, v in score.items()}
    assert not differences(names, score)
    key = "score/grnn/reference/category"
    names[key] = np.array(["mug+bowl"] * len(names[key]))
    assert list(differences(names, score)) == [key]


@pytest.mark.parametrize("change", ["threshold comparison", "oversegmentation k", "k-means restarts",
                                    "voxel boxes", "depth error"])
def test_a_changed_evaluation_fails_the_guard(change, fixed, monkeypatch):
    """Small changes of the evaluation code move the results beyond the tolerances: IoU counting a
    voxel occupied from the threshold minus 1e-3, 7 clusters before merging instead of 8, one
    k-means restart instead of 4, the voxels cast into the views 2% larger, depths scored on a
    depthnet whose inverse depth is 0.1% larger."""
    from garnet_lib import evaluation as ev
    from garnet_lib import metrics
    from garnet_lib import segmentation as sg

    ref = load_reference()
    if change == "threshold comparison":
        group = "score"
        real = metrics.per_view_iou
        monkeypatch.setattr(ev, "per_view_iou", lambda p, gt, threshold: real(p, gt, threshold - 1e-3))
    elif change == "oversegmentation k":
        group = "segmentation"
        monkeypatch.setattr(sg, "OVERSEGMENT_K", 7)
    elif change == "k-means restarts":
        group = "segmentation"
        monkeypatch.setitem(sg.KMEANS, "n_init", 1)
    elif change == "voxel boxes":
        group = "amodal"
        real_mesh = sg.voxel_box_mesh

        def larger(mask, grid, radius, R_rel=None):
            v, t = real_mesh(mask, grid, radius, R_rel)
            center = np.float32([0.0, 0.0, radius])
            return (v - center) * np.float32(1.02) + center, t

        monkeypatch.setattr(sg, "voxel_box_mesh", larger)
    else:
        group = "depth_quality"
        net = fixed["depthnet"]
        real_forward = type(net).forward
        monkeypatch.setattr(net, "forward", lambda rgb: {k: v * 1.001 if k == "inv_depth" else v
                                                         for k, v in real_forward(net, rgb).items()})
    with pytest.raises(AssertionError, match="bump EVAL_VERSION"):
        check(group, evaluate(group, fixed, ref["thresholds"]), ref)


# ---------------------------------------------------------------------------------------------
# Recording and comparing by hand
# ---------------------------------------------------------------------------------------------

def to_json(doc: dict) -> str:
    """``doc`` as JSON, one line per reference value (readable diffs when they are recorded again)."""
    head = ",\n".join(f" {json.dumps(k)}: {json.dumps(v, sort_keys=True)}" for k, v in doc.items() if k != "results")
    body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in doc["results"].items())
    return "{\n" + head + ',\n "results": {\n' + body + "\n }\n}\n"


def record() -> None:
    """Choose the thresholds, run every group and write :data:`REFERENCE` (atomically)."""
    from garnet_lib.utils import atomic_path

    inp = inputs()
    thresholds = choose_thresholds(inp)
    small = {k: v for k, v in thresholds.items() if v["margin"] < MIN_MARGIN}
    if small:
        raise SystemExit(f"thresholds too near a probability (margin < {MIN_MARGIN}): {small}; change the inputs")
    results = {}
    for g in GROUPS:
        results.update(evaluate(g, inp, thresholds))
    env = evalcache.environment()
    doc = {"EVAL_VERSION": evalcache.EVAL_VERSION, "recorded_with": env, "thresholds": thresholds,
           "tolerance": {"atol": ATOL, "rtol": RTOL},
           "results": {k: encode(v) for k, v in sorted(results.items())}}
    with atomic_path(REFERENCE, suffix=".json") as tmp:
        tmp.write_text(to_json(doc))
        tmp.chmod(0o644)
    print(f"recorded {len(results)} values of {len(GROUPS)} groups in {REFERENCE} "
          f"(EVAL_VERSION {evalcache.EVAL_VERSION}, {env['cpu']}, torch {env['torch']})")


def compare() -> None:
    """Print, for each group, which values differ from the references on this machine and by how much."""
    ref = load_reference()
    here = evalcache.environment()
    print(f"references: EVAL_VERSION {ref['EVAL_VERSION']}, recorded on {ref['recorded_with']['cpu']}; "
          f"here: EVAL_VERSION {evalcache.EVAL_VERSION}, {here['cpu']}")
    inp = inputs()
    for g in GROUPS:
        got = evaluate(g, inp, ref["thresholds"])
        worst = 0.0
        for k, v in got.items():
            a = np.asarray(v)
            if a.dtype.kind == "f" and k in ref["results"]:
                r = decode(ref["results"][k])
                if r.shape == a.shape and a.size:
                    worst = max(worst, float(np.nanmax(np.abs(a - r))))
        bad = differences(got, {k: v for k, v in ref["results"].items() if k.split("/")[0] == g})
        print(f"{g:<14}{len(got)} values, largest float difference {worst:.3g}, beyond tolerance: {len(bad)}")
        for k, why in bad.items():
            print(f"  {k}: {why}")


if __name__ == "__main__":
    import os

    from garnet_lib.testing import golden_main

    golden_main(__doc__, record, compare, setup=lambda: os.environ.__setitem__("GARNET_EVAL_CACHE", "0"))
