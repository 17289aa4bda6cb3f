"""The run store: what names a trained run, where its files live, how they are written, read and resumed.

Every trained thing of the workbook goes through this module: reconstruction models, depthnets and
segmentation fine-tunes (:func:`garnet_lib.train.train_model`), the baselines' held-out records
(:func:`garnet_lib.experiments.train_until_plateau`), policies
(:func:`garnet_lib.policy.train_policy`) and tree policies (:func:`garnet_lib.policy.fit_tree_policies`).

Identity
    A reconstruction run is identified by :func:`run_config`: the profile (every field but
    ``train.iterations``: a run's length is not its identity, see below), the environment, the
    model name and version, the seed, the walks per scene and their rule
    (:data:`garnet_lib.camera.WALK_RULE`), the world size, the data (the cache folder's name, which
    carries :data:`garnet_lib.data.GENERATOR_VERSION`, or the digest of arrays passed in) and, for a
    run started from other checkpoints, their identities. A policy's identity is
    :func:`garnet_lib.policy.policy_run_config` (``"kind": "policy"``), a set of tree policies'
    :func:`garnet_lib.policy.tree_policy_run_config` (``"kind": "tree-policy"``). Its hash names the folder.
Paths
    :func:`checkpoint_dir` is the one place a run's folder is built,
    ``<cache_root()>/checkpoints/<profile>-<env>-<model or kind>-<hash>/``, and :func:`run_file` the
    one place a file in it is named: ``checkpoint.pt`` (:data:`CHECKPOINT_FILE`) and ``history.json``
    of a reconstruction run, ``policy.pt`` (:data:`POLICY_FILE`) of a policy, ``plateau.json``
    (:data:`PLATEAU_FILE`) of a held-out record, ``tree_policy.pt`` (:data:`TREE_POLICY_FILE`) of the tree
    policies fitted on one reconstruction's search trees.
Writing
    Every file is written to a temporary name and renamed (:func:`save_state`, :func:`save_json`),
    so an interrupted write never leaves a truncated file under the real name.
Reading
    :func:`read_state` loads with ``torch.load(..., weights_only=True)`` only: a file that holds
    more than tensors and plain data is refused (:class:`CheckpointMismatchError`, nothing of it
    runs); an unreadable (truncated) one is moved aside with a warning and never reused; a stored
    identity that differs from the request raises :class:`CheckpointMismatchError`
    (:func:`check_identity`).
Length and resume
    A checkpoint stores how far the run got (``iteration``: iterations or updates), its **target**
    length (``target``: what the run was asked to reach) and its chunking (``checkpoint_every``).
    :func:`plan_run` decides what a request for a length does with what is stored: a finished run of
    exactly that length is reused; an interrupted run of that target resumes from its last
    checkpoint; anything else raises :class:`RunLengthError`: a finished shorter run is continued
    only when the caller says so (``extend=True``), and a run is never cut to a shorter request nor
    silently reused for it.
"""
from __future__ import annotations

import json
import os
import pickle
import random
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .camera import WALK_RULE
from .config import LR_SCHEDULE_FIELDS, Profile, config_hash, get_profile
from .data import data_identity
from .models import model_version
from .utils import arrays_digest, atomic_path, cache_root

CHECKPOINT_FORMAT = 1
DEFAULT_WALKS_PER_SCENE = 1000
DATA_SEED = 0

#: The files of a run folder (:func:`run_file`).
CHECKPOINT_FILE = "checkpoint.pt"
HISTORY_FILE = "history.json"
POLICY_FILE = "policy.pt"
PLATEAU_FILE = "plateau.json"
BEST_FILE = "best.pt"
TREE_POLICY_FILE = "tree_policy.pt"
#: The keys every stored training state has (:func:`read_state`).
STATE_KEYS = frozenset({"model", "optimizer", "iteration", "history", "config", "hash", "done"})


class CheckpointMismatchError(ValueError):
    """A stored run differs from the requested one (identity, length), or its file is not one the
    store may load (it holds more than tensors and plain data)."""


class RunLengthError(CheckpointMismatchError):
    """A stored run of the requested identity has another length than the one asked for: a finished
    run of another length, or an interrupted run of another target (:func:`plan_run`)."""


