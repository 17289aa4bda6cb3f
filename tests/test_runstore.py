"""The run store (garnet_lib.checkpoints): one path, one identity, one length rule for everything trained.

The bug class it rules out: a run's identity leaves out its length, so a request for another
length used to continue (or silently reuse) a stored run in place. Here a stored run of another
length is refused unless the caller asks to extend it, and an interrupted run resumes to the very
bytes of an uninterrupted one: reconstruction models and policies alike.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
import torch.nn as nn

from garnet_lib import policy as P
from garnet_lib.checkpoints import RunLengthError, plan_run, stored_length
from garnet_lib.config import get_profile
from garnet_lib.data import ViewSequenceDataset
from garnet_lib.models import build_model
from garnet_lib.testing import TinyReconstruction, synthetic_arrays
from garnet_lib.train import train_model

PROFILE = get_profile("smoke")
PKG = Path(__file__).resolve().parents[1] / "garnet_lib"


@pytest.fixture(scope="module")
def arrays():
    return synthetic_arrays(PROFILE, 8, 0)


@pytest.fixture(autouse=True)
def cache(isolated_cache):
    return isolated_cache


def run(arrays, iterations, **kw):
    kw.setdefault("progress", False)
    return train_model("tiny", PROFILE, "single", iterations=iterations, device="cpu", arrays=arrays,
                       model_fn=TinyReconstruction, overrides={"train": {"amp": "off"}},
                       checkpoint_every=2, **kw)


def same(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# -- the rule itself ---------------------------------------------------------------------------

def test_plan_run_reuses_resumes_and_refuses():
    finished = {"iteration": 4, "target": 4, "done": True}
    stopped = {"iteration": 2, "target": 4, "done": False}
    assert plan_run(None, 4) == ("new", 0)
    assert plan_run(finished, 4) == ("reuse", 4)
    assert plan_run(stopped, 4) == ("resume", 2)
    assert plan_run(finished, 8, extend=True) == ("resume", 4)
    for state, target in ((finished, 8), (finished, 2), (stopped, 8), (stopped, 1), (finished, 3)):
        with pytest.raises(RunLengthError):
            plan_run(state, target)
    with pytest.raises(RunLengthError, match="never continued, cut or reused"):
        plan_run(finished, 2, extend=True)  # extending never shortens
    # a checkpoint from before targets were stored: finished means its own length
    assert stored_length({"iteration": 5, "done": True}) == (5, 5, True)
    assert plan_run({"iteration": 5, "done": True}, 5) == ("reuse", 5)


# -- reconstruction models ---------------------------------------------------------------------

def test_a_longer_request_is_refused_unless_extended(arrays):
    m4, h4 = run(arrays, 4)
    path = Path(h4["meta"]["checkpoint"])
    before = path.read_bytes()
    with pytest.raises(RunLengthError, match="finished run of 4 iterations, and 6 iterations were asked for"
                                             "(.|\n)*extend=True"):
        run(arrays, 6)
    assert path.read_bytes() == before  # refused before anything was written
    m6, h6 = run(arrays, 6, extend=True)
    assert h6["meta"]["extended"] and h6["iteration"] == list(range(1, 7))
    straight, hs = run(arrays, 6, retrain=True)
    assert same(m6, straight) and hs["loss"] == h6["loss"]


def test_a_shorter_request_is_refused(arrays):
    _, h = run(arrays, 4)
    before = Path(h["meta"]["checkpoint"]).read_bytes()
    with pytest.raises(RunLengthError, match="finished run of 4 iterations, and 2 iterations were asked for"):
        run(arrays, 2)
    assert Path(h["meta"]["checkpoint"]).read_bytes() == before


def test_an_interrupted_run_resumes_to_the_same_bytes(arrays, cache, monkeypatch):
    def stop_at_3(it, hist):
        if it == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(arrays, 6, callback=stop_at_3)
    state = torch.load(next(cache.glob("checkpoints/*/checkpoint.pt")), weights_only=True)
    assert (state["iteration"], state["target"], state["done"]) == (2, 6, False)  # the last chunk's checkpoint
    with pytest.raises(RunLengthError, match="interrupted run at 2 of 6 iterations"):
        run(arrays, 8)  # another target than the interrupted run's: not silently continued
    resumed, hr = run(arrays, 6)
    assert hr["meta"]["resumed_from"] == 2 and hr["iteration"] == list(range(1, 7))
    monkeypatch.setenv("GARNET_CACHE", str(cache.parent / "straight"))
    straight, hs = run(arrays, 6)
    assert same(resumed, straight) and hr["loss"] == hs["loss"] and hr["items"] == hs["items"]


# -- policies ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def env():
    torch.manual_seed(0)
    model = build_model("grnn", PROFILE).eval()
    ds = ViewSequenceDataset(synthetic_arrays(PROFILE, 3, 0), PROFILE.data)
    return P.ActiveEnv(model, ds, 0.5, amp="off")


def test_an_interrupted_policy_resumes_to_the_same_bytes(env, cache, monkeypatch):
    cfg = P.PolicyConfig(episodes=32, batch_episodes=8)  # 4 updates

    def stop_at_3(updates, hist):
        if updates == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        P.train_policy(env, PROFILE, "single", 0, "recon@1", cfg, progress=False, checkpoint_every=2,
                       callback=stop_at_3)
    resumed, hr = P.train_policy(env, PROFILE, "single", 0, "recon@1", cfg, progress=False, checkpoint_every=2)
    assert hr["meta"]["resumed_from"] == 2 and len(hr["return"]) == 4
    again, ha = P.train_policy(env, PROFILE, "single", 0, "recon@1", cfg, progress=False)
    assert ha["meta"]["reused"] and same(again, resumed)
    monkeypatch.setenv("GARNET_CACHE", str(cache.parent / "straight"))
    straight, hs = P.train_policy(env, PROFILE, "single", 0, "recon@1", cfg, progress=False)
    assert same(resumed, straight)
    for k in ("episodes", "return", "rewards", "entropy", "loss", "advantage"):
        assert hr[k] == hs[k], k
    unsaved, _ = P.train_policy(env, PROFILE, "single", 0, "recon@1", cfg, progress=False, save=False)
    assert same(unsaved, straight)  # checkpointing changes nothing that is trained


# -- one store: every load strict, every path built in one place -------------------------------

def _calls(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node


def test_every_torch_load_is_weights_only():
    bad = []
    for path in PKG.rglob("*.py"):
        for call in _calls(path):
            f = call.func
            if isinstance(f, ast.Attribute) and f.attr == "load" and getattr(f.value, "id", "") == "torch":
                kw = {k.arg: k.value for k in call.keywords}
                if not (isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True):
                    bad.append(f"{path.name}:{call.lineno}")
    assert not bad, f"torch.load without weights_only=True: {bad}"


def test_checkpoint_paths_are_built_only_by_the_store():
    """The string "checkpoints" (the store's folder) appears in code only in checkpoints.py."""
    bad = []
    for path in PKG.rglob("*.py"):
        if path.name == "checkpoints.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.strip("/") == "checkpoints":
                bad.append(f"{path.relative_to(PKG)}:{node.lineno}")
    assert not bad, f"checkpoint paths built outside garnet_lib/checkpoints.py: {bad}"


# -- the learning-rate schedule ----------------------------------------------------------------

def test_learning_rate_schedule_shape():
    from garnet_lib.train import learning_rate

    t = get_profile("smoke").train.__class__(lr=1e-3, lr_schedule="cosine", lr_warmup=4, lr_horizon=14, lr_final=0.1)
    lrs = [learning_rate(t, s) for s in range(20)]
    assert lrs[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])  # linear warm-up
    assert lrs[4] == pytest.approx(1e-3) and lrs[9] == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))  # half-way
    assert lrs[14:] == pytest.approx([1e-4] * 6)  # the floor at and after the horizon
    assert all(a >= b for a, b in zip(lrs[3:], lrs[4:]))
    assert learning_rate(get_profile("smoke").train, 7) == get_profile("smoke").train.lr  # constant
    with pytest.raises(ValueError, match="lr_warmup"):
        t.__class__(lr_schedule="cosine", lr_warmup=5, lr_horizon=5)


