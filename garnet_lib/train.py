"""One training loop for every model, with cached, resumable, verified checkpoints.

``train_model(name, profile, env)`` trains ``build_model(name, profile)`` on random adjacent-view
sequences of the ``env`` training split with the occupancy cross-entropy at every view (against
the ground truth of the model's ``output_frame``) plus the model's auxiliary losses, with Adam.

Checkpoints
-----------
``<cache_root()>/checkpoints/<profile>-<env>-<model>-<hash>/`` holds ``checkpoint.pt`` (model,
optimizer, iteration, history, config, hash, RNG states, ``done``) and ``history.json``. The hash
covers the profile (every field but ``train.iterations``), the environment, the model name, the
seed, the walks per scene, the world size and the data. Both files are written atomically every
``checkpoint_every`` iterations and at the end, by rank 0 only.

- A rerun with a finished checkpoint of at least the requested iterations reuses it (no data is
  even loaded) unless ``retrain=True``.
- A checkpoint with fewer iterations (interrupted, or a longer run asked for) is resumed: model,
  optimizer, RNG states and the data stream continue where they stopped, so 4 + 4 iterations equal
  8 uninterrupted ones (fp32).
- A checkpoint whose stored config or hash differs from the request raises
  :class:`CheckpointMismatchError` (never a silent reuse).
- ``init_from=[...]`` starts a run from the weights of finished checkpoints (e.g. ``grnn_learnt_depth``
  from a trained ``grnn`` and a pretrained ``depthnet``); their hashes and iterations are part of
  the run's identity, and an unfinished or unfitting source raises instead of training.
- An unreadable (e.g. truncated) checkpoint is moved aside to ``checkpoint.pt.corrupt`` with a
  warning, and training restarts from scratch.

Data order
----------
The training set is a :class:`~garnet_lib.data.ViewSequenceDataset` with ``walks_per_scene``
seeded walks per scene. Sample position ``p`` of the run (iteration ``i``, slot ``k`` of rank
``r`` among ``W`` ranks: ``p = (i * B + k) * W + r``) reads item ``perm_e[p mod N]`` of the seeded
permutation of epoch ``e = p // N``: a pure function of the iteration, so resuming continues the
same stream, and ranks read disjoint shards (DistributedSampler-style).

Distributed
-----------
Under ``torchrun`` (``WORLD_SIZE > 1``) the process group is initialized (gloo on CPU, nccl on
CUDA), the model is wrapped in ``DistributedDataParallel`` (each rank a batch of ``batch_size``:
the effective batch is ``W * batch_size``), losses in the history are averaged over ranks, and
only rank 0 writes. CLI: ``python -m garnet_lib.train --model grnn --env single --profile smoke
--iterations 4`` (or ``torchrun --nproc_per_node=2 -m garnet_lib.train ...``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import time
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from .config import Profile, config_hash, get_profile
from .models import target_for
from .models.losses import occupancy_loss
from .utils import arrays_digest, atomic_path, autocast, cache_root, default_device, seed_everything

CHECKPOINT_FORMAT = 1
DEFAULT_WALKS_PER_SCENE = 1000
DATA_SEED = 0


class CheckpointMismatchError(ValueError):
    """A checkpoint was found whose stored config/hash differs from the requested run."""


# ---------------------------------------------------------------------------------------------
# Configuration, hashing and paths
# ---------------------------------------------------------------------------------------------

def resolve_profile(profile, **overrides) -> Profile:
    """A :class:`Profile` from a profile or its name, with ``data=``/``model=``/``train=`` overrides."""
    p = get_profile(profile) if isinstance(profile, str) or profile is None else profile
    overrides = {k: v for k, v in overrides.items() if v}
    return p.with_overrides(**overrides) if overrides else p


def _normalize(obj):
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def run_config(name: str, profile: Profile, env: str, seed: int, walks_per_scene: int,
               world_size: int = 1, data_id: str | None = None, init_id: list | None = None) -> dict:
    """The dict that identifies a training run (hashed into the checkpoint folder name).

    ``init_id``: the identities of the checkpoints the run starts from (see ``init_from`` of
    :func:`train_model`); absent from the dict when the run starts from scratch.
    """
    prof = profile.to_dict()
    prof["train"].pop("iterations", None)  # more iterations continue the same run
    from .data import dataset_dir
    from .models import model_version

    cfg = {
        "format": CHECKPOINT_FORMAT,
        "profile": prof,
        "env": env,
        "model": name,
        "model_version": model_version(name),
        "seed": int(seed),
        "walks_per_scene": int(walks_per_scene),
        "world_size": int(world_size),
        # the data cache's folder name: its config hash and the generating code's digest
        "data": data_id or f"cache:{dataset_dir(profile.name, profile.data, DATA_SEED).name}",
    }
    if init_id:
        cfg["init"] = list(init_id)
    return _normalize(cfg)


def checkpoint_dir(name: str, profile, env: str, seed: int = 0, walks_per_scene: int = DEFAULT_WALKS_PER_SCENE,
                   world_size: int = 1, data_id: str | None = None, **overrides) -> Path:
    """``cache_root()/checkpoints/<profile>-<env>-<model>-<hash>``."""
    profile = resolve_profile(profile, **overrides)
    cfg = run_config(name, profile, env, seed, walks_per_scene, world_size, data_id)
    return cache_root() / "checkpoints" / f"{profile.name}-{env}-{name}-{config_hash(cfg)}"


# ---------------------------------------------------------------------------------------------
# Data order
# ---------------------------------------------------------------------------------------------

class ShardedStream:
    """Seeded shuffled sample stream, sharded over ranks; ``indices(iteration)`` is pure."""

    def __init__(self, n: int, batch_size: int, seed: int, world_size: int = 1, rank: int = 0):
        if n < 1:
            raise ValueError("empty training set")
        self.n, self.B, self.seed, self.W, self.rank = int(n), int(batch_size), int(seed), int(world_size), int(rank)
        self._perm = lru_cache(maxsize=2)(self._permutation)

    def _permutation(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED, int(epoch)]))
        return rng.permutation(self.n)

    def indices(self, iteration: int) -> list[int]:
        out = []
        for k in range(self.B):
            p = (int(iteration) * self.B + k) * self.W + self.rank
            out.append(int(self._perm(p // self.n)[p % self.n]))
        return out


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------

def auxiliary_losses(model: nn.Module, out: dict, batch: dict) -> dict:
    """Extra loss terms of a model's output, by name (all scalars, float32).

    - ``out["aux_loss"]``: a scalar, or a dict of scalars, returned by the model itself;
    - ``model.auxiliary_loss(out, batch)`` if the model defines it (scalar or dict);
    - otherwise, when the model returns depthnet outputs (``inv_depth`` and ``mask_logits``,
      ``grnn_learnt_depth``), :func:`garnet_lib.models.depthnet.depthnet_loss` against
      ``batch["depth"]``/``batch["mask"]``.
    """
    terms = {}

    def add(prefix, val):
        if isinstance(val, dict):
            for k, v in val.items():
                terms[f"{prefix}{k}"] = v.float()
        elif val is not None:
            terms[prefix.rstrip("_") or "aux"] = val.float()

    if "aux_loss" in out:
        add("aux_", out["aux_loss"])
    fn = getattr(model, "auxiliary_loss", None)
    if callable(fn):
        add("aux_", fn(out, batch))
    elif "inv_depth" in out and "mask_logits" in out:
        from .models.depthnet import depthnet_loss

        terms["depthnet"] = depthnet_loss({"inv_depth": out["inv_depth"], "mask_logits": out["mask_logits"]},
                                          batch["depth"], batch["mask"]).float()
    return terms


# ---------------------------------------------------------------------------------------------
# Helpers: devices, memory format, RNG states, distributed
# ---------------------------------------------------------------------------------------------

def to_channels_last(model: nn.Module) -> nn.Module:
    """channels_last_3d for 5-D parameters (and channels_last for 4-D ones where the model allows)."""
    try:
        model.to(memory_format=torch.channels_last_3d)  # garnet models convert 4-D and 5-D params
    except RuntimeError:  # plain modules with 4-D params: convert the 5-D ones only
        with torch.no_grad():
            for p in model.parameters():
                if p.dim() == 5:
                    p.data = p.data.contiguous(memory_format=torch.channels_last_3d)
    return model


def _rng_state() -> dict:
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


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    random.setstate((3, tuple(st["python"]), st["python_gauss"]))
    if "cuda" in st and torch.cuda.is_available() and len(st["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(st["cuda"])


def dist_env() -> tuple[int, int, int]:
    """``(world_size, rank, local_rank)`` from torchrun's environment (``(1, 0, 0)`` without)."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    return ws, rank, local


