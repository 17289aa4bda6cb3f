"""The depthnet: a 2D U-Net from RGB to inverse depth and a foreground mask (supplementary Table 3).

The paper regresses *inverse* depth with an L2 loss and the mask with a binary cross-entropy.
Here the inverse depth is bounded by construction: ``inv = 1/d_max + sigmoid(raw) (1/d_min - 1/d_max)``
with ``[d_min, d_max] = [radius - extent, radius + extent]`` (a superset of the depths a point of
the grid can have), so the metric depth ``1 / inv`` is finite, positive and differentiable, and the
reconstruction loss can train the depthnet end to end through the unprojection.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .unet import Net, UNet2d


class DepthNet(Net):
    """RGB ``(N, 3, H, W)`` -> inverse depth and mask logits.

    Args:
        profile: a :class:`garnet_lib.config.Profile` (widths ``model.depthnet_channels``, camera
            ``data.radius`` and ``data.grid_extent``).

    ``forward(rgb) -> {"inv_depth": (N, 1, H, W) in (1/d_max, 1/d_min), "mask_logits": (N, 1, H, W)}``
    (float32). ``to_metric(pred) -> (depth (N, 1, H, W), mask_prob (N, 1, H, W))``.
    """

    def __init__(self, profile):
        super().__init__()
        m, d = profile.model, profile.data
        self.unet = UNet2d(3, 2, m.depthnet_channels, norm=m.norm)
        self.d_min = max(d.radius - d.grid_extent, 0.1 * d.radius)
        self.d_max = d.radius + d.grid_extent
        # start at the depth of the grid center and a mostly-background mask
        with torch.no_grad():
            self.unet.out.bias.zero_()
            inv_mid = 1.0 / d.radius
            lo, hi = 1.0 / self.d_max, 1.0 / self.d_min
            p = (inv_mid - lo) / (hi - lo)
            self.unet.out.bias[0] = float(torch.logit(torch.tensor(p)))
            self.unet.out.bias[1] = -1.0

    def forward(self, rgb: torch.Tensor) -> dict:
        if rgb.dim() != 4 or rgb.shape[1] != 3:
            raise ValueError(f"DepthNet expects rgb (N, 3, H, W), got {tuple(rgb.shape)}")
        raw = self.unet(self.cl(rgb - 0.5)).float()
        lo, hi = 1.0 / self.d_max, 1.0 / self.d_min
        inv = lo + torch.sigmoid(raw[:, :1]) * (hi - lo)
        return {"inv_depth": inv, "mask_logits": raw[:, 1:2]}

    @staticmethod
    def to_metric(pred: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Metric z-depth ``1 / inv_depth`` (everywhere, not zeroed on the background) and the mask
        probability, both ``(N, 1, H, W)`` and differentiable. :func:`garnet_lib.unproject.
        unproject_sequence` multiplies depth by the mask itself, so a soft mask is what it needs."""
        return 1.0 / pred["inv_depth"], torch.sigmoid(pred["mask_logits"])


def depthnet_loss(pred: dict, depth: torch.Tensor, mask: torch.Tensor, depth_weight: float = 100.0,
                  return_parts: bool = False):
    """L2 on inverse depth over the foreground + BCE on the mask (the paper's depthnet loss).

    Args:
        pred: :class:`DepthNet` output (``inv_depth``, ``mask_logits``), ``(N, 1, H, W)`` -- or with
            leading ``(B, T)`` dims, as long as ``depth`` and ``mask`` match.
        depth: ground-truth metric z-depth, 0 on the background; mask: {0, 1}.
        depth_weight: weight of the inverse-depth term (inverse depth in 1/world units). Inverse
            depths lie in about [0.33, 1] here, so an error of 0.05 world units at the grid center
            is an inverse-depth error of ~0.0125; the default 100 puts the depth term on the scale
            of the mask BCE (the paper gives no weight).
    Returns:
        The scalar loss (float32); with ``return_parts`` a dict ``loss``, ``inv_depth``, ``mask``.
    """
    inv = pred["inv_depth"].float()
    logits = pred["mask_logits"].float()
    depth, mask = depth.float().reshape(inv.shape), mask.float().reshape(inv.shape)
    fg = mask > 0.5
    inv_gt = torch.where(fg, 1.0 / depth.clamp(min=1e-6), torch.zeros_like(depth))
    sq = (inv - inv_gt) ** 2 * fg
    l_depth = sq.sum() / fg.sum().clamp(min=1)
    l_mask = F.binary_cross_entropy_with_logits(logits, mask)
    loss = depth_weight * l_depth + l_mask
    if return_parts:
        return {"loss": loss, "inv_depth": l_depth.detach(), "mask": l_mask.detach()}
    return loss


class DepthNetPretrain(Net):
    """The depthnet alone, as a sequence model for :func:`garnet_lib.train.train_model` (name ``depthnet``).

    ``forward(batch) -> {"inv_depth", "mask_logits": (B, T, 1, H, W)}`` from ``batch["rgb"] (B, T, 3, H, W)``:
    no occupancy output, so the training loop optimizes only :func:`depthnet_loss` (its auxiliary
    loss). Its state dict keys are ``depthnet.*``, the same as in ``GRNN(learnt_depth=True)``: a
    pretrained depthnet initializes ``grnn_learnt_depth`` (``train_model(..., init_from=[...])``).

    ``flip`` (default off): in training mode, mirror each image left-right with probability 1/2
    (drawn from torch's global generator, which the training loop seeds and checkpoints) and its
    prediction back, which is training on the mirrored pair (image, depth and mask; the principal
    point is the image center, so a mirrored view is a view of the mirrored scene). In eval mode
    the forward pass is the plain one. Tried on the cpu profile against the depthnet's overfitting
    (training loss 0.026 against 0.043 on the two-object test views at 12000 iterations) and not
    adopted: its training loss followed the plain run's (0.080 against 0.080 at 3000 iterations,
    0.049 against 0.046 at 6000) and its test depth error at 6000 iterations was 0.0445 world units,
    where a plain 6000-iteration pretraining had given 0.045 (notebook 03, "What was tried"). To
    repeat it: ``train_model("depthnet_flip", profile, "multi", iterations=6000,
    overrides={"train": {"batch_size": 8}}, model_fn=lambda n, p: DepthNetPretrain(p, flip=True))``.
    """

    def __init__(self, profile, flip: bool = False):
        super().__init__()
        self.depthnet = DepthNet(profile)
        self.flip = bool(flip)

    def forward(self, batch: dict) -> dict:
        rgb = batch["rgb"]
        if rgb.dim() != 5:
            raise ValueError(f"DepthNetPretrain expects rgb (B, T, 3, H, W), got {tuple(rgb.shape)}")
        B, T = rgb.shape[:2]
        x = rgb.reshape((B * T,) + tuple(rgb.shape[2:]))
        mirrored = None
        if self.training and self.flip:
            mirrored = (torch.rand(B * T, device=x.device) < 0.5).view(-1, 1, 1, 1)
            x = torch.where(mirrored, x.flip(-1), x)
        pred = self.depthnet(x)
        if mirrored is not None:
            pred = {k: torch.where(mirrored, v.flip(-1), v) for k, v in pred.items()}
        return {k: v.reshape((B, T) + tuple(v.shape[1:])) for k, v in pred.items()}