def resolve_profile(profile, overrides: dict | None = None) -> Profile:
    """A :class:`Profile` from a profile or its name (``None``: ``$GARNET_PROFILE``), with config
    ``overrides`` ``{section: {field: value}}`` for the sections ``data``, ``model``, ``train``
    (e.g. ``{"train": {"lr": 1e-4}}``); unknown sections or fields raise ``ValueError``."""
    if profile is not None and not isinstance(profile, (str, Profile)):
        raise ValueError(f"profile must be a Profile, a profile name or None, got {type(profile).__name__}")
    p = get_profile(profile) if isinstance(profile, str) or profile is None else profile
    if overrides is not None and not isinstance(overrides, dict):
        raise ValueError(f"overrides must be a dict {{section: {{field: value}}}}, got {type(overrides).__name__}")
    overrides = {k: v for k, v in (overrides or {}).items() if v}
    return p.with_overrides(**overrides) if overrides else p


def _normalize(obj):
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def run_config(name: str, profile: Profile, env: str, seed: int = 0, walks_per_scene: int = DEFAULT_WALKS_PER_SCENE,
               world_size: int = 1, data_id: str | None = None, init_id: list | None = None,
               pose_noise: dict | None = None) -> dict:
    """The dict that identifies a training run (hashed into the checkpoint folder name). The run's
    length (``train.iterations``) is not part of it: a checkpoint stores its target length, and
    :func:`plan_run` decides what another length asks of it.

    ``init_id``: the identities of the checkpoints the run starts from (see ``init_from`` of
    :func:`train_model`); absent from the dict when the run starts from scratch.
    ``pose_noise``: ``{"sigma_deg", "mode"}`` of the egomotion noise the run trains with (see
    ``pose_noise`` of :func:`train_model`); absent when it trains with exact poses, so the
    identities (and hashes) of runs without it are those they always had.
    """
    prof = profile.to_dict()
    prof["train"].pop("iterations", None)  # the length is the checkpoint's target, not the identity
    if prof["train"].get("lr_schedule", "constant") == "constant":  # a constant rate: the identity it always had
        for k in LR_SCHEDULE_FIELDS:
            prof["train"].pop(k, None)
    cfg = {
        "format": CHECKPOINT_FORMAT,
        "profile": prof,
        "env": env,
        "model": name,
        "model_version": model_version(name),
        "seed": int(seed),
        "walks_per_scene": int(walks_per_scene),
        "walk_rule": WALK_RULE,
        "world_size": int(world_size),
        # the data cache's folder name: its config hash and the generating code's digest
        "data": data_id or data_identity(profile, env, DATA_SEED),
    }
    if init_id:
        cfg["init"] = list(init_id)
    if pose_noise:
        cfg["pose_noise"] = {"sigma_deg": float(pose_noise["sigma_deg"]), "mode": str(pose_noise["mode"])}
    return _normalize(cfg)


def run_hash(cfg: dict) -> str:
    """The short hash of a :func:`run_config` dict that names its checkpoint folder."""
    return config_hash(cfg)


def checkpoints_root() -> Path:
    """``cache_root()/checkpoints``, the folder of every run folder."""
    return cache_root() / "checkpoints"


def checkpoint_dir(cfg: dict) -> Path:
    """The folder of a run, ``cache_root()/checkpoints/<profile>-<env>-<label>-<hash>``, from its
    identity (:func:`run_config`, or a policy's ``policy_run_config``): the one place a checkpoint
    path is built. ``label``: the identity's ``model``, else its ``kind`` (``policy``)."""
    label = cfg["model"] if "model" in cfg else cfg["kind"]
    return checkpoints_root() / f"{cfg['profile']['name']}-{cfg['env']}-{label}-{run_hash(cfg)}"


def run_file(cfg: dict, name: str = CHECKPOINT_FILE) -> Path:
    """The file ``name`` (:data:`CHECKPOINT_FILE`, :data:`HISTORY_FILE`, :data:`POLICY_FILE`,
    :data:`PLATEAU_FILE`, :data:`BEST_FILE`, :data:`TREE_POLICY_FILE`) of the run identified by ``cfg``, in its :func:`checkpoint_dir`."""
    if name not in (CHECKPOINT_FILE, HISTORY_FILE, POLICY_FILE, PLATEAU_FILE, BEST_FILE, TREE_POLICY_FILE):
        raise ValueError(f"run_file: unknown file {name!r} of a run folder")
    return checkpoint_dir(cfg) / name


def data_id_of(arrays: dict | None) -> str | None:
    """The data identity of training arrays passed in explicitly (``None``: the profile's cache)."""
    return None if arrays is None else "arrays:" + arrays_digest(arrays)



