"""The active-vision environment: episodes on a frozen reconstruction model, the action mask, the reward.

See :mod:`garnet_lib.policy` for the method as a whole."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..camera import ACTIONS, ACTION_NAMES, Grid, ViewSphere
from ..data import ViewSequenceDataset
from ..metrics import iou
from ..unproject import unproject_to_reference
from ..utils import autocast


N_ACTIONS = len(ACTIONS)


MASKED_LOGIT = -1e9

#: Rows of one GRU step + decode call in :meth:`ActiveEnv.advance` (a larger batch is split).
#: Measured on a 2-core AMD EPYC (AVX2, fp32, cpu profile, one search tree of 217 nodes): 7.6 s in
#: chunks of 4 against 11-12 s in chunks of 64 (the states of a large chunk outgrow the caches); the
#: IoUs were identical.
ADVANCE_CHUNK = 4


def _distinct(keys: list) -> tuple[list, list[int]]:
    """``keys`` -> ``(the distinct keys in first-seen order, each key's index among them)``: rows with
    one key share one GRU step (:meth:`ActiveEnv.reset`, :meth:`ActiveEnv.step`)."""
    distinct = list(dict.fromkeys(keys))
    at = {k: i for i, k in enumerate(distinct)}
    return distinct, [at[k] for k in keys]


def _check_threshold(threshold) -> float:
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold < 1:
        raise ValueError(f"threshold must be a probability in (0, 1), got {threshold!r}")
    return float(threshold)


@dataclass
class Episodes:
    """The state of ``B`` episodes of an :class:`ActiveEnv`.

    ``scenes (B,)``; ``views`` / ``ious``: one list per episode of the views visited (indices of the
    sphere) and the IoU after each; ``state (B, C, S, S, S)``: the GRU memory in the first view's
    frame; ``rgb (B, 3, H, W)``: the current view's image; ``occupancy (B, 1, S, S, S)``: the
    ground truth in the first view's frame; ``ref_angles (B, 2)`` degrees of the first view;
    ``gru_steps``: the GRU steps taken, one per distinct (scene, path of views) at each step
    (episodes that start alike and choose alike share their steps).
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
        #: One GRU step per distinct (scene, path of views) in :meth:`step` (False: one per episode,
        #: the loop before; tests/benchmarks/bench_policy.py measures the two side by side).
        self.share_paths = True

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

    def advance(self, x: torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """One GRU step for each row: ``x (B, 7, S^3)``, ``state (B, C, S^3)`` or None (first view)
        -> ``(new state (B, C, S^3), occupancy logits (B, 1, S^3) float32)``; rows go through the
        model :data:`ADVANCE_CHUNK` at a time."""
        if x.shape[0] > ADVANCE_CHUNK:
            parts = [self.advance(x[i:i + ADVANCE_CHUNK], None if state is None else state[i:i + ADVANCE_CHUNK])
                     for i in range(0, x.shape[0], ADVANCE_CHUNK)]
            return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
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
        """Start ``B`` episodes at ``first_views (B,)`` of ``scenes (B,)``: one GRU step per distinct
        (scene, first view), shared by the episodes that start there (a group of REINFORCE)."""
        scenes = np.asarray(scenes, dtype=np.int64).reshape(-1)
        first_views = np.asarray(first_views, dtype=np.int64).reshape(-1)
        if scenes.shape != first_views.shape or len(scenes) == 0:
            raise ValueError(f"reset needs scenes and first_views of the same length >= 1, got "
                             f"{scenes.shape} and {first_views.shape}")
        starts, index = _distinct(list(zip(scenes.tolist(), first_views.tolist())))
        which = torch.as_tensor(index, device=self.device)
        xs, rgbs, occ, ref = [], [], [], []
        for s, v in starts:
            self._check_episode(s, v)
            b = self.dataset.sample(int(s), [int(v)])
            x, rgb = self._unprojected(b, 0)
            xs.append(x)
            rgbs.append(rgb)
            occ.append(b["occupancy"])
            ref.append(b["angles"][0])
        occupancy = torch.stack(occ).to(self.device)
        state, logits = self.advance(torch.cat(xs), None)
        ious = self.score(logits, occupancy)[which.cpu().numpy()]
        return Episodes(scenes, [[int(v)] for v in first_views], [[float(i)] for i in ious],
                        state.index_select(0, which), torch.cat(rgbs).index_select(0, which),
                        occupancy.index_select(0, which), torch.stack(ref).index_select(0, which.cpu()),
                        gru_steps=len(starts))

    def valid_moves(self, view: int, visited) -> np.ndarray:
        """``(8,)`` bool: the moves from ``view`` that stay on the sphere and reach a view not in
        ``visited`` (:meth:`ViewSphere.unvisited_moves`: the rule every policy and baseline plays by,
        as random walks do)."""
        return self.sphere.unvisited_moves(view, visited)

    def action_masks(self, ep: Episodes) -> torch.Tensor:
        """``(B, 8)`` bool: the valid moves from each episode's current view (:meth:`valid_moves`)."""
        return torch.from_numpy(np.stack([self.valid_moves(v[-1], v) for v in ep.views])).to(self.device)

    def step(self, ep: Episodes, actions) -> np.ndarray:
        """Apply ``actions (B,)`` (indices of :data:`ACTIONS`); returns the rewards ``(B,)`` float64.

        A masked action (off the sphere, or back to a visited view: :meth:`valid_moves`) raises
        ``ValueError``.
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
        again = [b for b in range(B) if int(new_views[b]) in ep.visited(b)]
        if again:
            b = again[0]
            raise ValueError(f"action {ACTION_NAMES[actions[b]]} from view {cur[b]} returns to visited view "
                             f"{new_views[b]} (masked); valid: "
                             f"{[ACTION_NAMES[k] for k in np.flatnonzero(self.valid_moves(cur[b], ep.views[b]))]}")
        # episodes of one scene that have visited the same views in the same order hold the same
        # state (a group of REINFORCE that chose alike): one GRU step for each distinct path
        paths = [(int(ep.scenes[b]), *ep.views[b], int(new_views[b])) + (() if self.share_paths else (b,))
                 for b in range(B)]
        distinct, index = _distinct(paths)
        first = [paths.index(p) for p in distinct]
        which = torch.as_tensor(index, device=self.device)
        xs, imgs = zip(*(self.view_inputs(ep.scenes[b], [new_views[b]], ep.views[b][0]) for b in first))
        state, logits = self.advance(torch.cat(xs), ep.state[first])
        ep.state = state.index_select(0, which)
        new_iou = self.score(logits, ep.occupancy[first])[index]  # one IoU per distinct path
        ep.rgb = torch.cat(imgs).index_select(0, which.to(imgs[0].device))
        ep.gru_steps += len(distinct)
        rewards = np.zeros(B, dtype=np.float64)
        for b in range(B):
            rewards[b] = float(new_iou[b]) - ep.ious[b][-1]
            ep.ious[b].append(float(new_iou[b]))
            ep.views[b].append(int(new_views[b]))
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
