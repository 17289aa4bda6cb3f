"""2D and 3D U-Nets (supplementary Table 3) and the building blocks shared by every network.

Layout of a U-Net with encoder widths ``channels = (c_0, ..., c_{n-1})`` on an input of side ``S``::

    e_i  = block(conv 4^d, stride 2, pad 1)      width c_i at S / 2^(i+1)      i = 0..n-1
    b    = block(conv 3^d, stride 1) of e_{n-1}   width `bottleneck` (optional, 0: none)
    d_i  = [block(deconv 4^d, stride 2)(d_{i+1}) -> width c_{i-1}, e_{i-1}]   (skip concat)
    out  = deconv 4^d, stride 2 (linear, no norm) of d_1 -> out_ch at S
    head = block(conv 3^d) of d_1 (at S/2) -> conv 1^d -> embed_dim, conv 1^d -> n_classes (optional)

``block`` = conv -> norm -> leaky ReLU(0.2). This reproduces the paper's table: for the ``paper``
profile the 3D encoder is 16/32/64/128/256 (64^3 -> 2^3) and the decoder 128/64/32/16/1 with skip
concatenations; the 2D depthnet 64/128/256/512/512/512/512 with the decoder 512/512/512/256/128/64/2.
Differences (stated in the notebook): the optional stride-1 bottleneck is the authors' code's (a valid
4^3 conv to 256 channels there), not in the paper's table; the norm type is not given by the paper.

Memory format and precision: every network here is an :class:`Net`, whose ``.to(memory_format=
torch.channels_last_3d)`` converts 5-D weights to ``channels_last_3d`` and 4-D weights to
``channels_last`` (plain ``nn.Module.to`` would refuse a model that mixes 2D and 3D convolutions)
and makes the forward passes lay their activations out the same way. Everything runs under
``torch.autocast("cpu", dtype=torch.bfloat16)``; geometry (projections, sampling coordinates) and
losses are computed in float32. The one exception: on a CPU whose oneDNN gives a wrong bf16 weight
gradient for a 3D convolution with a kernel as large as its input (:class:`Conv3d`), those run in fp32.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ..config import check_grid_size
from ..utils import cpu_bf16_small_conv_ok

NORMS = ("layer", "group", "batch", "none")
LEAK = 0.2


class Net(nn.Module):
    """``nn.Module`` with a channels-last switch that works for mixed 2D/3D models.

    ``net.to(memory_format=torch.channels_last_3d)`` (or ``torch.channels_last``) converts 4-D
    parameters to ``channels_last`` and 5-D ones to ``channels_last_3d`` and sets
    :attr:`channels_last`; :meth:`cl` then lays activations out accordingly.
    """

    _channels_last: bool = False

    def to(self, *args, **kwargs):  # noqa: D102
        fmt = kwargs.pop("memory_format", None)
        if args or kwargs:
            super().to(*args, **kwargs)
        if fmt is not None:
            set_memory_format(self, fmt)
        return self

    @property
    def channels_last(self) -> bool:
        return self._channels_last

    def cl(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` in channels-last layout when the net was switched to it (4-D and 5-D tensors)."""
        if not self._channels_last:
            return x
        if x.dim() == 5:
            return x.contiguous(memory_format=torch.channels_last_3d)
        if x.dim() == 4:
            return x.contiguous(memory_format=torch.channels_last)
        return x


def set_memory_format(model: nn.Module, memory_format) -> nn.Module:
    """Convert ``model``'s conv weights and set the activation layout of its :class:`Net` parts.

    ``torch.channels_last_3d`` / ``torch.channels_last``: 4-D tensors to ``channels_last``, 5-D to
    ``channels_last_3d``. ``torch.contiguous_format``: back to the default.
    """
    on = memory_format in (torch.channels_last_3d, torch.channels_last)
    if not on and memory_format != torch.contiguous_format:
        raise ValueError(f"unsupported memory format {memory_format}")

    def convert(t):
        if t.dim() == 5:
            return t.contiguous(memory_format=torch.channels_last_3d if on else torch.contiguous_format)
        if t.dim() == 4:
            return t.contiguous(memory_format=torch.channels_last if on else torch.contiguous_format)
        return t

    with torch.no_grad():
        for mod in model.modules():
            for name, p in list(mod._parameters.items()):
                if p is not None and p.dim() in (4, 5):
                    p.data = convert(p.data)
            if isinstance(mod, Net):
                mod._channels_last = on
    return model


