"""Run identity and checkpoint files: what names a training run, where it lives, how it is read.

A training run is identified by :func:`run_config`: the profile (every field but
``train.iterations``, so that more iterations continue the same run), the environment, the model
name and version, the seed, the walks per scene and their rule (:data:`garnet_lib.camera.WALK_RULE`), the world size, the data (the cache folder's
name, which carries :data:`garnet_lib.data.GENERATOR_VERSION`, or the digest of arrays passed in)
and, for a run started from other checkpoints, their identities. Its hash names the folder
(:func:`checkpoint_dir`, the one path function):

``<cache_root()>/checkpoints/<profile>-<env>-<model>-<hash>/`` holding ``checkpoint.pt`` (model,
optimizer, iteration, history, config, hash, RNG states, ``done``) and ``history.json``.

Both files are written to a temporary name and renamed (:func:`save_checkpoint`), so an
interrupted write never leaves a truncated checkpoint under the real name; an unreadable file is
moved aside and never reused (:func:`load_checkpoint`); a stored config that differs from the
request raises :class:`CheckpointMismatchError`. The loop that writes them is
:mod:`garnet_lib.train`.
"""
from __future__ import annotations

import json
import os
import random
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .camera import WALK_RULE
from .config import Profile, config_hash, get_profile
from .data import data_identity
from .models import model_version
from .utils import arrays_digest, atomic_path, cache_root

CHECKPOINT_FORMAT = 1
DEFAULT_WALKS_PER_SCENE = 1000
DATA_SEED = 0


class CheckpointMismatchError(ValueError):
    """A checkpoint was found whose stored config/hash differs from the requested run."""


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
    """The dict that identifies a training run (hashed into the checkpoint folder name).

    ``init_id``: the identities of the checkpoints the run starts from (see ``init_from`` of
    :func:`train_model`); absent from the dict when the run starts from scratch.
    ``pose_noise``: ``{"sigma_deg", "mode"}`` of the egomotion noise the run trains with (see
    ``pose_noise`` of :func:`train_model`); absent when it trains with exact poses, so the
    identities (and hashes) of runs without it are those they always had.
    """
    prof = profile.to_dict()
    prof["train"].pop("iterations", None)  # more iterations continue the same run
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


def checkpoint_dir(cfg: dict) -> Path:
    """The folder of a run, ``cache_root()/checkpoints/<profile>-<env>-<model>-<hash>``, from its
    :func:`run_config`: the one place a checkpoint path is built."""
    return cache_root() / "checkpoints" / f"{cfg['profile']['name']}-{cfg['env']}-{cfg['model']}-{run_hash(cfg)}"


def find_runs(name: str, profile: Profile, env: str, seed: int = 0) -> list[tuple[dict, Path]]:
    """Finished plain runs of model ``name`` on ``env`` with ``profile``, whatever their ``train``
    settings: ``[(stored config, checkpoint file)]``, the most recently written first.

    "Plain": trained on the profile's cached data, from scratch, with exact poses and the default
    walks, i.e. its stored config equals :func:`run_config` of ``profile`` with the run's own
    ``train`` section. This finds, e.g., notebook 03's tuned 1D-LSTM without repeating its tuning.
    """
    found = []
    for folder in sorted((cache_root() / "checkpoints").glob(f"{profile.name}-{env}-{name}-*")):
        path = folder / "checkpoint.pt"
        state = load_checkpoint(path) if path.exists() else None
        if state is None or not state.get("done"):
            continue
        train = dict(state["config"].get("profile", {}).get("train", {}))
        try:
            prof = resolve_profile(profile, {"train": {k: v for k, v in train.items() if k != "iterations"}})
        except (ValueError, TypeError):
            continue
        want = run_config(name, prof, env, seed)
        if _normalize(state["config"]) == want and checkpoint_dir(want) == folder:
            found.append((state["config"], path, path.stat().st_mtime))
    return [(cfg, path) for cfg, path, _ in sorted(found, key=lambda t: -t[2])]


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



def save_checkpoint(path: Path, model: nn.Module, optimizer, iteration: int, history: dict, config: dict,
                    h: str, done: bool) -> None:
    """Write ``checkpoint.pt`` and ``history.json`` beside it, each atomically (temp file, rename)."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "model": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "iteration": int(iteration),
        "history": history,
        "config": config,
        "hash": h,
        "done": bool(done),
        "rng": rng_state(),
    }
    with atomic_path(path, suffix=".tmp") as tmp:
        torch.save(state, tmp)
    with atomic_path(path.parent / "history.json", suffix=".tmp") as tmp:
        tmp.write_text(json.dumps(history))


def load_checkpoint(path: Path, config: dict | None = None, h: str | None = None, rank: int = 0):
    """The stored dict, ``None`` if absent or unreadable (moved aside with a warning).

    Raises :class:`CheckpointMismatchError` if its config/hash differs from ``config``/``h``.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        missing = {"model", "optimizer", "iteration", "history", "config", "hash", "done"} - set(state)
        if missing:
            raise KeyError(f"missing keys {sorted(missing)}")
    except Exception as e:  # truncated / corrupted / not ours
        bad = path.with_name(path.name + ".corrupt")
        warnings.warn(f"checkpoint {path} is unreadable ({type(e).__name__}: {str(e)[:200]}); "
                      f"training restarts from scratch (the file is moved to {bad.name})", RuntimeWarning,
                      stacklevel=3)
        if rank == 0:
            try:
                os.replace(path, bad)
            except OSError:
                pass
        return None
    if config is not None and (state["hash"] != h or _normalize(state["config"]) != _normalize(config)):
        diff = _diff(state["config"], config)
        raise CheckpointMismatchError(
            f"checkpoint {path} was written for a different run (stored hash {state['hash']}, requested {h}); "
            f"differences (stored vs requested): {diff or 'none in the config, only the hash'}. "
            f"Refusing to reuse it: pass retrain=True to overwrite it, or use another cache folder.")
    return state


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
            p = p / "checkpoint.pt"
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
