"""One training loop for every model, with cached, resumable, verified checkpoints.

``train_model(name, profile, env)`` trains ``build_model(name, profile)`` on random adjacent-view
sequences of the ``env`` training split with the occupancy cross-entropy at every view (against
the ground truth of the model's ``output_frame``) plus the model's auxiliary losses, with Adam.

Checkpoints
-----------
Run identity, paths and checkpoint files are the run store, :mod:`garnet_lib.checkpoints` (the
folder of a run is ``<cache_root()>/checkpoints/<profile>-<env>-<model>-<hash>/``). The loop
writes them every ``checkpoint_every`` iterations and at the end, by rank 0 only, each with the
run's target length (``iterations``) and that chunking. What a request for ``iterations`` does with
a stored run is :func:`garnet_lib.checkpoints.plan_run`'s rule:

- a finished checkpoint of exactly ``iterations`` is reused (no data is even loaded) unless
  ``retrain=True``;
- an interrupted checkpoint of the same target is resumed: model, optimizer, RNG states and the
  data stream continue where they stopped, so a run stopped at 4 of 8 and resumed equals 8
  uninterrupted iterations (fp32);
- a finished shorter run is continued to ``iterations`` only with ``extend=True`` (then 4 + 4
  iterations equal 8 uninterrupted ones too); any other length (a longer run, a shorter one
  without ``extend``, an interrupted run of another target) raises :class:`RunLengthError`,
  saying what is stored and what was asked, and leaves the checkpoint untouched;
- a checkpoint whose stored config or hash differs from the request raises
  :class:`CheckpointMismatchError` (never a silent reuse), as does one that holds more than
  tensors and plain data (it is never unpickled);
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
--iterations 4`` (or ``torchrun --nproc_per_node=2 -m garnet_lib.train ...``); bad arguments are
reported as argparse does (one line, exit status 2).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from .checkpoints import (CHECKPOINT_FILE, DATA_SEED, DEFAULT_WALKS_PER_SCENE, CheckpointMismatchError,  # noqa: F401
                          RunLengthError, apply_init, checkpoint_dir, data_id_of, load_checkpoint, load_init,
                          parameter_digest, plan_run, resolve_profile, run_config, run_hash, save_checkpoint,
                          set_rng_state, unwrap)
from .config import ALL_ENVIRONMENTS, Profile
from .data import ViewSequenceDataset, collate, get_split
from .models import MODEL_NAMES, PRETRAIN_NAMES, SEGMENTATION_NAMES, target_for
from .models.losses import occupancy_loss
from .progress import progress_bar
from .utils import autocast, default_device, seed_everything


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
        return [index for _, index in self.draws(iteration)]

    def draws(self, iteration: int) -> list[tuple[int, int]]:
        """``(epoch, dataset index)`` of each slot of this rank's batch at ``iteration``: every index
        is drawn once per epoch, so the pair names one draw of the stream (pose noise is keyed by it)."""
        out = []
        for k in range(self.B):
            p = (int(iteration) * self.B + k) * self.W + self.rank
            out.append((p // self.n, int(self._perm(p // self.n)[p % self.n])))
        return out


# ---------------------------------------------------------------------------------------------
# Egomotion noise while training (the paper's Table 5, notebook 06)
# ---------------------------------------------------------------------------------------------

#: Salt of the pose-noise seeds, so that they never coincide with the stream's or the walks'.
POSE_NOISE_SALT = 0x9E5E


def normalize_pose_noise(pose_noise) -> dict | None:
    """``pose_noise`` of :func:`train_model` as ``{"sigma_deg": float, "mode": str}``, or ``None``
    for exact poses (``None``, or ``sigma_deg == 0``: the noise-free run itself).

    ``pose_noise``: ``{"sigma_deg": degrees >= 0, "mode": "independent" | "accumulating"}`` (``mode``
    defaults to ``independent``, the paper's training noise). Raises ``ValueError`` otherwise.
    """
    from .unproject import check_noise

    if pose_noise is None:
        return None
    if not isinstance(pose_noise, dict) or "sigma_deg" not in pose_noise \
            or set(pose_noise) - {"sigma_deg", "mode"}:
        raise ValueError(f"pose_noise must be a dict {{'sigma_deg': degrees, 'mode': 'independent' | "
                         f"'accumulating'}}, got {pose_noise!r}")
    sigma, mode = pose_noise["sigma_deg"], pose_noise.get("mode", "independent")
    check_noise(sigma, mode)
    return None if float(sigma) == 0.0 else {"sigma_deg": float(sigma), "mode": str(mode)}


def training_pose_noise(pose_noise: dict, seed: int, draws, T: int) -> torch.Tensor:
    """``(B, T, 2)`` float32 degrees of egomotion noise for one training batch (first view zero).

    Row ``k`` is :func:`garnet_lib.unproject.noise_angles` of ``SeedSequence([seed, POSE_NOISE_SALT,
    epoch, index])`` for ``draws[k] = (epoch, index)`` (:meth:`ShardedStream.draws`): fresh noise for
    every sequence the stream draws, and a pure function of the run's seed and position, so a resumed
    run continues with the very same noise.
    """
    from .unproject import noise_angles

    rows = [noise_angles(np.random.default_rng(np.random.SeedSequence([int(seed), POSE_NOISE_SALT, int(e), int(i)])),
                         1, T, pose_noise["sigma_deg"], pose_noise["mode"]) for e, i in draws]
    return torch.cat(rows, dim=0)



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



def freeze_modules(net: nn.Module, names) -> None:
    """Fix the weights of the submodules ``names`` (``train.freeze``): no gradient, no optimizer
    step. Raises ``ValueError`` naming the model's top-level submodules for an unknown name."""
    modules = dict(net.named_modules())
    for n in names:
        if n not in modules or not n:
            raise ValueError(f"train.freeze: {type(net).__name__} has no submodule {n!r}; "
                             f"its top-level submodules: {', '.join(k for k, _ in net.named_children())}")
        modules[n].requires_grad_(False)


def learning_rate(tcfg, step: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based) under ``tcfg``'s schedule
    (:class:`garnet_lib.config.TrainConfig`): ``lr`` when constant; with ``cosine``, ``lr * (step + 1)
    / lr_warmup`` during the warm-up, then ``lr * (f + (1 - f) * (1 + cos(pi * p)) / 2)`` with ``p``
    the fraction of the decay done (``(step - lr_warmup) / (lr_horizon - lr_warmup)``, at most 1) and
    ``f = lr_final``. A function of the step alone, so a resumed or extended run follows the curve
    of a straight one."""
    if tcfg.lr_schedule == "constant":
        return float(tcfg.lr)
    if tcfg.lr_horizon < 1:
        raise ValueError("a cosine schedule needs train.lr_horizon >= 1 (train_model sets it to the run's length)")
    step = int(step)
    if step < tcfg.lr_warmup:
        return float(tcfg.lr) * (step + 1) / tcfg.lr_warmup
    done = min(1.0, (step - tcfg.lr_warmup) / max(1, tcfg.lr_horizon - tcfg.lr_warmup))
    f = float(tcfg.lr_final)
    return float(tcfg.lr) * (f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * done)))


def training_step(model_: nn.Module, net: nn.Module, batch: dict, optimizer, tcfg, device, where: str = ""):
    """One optimizer step of :func:`train_model`: forward under ``tcfg.amp``'s autocast, the
    occupancy loss (``tcfg.pos_weight``) plus :func:`auxiliary_losses`, backward, ``optimizer.step()``.

    ``model_``: the module called (``net`` itself, or its DDP wrapper); ``batch``: a collated batch
    on ``device``. Returns ``(loss, occupancy_loss, aux)``, still attached to the graph (a model
    without ``occupancy_logits``, the depthnet trained alone, has an occupancy loss of 0). A
    non-finite loss raises ``FloatingPointError`` naming ``where``."""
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
        raise ValueError(f"model {type(net).__name__} returned neither occupancy_logits nor an auxiliary loss")
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite loss {loss.item()} at {where or 'a training step'}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss, occ, aux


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



# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------

def _new_history() -> dict:
    return {"iteration": [], "loss": [], "occupancy_loss": [], "aux": {}, "seconds": [], "items": []}


def _check_int(value, name: str, minimum: int, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}{' or None' if allow_none else ''}, got {value!r}")


def check_train_args(name, env: str, seed, iterations, walks_per_scene, checkpoint_every, model_fn, init_from) -> None:
    """Raise ``ValueError`` saying what is allowed when an argument of :func:`train_model` is off."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"model name must be a non-empty string, got {name!r}")
    if model_fn is None and name not in MODEL_NAMES + SEGMENTATION_NAMES + PRETRAIN_NAMES:
        raise ValueError(f"unknown model {name!r}; allowed: {', '.join(MODEL_NAMES + SEGMENTATION_NAMES + PRETRAIN_NAMES)} "
                         f"(or pass model_fn to train a model of your own)")
    if env not in ALL_ENVIRONMENTS:
        raise ValueError(f"unknown environment {env!r}; allowed: {', '.join(ALL_ENVIRONMENTS)}")
    _check_int(seed, "seed", 0)
    _check_int(iterations, "iterations", 0, allow_none=True)
    _check_int(walks_per_scene, "walks_per_scene", 1)
    _check_int(checkpoint_every, "checkpoint_every", 1, allow_none=True)
    if model_fn is not None and not callable(model_fn):
        raise ValueError(f"model_fn must be callable (name, profile) -> nn.Module, got {type(model_fn).__name__}")
    if init_from is not None and (isinstance(init_from, (str, os.PathLike)) or not hasattr(init_from, "__iter__")):
        raise ValueError(f"init_from must be a list of checkpoint files or folders, got {init_from!r}")


def train_model(name: str, profile=None, env: str = "single", seed: int = 0, iterations: int | None = None,
                retrain: bool = False, device=None, progress: bool = True, *,
                overrides: dict | None = None, arrays: dict | None = None, model_fn: Callable | None = None,
                walks_per_scene: int = DEFAULT_WALKS_PER_SCENE, checkpoint_every: int | None = None,
                ckpt_dir: str | os.PathLike | None = None, callback: Callable | None = None,
                init_from=None, pose_noise: dict | None = None, extend: bool = False):
    """Train (or resume, or reuse, or extend) model ``name`` on ``env``'s training split.

    This is also the way to *get* a trained model: with a finished checkpoint of the same run
    (same arguments), it loads it and returns at once, without loading any data.

    Args:
        name: a :func:`garnet_lib.models.build_model` name (``grnn``, ``grnn_learnt_depth``,
            ``lstm``, ``lsm``, ``lsm_depth``, ``depthnet``) or any label when ``model_fn`` is given.
        profile: a :class:`Profile` or its name (``None``: ``$GARNET_PROFILE``, default ``cpu``).
        iterations: total optimizer steps, ``>= 0`` (default ``profile.train.iterations``; 0 with
            ``init_from`` gives the initialized model, untrained): the run's target length. A stored
            run of another length raises :class:`RunLengthError` (see ``extend``).
        retrain: ignore (and overwrite) any checkpoint.
        extend: continue a stored shorter run (finished, or interrupted with another target) to
            ``iterations``, the same bytes as a straight run of ``iterations``. Without it, such a
            run raises :class:`RunLengthError`: lengthening a run is always the caller's explicit act.
        device: default :func:`default_device` (``cuda:LOCAL_RANK`` under torchrun on CUDA).
        overrides: config overrides ``{section: {field: value}}`` of the profile's ``data``,
            ``model`` and ``train`` sections, e.g. ``{"train": {"lr": 1e-4, "amp": "off"}}``.
        arrays: training arrays (as :meth:`SplitCache.load` returns); default the cached split.
            Their digest enters the hash.
        model_fn: ``model_fn(name, profile) -> nn.Module`` instead of ``build_model``.
        walks_per_scene: seeded walks per scene in the training dataset (``>= 1``).
        checkpoint_every: iterations between checkpoints (default ``max(50, 2 * log_every)``);
            stored with the checkpoint, it never changes what is trained.
        ckpt_dir: the checkpoint folder (default :func:`garnet_lib.checkpoints.checkpoint_dir`).
        callback: ``callback(iteration, history)`` after each step (raise to stop).
        init_from: finished checkpoints (files or folders) whose weights initialize the model
            (merged in order; e.g. a trained ``grnn`` and a pretrained ``depthnet`` for
            ``grnn_learnt_depth``); their hashes and iterations enter the run's identity.
        pose_noise: train with egomotion noise, ``{"sigma_deg": degrees, "mode": "independent" |
            "accumulating"}`` (:func:`normalize_pose_noise`): every training sequence gets fresh,
            seeded noise (:func:`training_pose_noise`) as ``batch["angle_noise"]``, the error of the
            pose the model is given (images, ground truth and the first view stay exact). It enters
            the run's identity only when set (sigma > 0), so a noisy run never reuses a clean one.

    Returns ``(model, history)``: the unwrapped model in eval mode, and a dict of per-iteration
    lists ``iteration``, ``loss`` (total), ``occupancy_loss``, ``aux`` ``{term: [...]}``,
    ``seconds``, ``items`` (the dataset indices of rank 0), plus ``meta``.
    Raises ``ValueError`` (saying what is allowed) for a bad argument, :class:`RunLengthError` for a
    stored run of another length, :class:`CheckpointMismatchError` for one of another identity.
    """
    check_train_args(name, env, seed, iterations, walks_per_scene, checkpoint_every, model_fn, init_from)
    if not isinstance(extend, bool):
        raise ValueError(f"extend must be True or False, got {extend!r}")
    pose_noise = normalize_pose_noise(pose_noise)
    prof = resolve_profile(profile, overrides)
    tcfg = prof.train
    iterations = int(tcfg.iterations if iterations is None else iterations)
    if tcfg.lr_schedule != "constant" and tcfg.lr_horizon == 0:  # the schedule spans this run: part of its identity
        prof = prof.with_overrides(train={"lr_horizon": max(iterations, tcfg.lr_warmup + 1)})
        tcfg = prof.train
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
                      model_fn, walks_per_scene, checkpoint_every, ckpt_dir, callback, ws, rank, init_from,
                      pose_noise, extend)
    finally:
        if created_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train(name, prof, env, seed, iterations, retrain, device, progress, arrays, model_fn, walks_per_scene,
           checkpoint_every, ckpt_dir, callback, ws, rank, init_from=None, pose_noise=None, extend=False):
    import torch.distributed as dist

    tcfg = prof.train
    distributed = ws > 1
    init_state, init_id = load_init(init_from) if init_from else (None, None)
    cfg = run_config(name, prof, env, seed, walks_per_scene, ws, data_id_of(arrays), init_id, pose_noise)
    h = run_hash(cfg)
    folder = Path(ckpt_dir) if ckpt_dir is not None else checkpoint_dir(cfg)
    ckpt_path = folder / CHECKPOINT_FILE
    checkpoint_every = int(checkpoint_every or max(50, 2 * tcfg.log_every))

    state = None if retrain else load_checkpoint(ckpt_path, cfg, h, rank)
    if distributed:
        dist.barrier()  # everyone has read the checkpoint before rank 0 may overwrite it
    action, start = plan_run(state, iterations, extend, ckpt_path)  # raises before anything is written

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
    freeze_modules(net, tcfg.freeze)
    optimizer = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=tcfg.lr)
    history = _new_history()
    if state is not None:
        net.load_state_dict(state["model"])
        history = state["history"]
        if action == "reuse":
            history.setdefault("meta", {}).update(reused=True, checkpoint=str(ckpt_path))
            return net.eval(), history
        optimizer.load_state_dict(state["optimizer"])
        if "rng" in state:
            set_rng_state(state["rng"])
    history["meta"] = {"name": name, "profile": prof.name, "env": env, "seed": int(seed), "hash": h,
                       "checkpoint": str(ckpt_path), "resumed_from": start, "target_iterations": iterations,
                       "extended": bool(state is not None and (state["done"] or
                                                               state.get("target") not in (None, iterations))),
                       "world_size": ws, "device": str(device), "reused": False,
                       "amp": tcfg.amp, "channels_last": bool(tcfg.channels_last), "init": init_id,
                       "pose_noise": pose_noise}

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
    bar = progress_bar(total=iterations, initial=start, desc=f"train {name}/{env}", disable=not progress)
    it = start
    try:
        while it < iterations:
            t0 = time.perf_counter()
            draws = stream.draws(it)
            idx = [i for _, i in draws]
            batch = collate([dataset[i] for i in idx])
            if pose_noise is not None:
                batch["angle_noise"] = training_pose_noise(pose_noise, seed, draws, dataset.T)
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(tcfg, it)
            loss, occ, aux = training_step(model_, net, batch, optimizer, tcfg, device,
                                           where=f"iteration {it} of {name}/{env}")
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
                save_checkpoint(ckpt_path, net, optimizer, it, history, cfg, h, done=it >= iterations,
                                target=iterations, checkpoint_every=checkpoint_every)
            if callback is not None:
                callback(it, history)
    finally:
        bar.close()
    if distributed:
        dist.barrier()
    return net.eval(), history



# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def _int_at_least(minimum: int, what: str):
    """An argparse type: an integer ``>= minimum``, with a message saying so."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive integer (>= 1)")
_non_negative_int = _int_at_least(0, "an integer >= 0")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return v


def _non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from .config import PROFILES

    ap = argparse.ArgumentParser(prog="python -m garnet_lib.train", description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, choices=MODEL_NAMES + SEGMENTATION_NAMES + PRETRAIN_NAMES)
    ap.add_argument("--env", default="single", choices=list(ALL_ENVIRONMENTS))
    ap.add_argument("--profile", default=None, choices=list(PROFILES),
                    help="default $GARNET_PROFILE or cpu")
    ap.add_argument("--seed", type=_non_negative_int, default=0)
    ap.add_argument("--iterations", type=_positive_int, default=None, help="default: the profile's")
    ap.add_argument("--lr", type=_positive_float, default=None)
    ap.add_argument("--batch-size", type=_positive_int, default=None)
    ap.add_argument("--amp", choices=["auto", "off", "bf16"], default=None)
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--extend", action="store_true",
                    help="continue a stored shorter run of the same identity to --iterations")
    ap.add_argument("--device", default=None, help="e.g. cpu, cuda, cuda:1 (default: cuda if available)")
    ap.add_argument("--walks-per-scene", type=_positive_int, default=DEFAULT_WALKS_PER_SCENE)
    ap.add_argument("--checkpoint-every", type=_positive_int, default=None)
    ap.add_argument("--pose-noise", type=_non_negative_float, default=None, metavar="SIGMA_DEG",
                    help="train with egomotion noise of this sigma (degrees; notebook 06)")
    ap.add_argument("--pose-noise-mode", choices=["independent", "accumulating"], default="independent")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--report", default=None,
                    help="write <report>.rank<r>.json per rank: final loss, items seen, parameter digest")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.device is not None:
        try:
            dev = torch.device(args.device)
        except RuntimeError as e:
            ap.error(f"argument --device: {e}")
        if dev.type == "cuda" and not torch.cuda.is_available():
            ap.error(f"argument --device: {args.device!r} asked for, but CUDA is not available here")
    train_over = {k: v for k, v in {"lr": args.lr, "batch_size": args.batch_size, "amp": args.amp}.items()
                  if v is not None}
    ws, rank, _ = dist_env()
    try:
        net, hist = train_model(args.model, args.profile, args.env, seed=args.seed, iterations=args.iterations,
                                retrain=args.retrain, extend=args.extend, device=args.device,
                                progress=not args.no_progress,
                                walks_per_scene=args.walks_per_scene, checkpoint_every=args.checkpoint_every,
                                overrides={"train": train_over} if train_over else None,
                                pose_noise=None if args.pose_noise is None else
                                {"sigma_deg": args.pose_noise, "mode": args.pose_noise_mode})
    except (ValueError, CheckpointMismatchError, FileNotFoundError) as e:
        ap.error(str(e))
    if args.report:
        rep = {"rank": rank, "world_size": ws, "loss": hist["loss"], "items": hist["items"],
               "params": parameter_digest(net)}
        Path(f"{args.report}.rank{rank}.json").write_text(json.dumps(rep))
    if rank == 0:
        last = f"{hist['loss'][-1]:.5f}" if hist["loss"] else "n/a"
        print(f"{args.model}/{args.env}: {len(hist['loss'])} iterations, last loss {last}; "
              f"checkpoint {hist['meta']['checkpoint']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