def _init_distributed(device: torch.device) -> bool:
    """Initialize the process group if needed; True if this call created it."""
    import torch.distributed as dist

    if dist.is_initialized():
        return False
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    return True


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") and isinstance(model, nn.parallel.DistributedDataParallel) else model


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------

def save_checkpoint(path: Path, model: nn.Module, optimizer, iteration: int, history: dict, config: dict,
                    h: str, done: bool) -> None:
    state = {
        "format": CHECKPOINT_FORMAT,
        "model": _unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "iteration": int(iteration),
        "history": history,
        "config": config,
        "hash": h,
        "done": bool(done),
        "rng": _rng_state(),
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


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------

def _new_history() -> dict:
    return {"iteration": [], "loss": [], "occupancy_loss": [], "aux": {}, "seconds": [], "items": []}


def train_model(name: str, profile=None, env: str = "single", seed: int = 0, iterations: int | None = None,
                retrain: bool = False, device=None, progress: bool = True, *,
                arrays: dict | None = None, model_fn: Callable | None = None,
                walks_per_scene: int = DEFAULT_WALKS_PER_SCENE, checkpoint_every: int | None = None,
                ckpt_dir: str | os.PathLike | None = None, callback: Callable | None = None,
                init_from=None, data: dict | None = None, model: dict | None = None,
                train: dict | None = None):
    """Train (or resume, or reuse) model ``name`` on ``env``'s training split.

    Args:
        name: a :func:`garnet_lib.models.build_model` name (``grnn``, ``grnn_learnt_depth``,
            ``lstm``, ``lsm``, ``lsm_depth``) or any label when ``model_fn`` is given.
        profile: a :class:`Profile` or its name (``None``: ``$GARNET_PROFILE``, default ``cpu``);
            ``data``/``model``/``train``: dicts of overrides of the profile's sections
            (e.g. ``train={"lr": 1e-4, "amp": "off"}``).
        iterations: total optimizer steps (default ``profile.train.iterations``).
        retrain: ignore (and overwrite) any checkpoint.
        device: default :func:`default_device` (``cuda:LOCAL_RANK`` under torchrun on CUDA).
        arrays: training arrays (as :meth:`SplitCache.load` returns); default the cached split.
            Their digest enters the hash.
        model_fn: ``model_fn(name, profile) -> nn.Module`` instead of ``build_model``.
        walks_per_scene: seeded walks per scene in the training dataset.
        checkpoint_every: iterations between checkpoints (default ``max(50, 2 * log_every)``).
        ckpt_dir: the checkpoint folder (default :func:`checkpoint_dir`).
        callback: ``callback(iteration, history)`` after each step (raise to stop).
        init_from: finished checkpoints (files or folders) whose weights initialize the model
            (merged in order; e.g. a trained ``grnn`` and a pretrained ``depthnet`` for
            ``grnn_learnt_depth``); their hashes and iterations enter the run's identity.

    Returns ``(model, history)``: the unwrapped model in eval mode, and a dict of per-iteration
    lists ``iteration``, ``loss`` (total), ``occupancy_loss``, ``aux`` ``{term: [...]}``,
    ``seconds``, ``items`` (the dataset indices of rank 0), plus ``meta``.
    """
    prof = resolve_profile(profile, data=data, model=model, train=train)
    tcfg = prof.train
    iterations = int(tcfg.iterations if iterations is None else iterations)
    ws, rank, local_rank = dist_env()
    distributed = ws > 1
    if device is None:
        device = default_device()
        if distributed and device.type == "cuda":
            device = torch.device("cuda", local_rank)
    device = torch.device(device)
    if device.type == "cuda" and device.index is not None:
        torch.cuda.set_device(device)
    created_group = _init_distributed(device) if distributed else False
    try:
        return _train(name, prof, env, seed, iterations, retrain, device, progress and rank == 0, arrays,
                      model_fn, walks_per_scene, checkpoint_every, ckpt_dir, callback, ws, rank, init_from)
    finally:
        if created_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train(name, prof, env, seed, iterations, retrain, device, progress, arrays, model_fn, walks_per_scene,
           checkpoint_every, ckpt_dir, callback, ws, rank, init_from=None):
    import torch.distributed as dist
    from tqdm.auto import tqdm

    from .data import ViewSequenceDataset, collate, get_split

    tcfg = prof.train
    distributed = ws > 1
    data_id = None if arrays is None else "arrays:" + arrays_digest(arrays)
    init_state, init_id = load_init(init_from) if init_from else (None, None)
    cfg = run_config(name, prof, env, seed, walks_per_scene, ws, data_id, init_id)
    h = config_hash(cfg)
    folder = Path(ckpt_dir) if ckpt_dir is not None else \
        cache_root() / "checkpoints" / f"{prof.name}-{env}-{name}-{h}"
    ckpt_path = folder / "checkpoint.pt"
    checkpoint_every = int(checkpoint_every or max(50, 2 * tcfg.log_every))

    state = None if retrain else load_checkpoint(ckpt_path, cfg, h, rank)
    if distributed:
        dist.barrier()  # everyone has read the checkpoint before rank 0 may overwrite it

    seed_everything(seed)
    if model_fn is None:
        from .models import build_model

        net = build_model(name, prof)
    else:
        net = model_fn(name, prof)
    if init_state is not None:
        apply_init(net, init_state)
    net = net.to(device)
    if tcfg.channels_last:
        to_channels_last(net)
    optimizer = torch.optim.Adam(net.parameters(), lr=tcfg.lr)
    history = _new_history()
    start = 0
    if state is not None:
        net.load_state_dict(state["model"])
        history = state["history"]
        start = int(state["iteration"])
        if start >= iterations:
            if start > iterations:
                warnings.warn(f"checkpoint {ckpt_path} has {start} iterations, more than the {iterations} asked "
                              f"for; reusing it (retrain=True trains exactly {iterations})", stacklevel=3)
            history.setdefault("meta", {}).update(reused=True, checkpoint=str(ckpt_path))
            return net.eval(), history
        optimizer.load_state_dict(state["optimizer"])
        if "rng" in state:
            _set_rng_state(state["rng"])
    history["meta"] = {"name": name, "profile": prof.name, "env": env, "seed": int(seed), "hash": h,
                       "checkpoint": str(ckpt_path), "resumed_from": start, "target_iterations": iterations,
                       "world_size": ws, "device": str(device), "reused": False,
                       "amp": tcfg.amp, "channels_last": bool(tcfg.channels_last), "init": init_id}

    # data: rank 0 renders/caches first, the others then read the cache
    if arrays is None:
        split = get_split(prof, env, "train", seed=DATA_SEED)
        if distributed:
            if rank == 0:
                split.ensure(progress=progress)
            dist.barrier()
        arrays = split.load(progress=progress)
    dataset = ViewSequenceDataset(arrays, prof.data, seq_len=prof.data.seq_len,
                                  walks_per_scene=walks_per_scene, seed=seed)
    stream = ShardedStream(len(dataset), tcfg.batch_size, seed, ws, rank)

    model_ = net
    if distributed:
        # size-1 dims make channels_last_3d strides ambiguous; DDP copies such grads (harmless)
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        model_ = nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    model_.train()
    bar = tqdm(total=iterations, initial=start, desc=f"train {name}/{env}", disable=not progress)
    it = start
    try:
        while it < iterations:
            t0 = time.perf_counter()
            idx = stream.indices(it)
            batch = {k: v.to(device, non_blocking=True) for k, v in collate([dataset[i] for i in idx]).items()}
            with autocast(device, tcfg.amp):
                out = model_(batch)
            aux = auxiliary_losses(net, out, batch)
            if "occupancy_logits" in out:
                occ = occupancy_loss(out["occupancy_logits"].float(), target_for(net, batch), tcfg.pos_weight)
                loss = occ + sum(aux.values()) if aux else occ
            elif aux:  # a part trained on its own (the depthnet): its auxiliary losses only
                occ = torch.zeros((), device=device)
                loss = sum(aux.values())
            else:
                raise ValueError(f"model {name!r} returned neither occupancy_logits nor an auxiliary loss")
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {loss.item()} at iteration {it} of {name}/{env}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            it += 1
            vals = torch.stack([loss.detach(), occ.detach()] + [v.detach() for v in aux.values()]).float()
            if distributed:
                dist.all_reduce(vals)
                vals /= ws
            vals = vals.cpu().tolist()
            history["iteration"].append(it)
            history["loss"].append(vals[0])
            history["occupancy_loss"].append(vals[1])
            for k, v in zip(aux, vals[2:]):
                history["aux"].setdefault(k, []).append(v)
            history["seconds"].append(time.perf_counter() - t0)
            history["items"].append(idx)
            bar.update(1)
            if it % max(1, tcfg.log_every) == 0 or it == iterations:
                bar.set_postfix(loss=f"{np.mean(history['loss'][-tcfg.log_every:]):.4f}")
            if rank == 0 and (it % checkpoint_every == 0 or it == iterations):
                save_checkpoint(ckpt_path, net, optimizer, it, history, cfg, h, done=it >= iterations)
            if callback is not None:
                callback(it, history)
    finally:
        bar.close()
    if distributed:
        dist.barrier()
    return net.eval(), history


def load_trained(name: str, profile=None, env: str = "single", seed: int = 0, device=None, **kwargs):
    """The model of a finished checkpoint (``FileNotFoundError`` if there is none); no training."""
    iterations = kwargs.pop("iterations", None)
    prof = resolve_profile(profile, data=kwargs.pop("data", None), model=kwargs.pop("model", None),
                           train=kwargs.pop("train", None))
    walks = kwargs.pop("walks_per_scene", DEFAULT_WALKS_PER_SCENE)
    arrays = kwargs.pop("arrays", None)
    data_id = None if arrays is None else "arrays:" + arrays_digest(arrays)
    cfg = run_config(name, prof, env, seed, walks, 1, data_id)
    h = config_hash(cfg)
    path = cache_root() / "checkpoints" / f"{prof.name}-{env}-{name}-{h}" / "checkpoint.pt"
    state = load_checkpoint(path, cfg, h)
    if state is None or not state["done"] or (iterations is not None and state["iteration"] < iterations):
        raise FileNotFoundError(f"no finished checkpoint for {name}/{env} at {path}")
    return train_model(name, prof, env, seed, iterations=state["iteration"], device=device, progress=False,
                       arrays=arrays, walks_per_scene=walks, **kwargs)


# ---------------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------------

def _smooth(y, k: int) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    if k <= 1 or len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[k:] - c[:-k]) / k
    return np.concatenate([np.cumsum(y[:k - 1]) / np.arange(1, k), out])