def rng_state() -> dict:
    """The RNG states of torch, numpy, Python (and CUDA), as a checkpoint stores them."""
    np_state = np.random.get_state()
    st = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                  int(np_state[3]), float(np_state[4])],
        "python": list(random.getstate()[1]),
        "python_gauss": random.getstate()[2],
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    random.setstate((3, tuple(st["python"]), st["python_gauss"]))
    if "cuda" in st and torch.cuda.is_available() and len(st["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(st["cuda"])



def unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") and isinstance(model, nn.parallel.DistributedDataParallel) else model



def save_state(path: Path, state: dict) -> None:
    """``torch.save(state)`` to ``path`` atomically (a temporary file, then a rename)."""
    with atomic_path(path, suffix=".tmp") as tmp:
        torch.save(state, tmp)


def save_json(path: Path, obj, indent: int | None = None) -> None:
    """``obj`` as JSON text to ``path`` atomically (a temporary file, then a rename)."""
    with atomic_path(path, suffix=".tmp") as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=indent))


def save_checkpoint(path: Path, model: nn.Module, optimizer, iteration: int, history: dict, config: dict,
                    h: str, done: bool, target: int | None = None, checkpoint_every: int | None = None) -> None:
    """Write ``checkpoint.pt`` and ``history.json`` beside it, each atomically (temp file, rename).

    ``target``: the iterations the run was asked to reach (default ``iteration``);
    ``checkpoint_every``: its chunking. Both are stored for :func:`plan_run`."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "model": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "iteration": int(iteration),
        "target": int(iteration if target is None else target),
        "checkpoint_every": None if checkpoint_every is None else int(checkpoint_every),
        "history": history,
        "config": config,
        "hash": h,
        "done": bool(done),
        "rng": rng_state(),
    }
    save_state(path, state)
    save_json(path.parent / HISTORY_FILE, history)


def read_state(path: Path, required=STATE_KEYS, rank: int = 0, what: str = "checkpoint") -> dict | None:
    """The dict stored at ``path``, loaded with ``torch.load(..., weights_only=True)``; ``None`` if
    absent or unreadable.

    A file that holds more than tensors and plain data (it would run code when unpickled) raises
    :class:`CheckpointMismatchError` before any of it runs. An unreadable one (truncated, not a
    torch file, or missing one of the ``required`` keys) is moved aside to ``<name>.corrupt`` (by
    rank 0) with a ``RuntimeWarning``, and ``None`` is returned: the run trains from scratch.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict):
            raise TypeError(f"holds a {type(state).__name__}, not a dict")
        missing = set(required) - set(state)
        if missing:
            raise KeyError(f"missing keys {sorted(missing)}")
    except pickle.UnpicklingError as e:
        if zipfile.is_zipfile(path):  # a torch file whose pickle is not tensors and plain data
            raise CheckpointMismatchError(
                f"{what} {path} holds more than tensors and plain data; refusing to load it (loading it "
                f"could run code). Delete it, pass retrain=True to overwrite it, or use another cache folder: "
                f"{str(e).splitlines()[0][:200]}") from e
        state = _unreadable(path, e, rank, what)
    except Exception as e:  # truncated / corrupted / not ours
        state = _unreadable(path, e, rank, what)
    return state


def _unreadable(path: Path, e: Exception, rank: int, what: str) -> None:
    bad = path.with_name(path.name + ".corrupt")
    warnings.warn(f"{what} {path} is unreadable ({type(e).__name__}: {str(e)[:200]}); "
                  f"training restarts from scratch (the file is moved to {bad.name})", RuntimeWarning,
                  stacklevel=4)
    if rank == 0:
        try:
            os.replace(path, bad)
        except OSError:
            pass
    return None


def check_identity(state: dict, path: Path, config: dict, h: str, what: str = "checkpoint") -> None:
    """Raise :class:`CheckpointMismatchError` if the stored ``config``/``hash`` of ``state`` differ
    from the request's, naming the differences."""
    if state.get("hash") != h or _normalize(state.get("config")) != _normalize(config):
        diff = _diff(state.get("config"), config)
        raise CheckpointMismatchError(
            f"{what} {path} was written for a different run (stored hash {state.get('hash')}, requested {h}); "
            f"differences (stored vs requested): {diff or 'none in the config, only the hash'}. "
            f"Refusing to reuse it: pass retrain=True to overwrite it, or use another cache folder.")


