"""Baselines: the paper's 1D-LSTM (supplementary Table 2) and Learnt Stereo Machines (Kar et al. 2017).

LSTMBaseline
    2D conv encoders of RGB and of depth (same architecture, separate weights: they take 3 and 2
    channels), a pose encoder fc(64)-fc(128) of the view's pose relative to the first view, a fuser
    fc(hidden/2)-fc(hidden) (the paper: 2048-4096), an LSTM of ``lstm_hidden`` units over the views,
    and a 3D deconvolution decoder to ``S^3`` in the first view's frame. Its output bias starts at the
    log-odds of the mean occupancy: an untuned prototype collapsed to empty predictions.

LSM
    A 2D U-Net extracts ``lsm_feature_channels`` features per pixel from RGB (RGB + depth + mask for
    "LSM + depth"); the features are unprojected *late*, with *absolute* poses, into a grid fixed in
    the world: each world voxel center is projected with ``K [R | t]`` (:mod:`garnet_lib.camera`) into
    every view and the feature map is sampled bilinearly there; the voxel's projected depth
    ``(z - radius) / (E / 2)`` is appended as a channel, and everything outside the view frustum is
    zero. A 1x1x1 conv back to F channels, a 3D ConvGRU and the 3D U-Net follow. Its ground truth
    is ``occupancy_world``.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..camera import Grid, ViewSphere, project_normalized, rotation_world_to_camera_torch
from .grnn import fold, fold_time_major, prior_logit, unfold, unfold_time_major
from .memory import ConvGRU3d, run_memory_folded
from .unet import LEAK, ConvBlock, Net, UNet2d, UNet3d

_ENCODER_STRIDES = (2, 2, 1, 2, 1, 2)  # the paper's 3x3 layers; its last layer is a 4x4 stride-2 conv


def depth_input(depth: torch.Tensor, mask: torch.Tensor, radius: float) -> torch.Tensor:
    """``[(depth - radius) * mask, mask]`` along dim -3: depth centered on the grid, 0 on background."""
    return torch.cat([(depth - radius) * mask, mask], dim=-3)


class ImageEncoder(nn.Sequential):
    """Supplementary Table 2's image encoder: 3x3 convs with strides 2, 2, 1, 2, 1, 2 (then 2), and a
    final 4x4 stride-2 conv; ``(N, in_ch, H, W) -> (N, channels[-1], h, h)``. ``out_features`` is
    ``channels[-1] * h * h``."""

    def __init__(self, in_ch: int, channels, image_size: int, norm: str = "group"):
        layers, prev, s = [], in_ch, int(image_size)
        for i, c in enumerate(channels[:-1]):
            stride = _ENCODER_STRIDES[i] if i < len(_ENCODER_STRIDES) else 2
            if s < 8:
                stride = 1
            layers.append(ConvBlock(prev, c, 3, stride, 1, dims=2, norm=norm))
            s = -(-s // stride)
            prev = c
        layers.append(ConvBlock(prev, channels[-1], 4, 2, 1, dims=2, norm=norm))
        s = (s - 2) // 2 + 1
        if s < 1:
            raise ValueError(f"image size {image_size} is too small for {len(channels)} encoder layers")
        super().__init__(*layers)
        self.out_features = int(channels[-1]) * s * s


class LSTMBaseline(Net):
    """The 1D-LSTM baseline.

    ``forward(batch) -> {"occupancy_logits": (B, T, 1, S, S, S), "hidden": (B, T, lstm_hidden)}``;
    batch keys ``rgb``, ``depth``, ``mask``, ``angles``. Pose input per view: sin/cos of its
    elevation, of the first view's elevation and of the azimuth relative to the first view (the
    output frame is the first view's, so this is all the pose it needs).
    """

    output_frame = "reference"

    def __init__(self, profile, use_depth: bool = True, occupancy_prior: float | None = None):
        super().__init__()
        m, d = profile.model, profile.data
        self.grid_size, self.radius, self.use_depth = int(d.grid_size), float(d.radius), bool(use_depth)
        hidden = int(m.lstm_hidden)
        self.rgb_encoder = ImageEncoder(3, m.lstm_encoder_channels, d.image_size, m.norm)
        self.depth_encoder = ImageEncoder(2, m.lstm_encoder_channels, d.image_size, m.norm) if use_depth else None
        feat = self.rgb_encoder.out_features * (2 if use_depth else 1)
        self.pose_encoder = nn.Sequential(nn.Linear(6, 64), nn.LeakyReLU(LEAK), nn.Linear(64, 128), nn.LeakyReLU(LEAK))
        self.fuser = nn.Sequential(nn.Linear(feat + 128, max(hidden // 2, 1)), nn.LeakyReLU(LEAK),
                                   nn.Linear(max(hidden // 2, 1), hidden), nn.LeakyReLU(LEAK))
        self.lstm = nn.LSTM(hidden, hidden, batch_first=True)
        dec = tuple(int(c) for c in m.lstm_decoder_channels)
        n_up = (len(dec) + 1) // 2  # layers 0, 2, 4, ...: 4^3 stride-2 deconvs; odd ones: 3^3 stride 1
        if self.grid_size % (2 ** n_up) or self.grid_size < 2 ** n_up:
            raise ValueError(f"grid size {self.grid_size} cannot be reached by {n_up} stride-2 deconvolutions; "
                             f"use a multiple of {2 ** n_up}")
        self.s0, self.c0 = self.grid_size // 2 ** n_up, dec[0]
        self.to_volume = nn.Linear(hidden, self.c0 * self.s0 ** 3)
        layers, prev = [], self.c0
        for i, c in enumerate(dec):
            if i % 2 == 0:
                layers.append(ConvBlock(prev, c, 4, 2, 1, dims=3, norm=m.norm, transpose=True))
            else:
                layers.append(ConvBlock(prev, c, 3, 1, 1, dims=3, norm=m.norm, transpose=True))
            prev = c
        self.decoder = nn.Sequential(*layers)
        self.out = nn.Conv3d(prev, 1, 1)  # the table's deconv3d(1,1,1,1,1)
        nn.init.constant_(self.out.bias, prior_logit() if occupancy_prior is None else prior_logit(occupancy_prior))

    @staticmethod
    def pose_features(angles: torch.Tensor) -> torch.Tensor:
        """``(B, T, 2)`` degrees -> ``(B, T, 6)``: sin/cos of elevation, first elevation, relative azimuth."""
        a = torch.deg2rad(angles.float())
        e, e0 = a[..., 0], a[:, :1, 0].expand_as(a[..., 0])
        daz = a[..., 1] - a[:, :1, 1]
        return torch.stack([e.sin(), e.cos(), e0.sin(), e0.cos(), daz.sin(), daz.cos()], dim=-1)

    def forward(self, batch: dict) -> dict:
        rgb = batch["rgb"]
        B, T = rgb.shape[:2]
        parts = [self.rgb_encoder(self.cl(fold(rgb) - 0.5)).flatten(1)]
        if self.depth_encoder is not None:
            dm = depth_input(batch["depth"].float(), batch["mask"].float(), self.radius)
            parts.append(self.depth_encoder(self.cl(fold(dm))).flatten(1))
        parts.append(self.pose_encoder(fold(self.pose_features(batch["angles"]))))
        fused = self.fuser(torch.cat([p.to(parts[0].dtype) for p in parts], dim=1))
        h, _ = self.lstm(unfold(fused, B))
        vol = self.to_volume(fold(h)).reshape(B * T, self.c0, self.s0, self.s0, self.s0)
        logits = self.out(self.decoder(self.cl(vol)))
        return {"occupancy_logits": unfold(logits.float(), B), "hidden": h.float()}


def project_world_grid(angles: torch.Tensor, sphere: ViewSphere, grid: Grid, image_size: int):
    """Project the world-aligned grid's voxel centers into views (:func:`garnet_lib.camera.project_normalized`).

    Args:
        angles: ``(N, 2)`` absolute (elevation, azimuth) degrees; sphere: the cameras (``fov_deg``,
        ``radius``); grid: the world-aligned grid ``(S, E)``; image_size: ``W = H`` of the views.
    Returns:
        ``coords (N, S, S*S, 2)`` grid_sample coordinates (align_corners=False: ``u_norm = 2 u / W - 1``
        with ``u = f x / z + W / 2``), ``depth (N, S, S, S)`` camera z-depth of each voxel center and
        ``valid (N, S, S, S)`` bool (in front of the camera and inside the image). Voxel ``[k, j, i]``
        is the world point ``(x_i, y_j, z_k)`` of :func:`garnet_lib.camera.voxel_centers`.
    """
    angles = angles.float()
    N, S = angles.shape[0], grid.size
    P = grid.centers_torch(torch.float32, angles.device)  # (S, S, S, 3)
    R = rotation_world_to_camera_torch(angles[:, 0], angles[:, 1]).to(angles.device)  # (N, 3, 3)
    X = torch.einsum("nij,kyxj->nkyxi", R, P)
    X = X + torch.tensor([0.0, 0.0, sphere.radius], device=angles.device)
    uv, valid = project_normalized(X, image_size, image_size, sphere.fov_deg)
    return uv.reshape(N, S, S * S, 2), X[..., 2], valid


class LSM(Net):
    """Learnt Stereo Machines with late unprojection of learned features into a world-fixed grid.

    Args:
        profile: widths ``lsm_feature_channels`` (features and GRU), ``depthnet_channels`` (its 2D
            U-Net), ``unet3d_*``; use_depth: also feed depth and mask to the 2D U-Net (LSM + depth).

    ``forward(batch) -> {"occupancy_logits": (B, T, 1, S, S, S), "memory_states": (B, T, F, S, S, S)}``
    in the world-aligned grid (``output_frame = "world"``: compare with ``occupancy_world``). Uses
    ``rgb``, ``angles`` (absolute), and ``depth``, ``mask`` when ``use_depth``; ``angle_noise``
    (B, T, 2) degrees is added to the angles when present.
    """

    output_frame = "world"
    version = 2  # enters the checkpoint identity (garnet_lib.checkpoints.run_config)

    def __init__(self, profile, use_depth: bool = False):
        super().__init__()
        m, d = profile.model, profile.data
        self.sphere, self.grid = ViewSphere.from_config(d), Grid.from_config(d)  # cameras, world-aligned grid
        self.radius, self.use_depth = float(d.radius), bool(use_depth)
        Fc = int(m.lsm_feature_channels)
        self.features = UNet2d(3 + (2 if use_depth else 0), Fc, m.depthnet_channels, norm=m.norm)
        # 1x1x1 conv F+1 -> F before the GRU (as GRNN's 7 -> C): the GRU's convolutions then see
        # 2F input channels, a multiple of 16 that the bf16 (AMX) kernels block well; 2F+1 did not.
        self.proj = nn.Conv3d(Fc + 1, Fc, 1)
        self.memory = ConvGRU3d(Fc, Fc, 3, norm=m.gru_norm, state_dtype="compute")
        self.unet = UNet3d(Fc, 1, m.unet3d_channels, m.unet3d_bottleneck, norm=m.norm, out_bias=prior_logit())

    def unproject(self, feats: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
        """Features ``(N, F, H, W)`` and absolute angles ``(N, 2)`` -> ``(N, F + 1, S, S, S)`` fp32."""
        with torch.autocast("cpu", enabled=False), torch.autocast("cuda", enabled=False):
            feats = feats.float()
            N, Fc, H, W = feats.shape
            if H != W:
                raise ValueError(f"LSM expects square images, got {H}x{W}")
            coords, Z, valid = project_world_grid(angles, self.sphere, self.grid, W)
            S = self.grid.size
            v = F.grid_sample(feats, coords, mode="bilinear", padding_mode="zeros", align_corners=False)
            v = v.reshape(N, Fc, S, S, S)
            z = ((Z - self.radius) / (self.grid.extent / 2.0))[:, None]
            return torch.cat([v, z], dim=1) * valid[:, None].float()

    def forward(self, batch: dict) -> dict:
        rgb = batch["rgb"]
        B, T = rgb.shape[:2]
        # time-major (row t*B + b) like the angles below and the memory: images, poses and
        # memory rows must line up (version 2 fixed images folded batch-major here)
        img = fold_time_major(rgb).float() - 0.5
        if self.use_depth:
            dm = depth_input(batch["depth"].float(), batch["mask"].float(), self.radius)
            img = torch.cat([img, fold_time_major(dm)], 1)
        feats = self.features(self.cl(img))
        angles = batch["angles"].float()
        if batch.get("angle_noise") is not None:
            angles = angles + batch["angle_noise"].float()
        x = self.unproject(feats, fold_time_major(angles))  # (T*B, F+1, S^3), time-major
        reads, _ = run_memory_folded(self.memory, self.proj(self.cl(x)), B)
        out = self.unet(reads)
        return {"occupancy_logits": unfold_time_major(out["out"].float(), B).contiguous(),
                "memory_states": unfold_time_major(reads.float(), B)}
