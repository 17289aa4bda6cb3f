"""Learning-free space carving from depth maps: the no-learning baseline of Table 1.

Every voxel of the reference (first-view) memory grid is projected into each view (the
conventions of :mod:`garnet_lib.camera`: ``X_cur - t = R_rel (X_ref - t)``, ``t = (0, 0, radius)``,
the projection :func:`garnet_lib.camera.project_normalized`; a voxel center reads the pixel its
projection falls in, ``floor(u), floor(v)`` with ``u = (u_norm + 1) W / 2``). A view *frees*
(carves) a voxel when the voxel center lies inside the view's frustum and

- the pixel is background (depth ``0``: the ray hits nothing): the whole ray is free;
- the pixel sees the table or another non-object surface (mask ``0``, depth ``d > 0``): free in
  front of it, ``z < d - margin`` (``carve_behind_table=True`` frees the whole ray: objects stand
  on the table, so nothing of interest lies behind it; off by default);
- the pixel sees an object (mask ``1``, depth ``d``): free in front of it, ``z < d - margin``.

Voxels behind an observed surface stay "occupied / unknown". **A voxel outside every frustum so
far stays unknown and counts as occupied** (``unseen="occupied"``, the conservative visual-hull
convention under which carving never removes an occupied voxel; ``unseen="free"`` is the
alternative). The occupancy after ``t`` views is "not carved by any of views ``1..t``", so it can
only shrink with more views. Outputs are hard 0/1 probabilities, so any threshold in (0, 1]
gives the same IoU.

``margin`` defaults to half a voxel side: a tolerance against the depth of the pixel center's
ray differing from the depth at the voxel center's own ray.
"""
from __future__ import annotations

import torch

from .camera import Grid, ViewSphere, project_normalized, relative_rotation_torch


def carve_views(depth: torch.Tensor, mask: torch.Tensor, angles: torch.Tensor, data_cfg,
                margin: float | None = None, carve_behind_table: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view carving of the first view's grid.

    ``depth``, ``mask`` ``(B, T, 1, H, W)``, ``angles`` ``(B, T, 2)`` degrees. Returns ``free`` and
    ``seen``, both ``(B, T, S^3)`` bool: view ``t`` frees the voxel / has the voxel in its frustum.
    """
    B, T, _, H, W = depth.shape
    if H != W:
        raise ValueError(f"square images expected, got {H}x{W}")
    sphere, grid = ViewSphere.from_config(data_cfg), Grid.from_config(data_cfg)
    margin = 0.5 * grid.voxel if margin is None else float(margin)
    dev = depth.device
    pts = grid.centers_torch(torch.float32, dev).reshape(-1, 3)  # (N, 3) relative to the grid center
    ang = angles.to(dev, torch.float32)
    R = relative_rotation_torch(ang[:, :1].expand(B, T, 2), ang).to(dev)  # (B, T, 3, 3) ref -> cur
    cam = torch.einsum("btij,nj->btni", R, pts)  # (B, T, N, 3)
    cam = cam + torch.tensor([0.0, 0.0, sphere.radius], device=dev)
    z = cam[..., 2]
    uv, seen = project_normalized(cam, H, W, sphere.fov_deg)
    u = (uv[..., 0] + 1.0) * (W / 2.0)  # pixel coordinates (pixel centers at +0.5)
    v = (uv[..., 1] + 1.0) * (H / 2.0)
    col = u.floor().clamp(0, W - 1).long()
    row = v.floor().clamp(0, H - 1).long()
    flat = (row * W + col)  # (B, T, N)
    d = depth.reshape(B, T, H * W).float().gather(2, flat)
    m = mask.reshape(B, T, H * W).float().gather(2, flat) > 0.5
    background = d <= 0
    in_front = z < d - margin
    if carve_behind_table:
        free = background | (~m) | in_front
    else:
        free = background | in_front
    return free & seen, seen


def carve_sequence(batch: dict, data_cfg, margin: float | None = None, unseen: str = "occupied",
                   carve_behind_table: bool = False) -> torch.Tensor:
    """Occupancy after each view ``(B, T, 1, S, S, S)`` (float 0/1) in the first view's frame.

    Uses ``batch["depth"]``, ``batch["mask"]`` (``(B, T, 1, H, W)``) and ``batch["angles"]``
    (``(B, T, 2)``). Occupied after ``t`` views = not carved by views ``1..t``; voxels no view so
    far has seen are occupied (``unseen="occupied"``) or free (``unseen="free"``).
    """
    if unseen not in ("occupied", "free"):
        raise ValueError(f"unseen must be 'occupied' or 'free', got {unseen!r}")
    free, seen = carve_views(batch["depth"], batch["mask"], batch["angles"], data_cfg, margin, carve_behind_table)
    carved = torch.cummax(free.to(torch.uint8), dim=1).values.bool()
    occ = ~carved
    if unseen == "free":
        ever_seen = torch.cummax(seen.to(torch.uint8), dim=1).values.bool()
        occ = occ & ever_seen
    B, T = occ.shape[:2]
    S = int(data_cfg.grid_size)
    return occ.float().reshape(B, T, 1, S, S, S)


class SpaceCarving(torch.nn.Module):
    """:func:`carve_sequence` as a parameter-free model for :func:`garnet_lib.evaluation.evaluate`.

    Returns ``{"occupancy_probs": ...}`` in the reference frame. Always computed in fp32: the carving
    is geometry (projections of voxel centers), so autocast (evaluation's bf16) is switched off inside.
    """

    output_frame = "reference"

    def __init__(self, data_cfg, margin: float | None = None, unseen: str = "occupied",
                 carve_behind_table: bool = False):
        super().__init__()
        self.data_cfg, self.margin, self.unseen, self.carve_behind_table = data_cfg, margin, unseen, carve_behind_table

    def forward(self, batch: dict) -> dict:
        with torch.autocast(batch["rgb"].device.type, enabled=False):
            return {"occupancy_probs": carve_sequence(batch, self.data_cfg, self.margin, self.unseen,
                                                      self.carve_behind_table)}
