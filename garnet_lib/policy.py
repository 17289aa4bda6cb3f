"""Active view selection (Sec. 3.3, Table 3): the environment, REINFORCE, the baselines, the oracle.

Environment (:class:`ActiveEnv`)
    An episode visits ``n_views`` (4) views of the 3 x 18 view sphere of one scene: the first view
    is given, then ``n_views - 1`` moves among :data:`garnet_lib.camera.ACTIONS`. A move whose
    elevation part would leave the sphere is *masked* (:meth:`ViewSphere.action_mask`): it can
    never be chosen, by training, by test or by any baseline, and :meth:`ActiveEnv.step` refuses it
    (``ValueError``) rather than clamping it into a repeat. A move back to an already visited view
    is allowed, but it adds no observation: the GRU memory and the reconstruction stay exactly as
    they were, so its reward is exactly 0.
Reconstruction
    The frozen ``grnn`` of notebook 03 (gt depth), fed one view at a time:
    :meth:`GRNN.unproject` (here :func:`unproject_to_reference`, the same fused unprojection, in the
    first view's frame, float32 outside autocast), :meth:`GRNN.aggregate` continuing from the GRU
    state, :meth:`GRNN.decode`. IoU is :func:`garnet_lib.metrics.iou` of the fp32 sigmoid of the
    logits at the profile's threshold against ``occupancy`` of the first view's frame.
Reward
    ``r_t = IoU_{t+1} - IoU_t`` (the paper's); the return of step ``t`` is the undiscounted sum of
    the rewards from ``t`` on (the horizon is 3 moves).
REINFORCE (:func:`reinforce_loss`)
    ``-mean(log pi(a_t) A_t) - entropy_weight * mean(H_t)`` with ``A_t = (G_t - b_t) / s``: ``b_t``
    a running (exponential) mean of the return of step ``t`` and ``s`` a running standard deviation
    of the returns (:class:`RunningBaseline`; the paper's "Monte Carlo baseline", no critic). Adam,
    gradient norm clipped. Actions are sampled in training, arg-max at test.
Baselines (on the same scenes and first views)
    ``random``: walks by :meth:`ViewSphere.random_walk` (uniform among the distinct unvisited
    neighbours, notebook 03's rule), averaged over ``n_random`` seeded walks per first view;
    ``oneway``: the same action at every step (bouncing off the top or bottom ring, see
    :func:`oneway_actions`), the direction chosen on the val split (:func:`choose_oneway`);
    ``greedy``: the move of largest immediate IoU gain (it sees the ground truth); ``oracle``: the
    best final IoU over *all* valid 4-view trajectories, exhaustively (:func:`search_tree`);
    ``oracle-100``: the best of 100 random walks (the paper's sampled oracle).
Exhaustive search (:func:`search_tree`)
    A tree over action sequences: the root (first view) is one GRU step, its children share it, and
    so on: at most ``1 + 8 + 64 + 512`` GRU steps and decodes without the mask. With it (3 rings),
    a middle-ring first view has 296 valid 4-view trajectories and 273 tree nodes that see a new view,
    a top or bottom one 206 and 195 (a revisit copies its parent and costs nothing). Running every
    trajectory from scratch (:func:`garnet_lib.testing.brute_force_final_iou`) costs about 4 steps
    and 4 decodes per trajectory instead. Every node is decoded (in batches), so the tree holds the IoU after every
    prefix: greedy, oneway, random and both oracles are then look-ups in it.
Checkpoints (:func:`train_policy`)
    ``cache_root()/checkpoints/<profile>-<env>-policy-<hash>/policy.pt``; the hash is of
    :func:`policy_run_config` (profile, env, seed, the reconstruction checkpoint's hash and
    iterations, :class:`PolicyConfig`, :data:`POLICY_VERSION`). Written once, finished, to a temp
    file then renamed; reused only when its stored identity equals the request
    (:class:`garnet_lib.checkpoints.CheckpointMismatchError` otherwise).
"""
from __future__ import annotations

import dataclasses
import json
import math
import pickle
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .camera import ACTIONS, ACTION_NAMES, Grid, ViewSphere
from .checkpoints import CheckpointMismatchError
from .config import CATEGORIES, config_hash
from .data import ViewSequenceDataset, dataset_dir
from .evalcache import memoize
from .metrics import iou
from .models.policy import PolicyNet
from .progress import progress_bar
from .unproject import unproject_to_reference
from .utils import atomic_path, autocast, cache_root, seed_everything