def make_norm(kind: str, channels: int, dims: int) -> nn.Module:
    """``layer``: GroupNorm(1, C), i.e. layer norm over (C, spatial) per sample with a per-channel
    affine (batch-independent, and the fastest norm in bf16 channels-last on the CPU: GroupNorm's
    backward there slows down with the number of groups); ``group``: GroupNorm with up to 8 groups
    of >= 2 channels; ``batch``: BatchNorm; ``none``."""
    if kind == "layer":
        return nn.GroupNorm(1, channels)
    if kind == "group":
        groups = next(g for g in (8, 4, 2, 1) if channels % g == 0 and channels // g >= 2 or g == 1)
        return nn.GroupNorm(groups, channels)
    if kind == "batch":
        return (nn.BatchNorm3d if dims == 3 else nn.BatchNorm2d)(channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}; allowed: {', '.join(NORMS)}")


def _fp32_on_this_cpu(conv, x: torch.Tensor) -> bool:
    """True where ``conv`` (a 3D convolution or transposed convolution) must run in fp32 on ``x``
    ``(B, C, D, H, W)``: on the CPU, under bf16 autocast, with a kernel at least as large as the
    input along some axis, where :func:`garnet_lib.utils.cpu_bf16_small_conv_ok` finds oneDNN's
    bf16 weight gradient wrong."""
    return (x.device.type == "cpu" and torch.is_autocast_enabled("cpu")
            and any(k >= s for k, s in zip(conv.kernel_size, x.shape[2:])) and not cpu_bf16_small_conv_ok())


class _Fp32WhereBroken:
    """The forward of :class:`Conv3d` and :class:`ConvTranspose3d`: in fp32, outside autocast, where
    :func:`_fp32_on_this_cpu`; else the torch class's own forward, to the bit."""

    def forward(self, x: torch.Tensor, *args) -> torch.Tensor:
        if _fp32_on_this_cpu(self, x):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float(), *args)
        return super().forward(x, *args)


class Conv3d(_Fp32WhereBroken, nn.Conv3d):
    """``nn.Conv3d`` that computes in fp32 where :func:`_fp32_on_this_cpu`: the U-Net's bottleneck
    (a 3^3 kernel on a 2^3 input) and the policy's last convolutions. These are the smallest
    convolutions of the networks, so fp32 costs nothing measurable. Elsewhere, and on every CPU whose
    bf16 gradient is right, it is ``nn.Conv3d`` itself."""