def test_a_constant_rate_keeps_its_identity_and_a_schedule_is_part_of_it(arrays):
    from garnet_lib.checkpoints import run_config

    prof = get_profile("smoke")
    plain = run_config("tiny", prof, "single")
    assert not set(plain["profile"]["train"]) & {"lr_schedule", "lr_warmup", "lr_horizon", "lr_final"}
    cos = run_config("tiny", prof.with_overrides(train={"lr_schedule": "cosine", "lr_horizon": 8}), "single")
    assert cos["profile"]["train"]["lr_horizon"] == 8 and cos != plain


def test_a_chunked_scheduled_run_follows_the_straight_curve(arrays, cache, monkeypatch):
    """A cosine run to its horizon of 6, trained as 4 then extended to 6, equals one straight run."""
    def scheduled(n, **kw):
        kw.setdefault("progress", False)
        return train_model("tiny", PROFILE, "single", iterations=n, device="cpu", arrays=arrays,
                           model_fn=TinyReconstruction, checkpoint_every=2, overrides={"train": {
                               "amp": "off", "lr_schedule": "cosine", "lr_warmup": 1, "lr_horizon": 6}}, **kw)

    scheduled(4)
    chunked, hc = scheduled(6, extend=True)
    monkeypatch.setenv("GARNET_CACHE", str(cache.parent / "straight"))
    straight, hs = scheduled(6)
    assert same(chunked, straight) and hc["loss"] == hs["loss"]
    implicit, hi = train_model("tiny", PROFILE, "single", iterations=6, device="cpu", arrays=arrays,
                               model_fn=TinyReconstruction, progress=False, overrides={"train": {
                                   "amp": "off", "lr_schedule": "cosine", "lr_warmup": 1}})
    assert hi["meta"]["hash"] == hs["meta"]["hash"]  # lr_horizon 0: the run's own length, 6