#: Bump when the environment, the reward, the loss or the training loop changes what is trained.
POLICY_VERSION = 1
N_ACTIONS = len(ACTIONS)
MASKED_LOGIT = -1e9
#: The baselines of Table 3 (the active policies are named ``active`` / ``active_seed<k>``).
BASELINES = ("random", "oneway", "greedy", "oracle", "oracle-100")


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PolicyConfig:
    """What a policy training run does; every field enters its checkpoint's identity.

    episodes: training episodes (sampled scene of the train split, uniform first view);
    batch_episodes: episodes per update (>= 2: the policy's batch norm needs a batch);
    lr: Adam's learning rate; entropy_weight: weight of the mean entropy bonus; grad_clip: max
    gradient norm; baseline_momentum: of the running mean / std of the returns; n_views: views per
    episode (the first one given); amp: autocast of the *policy* network (the reconstruction's is
    :class:`ActiveEnv`'s). Default "off" (fp32): under bf16 autocast this CPU's conv3d backward on a
    1^3 input (the policy's last memory layer at the smoke profile's 16^3 grid) returned garbage
    weight gradients (different on every call, up to 1e30, then NaN logits); fp32 is exact, and the
    policy costs little beside the GRU steps.
    """

    episodes: int = 960
    batch_episodes: int = 8
    lr: float = 5e-4
    entropy_weight: float = 0.01
    grad_clip: float = 10.0
    baseline_momentum: float = 0.9
    n_views: int = 4
    amp: str = "off"

    def __post_init__(self):
        for name, lo in (("episodes", 1), ("batch_episodes", 2), ("n_views", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"PolicyConfig.{name} must be an integer >= {lo}, got {v!r}")
        for name in ("lr", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise ValueError(f"PolicyConfig.{name} must be a positive number, got {v!r}")
        if not isinstance(self.entropy_weight, (int, float)) or not 0 <= self.entropy_weight < math.inf:
            raise ValueError(f"PolicyConfig.entropy_weight must be a number >= 0, got {self.entropy_weight!r}")
        if not isinstance(self.baseline_momentum, (int, float)) or not 0 <= self.baseline_momentum < 1:
            raise ValueError(f"PolicyConfig.baseline_momentum must be in [0, 1), got {self.baseline_momentum!r}")
        if self.amp not in ("auto", "off", "bf16"):
            raise ValueError(f"PolicyConfig.amp must be one of auto, off, bf16; got {self.amp!r}")


def _check_threshold(threshold) -> float:
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold < 1:
        raise ValueError(f"threshold must be a probability in (0, 1), got {threshold!r}")
    return float(threshold)


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------

@dataclass
class Episodes:
    """The state of ``B`` episodes of an :class:`ActiveEnv`.

    ``scenes (B,)``; ``views`` / ``ious``: one list per episode of the views visited (indices of the
    sphere) and the IoU after each; ``state (B, C, S, S, S)``: the GRU memory in the first view's
    frame; ``rgb (B, 3, H, W)``: the current view's image; ``occupancy (B, 1, S, S, S)``: the
    ground truth in the first view's frame; ``ref_angles (B, 2)`` degrees of the first view.
    """

    scenes: np.ndarray
    views: list
    ious: list
    state: torch.Tensor
    rgb: torch.Tensor
    occupancy: torch.Tensor
    ref_angles: torch.Tensor
    gru_steps: int = 0

    @property
    def current(self) -> np.ndarray:
        return np.array([v[-1] for v in self.views], dtype=np.int64)

    def visited(self, b: int) -> set:
        return set(self.views[b])


class ActiveEnv:
    """Batched episodes on the scenes of ``dataset`` with the frozen reconstruction ``model``.

    Args:
        model: a :class:`garnet_lib.models.grnn.GRNN` (gt depth: reads ``depth``/``mask``); frozen.
        dataset: a :class:`ViewSequenceDataset` (its arrays give every view of every scene).
        threshold: the IoU threshold (``profile.train.iou_threshold``).
        amp: autocast mode of the GRU and decoder (:func:`garnet_lib.utils.autocast`).
    """

    def __init__(self, model, dataset: ViewSequenceDataset, threshold: float, amp: str = "auto"):
        if not isinstance(dataset, ViewSequenceDataset):
            raise ValueError(f"dataset must be a ViewSequenceDataset, got {type(dataset).__name__}")
        for attr in ("aggregate", "decode", "memory"):
            if not hasattr(model, attr):
                raise ValueError(f"model must be a GRNN (aggregate, decode, memory); {type(model).__name__} "
                                 f"has no {attr!r}")
        if amp not in ("auto", "off", "bf16"):
            raise ValueError(f"amp must be one of auto, off, bf16; got {amp!r}")
        self.model, self.dataset, self.amp = model.eval(), dataset, amp
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.threshold = _check_threshold(threshold)
        self.sphere: ViewSphere = dataset.sphere
        self.grid = Grid.from_config(dataset.cfg)
        self.masks = np.stack([self.sphere.action_mask(v) for v in range(self.sphere.n_views)])  # (V, 8)
        self.moves = np.array([self.sphere.neighbors(v) for v in range(self.sphere.n_views)])  # (V, 8)
        self.device = next(model.parameters()).device

    # -- inputs ----------------------------------------------------------------------------------

    def _check_episode(self, scene, view):
        if not 0 <= int(scene) < self.dataset.n_scenes:
            raise ValueError(f"scene {scene} out of range 0..{self.dataset.n_scenes - 1}")
        if not 0 <= int(view) < self.sphere.n_views:
            raise ValueError(f"first view {view} out of range 0..{self.sphere.n_views - 1}")

    def view_inputs(self, scene: int, views, ref_view: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Unprojected ``views`` of ``scene`` in the frame of ``ref_view``: ``(n, 7, S, S, S)``
        float32, and their images ``(n, 3, H, W)`` in [0, 1]."""
        views = [int(v) for v in views]
        return self._unprojected(self.dataset.sample(int(scene), [int(ref_view)] + views), 1)

    def _unprojected(self, b: dict, first: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Views ``first..`` of a sample ``b`` (:meth:`ViewSequenceDataset.sample`) unprojected in the
        frame of its view 0: ``((n, 7, S, S, S), (n, 3, H, W))`` on the device."""
        rgb, n = b["rgb"][first:], b["rgb"].shape[0] - first
        with torch.autocast("cpu", enabled=False):
            x = unproject_to_reference(rgb, b["depth"][first:], b["mask"][first:], b["angles"][:1].expand(n, 2),
                                       b["angles"][first:], self.sphere, self.grid)
        return x.to(self.device), rgb.to(self.device)

    def image(self, scene: int, view: int) -> torch.Tensor:
        """The RGB image ``(3, H, W)`` in [0, 1] of ``view`` of ``scene`` (what the policy sees), on the device."""
        # a copy: the cached arrays are read-only, and torch warns on a tensor that views one
        return torch.tensor(self.dataset.a["rgb"][int(scene), int(view)]).permute(2, 0, 1).float().div_(255.0) \
            .to(self.device)

    def advance(self, x: torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """One GRU step for each row: ``x (B, 7, S^3)``, ``state (B, C, S^3)`` or None (first view)
        -> ``(new state (B, C, S^3), occupancy logits (B, 1, S^3) float32)``."""
        with torch.no_grad(), autocast(self.device, self.amp):
            _, new = self.model.aggregate(x[:, None], state)
            logits = self.model.decode(self.model.memory.read(new), x.shape[0])["occupancy_logits"][:, 0]
        return new, logits.float()

    def score(self, logits: torch.Tensor, occupancy: torch.Tensor) -> np.ndarray:
        """IoU ``(B,)`` float64 of fp32 ``sigmoid(logits)`` at the threshold against ``occupancy``."""
        return iou(torch.sigmoid(logits.float()), occupancy, self.threshold).numpy()

    def memory(self, ep: Episodes) -> torch.Tensor:
        """The memory the policy reads, ``(B, C, S, S, S)`` float32 (the GRU state is kept in bf16
        under autocast)."""
        return self.model.memory.read(ep.state).float()

    # -- episodes --------------------------------------------------------------------------------

    def reset(self, scenes, first_views) -> Episodes:
        """Start ``B`` episodes at ``first_views (B,)`` of ``scenes (B,)``: one GRU step each."""
        scenes = np.asarray(scenes, dtype=np.int64).reshape(-1)
        first_views = np.asarray(first_views, dtype=np.int64).reshape(-1)
        if scenes.shape != first_views.shape or len(scenes) == 0:
            raise ValueError(f"reset needs scenes and first_views of the same length >= 1, got "
                             f"{scenes.shape} and {first_views.shape}")
        xs, rgbs, occ, ref = [], [], [], []
        for s, v in zip(scenes, first_views):
            self._check_episode(s, v)
            b = self.dataset.sample(int(s), [int(v)])
            x, rgb = self._unprojected(b, 0)
            xs.append(x)
            rgbs.append(rgb)
            occ.append(b["occupancy"])
            ref.append(b["angles"][0])
        occupancy = torch.stack(occ).to(self.device)
        state, logits = self.advance(torch.cat(xs), None)
        ious = self.score(logits, occupancy)
        return Episodes(scenes, [[int(v)] for v in first_views], [[float(i)] for i in ious], state,
                        torch.cat(rgbs), occupancy, torch.stack(ref), gru_steps=len(scenes))

    def action_masks(self, ep: Episodes) -> torch.Tensor:
        """``(B, 8)`` bool: the valid moves from each episode's current view."""
        return torch.from_numpy(self.masks[ep.current]).to(self.device)

    def step(self, ep: Episodes, actions) -> np.ndarray:
        """Apply ``actions (B,)`` (indices of :data:`ACTIONS`); returns the rewards ``(B,)`` float64.

        A masked action raises ``ValueError``. A move to a visited view costs no GRU step and its
        reward is exactly 0 (memory and reconstruction unchanged).
        """
        actions = np.asarray(actions.cpu() if isinstance(actions, torch.Tensor) else actions, dtype=np.int64)
        actions = actions.reshape(-1)
        B = len(ep.scenes)
        if actions.shape != (B,) or actions.min() < 0 or actions.max() >= N_ACTIONS:
            raise ValueError(f"actions must be ({B},) indices in 0..{N_ACTIONS - 1}, got {actions!r}")
        cur = ep.current
        bad = ~self.masks[cur, actions]
        if bad.any():
            b = int(np.flatnonzero(bad)[0])
            raise ValueError(f"action {ACTION_NAMES[actions[b]]} from view {cur[b]} leaves the sphere (masked); "
                             f"valid: {[ACTION_NAMES[k] for k in np.flatnonzero(self.masks[cur[b]])]}")
        new_views = self.moves[cur, actions]
        fresh = [b for b in range(B) if int(new_views[b]) not in ep.visited(b)]
        rewards = np.zeros(B, dtype=np.float64)
        rgb = ep.rgb.clone()
        if fresh:
            xs, imgs = zip(*(self.view_inputs(ep.scenes[b], [new_views[b]], ep.views[b][0]) for b in fresh))
            idx = torch.as_tensor(fresh, device=self.device)
            state, logits = self.advance(torch.cat(xs), ep.state.index_select(0, idx))
            new_iou = self.score(logits, ep.occupancy.index_select(0, idx))
            full = ep.state.clone()
            full[idx] = state.to(full.dtype)
            ep.state = full
            rgb[idx] = torch.cat(imgs)
            ep.gru_steps += len(fresh)
        k = 0
        for b in range(B):
            last = ep.ious[b][-1]
            if fresh and k < len(fresh) and fresh[k] == b:
                ep.ious[b].append(float(new_iou[k]))
                rewards[b] = float(new_iou[k]) - last
                k += 1
            else:  # a revisit: no new observation, reward exactly 0
                ep.ious[b].append(last)
                rgb[b] = self.image(ep.scenes[b], new_views[b])
            ep.views[b].append(int(new_views[b]))
        ep.rgb = rgb
        return rewards


def rollout(env: ActiveEnv, scenes, first_views, choose, n_views: int = 4) -> dict:
    """Run ``choose(t, env, episodes) -> actions (B,)`` for ``n_views - 1`` moves.

    Returns ``views (B, n_views)``, ``actions (B, n_views - 1)``, ``ious (B, n_views)`` float64 and
    ``rewards (B, n_views - 1)``.
    """
    if isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < 1:
        raise ValueError(f"n_views must be an integer >= 1, got {n_views!r}")
    ep = env.reset(scenes, first_views)
    acts, rews = [], []
    for t in range(n_views - 1):
        a = np.asarray(choose(t, env, ep), dtype=np.int64).reshape(-1)
        rews.append(env.step(ep, a))
        acts.append(a)
    B = len(ep.scenes)
    return {"views": np.array(ep.views, dtype=np.int64), "ious": np.array(ep.ious, dtype=np.float64),
            "actions": np.stack(acts, 1) if acts else np.zeros((B, 0), np.int64),
            "rewards": np.stack(rews, 1) if rews else np.zeros((B, 0))}


# ---------------------------------------------------------------------------------------------
# Policies as choosers
# ---------------------------------------------------------------------------------------------

def masked_distribution(logits: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``logits (B, 8)``, ``mask (B, 8)`` bool -> ``(log-probabilities (B, 8) float32, entropy (B,))``.

    Masked actions get probability exactly 0 (their logits are set to ``-1e9`` before the
    log-softmax: ``exp`` underflows to 0 in float32, and unlike ``-inf`` the gradients stay finite);
    every row needs at least one valid action.
    """
    if logits.shape != mask.shape or logits.dim() != 2:
        raise ValueError(f"logits and mask must both be (B, {N_ACTIONS}), got {tuple(logits.shape)} "
                         f"and {tuple(mask.shape)}")
    if not bool(mask.any(1).all()):
        raise ValueError("every row of the mask needs at least one valid action")
    logp = torch.log_softmax(logits.float().masked_fill(~mask, MASKED_LOGIT), dim=1)
    ent = -(logp.exp() * logp.masked_fill(~mask, 0.0)).sum(1)
    return logp, ent


def policy_chooser(policy: PolicyNet, amp: str = "off"):
    """Arg-max actions of ``policy`` (eval mode) among the valid moves: a ``choose`` for :func:`rollout`."""
    def choose(t, env, ep):
        policy.eval()
        with torch.no_grad(), autocast(env.device, amp):
            logits = policy(ep.rgb, env.memory(ep))
        logp, _ = masked_distribution(logits, env.action_masks(ep))
        return logp.argmax(1).cpu().numpy()
    return choose


def oneway_actions(sphere: ViewSphere, first_view: int, action: int, n_moves: int) -> list[int]:
    """The *oneway* policy: ``action`` at every step; where it would leave the sphere its elevation
    part is reversed (it bounces off the top or bottom ring) and keeps the reversed direction."""
    if not 0 <= int(action) < N_ACTIONS:
        raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {action!r}")
    a, v, out = int(action), int(first_view), []
    for _ in range(int(n_moves)):
        if not sphere.action_mask(v)[a]:
            de, da = ACTIONS[a]
            a = ACTIONS.index((-de, da))
        out.append(a)
        v = sphere.move(v, a)
    return out


def fixed_chooser(actions: np.ndarray):
    """A ``choose`` playing the given ``actions (B, n_moves)``."""
    actions = np.asarray(actions, dtype=np.int64)
    return lambda t, env, ep: actions[:, t]


@memoize("oneway")
def choose_oneway(env: ActiveEnv, scenes, first_views, n_views: int = 4) -> dict:
    """Score the 8 oneway directions on ``(scenes, first_views)`` (the val split's): returns
    ``{"final_iou": (8,) mean IoU after the last view, "best": index of ACTIONS, "name": ...}``."""
    finals = []
    for a in progress_bar(range(N_ACTIONS), desc="oneway directions (val)"):
        acts = np.array([oneway_actions(env.sphere, v, a, n_views - 1) for v in first_views])
        finals.append(rollout(env, scenes, first_views, fixed_chooser(acts), n_views)["ious"][:, -1].mean())
    finals = np.array(finals)
    best = int(np.argmax(finals))
    return {"final_iou": finals, "best": best, "name": ACTION_NAMES[best]}


# ---------------------------------------------------------------------------------------------
# REINFORCE
# ---------------------------------------------------------------------------------------------

class RunningBaseline:
    """Running mean of the return of each step ``(n_steps,)`` and a running standard deviation of
    all returns (exponential, ``momentum``), initialized from the first batch."""

    def __init__(self, n_steps: int, momentum: float = 0.9):
        self.mean = np.zeros(int(n_steps))
        self.std = 1.0
        self.momentum, self.started = float(momentum), False

    def advantages(self, returns: torch.Tensor) -> torch.Tensor:
        """``(B, n_steps)`` returns -> advantages ``(G - b_t) / s`` (then the statistics update)."""
        g = returns.detach().double().cpu().numpy()
        if not self.started:
            self.mean, self.std, self.started = g.mean(0), float(g.std()) + 1e-8, True
        adv = (g - self.mean) / max(self.std, 1e-3)
        m = self.momentum
        self.mean = m * self.mean + (1 - m) * g.mean(0)
        self.std = m * self.std + (1 - m) * float(g.std())
        return torch.as_tensor(adv, dtype=torch.float32)


def returns_of(rewards: torch.Tensor) -> torch.Tensor:
    """Undiscounted returns ``G_t = sum_{k >= t} r_k`` of ``rewards (B, T)``."""
    return rewards.flip(1).cumsum(1).flip(1)


def reinforce_loss(logp: torch.Tensor, entropy: torch.Tensor, rewards: torch.Tensor, baseline: RunningBaseline,
                   entropy_weight: float) -> tuple[torch.Tensor, dict]:
    """``logp``, ``entropy``, ``rewards``: ``(B, T)`` (log-probability and entropy of each step's
    action distribution, the reward after it) -> ``(loss, stats)``; the loss is
    ``-mean(logp * A) - entropy_weight * mean(entropy)``, ``A`` from ``baseline``."""
    if not (logp.shape == entropy.shape == rewards.shape) or logp.dim() != 2:
        raise ValueError(f"logp, entropy and rewards must all be (B, T); got {tuple(logp.shape)}, "
                         f"{tuple(entropy.shape)}, {tuple(rewards.shape)}")
    G = returns_of(rewards.float())
    adv = baseline.advantages(G).to(logp.device)
    loss = -(logp * adv).mean() - float(entropy_weight) * entropy.mean()
    return loss, {"return": float(G[:, 0].mean()), "entropy": float(entropy.mean().detach())}


def policy_run_config(profile, env: str, seed: int, recon_id: str, cfg: PolicyConfig, threshold: float) -> dict:
    """The identity of a policy training run (hashed into its checkpoint folder's name)."""
    return json.loads(json.dumps({
        "kind": "policy", "version": POLICY_VERSION, "profile": profile.to_dict(), "env": env, "seed": int(seed),
        "reconstruction": str(recon_id), "policy": dataclasses.asdict(cfg), "threshold": float(threshold),
        "data": dataset_dir(profile.name, profile.data, 0).name}, sort_keys=True, default=str))


def policy_checkpoint_path(run: dict):
    """``cache_root()/checkpoints/<profile>-<env>-policy-<hash>/policy.pt``."""
    return (cache_root() / "checkpoints" / f"{run['profile']['name']}-{run['env']}-policy-{config_hash(run)}"
            / "policy.pt")


def reconstruction_id(history: dict) -> str:
    """``"<hash>@<iterations>"`` of a :func:`garnet_lib.train.train_model` history."""
    meta = history.get("meta", {})
    if "hash" not in meta:
        raise ValueError("the reconstruction model's history has no meta['hash'] (get it from train_model)")
    return f"{meta['hash']}@{len(history.get('iteration', []))}"


def train_policy(env: ActiveEnv, profile, env_name: str, seed: int, recon_id: str, cfg: PolicyConfig | None = None,
                 retrain: bool = False, progress: bool = True, save: bool = True) -> tuple[PolicyNet, dict]:
    """Train (or reuse) a :class:`PolicyNet` with REINFORCE on the episodes of ``env`` (train split).

    Episodes: scene uniform among ``env.dataset``'s, first view uniform over the sphere, actions
    sampled among the valid moves; ``cfg.batch_episodes`` episodes per Adam update. Seeded: the
    same arguments give the same weights and history. Returns ``(policy in eval mode, history)``;
    history lists per update ``episodes`` (done so far), ``return`` (mean sum of rewards),
    ``rewards`` (mean per step), ``entropy``, ``loss``, ``revisits`` (share of moves to a visited
    view), ``seconds``, plus ``meta``.
    """
    cfg = cfg or PolicyConfig()
    if not isinstance(cfg, PolicyConfig):
        raise ValueError(f"cfg must be a PolicyConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    run = policy_run_config(profile, env_name, int(seed), recon_id, cfg, env.threshold)
    h = config_hash(run)
    path = policy_checkpoint_path(run)
    if save and not retrain and path.exists():
        try:  # tensors and plain data only: a checkpoint file can never run code
            state = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise CheckpointMismatchError(f"policy checkpoint {path} holds more than tensors and plain data; "
                                          f"refusing to load it (delete it to retrain): {e}") from e
        if state.get("hash") != h or state.get("config") != run:
            raise CheckpointMismatchError(f"policy checkpoint {path} was written for another run "
                                          f"(stored hash {state.get('hash')}, requested {h}); refusing to reuse it")
        if state.get("done"):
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
    baseline = RunningBaseline(cfg.n_views - 1, cfg.baseline_momentum)
    hist = {k: [] for k in ("episodes", "return", "rewards", "entropy", "loss", "revisits", "seconds")}
    n_updates = math.ceil(cfg.episodes / cfg.batch_episodes)
    bar = progress_bar(total=n_updates, desc=f"REINFORCE {env_name} seed {seed}", disable=not progress)
    done = 0
    try:
        for _ in range(n_updates):
            t0 = time.perf_counter()
            B = cfg.batch_episodes
            scenes = rng.integers(env.dataset.n_scenes, size=B)
            first = rng.integers(env.sphere.n_views, size=B)
            ep = env.reset(scenes, first)
            policy.train()
            logps, ents, rews, revisits = [], [], [], 0
            for _t in range(cfg.n_views - 1):
                with autocast(env.device, cfg.amp):
                    logits = policy(ep.rgb, env.memory(ep))
                logp, ent = masked_distribution(logits, env.action_masks(ep))
                a = torch.multinomial(logp.detach().exp().cpu(), 1, generator=gen)[:, 0]
                logps.append(logp.gather(1, a[:, None].to(logp.device))[:, 0])
                ents.append(ent)
                before = [len(set(v)) for v in ep.views]
                rews.append(torch.as_tensor(env.step(ep, a.numpy())))
                revisits += sum(len(set(v)) == n for v, n in zip(ep.views, before))
            rewards = torch.stack(rews, 1)
            loss, stats = reinforce_loss(torch.stack(logps, 1), torch.stack(ents, 1), rewards, baseline,
                                         cfg.entropy_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            opt.step()
            done += B
            hist["episodes"].append(done)
            hist["return"].append(stats["return"])
            hist["rewards"].append(rewards.mean(0).tolist())
            hist["entropy"].append(stats["entropy"])
            hist["loss"].append(float(loss.detach()))
            hist["revisits"].append(revisits / (B * (cfg.n_views - 1)))
            hist["seconds"].append(time.perf_counter() - t0)
            bar.update(1)
            bar.set_postfix(ret=f"{np.mean(hist['return'][-10:]):.3f}")
    finally:
        bar.close()
    hist["meta"] = {"hash": h, "checkpoint": str(path), "env": env_name, "seed": int(seed), "reused": False,
                    "reconstruction": recon_id}
    if save:
        state = {"model": policy.state_dict(), "config": run, "hash": h, "done": True, "history": hist}
        with atomic_path(path, suffix=".tmp") as tmp:
            torch.save(state, tmp)
    return policy.eval(), hist


# ---------------------------------------------------------------------------------------------
# Exhaustive search over trajectories, sharing prefixes
# ---------------------------------------------------------------------------------------------

@dataclass
class SearchTree:
    """Every valid trajectory of ``n_views`` views from one first view of one scene.

    ``views (P, n_views)``, ``actions (P, n_views - 1)`` (in action order, depth first),
    ``ious (P, n_views)`` float64 (the IoU after each view along each path); ``gru_steps`` and
    ``decodes``: the work the search did.
    """

    scene: int
    first_view: int
    views: np.ndarray
    actions: np.ndarray
    ious: np.ndarray
    gru_steps: int
    decodes: int
    _index: dict = field(default_factory=dict, repr=False)

    def lookup(self, actions) -> int:
        """The path index of an action sequence (``ValueError`` if it is not a valid path)."""
        if not self._index:
            self._index = {tuple(int(x) for x in a): i for i, a in enumerate(self.actions)}
        key = tuple(int(x) for x in actions)
        if key not in self._index:
            raise ValueError(f"actions {key} are not a valid trajectory from view {self.first_view}")
        return self._index[key]

    def lookup_views(self, views) -> int:
        """The path index of a view sequence (each step one move)."""
        for i, v in enumerate(self.views):
            if tuple(int(x) for x in v) == tuple(int(x) for x in views):
                return i
        raise ValueError(f"views {list(views)} are not a trajectory of this tree")

    def oracle(self) -> int:
        """The path of largest final IoU (the first in action order among ties)."""
        return int(np.argmax(self.ious[:, -1]))

    def greedy(self) -> int:
        """The 1-step greedy path: at each step the move of largest IoU after it (first among ties)."""
        idx = np.arange(len(self.actions))
        for t in range(self.actions.shape[1]):
            best = self.ious[idx, t + 1].max()
            a = self.actions[idx[self.ious[idx, t + 1] == best], t].min()
            idx = idx[self.actions[idx, t] == a]
        return int(idx[0])


def search_tree(env: ActiveEnv, scene: int, first_view: int, n_views: int = 4, chunk: int = 64) -> SearchTree:
    """Exhaustive search over the valid trajectories from ``first_view``, sharing GRU states of
    common prefixes: one GRU step and one decode per tree node that sees a new view (a revisit
    copies its parent); nodes of a level go through the GRU and decoder ``chunk`` at a time, and
    the states of the last level are not kept."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    env._check_episode(scene, first_view)
    ep = env.reset([scene], [first_view])
    # per level: lists of nodes (parent, action, view, path views, iou, state)
    paths_v, paths_a, paths_i = [[int(first_view)]], [[]], [[ep.ious[0][0]]]
    states = [ep.state[0]]
    steps, decodes = 1, 1
    cache: dict = {}
    for depth in range(1, n_views):
        last = depth == n_views - 1
        nv, na, ni, parents, fresh = [], [], [], [], []
        for p, pv in enumerate(paths_v):
            v = pv[-1]
            for a in np.flatnonzero(env.masks[v]):
                w = int(env.moves[v, a])
                nv.append(pv + [w])
                na.append(paths_a[p] + [int(a)])
                parents.append(p)
                ni.append(list(paths_i[p]))
                fresh.append(w not in pv)
        need = sorted({pv[-1] for pv, f in zip(nv, fresh) if f} - set(cache))
        if need:
            x, _ = env.view_inputs(scene, need, first_view)
            cache.update({w: x[k] for k, w in enumerate(need)})
        new_states = [None] * len(nv)
        rows = [k for k, f in enumerate(fresh) if f]
        for s in range(0, len(rows), chunk):
            part = rows[s:s + chunk]
            x = torch.stack([cache[nv[k][-1]] for k in part])
            st = torch.stack([states[parents[k]] for k in part])
            new, logits = env.advance(x, st)
            scores = env.score(logits, ep.occupancy.expand(len(part), *ep.occupancy.shape[1:]))
            for j, k in enumerate(part):
                ni[k].append(float(scores[j]))
                if not last:
                    new_states[k] = new[j]
            steps += len(part)
            decodes += len(part)
        for k, f in enumerate(fresh):
            if not f:
                ni[k].append(ni[k][-1])
                new_states[k] = states[parents[k]]
        paths_v, paths_a, paths_i, states = nv, na, ni, ([] if last else new_states)
    return SearchTree(int(scene), int(first_view), np.array(paths_v, np.int64), np.array(paths_a, np.int64),
                      np.array(paths_i, np.float64), steps, decodes)


# ---------------------------------------------------------------------------------------------
# Evaluation: every policy on the same scenes and first views
# ---------------------------------------------------------------------------------------------

def first_views(n_scenes: int, per_scene: int, n_views: int, seed: int = 0) -> np.ndarray:
    """``(n_scenes, per_scene)`` distinct first views per scene, uniform over the sphere, seeded."""
    if not 1 <= int(per_scene) <= int(n_views):
        raise ValueError(f"per_scene must be in 1..{n_views}, got {per_scene!r}")
    rng = np.random.default_rng([int(seed), 404])
    return np.stack([rng.choice(int(n_views), size=int(per_scene), replace=False) for _ in range(int(n_scenes))])


@memoize("policies", skip=("progress",))
def evaluate_policies(env: ActiveEnv, scenes, views_per_scene: np.ndarray, policies: dict, oneway: int,
                      n_views: int = 4, n_random: int = 20, n_oracle_samples: int = 100, seed: int = 0,
                      chunk: int = 64, progress: bool = True) -> dict:
    """Score every policy on the same episodes: scene ``scenes[i]`` from each first view of
    ``views_per_scene[i]``.

    ``policies``: ``{name: PolicyNet}`` (arg-max rollouts); ``oneway``: the action index chosen on
    val. Returns ``{"scene": (N,), "first_view": (N,), "categories": (N, 2), "iou": {name: (N,
    n_views)}, "views": {name: (N, n_views)}, "gru_steps": (N,), "seconds": float}`` where ``N`` is
    the number of episodes; ``random`` is the mean over ``n_random`` walks per episode (its
    ``views`` the first walk), ``oracle-100`` the best of ``n_oracle_samples`` walks.
    """
    scenes = np.asarray(scenes, dtype=np.int64)
    views_per_scene = np.asarray(views_per_scene, dtype=np.int64)
    if views_per_scene.ndim != 2 or len(views_per_scene) != len(scenes):
        raise ValueError(f"views_per_scene must be (n_scenes, k) for {len(scenes)} scenes, got {views_per_scene.shape}")
    ep_scene = np.repeat(scenes, views_per_scene.shape[1])
    ep_first = views_per_scene.reshape(-1)
    t0 = time.perf_counter()
    res = {"scene": ep_scene, "first_view": ep_first, "categories": env.dataset.a["categories"][ep_scene],
           "iou": {k: [] for k in BASELINES}, "views": {k: [] for k in BASELINES}, "gru_steps": []}
    rng = np.random.default_rng([int(seed), 606])
    for s, v in progress_bar(list(zip(ep_scene, ep_first)), desc="exhaustive search"):
        tree = search_tree(env, int(s), int(v), n_views, chunk)
        res["gru_steps"].append(tree.gru_steps)
        walks = [tree.lookup_views(env.sphere.random_walk(rng, n_views, start=int(v)))
                 for _ in range(max(n_random, n_oracle_samples))]
        rand = walks[:n_random]
        best = max(walks[:n_oracle_samples], key=lambda i: (tree.ious[i, -1], -i))
        picks = {"oneway": tree.lookup(oneway_actions(env.sphere, v, oneway, n_views - 1)),
                 "greedy": tree.greedy(), "oracle": tree.oracle(), "oracle-100": best}
        res["iou"]["random"].append(tree.ious[rand].mean(0))
        res["views"]["random"].append(tree.views[rand[0]])
        for k, i in picks.items():
            res["iou"][k].append(tree.ious[i])
            res["views"][k].append(tree.views[i])
    for name, pol in policies.items():
        out = [rollout(env, ep_scene[i:i + 16], ep_first[i:i + 16], policy_chooser(pol), n_views)
               for i in range(0, len(ep_scene), 16)]
        res["iou"][name] = np.concatenate([o["ious"] for o in out])
        res["views"][name] = np.concatenate([o["views"] for o in out])
    res["iou"] = {k: np.asarray(v, dtype=np.float64) for k, v in res["iou"].items()}
    res["views"] = {k: np.asarray(v, dtype=np.int64) for k, v in res["views"].items()}
    res["gru_steps"] = np.asarray(res["gru_steps"])
    res["seconds"] = time.perf_counter() - t0
    return res


def percent_increase(ious: np.ndarray) -> np.ndarray:
    """``ious (N, T)`` -> ``(T,)`` percent increase of the mean IoU after each view over the mean
    single-view IoU: ``100 (mean_t / mean_1 - 1)`` (a ratio of means, so a tiny first-view IoU of
    one episode cannot dominate)."""
    m = np.asarray(ious, dtype=np.float64).mean(0)
    return 100.0 * (m / m[0] - 1.0)


def worst_first_view(ious: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """``(T,)``: per scene the first view whose final IoU is lowest, its IoU curve; mean over scenes."""
    ious, scene = np.asarray(ious), np.asarray(scene)
    rows = []
    for s in np.unique(scene):
        sel = np.flatnonzero(scene == s)
        rows.append(ious[sel[np.argmin(ious[sel, -1])]])
    return np.mean(rows, axis=0)


def category_of(categories: np.ndarray) -> list[str]:
    """Scene category label: the single object's category, or ``"two objects"``."""
    out = []
    for c in np.asarray(categories):
        names = [CATEGORIES[i] for i in c if i >= 0]
        out.append(names[0] if len(names) == 1 else "two objects")
    return out


# ---------------------------------------------------------------------------------------------
# Notebook 05's experiment, one call per step
# ---------------------------------------------------------------------------------------------

def reconstruction_model(profile, env_name: str) -> tuple[torch.nn.Module, str]:
    """Notebook 03's frozen ``grnn`` of ``env_name`` (``train_model("grnn", profile, env, seed=0)``,
    no overrides: its cached checkpoint is reused) and its identity ``"<hash>@<iterations>"``."""
    from .train import train_model

    model, hist = train_model("grnn", profile, env_name, seed=0, progress=False)
    return model.eval(), reconstruction_id(hist)


def make_envs(profile, model, env_name: str, amp: str = "auto", splits=("train", "val", "test")) -> dict:
    """``{split: ActiveEnv}`` for the ``splits`` of ``env_name`` (the cached data of the profile;
    the test split is :func:`garnet_lib.experiments.test_dataset`'s, the val split
    :func:`garnet_lib.experiments.val_dataset`'s). Each split's arrays stay in memory while its
    environment lives (a cpu training split is about 1-1.5 GB): ask only for the splits needed now."""
    from .data import get_split
    from .experiments import test_dataset, val_dataset

    bad = [x for x in splits if x not in ("train", "val", "test")]
    if bad or not splits:
        raise ValueError(f"make_envs: splits must be some of train, val, test; got {splits!r}")
    thr = profile.train.iou_threshold
    build = {"train": lambda: ViewSequenceDataset(get_split(profile, env_name, "train").load(progress=False), profile.data),
             "val": lambda: val_dataset(profile, env_name), "test": lambda: test_dataset(profile, env_name)}
    return {x: ActiveEnv(model, build[x](), thr, amp) for x in splits}


def train_policies(env: ActiveEnv, profile, env_name: str, seeds, recon_id: str, cfg: PolicyConfig,
                   progress: bool = True) -> dict:
    """``{seed: (policy, history)}``: :func:`train_policy` for each seed (reused when cached)."""
    return {int(s): train_policy(env, profile, env_name, int(s), recon_id, cfg, progress=progress) for s in seeds}


def val_oneway(env: ActiveEnv, n_scenes: int, per_scene: int, n_views: int = 4, seed: int = 0) -> dict:
    """:func:`choose_oneway` on the first ``n_scenes`` scenes of ``env``'s split (val), from
    ``per_scene`` seeded first views each."""
    n = min(int(n_scenes), env.dataset.n_scenes)
    fv = first_views(n, per_scene, env.sphere.n_views, seed + 1)
    return choose_oneway(env, np.repeat(np.arange(n), fv.shape[1]), fv.reshape(-1), n_views)


def evaluate_test(env: ActiveEnv, n_scenes: int, per_scene: int, policies: dict, oneway: int, n_views: int = 4,
                  n_random: int = 20, n_oracle_samples: int = 100, seed: int = 0) -> dict:
    """:func:`evaluate_policies` on the first ``n_scenes`` test scenes from ``per_scene`` seeded
    first views each; ``policies``: ``{seed: (policy, history)}`` (named ``active_seed<k>``)."""
    n = min(int(n_scenes), env.dataset.n_scenes)
    fv = first_views(n, per_scene, env.sphere.n_views, seed)
    pols = {f"active_seed{s}": p for s, (p, _) in policies.items()}
    res = evaluate_policies(env, np.arange(n), fv, pols, oneway, n_views, n_random, n_oracle_samples, seed)
    res["active"] = sorted(pols)
    return res
