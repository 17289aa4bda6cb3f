"""The geometry-aware recurrent network (Sec. 3.1): unproject, align, aggregate in a 3D GRU, decode.

Per view ``t`` of a sequence (the first view is the reference frame):

1. depth and mask: from the batch (``grnn``) or predicted by a :class:`DepthNet` (``grnn_learnt_depth``);
2. :func:`garnet_lib.unproject.unproject_sequence` -> ``(B, T, 7, S, S, S)`` in the reference frame
   (float32, outside autocast: projection coordinates must not be rounded to bf16);
3. a 1x1x1 conv to ``gru_channels``, all views at once (T folded into the batch);
4. the 3D ConvGRU over t (the only sequential part), state in fp32;
5. the 3D U-Net on all T memory states at once -> occupancy logits after every view, and with
   ``with_segmentation`` half-resolution embeddings and class logits.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..camera import Grid, ViewSphere
from ..config import multi_class_index
from ..unproject import N_CHANNELS, unproject_sequence
from .depthnet import DepthNet
from .losses import contrastive_embedding_loss, downsample_labels, object_class_loss
from .memory import build_memory, run_memory_folded
from .unet import Net, UNet3d

#: Initial occupancy probability of the output biases (log-odds ~ -2.9): models start calibrated.
OCCUPANCY_PRIOR = 0.05


def prior_logit(p: float = OCCUPANCY_PRIOR) -> float:
    return math.log(p / (1.0 - p))


def fold(x: torch.Tensor) -> torch.Tensor:
    """``(B, T, ...) -> (B*T, ...)``."""
    return x.reshape((x.shape[0] * x.shape[1],) + tuple(x.shape[2:]))


def unfold(x: torch.Tensor, B: int) -> torch.Tensor:
    """``(B*T, ...) -> (B, T, ...)``."""
    return x.reshape((B, x.shape[0] // B) + tuple(x.shape[1:]))


def fold_time_major(x: torch.Tensor, channels_last: bool = False) -> torch.Tensor:
    """``(B, T, C, D, H, W) -> (T*B, C, D, H, W)`` (row ``t*B + b``) in one copy, optionally
    directly into channels_last_3d layout (no copy when ``x`` is a view of time-major
    channels_last_3d memory, as :meth:`GRNN.unproject` returns); otherwise contiguous."""
    B, T, C = x.shape[:3]
    if channels_last and x.dim() == 6:
        y = x.permute(1, 0, 3, 4, 5, 2).reshape((T * B,) + tuple(x.shape[3:]) + (C,))
        return y.permute(0, 4, 1, 2, 3)
    return x.transpose(0, 1).reshape((T * B,) + tuple(x.shape[2:])).contiguous()


def unfold_time_major(x: torch.Tensor, B: int) -> torch.Tensor:
    """``(T*B, ...) -> (B, T, ...)``, a view (not contiguous for T > 1)."""
    return x.reshape((x.shape[0] // B, B) + tuple(x.shape[1:])).transpose(0, 1)


class GRNN(Net):
    """Geometry-aware recurrent network.

    Args:
        profile: :class:`garnet_lib.config.Profile` (widths from ``model``, camera and ``S`` from ``data``).
        learnt_depth: predict depth and mask with a :class:`DepthNet` (trained end to end) instead of
            reading ``batch["depth"]`` and ``batch["mask"]``.
        with_segmentation: add the half-resolution embedding / class head to the U-Net.
        memory: ``"gru"`` (the paper), ``"mean"`` or ``"max"`` (the alternatives it tried).
        unproject_method: ``"fused"`` (one sampling) or ``"two_step"`` (the paper's two resamplings).
        gru_state: ``"compute"`` keeps the GRU state in the compute dtype (bf16 under autocast: ~12%
            faster training steps at 32^3; the state differs from fp32 by <= 0.003 after 8 views and
            the logits not measurably more than with an fp32 state), ``"float32"`` always in fp32.

    ``forward(batch) -> dict`` with batch keys ``rgb (B, T, 3, H, W)``, ``angles (B, T, 2)``, and
    ``depth``, ``mask (B, T, 1, H, W)`` unless ``learnt_depth``; optional ``angle_noise (B, T, 2)``
    degrees (egomotion noise, see :func:`garnet_lib.unproject.noise_angles`). Returns (float32):

    - ``occupancy_logits (B, T, 1, S, S, S)``: the prediction after each view, reference frame;
    - ``memory_states (B, T, C, S, S, S)``: the memory after each view (``C = gru_channels``; a
      non-contiguous view of the time-major buffer the decoder ran on);
    - with ``learnt_depth``: ``inv_depth``, ``mask_logits`` ``(B, T, 1, H, W)`` (for
      :func:`depthnet_loss`), ``depth_pred``, ``mask_pred`` (what was unprojected);
    - with ``with_segmentation``: ``embeddings (B, T, embed_dim, S/2, S/2, S/2)``,
      ``class_logits (B, T, n_classes, S/2, S/2, S/2)``.
    """

    output_frame = "reference"

    def __init__(self, profile, learnt_depth: bool = False, with_segmentation: bool = False, memory: str = "gru",
                 unproject_method: str = "fused", gru_state: str = "compute"):
        super().__init__()
        m, d = profile.model, profile.data
        self.profile = profile
        self.sphere, self.grid = ViewSphere.from_config(d), Grid.from_config(d)  # cameras, memory grid
        self.learnt_depth, self.with_segmentation = bool(learnt_depth), bool(with_segmentation)
        self.unproject_method = unproject_method
        self.depthnet = DepthNet(profile) if learnt_depth else None
        C = int(m.gru_channels)
        self.proj = nn.Conv3d(N_CHANNELS, C, 1)
        self.memory = build_memory(memory, C, C, norm=m.gru_norm if memory == "gru" else "none", state_dtype=gru_state)
        self.unet = UNet3d(C, 1, m.unet3d_channels, m.unet3d_bottleneck, norm=m.norm,
                           embed_dim=m.embed_dim if with_segmentation else 0,
                           n_classes=m.n_classes if with_segmentation else 0,
                           out_bias=prior_logit())

    # -- the three stages, usable one at a time by the active-vision loop -------------------------

    def depth_and_mask(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """``(depth, mask, extra outputs)``, depth and mask ``(B, T, 1, H, W)`` float32."""
        if self.depthnet is None:
            return batch["depth"].float(), batch["mask"].float(), {}
        rgb = batch["rgb"]
        B = rgb.shape[0]
        pred = self.depthnet(fold(rgb))
        depth, mask = DepthNet.to_metric(pred)
        extra = {"inv_depth": unfold(pred["inv_depth"], B), "mask_logits": unfold(pred["mask_logits"], B),
                 "depth_pred": unfold(depth, B), "mask_pred": unfold(mask, B)}
        return extra["depth_pred"], extra["mask_pred"], extra

    def unproject(self, batch: dict, depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(B, T, 7, S, S, S)`` float32, computed outside autocast: a view of time-major
        channels_last_3d memory (``unproject_sequence(..., folded=True)``), which
        :func:`fold_time_major` turns into the projection's input without a copy."""
        with torch.autocast("cpu", enabled=False), torch.autocast("cuda", enabled=False):
            noise = batch.get("angle_noise")
            x = unproject_sequence(batch["rgb"].float(), depth.float(), mask.float(), batch["angles"].float(),
                                   self.sphere, self.grid, method=self.unproject_method,
                                   noise=None if noise is None else noise.float(), folded=True)
            return unfold_time_major(x, depth.shape[0])

    def aggregate(self, x: torch.Tensor, state=None):
        """Unprojected ``x (B, T, 7, S^3)`` -> ``(memory reads (T*B, C, S^3) fp32 time-major, final state)``.

        Pass ``state`` to continue a sequence (the active-vision loop feeds one view at a time).
        """
        B = x.shape[0]
        feats = self.proj(self.cl(fold_time_major(x, self.channels_last)))
        return run_memory_folded(self.memory, feats, B, state)

    def decode(self, reads: torch.Tensor, batch_size: int) -> dict:
        """Time-major memory reads ``(T*B, C, S^3)`` -> U-Net outputs ``(B, T, ...)`` float32."""
        out = self.unet(reads)
        res = {"occupancy_logits": unfold_time_major(out["out"].float(), batch_size).contiguous()}
        if "embeddings" in out:
            res["embeddings"] = unfold_time_major(out["embeddings"].float(), batch_size)
        if "class_logits" in out:
            res["class_logits"] = unfold_time_major(out["class_logits"].float(), batch_size)
        return res

    def forward(self, batch: dict) -> dict:
        depth, mask, extra = self.depth_and_mask(batch)
        x = self.unproject(batch, depth, mask)
        B = x.shape[0]
        reads, _ = self.aggregate(x)
        out = self.decode(reads, B)
        out["memory_states"] = unfold_time_major(reads.float(), B)
        out.update(extra)
        return out


class GRNNSeg(GRNN):
    """:class:`GRNN` with the segmentation head trained (Sec. 3.2): ``build_model("grnn_seg")``.

    Its :meth:`auxiliary_loss` adds, at every view, the contrastive embedding loss
    (:func:`contrastive_embedding_loss`: the same number of voxels sampled from each object and from
    empty space) and the classification loss of each ground-truth object's averaged class logits
    (:func:`object_class_loss`), both against the first-view-frame labels ``batch["instance_grid"]
    (B, S, S, S)`` downsampled to the head's ``S/2`` (:func:`downsample_labels`), and the classes
    ``multi_class_index(batch["object_categories"])`` (helmet, mug, bowl, camera). The training loop
    adds the occupancy loss. ``LOSS`` holds the weights and the sample count; changing it changes
    what is trained, so bump ``version``.

    Weights 0.1 (version 2): fine-tuned from ``grnn`` for 500 iterations on the cpu profile, weights
    1.0 (version 1) let the two new terms (about 0.7 and 1.4 at the start, against an occupancy loss
    of 0.04) pull the shared decoder away from occupancy: test occupancy IoU after 4 views fell from
    0.61 to 0.53. With 0.1 it rose to 0.63, and segmentation IoU rose too (0.59 against 0.50 with k
    known, on the same 80 test sequences).  Learning rate 2e-4 with weights 1.0 was worse still (0.49).

    Voxels sampled per region: ``LOSS["samples_per_region"]`` (the authors' 1024) capped at a
    sixteenth of the head's grid, ``(S/2)^3 / 16`` (256 at 32^3, 64 at the smoke profile's 16^3;
    1024 at 64^3): at 32^3 an object has a few hundred half-resolution voxels, so 1024 draws with
    replacement would repeat each several times, and the pairwise terms cost the square of it
    (1024 made a training step 2.5 times slower than ``grnn``'s on the CPU).
    """

    version = 2
    LOSS = {"embedding_weight": 0.1, "class_weight": 0.1, "samples_per_region": 1024}

    def __init__(self, profile, **kwargs):
        kwargs.setdefault("with_segmentation", True)
        if not kwargs["with_segmentation"]:
            raise ValueError("GRNNSeg always has its segmentation head (use GRNN for none)")
        super().__init__(profile, learnt_depth=kwargs.pop("learnt_depth", False), **kwargs)
        half = int(profile.data.grid_size) // 2
        self.samples_per_region = int(max(64, min(self.LOSS["samples_per_region"], half ** 3 // 16)))

    def auxiliary_loss(self, out: dict, batch: dict) -> dict:
        """``{"embedding": scalar, "class": scalar}`` float32, weighted, averaged over the T views."""
        labels = downsample_labels(batch["instance_grid"])
        classes = multi_class_index(batch["object_categories"])
        emb, logits = out["embeddings"], out["class_logits"]
        T = emb.shape[1]
        e = contrastive_embedding_loss(emb, labels, self.samples_per_region)
        c = sum(object_class_loss(logits[:, t], labels, classes) for t in range(T)) / T
        return {"embedding": self.LOSS["embedding_weight"] * e, "class": self.LOSS["class_weight"] * c}
