"""Losses: occupancy cross-entropy at every view, and the contrastive loss of the segmentation embeddings.

Both are computed in float32 whatever the dtype of their inputs (bf16 autocast).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float = 1.0,
                   per_view: bool = False) -> torch.Tensor:
    """Sigmoid cross-entropy with a positive weight, averaged over voxels, batch and views.

    Args:
        logits: ``(B, T, 1, S, S, S)`` predictions after each view; target: ``(B, 1, S, S, S)`` in
            [0, 1] (the same ground truth for every view of the sequence); pos_weight: weight of the
            occupied voxels' term.
        per_view: return the ``(T,)`` per-view losses instead of their mean.
    """
    if logits.dim() != 6 or target.dim() != 5 or logits.shape[0] != target.shape[0] \
            or logits.shape[2:] != target.shape[1:]:
        raise ValueError(f"occupancy_loss expects logits (B, T, 1, S, S, S) and target (B, 1, S, S, S), "
                         f"got {tuple(logits.shape)} and {tuple(target.shape)}")
    logits = logits.float()
    tgt = target.float()[:, None].expand_as(logits)
    pw = torch.tensor(float(pos_weight), device=logits.device)
    loss = F.binary_cross_entropy_with_logits(logits, tgt, pos_weight=pw, reduction="none")
    per = loss.mean(dim=(0, 2, 3, 4, 5))
    return per if per_view else per.mean()


def downsample_labels(labels: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """Integer label grid ``(B, S, S, S)`` -> ``(B, S/f, S/f, S/f)``: the most frequent label of each
    ``f^3`` block, ties broken towards the *object* with the lowest id (a block half full of an
    object counts as the object, so thin parts survive). Matches the half-resolution embeddings."""
    if labels.dim() != 4:
        raise ValueError(f"labels must be (B, S, S, S), got {tuple(labels.shape)}")
    labels = labels.long()
    n = int(labels.max().item()) + 1 if labels.numel() else 1
    onehot = F.one_hot(labels, n).permute(0, 4, 1, 2, 3).float()  # (B, n, S, S, S)
    counts = F.avg_pool3d(onehot, factor) * factor ** 3
    # prefer objects over background on ties, and lower ids among objects
    bonus = torch.zeros(n, device=labels.device)
    if n > 1:
        bonus[1:] = 0.5 - torch.arange(1, n, device=labels.device) * (0.25 / n)
    return (counts + bonus[None, :, None, None, None]).argmax(dim=1)


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise Euclidean distances ``(..., n, E), (..., m, E) -> (..., n, m)``, with a gradient at 0."""
    sq = (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2.0 * a @ b.transpose(-1, -2)
    return torch.sqrt(sq.clamp(min=0.0) + 1e-8)


def contrastive_embedding_loss(emb: torch.Tensor, instance: torch.Tensor, n_samples: int = 1024,
                               push_margin: float = 1.0, pull_margin: float = 0.1, generator=None,
                               return_parts: bool = False):
    """Metric-learning loss of voxel embeddings (as the authors' code; Hadsell et al. hinge form).

    Per scene, the same number ``n_samples`` of voxels is sampled (with replacement) from each
    region present -- background (0), object 1, object 2, ... -- so the loss is balanced rather
    than proportional to volume. Pull: within each *object*, the mean over sample pairs of
    ``relu(d - pull_margin)``. Push: between every two regions (background included), the mean
    over sample pairs of ``relu(push_margin - d)``. Total = push + 2 pull, averaged over scenes
    (and views).

    Args:
        emb: ``(B, E, s, s, s)`` embeddings, or ``(B, T, E, s, s, s)``: the embeddings after each of
            ``T`` views of a sequence, which share the scene's labels (and, per scene, the sampled
            voxels: one sampling, all views scored at once); instance: ``(B, s, s, s)`` int labels at
            the same resolution (see :func:`downsample_labels`).
        generator: a ``torch.Generator`` for the voxel sampling (reproducible tests).
    Returns:
        Scalar float32 loss (0 for scenes with a single region); with ``return_parts`` a dict
        ``loss``, ``push``, ``pull``.
    """
    per_view = emb.dim() == 6
    if (emb.dim() not in (5, 6)) or instance.dim() != 4 or emb.shape[0] != instance.shape[0] \
            or emb.shape[-3:] != instance.shape[1:]:
        raise ValueError(f"expects emb (B, E, s, s, s) or (B, T, E, s, s, s) and instance (B, s, s, s) of the same s, "
                         f"got {tuple(emb.shape)} and {tuple(instance.shape)}")
    e6 = emb if per_view else emb[:, None]
    B, T, E = e6.shape[:3]
    flat = e6.float().reshape(B, T, E, -1).transpose(2, 3)  # (B, T, V, E)
    lab = instance.reshape(B, -1).long()
    push_tot = emb.new_zeros((), dtype=torch.float32)
    pull_tot = emb.new_zeros((), dtype=torch.float32)
    for b in range(B):
        samples, ids = [], []
        for r in torch.unique(lab[b]).tolist():
            idx = torch.nonzero(lab[b] == r, as_tuple=False)[:, 0]
            pick = idx[torch.randint(len(idx), (n_samples,), generator=generator, device=idx.device)]
            samples.append(flat[b][:, pick])  # (T, n, E)
            ids.append(r)
        pull = [F.relu(_dist(s, s) - pull_margin).mean() for s, r in zip(samples, ids) if r > 0]
        push = [F.relu(push_margin - _dist(samples[i], samples[j])).mean()
                for i in range(len(samples)) for j in range(i + 1, len(samples))]
        if pull:
            pull_tot = pull_tot + torch.stack(pull).mean()
        if push:
            push_tot = push_tot + torch.stack(push).mean()
    push_tot, pull_tot = push_tot / B, pull_tot / B
    loss = push_tot + 2.0 * pull_tot
    if return_parts:
        return {"loss": loss, "push": push_tot.detach(), "pull": pull_tot.detach()}
    return loss


def object_class_loss(class_logits: torch.Tensor, instance: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of each ground-truth object's *averaged* class logits against its class.

    For object ``o`` of scene ``b`` (label ``o`` in ``instance``), the logits of its voxels are
    averaged, ``mean_{v: instance[b, v] = o} class_logits[b, :, v]``, and scored against
    ``classes[b, o - 1]`` (the paper's classification of a voxel group, with ground-truth groups in
    training). Objects without a class (``-1``) or without a voxel at this resolution are skipped.

    Args:
        class_logits: ``(B, C, s, s, s)``; instance: ``(B, s, s, s)`` int labels (0: empty, 1..n the
            objects, e.g. :func:`downsample_labels` of the full-resolution ground truth);
        classes: ``(B, n)`` int class indices in ``[0, C)`` of objects ``1..n``, ``-1`` for none.
    Returns:
        Scalar float32, the mean over the objects scored (0 when there is none).
    """
    if class_logits.dim() != 5 or instance.dim() != 4 or classes.dim() != 2 \
            or class_logits.shape[0] != instance.shape[0] or class_logits.shape[2:] != instance.shape[1:] \
            or classes.shape[0] != instance.shape[0]:
        raise ValueError(f"object_class_loss expects class_logits (B, C, s, s, s), instance (B, s, s, s) and classes "
                         f"(B, n); got {tuple(class_logits.shape)}, {tuple(instance.shape)}, {tuple(classes.shape)}")
    C = class_logits.shape[1]
    if ((classes >= C) | (classes < -1)).any():
        raise ValueError(f"classes must be in [0, {C}) or -1 (no object), got {classes.unique().tolist()}")
    B = class_logits.shape[0]
    flat = class_logits.float().reshape(B, C, -1)
    lab = instance.reshape(B, -1).long()
    n = classes.shape[1]
    onehot = F.one_hot(lab.clamp(max=n), n + 1)[..., 1:].float()  # (B, V, n): voxel v in object o
    counts = onehot.sum(1)  # (B, n)
    mean_logits = torch.einsum("bcv,bvn->bnc", flat, onehot) / counts.clamp(min=1)[..., None]
    keep = (classes >= 0) & (counts > 0)
    if not keep.any():
        return class_logits.new_zeros((), dtype=torch.float32)
    return F.cross_entropy(mean_logits[keep], classes[keep].long())
