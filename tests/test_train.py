"""The training loop: learning, determinism, checkpoint resume / extend / reuse / mismatch / corruption, DDP.

The run store's length rules (a stored run of another length is refused) are tests/test_runstore.py."""
from __future__ import annotations

import json
import os
import socket
import time
import warnings

import numpy as np
import pytest
import torch

from garnet_lib.config import get_profile
from garnet_lib.utils import arrays_digest
from garnet_lib.checkpoints import (CheckpointMismatchError, RunLengthError, checkpoint_dir, parameter_digest,
                                    resolve_profile, run_config)
from garnet_lib.train import ShardedStream, main, train_model
from garnet_lib.viz import plot_history
from garnet_lib.testing import TinyReconstruction, synthetic_arrays as _synthetic_arrays

PROFILE = get_profile("smoke")
FP32 = {"amp": "off"}


class Tiny(TinyReconstruction):
    """:class:`garnet_lib.testing.TinyReconstruction` on the smoke profile."""

    def __init__(self, name=None, profile=PROFILE):
        super().__init__(name, profile)


class TinyAux(Tiny):
    """Also returns an auxiliary loss."""

    def forward(self, batch):
        out = super().forward(batch)
        out["aux_loss"] = 0.1 * (self.prior ** 2).mean()
        return out


def tiny_fn(name, profile):
    return TinyAux(name, profile) if name == "tiny_aux" else Tiny(name, profile)


def synthetic_arrays(n=12, seed=0) -> dict:
    return _synthetic_arrays(PROFILE, n, seed)


@pytest.fixture(scope="module")
def arrays(tmp_path_factory):
    """The smoke training split (12 rendered scenes), or synthetic arrays without a renderer."""
    try:
        from garnet_lib.data import get_split

        return get_split(PROFILE, "single", "train", root=tmp_path_factory.mktemp("data")).load(progress=False)
    except ImportError as e:  # renderer / shapes not importable
        warnings.warn(f"real smoke data unavailable ({e}); using synthetic arrays")
        return synthetic_arrays()


@pytest.fixture(autouse=True)
def cache(isolated_cache):
    return isolated_cache


def run(arrays, iterations, name="tiny", seed=0, train=None, **kw):
    kw.setdefault("progress", False)
    return train_model(name, PROFILE, "single", seed=seed, iterations=iterations, device="cpu", arrays=arrays,
                       model_fn=tiny_fn, overrides={"train": dict(FP32, **(train or {}))}, **kw)


def params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def assert_same_params(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ---------------------------------------------------------------------------------------------


def test_stream_is_pure_and_sharded():
    s = ShardedStream(50, batch_size=3, seed=1)
    assert s.indices(7) == ShardedStream(50, 3, 1).indices(7)
    seen = sum((s.indices(i) for i in range(50 // 3)), [])
    assert len(set(seen)) == len(seen)  # one epoch: no repeats
    r0, r1 = ShardedStream(50, 3, 1, world_size=2, rank=0), ShardedStream(50, 3, 1, world_size=2, rank=1)
    a, b = sum((r0.indices(i) for i in range(8)), []), sum((r1.indices(i) for i in range(8)), [])
    assert not set(a) & set(b)
    assert ShardedStream(50, 3, 2).indices(0) != s.indices(0)


def test_loss_decreases(arrays, cache):
    model, hist = run(arrays, 20, name="tiny_aux", train={"lr": 1e-2})
    loss = np.array(hist["loss"])
    assert len(loss) == 20 and hist["iteration"] == list(range(1, 21))
    assert loss[-5:].mean() < 0.7 * loss[:5].mean(), loss
    assert "aux" in hist["aux"] and len(hist["aux"]["aux"]) == 20
    np.testing.assert_allclose(loss, np.array(hist["occupancy_loss"]) + np.array(hist["aux"]["aux"]), rtol=1e-5)
    # the model is the trained one: its prior moved
    assert model.prior.abs().max() > 0.01 and not model.training
    (folder,) = list((cache / "checkpoints").iterdir())
    assert folder.name.startswith("smoke-single-tiny_aux-")
    cfg = run_config("tiny_aux", resolve_profile(PROFILE, {"train": {"lr": 1e-2, "amp": "off"}}), "single", seed=0,
                     data_id="arrays:" + arrays_digest(arrays))
    assert folder == checkpoint_dir(cfg)
    assert json.loads((folder / "history.json").read_text())["loss"] == hist["loss"]
    ax = plot_history(folder / "history.json")
    assert len(ax.lines) >= 2


def test_same_seed_same_history(arrays):
    _, h1 = run(arrays, 6)
    _, h2 = run(arrays, 6, retrain=True)
    assert h2["meta"]["resumed_from"] == 0 and not h2["meta"]["reused"]
    assert h1["loss"] == h2["loss"] and h1["items"] == h2["items"]
    _, h3 = run(arrays, 6, seed=1)
    assert h3["loss"] != h1["loss"] and h3["items"] != h1["items"]


def test_resume_equals_uninterrupted(arrays, tmp_path, monkeypatch):
    """A finished run of 4 extended (``extend=True``) to 8 equals 8 uninterrupted iterations."""
    m4, h4 = run(arrays, 4, checkpoint_every=2)
    assert len(h4["loss"]) == 4
    m8, h8 = run(arrays, 8, checkpoint_every=2, extend=True)
    assert h8["meta"]["resumed_from"] == 4 and h8["meta"]["extended"] and h8["iteration"] == list(range(1, 9))
    assert h8["loss"][:4] == h4["loss"]
    state = torch.load(h8["meta"]["checkpoint"], weights_only=True)
    assert state["iteration"] == 8 and state["done"] and state["target"] == 8 and state["checkpoint_every"] == 2

    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "other"))
    m8u, h8u = run(arrays, 8, checkpoint_every=100)
    assert h8u["meta"]["resumed_from"] == 0
    assert h8u["loss"] == h8["loss"]
    assert_same_params(params(m8u), params(m8))


def test_interrupted_run_resumes_from_last_checkpoint(arrays, tmp_path, monkeypatch):
    def stop_at_5(it, hist):
        if it == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(arrays, 8, checkpoint_every=2, callback=stop_at_5)
    m, h = run(arrays, 8, checkpoint_every=2)
    assert h["meta"]["resumed_from"] == 4
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path / "other"))
    mu, hu = run(arrays, 8)
    assert hu["loss"] == h["loss"]
    assert_same_params(params(mu), params(m))


