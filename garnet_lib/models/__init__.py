"""Networks of the workbook.

Reconstruction models share one interface: ``forward(batch: dict) -> dict`` with at least
``"occupancy_logits" (B, T, 1, S, S, S)`` -- the prediction after each of the T views -- and an
attribute ``output_frame``: ``"reference"`` (compare with ``batch["occupancy"]``, the first view's
frame) or ``"world"`` (compare with ``batch["occupancy_world"]``; LSM). :func:`target_for` picks it.

==========================  =================================================================
``build_model`` name        model
==========================  =================================================================
``grnn``                    :class:`GRNN` with ground-truth depth and mask (the paper's model)
``grnn_learnt_depth``       :class:`GRNN` with :class:`DepthNet` predictions, trained end to end
``lstm``                    :class:`LSTMBaseline` (the paper's 1D-LSTM, RGB + depth + pose)
``lsm``                     :class:`LSM` from RGB (Learnt Stereo Machines, world grid)
``lsm_depth``               :class:`LSM` from RGB + depth + mask
``grnn_seg``                :class:`GRNNSeg`: ``grnn`` with the segmentation embeddings and class
                            logits trained (notebook 04; not a Table 1 row)
``depthnet``                :class:`DepthNetPretrain`: the depthnet alone (no occupancy output),
                            pretrained before ``grnn_learnt_depth``
==========================  =================================================================

Every model is a :class:`Net`: ``model.to(memory_format=torch.channels_last_3d)`` works even for
models that mix 2D and 3D convolutions, and all run under ``torch.autocast(..., torch.bfloat16)``.
"""
from __future__ import annotations

import torch

from ..config import Profile, get_profile
from .baselines import LSM, LSTMBaseline, project_world_grid
from .depthnet import DepthNet, DepthNetPretrain, depthnet_loss
from .grnn import GRNN, OCCUPANCY_PRIOR, GRNNSeg
from .losses import contrastive_embedding_loss, downsample_labels, object_class_loss, occupancy_loss
from .memory import ConvGRU3d, MaxPoolMemory, MeanPoolMemory, build_memory, run_memory
from .policy import PolicyNet
from .unet import Net, UNet2d, UNet3d, set_memory_format

#: the reconstruction models (``occupancy_logits`` out); ``PRETRAIN_NAMES``: parts trained on their own
MODEL_NAMES = ("grnn", "grnn_learnt_depth", "lstm", "lsm", "lsm_depth")
PRETRAIN_NAMES = ("depthnet",)
#: models trained with the segmentation and classification losses besides occupancy (notebook 04)
SEGMENTATION_NAMES = ("grnn_seg",)


def model_version(name: str) -> int:
    """The behaviour version of a model (class attribute ``version``, default 1).

    Bump it when a change alters what a trained model computes: it enters the checkpoint identity,
    so old checkpoints are never silently reused for the new code.
    """
    cls = {"grnn": GRNN, "grnn_learnt_depth": GRNN, "lstm": LSTMBaseline, "lsm": LSM, "lsm_depth": LSM,
           "grnn_seg": GRNNSeg, "depthnet": DepthNetPretrain}.get(name)
    return int(getattr(cls, "version", 1)) if cls is not None else 1


def build_model(name: str, profile: Profile | str | None = None, **kwargs) -> torch.nn.Module:
    """Build a reconstruction model by name (see the module docstring) for a profile (object or name).

    Extra keyword arguments go to the model's constructor (e.g. ``with_segmentation=True`` or
    ``memory="mean"`` for the GRNNs). Unknown names raise ``ValueError`` listing the allowed ones.
    """
    if not isinstance(profile, Profile):
        profile = get_profile(profile)
    if name == "grnn":
        return GRNN(profile, learnt_depth=False, **kwargs)
    if name == "grnn_learnt_depth":
        return GRNN(profile, learnt_depth=True, **kwargs)
    if name == "lstm":
        return LSTMBaseline(profile, **kwargs)
    if name == "lsm":
        return LSM(profile, use_depth=False, **kwargs)
    if name == "lsm_depth":
        return LSM(profile, use_depth=True, **kwargs)
    if name == "grnn_seg":
        return GRNNSeg(profile, **kwargs)
    if name == "depthnet":
        return DepthNetPretrain(profile, **kwargs)
    raise ValueError(f"unknown model {name!r}; allowed: {', '.join(MODEL_NAMES + SEGMENTATION_NAMES + PRETRAIN_NAMES)}")


def target_for(model: torch.nn.Module, batch: dict) -> torch.Tensor:
    """The ground truth ``(B, 1, S, S, S)`` a model's output is compared with (by ``output_frame``)."""
    frame = getattr(model, "output_frame", "reference")
    if frame == "reference":
        return batch["occupancy"]
    if frame == "world":
        return batch["occupancy_world"]
    raise ValueError(f"unknown output_frame {frame!r}; expected 'reference' or 'world'")


__all__ = [
    "MODEL_NAMES", "PRETRAIN_NAMES", "SEGMENTATION_NAMES", "GRNNSeg", "object_class_loss", "build_model", "model_version", "target_for", "GRNN", "DepthNet", "DepthNetPretrain", "depthnet_loss", "LSTMBaseline", "LSM",
    "PolicyNet", "ConvGRU3d", "MeanPoolMemory", "MaxPoolMemory", "build_memory", "run_memory", "UNet2d",
    "UNet3d", "Net", "set_memory_format", "occupancy_loss", "contrastive_embedding_loss", "downsample_labels",
    "project_world_grid", "OCCUPANCY_PRIOR",
]
