"""REINFORCE: the policy's configuration, the leave-one-out baseline, the loss, and the training run in the run store.

See :mod:`garnet_lib.policy` for the method as a whole."""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..checkpoints import (POLICY_FILE, load_checkpoint, plan_run, rng_state, run_file, save_state,
                          set_rng_state)
from ..config import config_hash
from ..data import dataset_dir
from ..models.policy import PolicyNet
from ..progress import progress_bar
from ..utils import autocast, seed_everything

from .env import ActiveEnv, masked_distribution


#: Bump when the environment, the reward, the loss or the training loop changes what is trained
#: (2: visited views masked; the leave-one-out baseline of a group of episodes).
POLICY_VERSION = 2


@dataclass(frozen=True)
class PolicyConfig:
    """What a policy training run does; every field enters its checkpoint's identity.

    episodes: training episodes; batch_episodes: episodes per update, in groups of ``group``
    episodes that share one (scene, first view), a train scene and a first view drawn uniformly per
    group (``batch_episodes`` a multiple of ``group``; ``group >= 2``: each episode's baseline is the
    mean return of the other ``group - 1``, which removes the scene's and the first view's
    difficulty from the advantage, :func:`leave_one_out`); lr: Adam's learning rate;
    entropy_weight: weight of the mean entropy bonus (the advantages are IoU gains, unscaled);
    grad_clip: max gradient norm; n_views: views per episode (the first one given); amp: autocast of
    the *policy* network (the reconstruction's is :class:`ActiveEnv`'s). Default "off" (fp32): under
    bf16 autocast this CPU's conv3d backward on a 1^3 input (the policy's last memory layer at the
    smoke profile's 16^3 grid) returned garbage weight gradients (different on every call, up to
    1e30, then NaN logits); fp32 is exact, and the policy costs little beside the GRU steps.
    """

    episodes: int = 2560
    batch_episodes: int = 16
    group: int = 4
    lr: float = 5e-4
    entropy_weight: float = 0.005
    grad_clip: float = 10.0
    n_views: int = 4
    amp: str = "off"

    def __post_init__(self):
        for name, lo in (("episodes", 1), ("batch_episodes", 2), ("group", 2), ("n_views", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"PolicyConfig.{name} must be an integer >= {lo}, got {v!r}")
        if self.batch_episodes % self.group:
            raise ValueError(f"PolicyConfig.batch_episodes ({self.batch_episodes}) must be a multiple of group "
                             f"({self.group})")
        for name in ("lr", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise ValueError(f"PolicyConfig.{name} must be a positive number, got {v!r}")
        if not isinstance(self.entropy_weight, (int, float)) or not 0 <= self.entropy_weight < math.inf:
            raise ValueError(f"PolicyConfig.entropy_weight must be a number >= 0, got {self.entropy_weight!r}")
        if self.amp not in ("auto", "off", "bf16"):
            raise ValueError(f"PolicyConfig.amp must be one of auto, off, bf16; got {self.amp!r}")


def leave_one_out(returns: torch.Tensor, group: int) -> torch.Tensor:
    """Advantages ``(B, T)`` of ``returns (B, T)`` whose rows come in consecutive groups of ``group``
    episodes of one (scene, first view): each return minus the mean of the other ``group - 1`` of
    its group, step by step (unbiased: the baseline does not depend on the episode's own actions)."""
    B, T = returns.shape
    if group < 2 or B % group:
        raise ValueError(f"leave_one_out needs group >= 2 dividing the batch, got group {group} for {B} episodes")
    g = returns.detach().reshape(B // group, group, T)
    others = (g.sum(1, keepdim=True) - g) / (group - 1)
    return (g - others).reshape(B, T)


def returns_of(rewards: torch.Tensor) -> torch.Tensor:
    """Undiscounted returns ``G_t = sum_{k >= t} r_k`` of ``rewards (B, T)``."""
    return rewards.flip(1).cumsum(1).flip(1)


def reinforce_loss(logp: torch.Tensor, entropy: torch.Tensor, rewards: torch.Tensor, group: int,
                   entropy_weight: float) -> tuple[torch.Tensor, dict]:
    """``logp``, ``entropy``, ``rewards``: ``(B, T)`` (log-probability and entropy of each step's
    action distribution, the reward after it; rows in groups of ``group``, :func:`leave_one_out`)
    -> ``(loss, stats)``; the loss is ``-mean(logp * A) - entropy_weight * mean(entropy)``."""
    if not (logp.shape == entropy.shape == rewards.shape) or logp.dim() != 2:
        raise ValueError(f"logp, entropy and rewards must all be (B, T); got {tuple(logp.shape)}, "
                         f"{tuple(entropy.shape)}, {tuple(rewards.shape)}")
    G = returns_of(rewards.float())
    adv = leave_one_out(G, group).to(logp.device)
    loss = -(logp * adv).mean() - float(entropy_weight) * entropy.mean()
    return loss, {"return": float(G[:, 0].mean()), "entropy": float(entropy.mean().detach()),
                  "advantage": float(adv[:, 0].abs().mean())}


def policy_run_config(profile, env: str, seed: int, recon_id: str, cfg: PolicyConfig, threshold: float) -> dict:
    """The identity of a policy training run (hashed into its checkpoint folder's name)."""
    return json.loads(json.dumps({
        "kind": "policy", "version": POLICY_VERSION, "profile": profile.to_dict(), "env": env, "seed": int(seed),
        "reconstruction": str(recon_id), "policy": dataclasses.asdict(cfg), "threshold": float(threshold),
        "data": dataset_dir(profile.name, profile.data, 0).name}, sort_keys=True, default=str))


def policy_checkpoint_path(run: dict):
    """The policy file of the run ``run`` (:func:`policy_run_config`) in the run store:
    ``cache_root()/checkpoints/<profile>-<env>-policy-<hash>/policy.pt``
    (:func:`garnet_lib.checkpoints.run_file`)."""
    return run_file(run, POLICY_FILE)


def reconstruction_id(history: dict) -> str:
    """``"<hash>@<iterations>"`` of a :func:`garnet_lib.train.train_model` history."""
    meta = history.get("meta", {})
    if "hash" not in meta:
        raise ValueError("the reconstruction model's history has no meta['hash'] (get it from train_model)")
    return f"{meta['hash']}@{len(history.get('iteration', []))}"


#: Updates between two checkpoints of :func:`train_policy` (its ``checkpoint_every``).
POLICY_CHECKPOINT_EVERY = 10


#: What every stored policy state holds (a finished one written before resume was stored holds no
#: more: it is reused, never resumed).
_POLICY_KEYS = frozenset({"model", "config", "hash", "done", "history"})


_HISTORY_KEYS = ("episodes", "return", "rewards", "entropy", "loss", "advantage", "seconds")


def train_policy(env: ActiveEnv, profile, env_name: str, seed: int, recon_id: str, cfg: PolicyConfig | None = None,
                 retrain: bool = False, progress: bool = True, save: bool = True, *,
                 checkpoint_every: int | None = None, callback=None) -> tuple[PolicyNet, dict]:
    """Train (or resume, or reuse) a :class:`PolicyNet` with REINFORCE on the episodes of ``env``
    (train split).

    Episodes: in groups of ``cfg.group`` sharing a scene (uniform among ``env.dataset``'s) and a
    first view (uniform over the sphere), actions sampled among the valid moves (never off the
    sphere, never back to a visited view); ``cfg.batch_episodes`` episodes per Adam update,
    ``ceil(episodes / batch_episodes)`` updates in all: the run's target length. Seeded: the same
    arguments give the same weights and history.

    With ``save`` (default), the run lives in the run store (:func:`policy_checkpoint_path`): a
    checkpoint every ``checkpoint_every`` updates (default :data:`POLICY_CHECKPOINT_EVERY`) and at
    the end holds the policy, the optimizer, the states of the episode generator (numpy), the action sampler (torch) and the global RNGs, the history and the
    updates done. A finished run is reused; an interrupted one resumes from its last checkpoint and
    gives the very bytes of an uninterrupted one; a stored run of another length, or of another
    identity, raises :class:`garnet_lib.checkpoints.CheckpointMismatchError`
    (:func:`garnet_lib.checkpoints.plan_run`; the length, ``cfg.episodes``, is part of the identity).
    ``retrain``: ignore (and overwrite) what is stored. ``callback(updates_done, history)`` after each
    update (raise to stop).

    Returns ``(policy in eval mode, history)``; history lists per update ``episodes`` (done so far),
    ``return`` (mean sum of rewards), ``rewards`` (mean per step), ``entropy``, ``loss``,
    ``advantage`` (mean absolute advantage of the first move), ``seconds``, plus ``meta``.
    """
    cfg = cfg or PolicyConfig()
    if not isinstance(cfg, PolicyConfig):
        raise ValueError(f"cfg must be a PolicyConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    every = POLICY_CHECKPOINT_EVERY if checkpoint_every is None else checkpoint_every
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"checkpoint_every must be an integer >= 1 or None, got {checkpoint_every!r}")
    every = int(every)
    run = policy_run_config(profile, env_name, int(seed), recon_id, cfg, env.threshold)
    h = config_hash(run)
    path = policy_checkpoint_path(run)
    n_updates = math.ceil(cfg.episodes / cfg.batch_episodes)
    state = None
    if save and not retrain:
        state = load_checkpoint(path, run, h, required=_POLICY_KEYS, what="policy checkpoint")
        if state is not None and "iteration" not in state:  # written once, finished, before resume was stored
            state["iteration"] = len(state["history"].get("episodes", []))
    action, start = plan_run(state, n_updates, path=path, unit="updates", extend_option=None)
    if action == "reuse":
        policy = PolicyNet(profile).to(env.device)
        policy.load_state_dict(state["model"])
        hist = state["history"]
        hist["meta"] = dict(hist["meta"], reused=True)
        return policy.eval(), hist
    seed_everything(int(seed))
    policy = PolicyNet(profile).to(env.device)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([int(seed), 505])
    gen = torch.Generator().manual_seed(int(seed))
    hist = {k: [] for k in _HISTORY_KEYS}
    if action == "resume":
        policy.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["generator"]
        gen.set_state(state["sampler"])
        set_rng_state(state["rng"])
        hist = {k: list(state["history"][k]) for k in _HISTORY_KEYS}
    meta = {"hash": h, "checkpoint": str(path), "env": env_name, "seed": int(seed), "reused": False,
            "reconstruction": recon_id, "resumed_from": int(start), "target_updates": int(n_updates)}

    def checkpoint(updates: int, done: bool) -> None:
        history = dict(hist, meta=meta) if done else {k: hist[k] for k in _HISTORY_KEYS}
        save_state(path, {"model": policy.state_dict(), "optimizer": opt.state_dict(), "config": run, "hash": h,
                          "iteration": int(updates), "target": int(n_updates), "checkpoint_every": every,
                          "done": bool(done), "history": history, "generator": rng.bit_generator.state, "sampler": gen.get_state(), "rng": rng_state()})

    bar = progress_bar(total=n_updates, initial=start, desc=f"REINFORCE {env_name} seed {seed}", disable=not progress)
    episodes_done = start * cfg.batch_episodes
    try:
        for u in range(start, n_updates):
            t0 = time.perf_counter()
            B, K = cfg.batch_episodes, cfg.group
            scenes = np.repeat(rng.integers(env.dataset.n_scenes, size=B // K), K)
            first = np.repeat(rng.integers(env.sphere.n_views, size=B // K), K)
            ep = env.reset(scenes, first)
            policy.train()
            logps, ents, rews = [], [], []
            for _t in range(cfg.n_views - 1):
                with autocast(env.device, cfg.amp):
                    logits = policy(ep.rgb, env.memory(ep))
                logp, ent = masked_distribution(logits, env.action_masks(ep))
                a = torch.multinomial(logp.detach().exp().cpu(), 1, generator=gen)[:, 0]
                logps.append(logp.gather(1, a[:, None].to(logp.device))[:, 0])
                ents.append(ent)
                rews.append(torch.as_tensor(env.step(ep, a.numpy())))
            rewards = torch.stack(rews, 1)
            loss, stats = reinforce_loss(torch.stack(logps, 1), torch.stack(ents, 1), rewards, K, cfg.entropy_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            opt.step()
            episodes_done += B
            hist["episodes"].append(episodes_done)
            hist["return"].append(stats["return"])
            hist["rewards"].append(rewards.mean(0).tolist())
            hist["entropy"].append(stats["entropy"])
            hist["loss"].append(float(loss.detach()))
            hist["advantage"].append(stats["advantage"])
            hist["seconds"].append(time.perf_counter() - t0)
            bar.update(1)
            bar.set_postfix(ret=f"{np.mean(hist['return'][-10:]):.3f}")
            if save and ((u + 1) % every == 0 or u + 1 == n_updates):
                checkpoint(u + 1, done=u + 1 == n_updates)
            if callback is not None:
                callback(u + 1, hist)
    finally:
        bar.close()
    hist["meta"] = meta
    return policy.eval(), hist