def test_rerun_reuses_finished_checkpoint(arrays):
    m1, h1 = run(arrays, 4)
    path = h1["meta"]["checkpoint"]
    mtime = os.stat(path).st_mtime_ns
    m2, h2 = run(arrays, 4)
    assert h2["meta"]["reused"] and m2.calls == 0  # no forward pass at all
    assert os.stat(path).st_mtime_ns == mtime
    assert h2["loss"] == h1["loss"]
    assert_same_params(params(m1), params(m2))
    with pytest.raises(RunLengthError, match="finished run of 4 iterations, and 2 iterations were asked for"):
        run(arrays, 2)  # a longer run is never reused for a shorter request
    assert os.stat(path).st_mtime_ns == mtime
    _, h4 = run(arrays, 4, retrain=True)
    assert not h4["meta"]["reused"] and h4["loss"] == h1["loss"]


def test_mismatched_config_raises(arrays, tmp_path):
    folder = tmp_path / "fixed"
    run(arrays, 2, ckpt_dir=folder)
    with pytest.raises(CheckpointMismatchError, match="lr"):
        run(arrays, 2, ckpt_dir=folder, train={"lr": 5e-2})
    # a tampered stored config under the default folder is refused too
    _, h = run(arrays, 2)
    state = torch.load(h["meta"]["checkpoint"], weights_only=True)
    state["config"]["seed"] = 123
    torch.save(state, h["meta"]["checkpoint"])
    with pytest.raises(CheckpointMismatchError, match="seed"):
        run(arrays, 2)
    _, h2 = run(arrays, 2, retrain=True)  # retrain overwrites it
    assert not h2["meta"]["reused"]


def test_truncated_checkpoint_retrains(arrays):
    _, h1 = run(arrays, 4)
    path = h1["meta"]["checkpoint"]
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.warns(RuntimeWarning, match="unreadable"):
        _, h2 = run(arrays, 4)
    assert h2["meta"]["resumed_from"] == 0 and not h2["meta"]["reused"]
    assert h2["loss"] == h1["loss"]
    assert os.path.exists(path + ".corrupt")
    assert torch.load(path, weights_only=True)["done"]


def test_bf16_channels_last_runs(arrays):
    _, h = run(arrays, 3, train={"amp": "auto", "channels_last": True})
    assert np.all(np.isfinite(h["loss"]))


# ---------------------------------------------------------------------------------------------
# DistributedDataParallel on gloo, two processes
# ---------------------------------------------------------------------------------------------