def plot_history(history: dict | str | os.PathLike, ax=None, smooth: int | None = None, label: str | None = None,
                 log: bool = True):
    """Training loss against iteration (raw, faint; moving average of ``smooth`` steps, solid).

    ``history`` is a history dict or the path of a ``history.json``. Returns the axes.
    """
    import matplotlib.pyplot as plt

    if not isinstance(history, dict):
        history = json.loads(Path(history).read_text())
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.2))
    it = np.asarray(history["iteration"])
    k = smooth or max(1, len(it) // 30)
    series = [("total", history["loss"])]
    if history.get("aux"):
        if any(v != 0 for v in history["occupancy_loss"]):  # a part trained alone has no occupancy term
            series.append(("occupancy", history["occupancy_loss"]))
        series += [(k_, v) for k_, v in history["aux"].items()]
    prefix = f"{label}: " if label else ""
    for i, (nm, y) in enumerate(series):
        line, = ax.plot(it, _smooth(y, k), label=prefix + nm, lw=1.5 if i == 0 else 1.0)
        ax.plot(it, y, color=line.get_color(), alpha=0.2, lw=0.6)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    if log:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m garnet_lib.train", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="grnn, grnn_learnt_depth, lstm, lsm, lsm_depth")
    ap.add_argument("--env", default="single", choices=["single", "multi"])
    ap.add_argument("--profile", default=None, help="smoke, cpu or paper (default $GARNET_PROFILE or cpu)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--amp", choices=["auto", "off", "bf16"], default=None)
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--walks-per-scene", type=int, default=DEFAULT_WALKS_PER_SCENE)
    ap.add_argument("--checkpoint-every", type=int, default=None)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--report", default=None,
                    help="write <report>.rank<r>.json per rank: final loss, items seen, parameter digest")
    args = ap.parse_args(argv)
    train_over = {k: v for k, v in {"lr": args.lr, "batch_size": args.batch_size, "amp": args.amp}.items()
                  if v is not None}
    ws, rank, _ = dist_env()
    net, hist = train_model(args.model, args.profile, args.env, seed=args.seed, iterations=args.iterations,
                            retrain=args.retrain, device=args.device, progress=not args.no_progress,
                            walks_per_scene=args.walks_per_scene, checkpoint_every=args.checkpoint_every,
                            train=train_over or None)
    if args.report:
        rep = {"rank": rank, "world_size": ws, "loss": hist["loss"], "items": hist["items"],
               "params": parameter_digest(net)}
        Path(f"{args.report}.rank{rank}.json").write_text(json.dumps(rep))
    if rank == 0:
        last = hist["loss"][-1] if hist["loss"] else math.nan
        print(f"{args.model}/{args.env}: {len(hist['loss'])} iterations, last loss {last:.5f}; "
              f"checkpoint {hist['meta']['checkpoint']}")
    return 0


def parameter_digest(model: nn.Module) -> str:
    """sha256 of the model's state dict (names, shapes and bytes), to compare replicas."""
    import hashlib

    hsh = hashlib.sha256()
    for k, v in sorted(_unwrap(model).state_dict().items()):
        hsh.update(k.encode())
        hsh.update(v.detach().cpu().contiguous().numpy().tobytes())
    return hsh.hexdigest()


if __name__ == "__main__":
    raise SystemExit(main())