class ConvTranspose3d(_Fp32WhereBroken, nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` with :class:`Conv3d`'s fp32 rule (the same oneDNN weight gradient)."""


class ConvBlock(nn.Sequential):
    """conv (or transposed conv) -> norm -> leaky ReLU(0.2), in 2 or 3 dimensions."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int = 1, padding: int = 0,
                 dims: int = 3, norm: str = "group", transpose: bool = False, act: bool = True):
        conv_cls = {(3, False): Conv3d, (3, True): ConvTranspose3d,
                    (2, False): nn.Conv2d, (2, True): nn.ConvTranspose2d}[(dims, transpose)]
        layers = [conv_cls(in_ch, out_ch, kernel, stride=stride, padding=padding, bias=norm == "none"),
                  make_norm(norm, out_ch, dims)]
        if act:
            layers.append(nn.LeakyReLU(LEAK, inplace=True))
        super().__init__(*layers)


def _check_divisible(shape, n_down: int, dims: int, what: str) -> None:
    if dims == 3:
        for s in shape:
            check_grid_size(int(s), n_down)
    else:
        bad = [int(s) for s in shape if int(s) % (2 ** n_down) or int(s) < 2 ** n_down]
        if bad:
            raise ValueError(f"{what} of size {tuple(int(s) for s in shape)} cannot be halved {n_down} times "
                             f"by the 2D U-Net; use sides that are multiples of {2 ** n_down}")


class _UNet(Net):
    def __init__(self, in_ch, out_ch, channels, bottleneck=0, dims=3, norm="group", embed_dim=0, n_classes=0,
                 out_bias=None):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if not channels:
            raise ValueError("a U-Net needs at least one encoder width")
        self.in_ch, self.out_ch, self.channels, self.dims = in_ch, out_ch, channels, dims
        self.n_down = len(channels)
        self.encoder = nn.ModuleList()
        prev = in_ch
        for c in channels:
            self.encoder.append(ConvBlock(prev, c, 4, 2, 1, dims, norm))
            prev = c
        self.bottleneck = ConvBlock(prev, bottleneck, 3, 1, 1, dims, norm) if bottleneck else nn.Identity()
        prev = bottleneck or prev
        self.decoder = nn.ModuleList()
        for i in range(self.n_down - 1, 0, -1):  # up to the resolution of e_{i-1}
            self.decoder.append(ConvBlock(prev, channels[i - 1], 4, 2, 1, dims, norm, transpose=True))
            prev = 2 * channels[i - 1]
        self.half_channels = prev  # features at S/2, before the last deconv
        conv = nn.Conv3d if dims == 3 else nn.Conv2d
        deconv = nn.ConvTranspose3d if dims == 3 else nn.ConvTranspose2d
        self.out = deconv(prev, out_ch, 4, stride=2, padding=1)  # the table's last deconv, linear
        if out_bias is not None:
            nn.init.constant_(self.out.bias, float(out_bias))
        self.embed_dim, self.n_classes = int(embed_dim), int(n_classes)
        if self.embed_dim or self.n_classes:
            width = max(channels[0], self.embed_dim)
            self.head = ConvBlock(prev, width, 3, 1, 1, dims, norm)
            self.embed_out = conv(width, self.embed_dim, 1) if self.embed_dim else None
            self.class_out = conv(width, self.n_classes, 1) if self.n_classes else None
        else:
            self.head = None

    def _run(self, x):
        _check_divisible(x.shape[2:], self.n_down, self.dims, "input")
        x = self.cl(x)
        skips = []
        for enc in self.encoder:
            x = enc(x)
            skips.append(x)
        x = self.bottleneck(x)
        for j, dec in enumerate(self.decoder):
            x = dec(x)
            x = torch.cat([x, skips[self.n_down - 2 - j]], dim=1)
        half = x
        out = {"out": self.out(half)}
        if self.head is not None:
            h = self.head(half)
            if self.embed_out is not None:
                out["embeddings"] = self.embed_out(h)
            if self.class_out is not None:
                out["class_logits"] = self.class_out(h)
        return out


class UNet3d(_UNet):
    """3D U-Net decoder of the memory (supplementary Table 3).

    Args:
        in_ch, out_ch: input and output channels; channels: encoder widths (each a stride-2 4^3
        conv); bottleneck: width of a stride-1 3^3 conv at the coarsest level (0: none);
        norm: ``group`` / ``batch`` / ``none``; embed_dim, n_classes: widths of the optional
        half-resolution head (0: no head); out_bias: initial bias of the output conv (e.g. the
        log-odds of the mean occupancy).

    ``forward(x (N, in_ch, S, S, S)) -> dict``: ``"out" (N, out_ch, S, S, S)``, and with the head
    ``"embeddings" (N, embed_dim, S/2, S/2, S/2)``, ``"class_logits" (N, n_classes, S/2, S/2, S/2)``.
    Raises ``ValueError`` unless every side is a multiple of ``2 ** len(channels)`` (and >= 8).
    """

    def __init__(self, in_ch: int, out_ch: int, channels, bottleneck: int = 0, norm: str = "group",
                 embed_dim: int = 0, n_classes: int = 0, out_bias: float | None = None):
        super().__init__(in_ch, out_ch, channels, bottleneck, 3, norm, embed_dim, n_classes, out_bias)

    def forward(self, x: torch.Tensor) -> dict:
        if x.dim() != 5:
            raise ValueError(f"UNet3d expects (N, C, D, H, W), got {tuple(x.shape)}")
        return self._run(x)


class UNet2d(_UNet):
    """2D U-Net (the depthnet of supplementary Table 3, and LSM's image feature extractor).

    ``forward(x (N, in_ch, H, W)) -> (N, out_ch, H, W)``; H and W must be multiples of
    ``2 ** len(channels)`` (``ValueError`` otherwise).
    """

    def __init__(self, in_ch: int, out_ch: int, channels, norm: str = "group", bottleneck: int = 0):
        super().__init__(in_ch, out_ch, channels, bottleneck, 2, norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4:
            raise ValueError(f"UNet2d expects (N, C, H, W), got {tuple(x.shape)}")
        return self._run(x)["out"]