def _ddp_worker(rank, world_size, port, cache, arrays, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank), GARNET_CACHE=cache)
    torch.set_num_threads(1)
    model, hist = train_model("tiny", PROFILE, "single", seed=0, iterations=4, device="cpu", progress=False,
                              arrays=arrays, model_fn=tiny_fn, overrides={"train": {"amp": "off", "lr": 1e-2}})
    with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as f:
        json.dump({"items": hist["items"], "loss": hist["loss"], "params": parameter_digest(model),
                   "pid": os.getpid(), "meta": hist["meta"]}, f)
    # torch 2.13's gloo sometimes aborts a worker in the interpreter's teardown, after train_model has
    # returned and destroyed the process group ("terminate called without an active exception", SIGABRT;
    # 2 of 4 runs on an AMD EPYC of family 26): the worker's work is done and written, so it leaves at once
    os._exit(0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_gloo(arrays, tmp_path, cache):
    import torch.multiprocessing as mp

    small = {k: v[:4] for k, v in arrays.items()}
    ctx = mp.start_processes(_ddp_worker, args=(2, _free_port(), str(cache), small, str(tmp_path)),
                             nprocs=2, join=False, start_method="spawn")
    deadline = time.time() + 120
    while not ctx.join(timeout=5):
        if time.time() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail("DDP run timed out after 120 s")
    r = [json.loads((tmp_path / f"rank{i}.json").read_text()) for i in range(2)]
    assert r[0]["pid"] != r[1]["pid"] and r[0]["pid"] != os.getpid()
    assert r[0]["meta"]["world_size"] == 2
    seen0, seen1 = sum(r[0]["items"], []), sum(r[1]["items"], [])
    assert len(seen0) == len(seen1) == 4 * PROFILE.train.batch_size
    assert not set(seen0) & set(seen1)  # different shards
    assert r[0]["params"] == r[1]["params"]  # replicas stayed identical
    assert r[0]["loss"] == r[1]["loss"]  # all-reduced mean loss
    ckpts = list((cache / "checkpoints").glob("*/checkpoint.pt"))
    assert len(ckpts) == 1  # only rank 0 wrote
    state = torch.load(ckpts[0], weights_only=True)
    assert state["done"] and state["iteration"] == 4 and state["config"]["world_size"] == 2


# --- initialization from finished checkpoints; the depthnet trained on its own -------------------

def test_init_from_copies_weights_and_enters_identity(arrays, cache):
    src, h_src = run(arrays, 4, train={"lr": 1e-2})
    src_params = params(src)
    # zero iterations of a new run that starts from the source: exactly the source's weights
    dst, h_dst = run(arrays, 0, train={"lr": 1e-3}, init_from=[h_src["meta"]["checkpoint"]])
    assert_same_params(params(dst), src_params)
    assert h_dst["meta"]["init"] == [f"{h_src['meta']['hash']}@4"]
    # the init is part of the identity: same run without it lives elsewhere
    _, h_plain = run(arrays, 0, train={"lr": 1e-3})
    assert h_plain["meta"]["hash"] != h_dst["meta"]["hash"]
    # a folder works as well as the file
    dst2, _ = run(arrays, 0, train={"lr": 1e-3}, init_from=[os.path.dirname(h_src["meta"]["checkpoint"])],
                  retrain=True)
    assert_same_params(params(dst2), src_params)


def test_init_from_refuses_unfinished_or_mismatched(arrays, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a finished checkpoint"):
        run(arrays, 1, init_from=[tmp_path / "nowhere"])
    # an unfinished checkpoint: interrupt a run after its first checkpoint
    def stop(it, hist):
        if it == 2:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run(arrays, 4, checkpoint_every=1, callback=stop, ckpt_dir=tmp_path / "half")
    with pytest.raises(FileNotFoundError, match="not a finished"):
        run(arrays, 1, init_from=[tmp_path / "half"])
    # weights of another architecture
    _, h = run(arrays, 2)
    with pytest.raises(ValueError, match="does not fit the model"):
        train_model("grnn", PROFILE, "single", iterations=1, device="cpu", arrays=arrays, progress=False,
                    overrides={"train": FP32}, init_from=[h["meta"]["checkpoint"]])


def test_depthnet_pretraining_learns_and_initializes_learnt_depth(arrays):
    from garnet_lib.models import build_model

    net, hist = train_model("depthnet", PROFILE, "single", iterations=12, device="cpu", arrays=arrays,
                            progress=False, overrides={"train": {"lr": 3e-3, "amp": "off"}})
    dn = np.array(hist["aux"]["depthnet"])
    assert np.all(np.array(hist["occupancy_loss"]) == 0.0)
    np.testing.assert_allclose(hist["loss"], dn, rtol=1e-6)
    assert dn[-3:].mean() < dn[:3].mean(), dn
    # its weights are exactly the depthnet of grnn_learnt_depth
    learnt, h2 = train_model("grnn_learnt_depth", PROFILE, "single", iterations=0, device="cpu", arrays=arrays,
                             progress=False, overrides={"train": FP32}, init_from=[hist["meta"]["checkpoint"]])
    ref = build_model("grnn_learnt_depth", PROFILE).state_dict()
    got, src = learnt.state_dict(), net.state_dict()
    assert set(src) < set(got)
    for k in src:
        assert torch.equal(got[k], src[k]), k
    assert any(not torch.equal(got[k], ref[k]) for k in src)


# ---------------------------------------------------------------------------------------------
# bad input: clear errors, nothing written
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, match", [
    (["--model", "grnn", "--iterations", "-5"], "--iterations: expected a positive integer"),
    (["--model", "grnn", "--iterations", "0"], "--iterations: expected a positive integer"),
    (["--model", "grnn", "--batch-size", "0"], "--batch-size: expected a positive integer"),
    (["--model", "grnn", "--lr", "abc"], "--lr: expected a positive number"),
    (["--model", "grnn", "--lr", "-1"], "--lr: expected a positive finite number"),
    (["--model", "nope"], "--model: invalid choice"),
    (["--model", "grnn", "--env", "room"], "--env: invalid choice"),
    (["--model", "grnn", "--seed", "-1"], "--seed: expected an integer >= 0"),
    (["--model", "grnn", "--pose-noise", "-5"], "--pose-noise: expected a finite number >= 0"),
    (["--model", "grnn", "--pose-noise", "5", "--pose-noise-mode", "drift"], "--pose-noise-mode: invalid choice"),
])
def test_cli_rejects_bad_arguments_as_argparse_does(argv, match, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    with pytest.raises(SystemExit) as e:
        main(argv + ["--profile", "smoke", "--no-progress"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err, err
    assert not (tmp_path / "checkpoints").exists()


def test_cli_pose_noise_reaches_the_run(tmp_path, monkeypatch, capsys):
    """``--pose-noise 5`` trains the same run as ``train_model(pose_noise=...)``: its identity has the noise."""
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    assert main(["--model", "grnn", "--profile", "smoke", "--iterations", "1", "--no-progress", "--pose-noise", "5",
                 "--pose-noise-mode", "accumulating"]) == 0
    ckpt = torch.load(next((tmp_path / "checkpoints").glob("*/checkpoint.pt")), weights_only=True)
    assert ckpt["config"]["pose_noise"] == {"sigma_deg": 5.0, "mode": "accumulating"}


def test_cli_bad_argument_exit_status_in_a_real_process(tmp_path):
    import subprocess
    import sys

    env = dict(os.environ, GARNET_CACHE=str(tmp_path))
    r = subprocess.run([sys.executable, "-m", "garnet_lib.train", "--model", "grnn", "--profile", "smoke",
                        "--iterations", "-5"], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("python -m garnet_lib.train: error: argument --iterations")
    assert "Traceback" not in r.stderr and not (tmp_path / "checkpoints").exists()


@pytest.mark.parametrize("kwargs, match", [
    ({"iterations": -5}, "iterations must be an integer >= 0"),
    ({"iterations": 2.5}, "iterations must be an integer"),
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"env": "room"}, "unknown environment 'room'"),
    ({"walks_per_scene": 0}, "walks_per_scene must be an integer >= 1"),
    ({"checkpoint_every": 0}, "checkpoint_every must be an integer >= 1"),
    ({"overrides": {"train": {"batch_size": 0}}}, "train.batch_size must be an integer >= 1"),
    ({"overrides": {"train": {"lr": -1.0}}}, "train.lr must be a positive number"),
    ({"overrides": {"trian": {"lr": 1.0}}}, "unknown config section 'trian'"),
    ({"overrides": {"train": {"learning_rate": 1.0}}}, "unknown train fields"),
    ({"init_from": "some/checkpoint.pt"}, "init_from must be a list"),
])
def test_train_model_rejects_bad_arguments(kwargs, match, tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    args = dict(env="single", iterations=2, device="cpu", progress=False)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        train_model("grnn", PROFILE, **args)
    assert not (tmp_path / "checkpoints").exists()


def test_train_model_rejects_unknown_model_name(tmp_path, monkeypatch):
    monkeypatch.setenv("GARNET_CACHE", str(tmp_path))
    with pytest.raises(ValueError, match="unknown model 'gru'; allowed: grnn"):
        train_model("gru", PROFILE, "single", iterations=1, device="cpu", progress=False)


def test_freeze_keeps_a_submodule_fixed_and_enters_identity(arrays):
    net0, h0 = run(arrays, 0)
    before = params(net0)
    net, h = run(arrays, 3, train={"freeze": ["conv"], "lr": 1e-2})
    after = params(net)
    assert torch.equal(before["conv.weight"], after["conv.weight"])  # frozen: not one step
    assert not torch.equal(before["prior"], after["prior"])  # the rest trains
    assert h["meta"]["hash"] != run(arrays, 3, train={"lr": 1e-2})[1]["meta"]["hash"]
    with pytest.raises(ValueError, match="no submodule 'decoder'.*conv"):
        run(arrays, 1, train={"freeze": ["decoder"]})
    with pytest.raises(ValueError, match="train.freeze"):
        run(arrays, 1, train={"freeze": [3]})