def load_checkpoint(path: Path, config: dict | None = None, h: str | None = None, rank: int = 0,
                    required=STATE_KEYS, what: str = "checkpoint"):
    """The stored dict (:func:`read_state`), ``None`` if absent or unreadable (moved aside with a
    warning).

    Raises :class:`CheckpointMismatchError` if it holds more than tensors and plain data, or if
    ``config`` is given and its stored config/hash differs from ``config``/``h``.
    """
    state = read_state(path, required, rank, what)
    if state is not None and config is not None:
        check_identity(state, Path(path), config, h, what)
    return state


def stored_length(state: dict) -> tuple[int, int | None, bool]:
    """``(iteration, target, done)`` of a stored state. A checkpoint written before targets were
    stored has none: a finished one's target is its iteration count, an interrupted one's is
    unknown (``None``)."""
    it, done = int(state["iteration"]), bool(state["done"])
    target = state.get("target")
    if target is None and done:
        target = it
    return it, None if target is None else int(target), done


def plan_run(state: dict | None, target: int, extend: bool = False, path=None, unit: str = "iterations",
             extend_option: str | None = "extend=True") -> tuple[str, int]:
    """What a request for a run of length ``target`` does with the stored ``state``.

    Returns ``("new", 0)`` (nothing stored: train from scratch), ``("reuse", n)`` (a finished run of
    exactly ``target``) or ``("resume", n)`` (continue from the ``n`` stored ``unit``): an
    interrupted run of the same target, an interrupted run that recorded no target (written before
    targets were stored; it resumes to the length asked), or, with ``extend=True``, any stored run
    shorter than ``target``, finished or not (continuing it is the caller's explicit act).

    Raises :class:`RunLengthError` otherwise: a stored run longer than ``target``, or as long but
    unfinished, and, without ``extend``, a finished shorter run or an interrupted one of another
    target. The message says what is stored, what was asked and the ways on (``extend_option``:
    how the caller extends a run; ``None`` where it cannot).
    """
    if state is None:
        return "new", 0
    it, stored, done = stored_length(state)
    target = int(target)
    if done and it == target:
        return "reuse", it
    if it < target and (extend or stored is None or (not done and stored == target)):
        return "resume", it
    what = (f"a finished run of {it} {unit}" if done else
            f"an interrupted run at {it} of {stored if stored is not None else 'an unrecorded number of'} {unit}")
    ways = []
    if it < target and extend_option:
        ways.append(f"pass {extend_option} to continue it to {target}")
    if not done and stored is not None and stored > it:
        ways.append(f"ask for its own {stored} {unit} to resume it")
    ways += [f"pass retrain=True to train {target} {unit} from scratch over it", "or use another cache folder "
             "($GARNET_CACHE)"]
    raise RunLengthError(
        f"{path or 'the stored run'} holds {what}, and {target} {unit} were asked for; a stored run is never "
        f"continued, cut or reused for another length silently: {'; '.join(ways)}.")


def load_init(paths) -> tuple[dict, list[str]]:
    """Merged model state dicts of finished checkpoints, and their identities ``"<hash>@<iteration>"``.

    ``paths``: checkpoint files or folders, applied in order (later ones win on shared keys).
    Raises ``FileNotFoundError`` for a missing, unreadable or unfinished checkpoint: a run is never
    initialized from a half-trained or corrupted file.
    """
    merged, ids = {}, []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            p = p / CHECKPOINT_FILE
        state = load_checkpoint(p) if p.exists() else None
        if state is None or not state.get("done"):
            raise FileNotFoundError(f"init_from: {p} is not a finished checkpoint (train that run first)")
        merged.update(state["model"])
        ids.append(f"{state['hash']}@{int(state['iteration'])}")
    return merged, ids


def apply_init(net: nn.Module, init_state: dict) -> None:
    """Copy ``init_state`` into ``net``: every key must exist in ``net`` with the same shape."""
    own = net.state_dict()
    bad = [k for k in init_state if k not in own]
    wrong = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in init_state.items()
             if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if bad or wrong:
        raise ValueError(f"init_from does not fit the model: unknown keys {bad[:5]}"
                         f"{' ...' if len(bad) > 5 else ''}; shape mismatches {wrong[:5]}")
    with torch.no_grad():
        for k, v in init_state.items():
            own[k].copy_(v)


def _diff(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} vs {b!r}"]



def parameter_digest(model: nn.Module) -> str:
    """:func:`garnet_lib.utils.arrays_digest` of the model's state dict (names, dtypes, shapes and
    bytes), to compare replicas."""
    return arrays_digest({k: v.detach().float().cpu().contiguous().numpy()
                          for k, v in unwrap(model).state_dict().items()})
