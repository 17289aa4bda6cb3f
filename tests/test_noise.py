"""Egomotion noise (notebook 06, the paper's Table 5): the noise itself, how it enters the models,
training with noise (seeded, resumable, its own run identity) and the study's tables."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from garnet_lib import claims, noise_study
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.checkpoints import run_config, run_hash
from garnet_lib.config import get_profile
from garnet_lib.data import ViewSequenceDataset
from garnet_lib.evaluation import evaluate
from garnet_lib.models import build_model
from garnet_lib.testing import synthetic_batch
from garnet_lib.train import ShardedStream, normalize_pose_noise, train_model, training_pose_noise
from garnet_lib.unproject import NOISE_MODES, noise_angles, unproject_sequence
from garnet_lib.testing import synthetic_arrays as _synthetic_arrays

PROFILE = get_profile("smoke")
SPHERE, GRID = ViewSphere.from_config(PROFILE.data), Grid.from_config(PROFILE.data)


def synthetic_arrays(n=6, seed=0) -> dict:
    return _synthetic_arrays(PROFILE, n, seed, categories=("chair", "car"))


@pytest.fixture(scope="module")
def arrays():
    return synthetic_arrays()


@pytest.fixture(autouse=True)
def cache(isolated_cache):
    return isolated_cache


# ---------------------------------------------------------------------------------------------
# The noise
# ---------------------------------------------------------------------------------------------

def test_sigma_zero_noisy_path_equals_clean_bit_for_bit():
    b = synthetic_batch(PROFILE, B=2, T=4, seed=3)
    B, T = b["angles"].shape[:2]
    for mode in NOISE_MODES:
        zero = noise_angles(np.random.default_rng(1), B, T, 0.0, mode)
        assert torch.equal(zero, torch.zeros(B, T, 2))
        for method in ("fused", "two_step"):
            clean = unproject_sequence(b["rgb"], b["depth"], b["mask"], b["angles"], SPHERE, GRID, method=method)
            noisy = unproject_sequence(b["rgb"], b["depth"], b["mask"], b["angles"], SPHERE, GRID, method=method,
                                       noise=zero)
            assert torch.equal(clean, noisy), (mode, method)
    zero = torch.zeros(B, T, 2)
    torch.manual_seed(0)
    for name in ("grnn", "lsm"):
        model = build_model(name, PROFILE).eval()
        with torch.no_grad():
            clean = model(b)["occupancy_logits"]
            noisy = model(dict(b, angle_noise=zero))["occupancy_logits"]
            moved = model(dict(b, angle_noise=noise_angles(0, B, T, 10.0)))["occupancy_logits"]
        assert torch.equal(clean, noisy), name
        assert not torch.equal(clean, moved), f"{name} ignores angle_noise"


def test_accumulating_variance_grows_linearly_independent_does_not():
    n, T, sigma = 40000, 6, 5.0
    ind = noise_angles(np.random.default_rng(0), n, T, sigma, "independent").double()
    acc = noise_angles(np.random.default_rng(0), n, T, sigma, "accumulating").double()
    var_ind = ind.var(dim=(0, 2)).numpy()  # (T,) per view, over draws and both angles
    var_acc = acc.var(dim=(0, 2)).numpy()
    t = np.arange(T)
    # the estimate of a variance from 2n normal draws has a relative standard error sqrt(1/n) = 0.5%
    np.testing.assert_allclose(var_acc[1:], t[1:] * sigma ** 2, rtol=0.04)
    np.testing.assert_allclose(var_ind[1:], np.full(T - 1, sigma ** 2), rtol=0.04)
    slope_acc, icpt_acc = np.polyfit(t, var_acc, 1)
    slope_ind = np.polyfit(t[1:], var_ind[1:], 1)[0]
    assert abs(slope_acc - sigma ** 2) < 0.04 * sigma ** 2 and abs(icpt_acc) < 0.1 * sigma ** 2
    assert abs(slope_ind) < 0.02 * sigma ** 2
    # the error at view i is the error at view i - 1 plus a fresh draw, independent of it
    steps = (acc[:, 1:] - acc[:, :-1])
    torch.testing.assert_close(steps, ind[:, 1:], atol=1e-4, rtol=0)
    corr = np.corrcoef(acc[:, 2:, 0].flatten().numpy() - acc[:, 1:-1, 0].flatten().numpy(),
                       acc[:, 1:-1, 0].flatten().numpy())[0, 1]
    assert abs(corr) < 0.02


def test_first_view_never_gets_noise():
    for mode in NOISE_MODES:
        for sigma in (0.5, 5.0, 30.0):
            assert torch.all(noise_angles(7, 50, 5, sigma, mode)[:, 0] == 0)
            assert torch.all(noise_study.test_noise(3, 5, sigma, mode)[0] == 0)
            n = training_pose_noise({"sigma_deg": sigma, "mode": mode}, 0, [(0, 1), (0, 9), (2, 4)], 5)
            assert n.shape == (3, 5, 2) and torch.all(n[:, 0] == 0) and torch.all(n[:, 1:] != 0)


def test_seeded_noise_is_reproducible():
    a = noise_angles(np.random.default_rng(5), 3, 4, 5.0, "accumulating")
    assert torch.equal(a, noise_angles(np.random.default_rng(5), 3, 4, 5.0, "accumulating"))
    assert torch.equal(a, noise_angles(5, 3, 4, 5.0, "accumulating"))  # an int seed is a default_rng
    assert not torch.equal(a, noise_angles(6, 3, 4, 5.0, "accumulating"))
    # test noise: a function of the item, paired across sigma and kind (the same standard-normal steps)
    t5 = noise_study.test_noise(4, 4, 5.0, "independent")
    assert torch.equal(t5, noise_study.test_noise(4, 4, 5.0, "independent"))
    torch.testing.assert_close(noise_study.test_noise(4, 4, 10.0, "independent"), 2 * t5)
    torch.testing.assert_close(noise_study.test_noise(4, 4, 5.0, "accumulating"), torch.cumsum(t5, 0))
    assert not torch.equal(t5, noise_study.test_noise(5, 4, 5.0, "independent"))
    # training noise: a function of (seed, epoch, index)
    spec = {"sigma_deg": 5.0, "mode": "independent"}
    draws = [(0, 3), (0, 7)]
    n1 = training_pose_noise(spec, 0, draws, 4)
    assert torch.equal(n1, training_pose_noise(spec, 0, draws, 4))
    assert torch.equal(n1[1], training_pose_noise(spec, 0, [(0, 7)], 4)[0])  # not a function of the slot
    assert not torch.equal(n1, training_pose_noise(spec, 1, draws, 4))
    assert not torch.equal(n1[0], training_pose_noise(spec, 0, [(1, 3)], 4)[0])  # a new epoch, a new draw


@pytest.mark.parametrize("sigma, mode, match", [
    (-1.0, "independent", "sigma_deg must be a finite number of degrees >= 0"),
    (float("nan"), "independent", "sigma_deg must be a finite number"),
    ("5", "independent", "sigma_deg must be a finite number"),
    (5.0, "drift", "noise mode must be one of 'independent', 'accumulating'"),
])
def test_bad_noise_is_a_clear_error(sigma, mode, match):
    with pytest.raises(ValueError, match=match):
        noise_angles(0, 2, 3, sigma, mode)
    with pytest.raises(ValueError, match=match):
        normalize_pose_noise({"sigma_deg": sigma, "mode": mode})
    with pytest.raises(ValueError, match=match):
        noise_study.NoisyPoses([], sigma, mode)


def test_bad_pose_noise_argument_is_a_clear_error(arrays):
    for bad in ({"sigma": 5.0}, {"sigma_deg": 5.0, "kind": "independent"}, 5.0):
        with pytest.raises(ValueError, match="pose_noise must be a dict"):
            normalize_pose_noise(bad)
    with pytest.raises(ValueError, match="sigma_deg must be"):
        train_model("tiny", PROFILE, "single", iterations=1, arrays=arrays, model_fn=NoiseProbe,
                    pose_noise={"sigma_deg": -5.0}, progress=False)
    assert normalize_pose_noise({"sigma_deg": 0}) is None
    assert normalize_pose_noise({"sigma_deg": 2}) == {"sigma_deg": 2.0, "mode": "independent"}


# ---------------------------------------------------------------------------------------------
# Training with noise
# ---------------------------------------------------------------------------------------------

class NoiseProbe(nn.Module):
    """A tiny model whose output depends on the pose noise it is given; it records that noise."""

    output_frame = "reference"

    def __init__(self, name=None, profile=PROFILE):
        super().__init__()
        self.S = profile.data.grid_size
        self.prior = nn.Parameter(torch.zeros(1, 1, self.S, self.S, self.S))
        self.w = nn.Parameter(torch.tensor(0.1))
        self.seen = []

    def forward(self, batch):
        B, T = batch["depth"].shape[:2]
        noise = batch.get("angle_noise")
        self.seen.append(None if noise is None else noise.detach().clone())
        shift = torch.zeros(B, T) if noise is None else noise.float().abs().sum(-1) / 10.0
        logits = self.prior.expand(B * T, 1, self.S, self.S, self.S).reshape(B, T, 1, self.S, self.S, self.S)
        return {"occupancy_logits": logits + self.w * shift[:, :, None, None, None, None]}


NOISE = {"sigma_deg": 5.0, "mode": "independent"}


def _run(arrays, iterations, **kw):
    kw.setdefault("progress", False)
    return train_model("probe", PROFILE, "single", seed=kw.pop("seed", 0), iterations=iterations, device="cpu",
                       arrays=arrays, model_fn=NoiseProbe, overrides={"train": {"amp": "off"}}, **kw)


def test_training_with_noise_is_seeded_and_reaches_the_model(arrays):
    m1, h1 = _run(arrays, 3, pose_noise=NOISE)
    m2, h2 = _run(arrays, 3, pose_noise=NOISE, retrain=True)
    assert h1["loss"] == h2["loss"] and h1["items"] == h2["items"]
    for a, b in zip(m1.seen, m2.seen):
        assert torch.equal(a, b)
    # the noise each step saw is the pure function of (seed, epoch, index) of the stream
    stream = ShardedStream(len(arrays["rgb"]) * 1000, PROFILE.train.batch_size, 0)
    T = PROFILE.data.seq_len
    for it, seen in enumerate(m1.seen):
        assert torch.equal(seen, training_pose_noise(NOISE, 0, stream.draws(it), T))
        assert torch.all(seen[:, 0] == 0) and torch.all(seen[:, 1:] != 0)
    assert len({tuple(s.flatten().tolist()) for s in m1.seen}) == len(m1.seen)  # fresh noise every step
    # another seed, other noise
    m3, _ = _run(arrays, 3, pose_noise=NOISE, seed=1)
    assert not torch.equal(m3.seen[0], m1.seen[0])
    # and a clean run gives the model no noise at all
    m4, _ = _run(arrays, 2)
    assert m4.seen == [None, None]


def test_noisy_training_resumes_exactly(arrays, tmp_path, monkeypatch):
    _, h2 = _run(arrays, 2, pose_noise=NOISE, checkpoint_every=1)
    m4, h4 = _run(arrays, 4, pose_noise=NOISE, checkpoint_every=1, extend=True)
    assert h4["meta"]["resumed_from"] == 2 and h4["loss"][:2] == h2["loss"]
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "other"))
    m4u, h4u = _run(arrays, 4, pose_noise=NOISE)
    assert h4u["meta"]["resumed_from"] == 0 and h4u["loss"] == h4["loss"]
    for k, v in m4.state_dict().items():
        assert torch.equal(v, m4u.state_dict()[k]), k


def test_noise_is_part_of_the_run_identity(arrays):
    _, clean = _run(arrays, 2)
    _, noisy = _run(arrays, 2, pose_noise=NOISE)
    assert not noisy["meta"]["reused"], "a noisy run reused the clean checkpoint"
    assert noisy["meta"]["hash"] != clean["meta"]["hash"]
    assert noisy["meta"]["checkpoint"] != clean["meta"]["checkpoint"]
    assert noisy["meta"]["pose_noise"] == NOISE
    _, acc = _run(arrays, 2, pose_noise={"sigma_deg": 5.0, "mode": "accumulating"})
    _, big = _run(arrays, 2, pose_noise={"sigma_deg": 10.0})
    assert len({clean["meta"]["hash"], noisy["meta"]["hash"], acc["meta"]["hash"], big["meta"]["hash"]}) == 4
    # the same noisy run again is reused; sigma 0 is the clean run itself
    _, again = _run(arrays, 2, pose_noise=dict(NOISE))
    assert again["meta"]["reused"] and again["meta"]["hash"] == noisy["meta"]["hash"]
    _, zero = _run(arrays, 2, pose_noise={"sigma_deg": 0.0})
    assert zero["meta"]["reused"] and zero["meta"]["hash"] == clean["meta"]["hash"]


def test_run_config_without_noise_is_unchanged():
    """Existing checkpoints keep their hashes: no ``pose_noise`` key unless it is set."""
    cfg = run_config("grnn", PROFILE, "single", 0)
    assert "pose_noise" not in cfg
    assert cfg == run_config("grnn", PROFILE, "single", 0, pose_noise=None)
    noisy = run_config("grnn", PROFILE, "single", 0, pose_noise=NOISE)
    assert noisy["pose_noise"] == NOISE and {k: v for k, v in noisy.items() if k != "pose_noise"} == cfg
    assert run_hash(noisy) != run_hash(cfg)


# ---------------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------------

def _test_set(arrays):
    return ViewSequenceDataset(arrays, PROFILE.data, seq_len=4, walks_per_scene=2, seed=1000)


def test_category_subset_and_noisy_poses(arrays):
    test = _test_set(arrays)
    chairs = noise_study.category_subset(test, "chair")
    assert chairs.items == [i for i in range(len(test)) if (i % test.n_scenes) % 2 == 0]
    noisy = noise_study.NoisyPoses(chairs, 5.0, "accumulating")
    for i in (0, len(chairs) - 1):
        item, base = noisy[i], test[chairs.items[i]]
        assert torch.equal(item["angles"], base["angles"]) and torch.equal(item["rgb"], base["rgb"])
        assert torch.equal(item["angle_noise"], noise_study.test_noise(i, 4, 5.0, "accumulating"))
    with pytest.raises(ValueError, match="unknown category"):
        noise_study.category_subset(test, "sofa")


def test_sweep_at_sigma_zero_equals_plain_evaluation(arrays):
    test = noise_study.category_subset(_test_set(arrays), "chair")
    torch.manual_seed(0)
    models = {"grnn": build_model("grnn", PROFILE).eval(), "lsm": build_model("lsm", PROFILE).eval()}
    sweep = noise_study.noise_sweep(models, test, [0.0, 20.0], 0.4, GRID, batch_size=2, progress=False)
    assert set(sweep) == {"grnn", "lsm"} and set(sweep["grnn"]) == set(NOISE_MODES)
    assert sweep["grnn"]["accumulating"][0.0] is sweep["grnn"]["independent"][0.0]
    plain = evaluate(models["grnn"], test, threshold=0.4, batch_size=2)
    assert np.array_equal(plain["iou"], sweep["grnn"]["independent"][0.0]["iou"])
    # view 1 has no noise: its IoU is the same at every sigma and kind
    for k in models:
        for mode in NOISE_MODES:
            assert np.array_equal(sweep[k][mode][20.0]["iou"][:, 0], sweep[k][mode][0.0]["iou"][:, 0])
    with pytest.raises(ValueError, match="sigma_deg"):
        noise_study.noise_sweep(models, test, [-1.0], 0.4, GRID, progress=False)
    with pytest.raises(ValueError, match="noise mode"):
        noise_study.noise_sweep(models, test, [1.0], 0.4, GRID, modes=("gaussian",), progress=False)


def _fake(iou, scenes):
    iou = np.asarray(iou, dtype=np.float64)
    return {"iou": iou, "scene": np.asarray(scenes), "views": np.zeros((len(iou), iou.shape[1]), int)}


def test_table5_claims_against_hand_computed_differences(tmp_path):
    rng = np.random.default_rng(0)
    n, scenes = 40, np.repeat(np.arange(20), 2)
    base = rng.uniform(0.5, 0.7, (n, 4))
    gt, ind, acc = "groundtruth egomotion", "independent egomotion noise", "accumulating egomotion noise"
    clean = {gt: _fake(base, scenes), ind: _fake(base - [0, .05, .08, .10], scenes),
             acc: _fake(base - [0, .05, .10, .12], scenes)}
    noisy = {gt: _fake(base - 0.01, scenes), ind: _fake(base - [0, .02, .03, .04], scenes),
             acc: _fake(base + [0, .05, .05, .05], scenes)}
    md = noise_study.table5_claims({"grnn": clean, "grnn_noise": noisy}, out_dir=tmp_path)
    rows = claims.read_claims(tmp_path)["table5"]
    by = {(r["key"], r["setting"]): r for r in rows}
    r = by["noise_degrades", ind]
    assert r["mean"] == pytest.approx(0.10) and r["verdict"] == "holds"
    retained = np.mean(base[:, 3] - 0.10) / np.mean(base[:, 3])
    assert r["note"] == f"retains {retained:.0%} of the exact-egomotion IoU"
    assert r["paper"] == pytest.approx(0.64 - 0.56)
    r = by["noise_graceful", acc]
    assert r["mean"] == pytest.approx(np.mean(base[:, 3] - 0.12 - base[:, 0]))
    r = by["noise_training", ind]
    assert r["mean"] == pytest.approx(0.06) and r["verdict"] == "holds"
    assert r["note"] == "recovers 60% of the loss" and r["paper"] == pytest.approx(0.59 - 0.56)
    assert by["noise_training", acc]["note"] == f"recovers {0.17 / 0.12:.0%} of the loss"
    assert "holds" in md and (tmp_path / "table5_claims.csv").exists()
    # Table 5 itself: ours after the last view beside the paper's
    t5 = noise_study.table5_rows({"grnn": clean, "grnn_noise": noisy}, out_dir=tmp_path)
    assert [r["test"] for r in t5] == [gt, ind, acc]
    assert t5[1]["grnn"] == pytest.approx(np.mean(base[:, 3] - 0.10))
    assert t5[1]["grnn_paper"] == 0.56 and t5[2]["grnn_noise_paper"] == 0.58
    assert t5[0]["grnn_lo"] <= t5[0]["grnn"] <= t5[0]["grnn_hi"]
    assert "0.56" in (tmp_path / "table5.md").read_text()


def test_degradation_rows_pair_the_drop(tmp_path):
    rng = np.random.default_rng(1)
    scenes = np.repeat(np.arange(10), 2)
    base = rng.uniform(0.4, 0.8, (20, 4))
    sweep = {k: {"independent": {0.0: _fake(base, scenes), 5.0: _fake(base - d, scenes)}}
             for k, d in (("grnn", 0.1), ("lsm", 0.05))}
    rows = noise_study.degradation_rows(sweep)
    r = next(r for r in rows if r["model"] == "lsm" and r["sigma"] == 5.0)
    assert r["drop"] == pytest.approx(0.05) and r["drop_lo"] == pytest.approx(0.05)
    assert r["vs_reference"] == pytest.approx(-0.05)
    assert r["retained"] == pytest.approx(np.mean(base[:, 3] - 0.05) / np.mean(base[:, 3]))
    assert "vs_reference" not in next(r for r in rows if r["model"] == "grnn")
    assert "lsm" not in noise_study.noise_curve_table(rows, out_dir=tmp_path)  # labelled, not keyed
    assert (tmp_path / "06_sigma_curves.csv").exists()
    assert not math.isnan(r["iou_lo"])
