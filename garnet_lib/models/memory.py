"""Recurrent 3D memories: the paper's convolutional GRU and the pooling alternatives it tried.

Every memory has the same interface, so :class:`garnet_lib.models.grnn.GRNN` can swap them:

``init_state(x) -> state``
    The state before the first view, for an input ``x (B, C_in, D, H, W)``.
``step(x, state) -> state``
    One update with the (egomotion-aligned) features of one view.
``read(state) -> (B, hidden, D, H, W)``
    The memory tensor that the decoder and the policy see.

Precision: under bf16 autocast the convolutions and gates run in bf16. The GRU state is float32
with ``state_dtype="float32"`` (the blend ``u h + (1 - u) c`` is then evaluated in fp32) or in the
compute dtype with ``state_dtype="compute"`` (what the models use: measured at 32^3, the state then
differs from an fp32 run by <= 0.003 after 8 views instead of 0.002, the logits no more than with an
fp32 state, and a training step is ~12% faster because no dtype conversions are needed).

Speed (``ConvGRU3d(elementwise="fused")``, the default; the same parameters and equations): the
element-wise part of a step runs in two hand-written autograd functions (:class:`_GateReset`,
:class:`_TanhBlend`) whose tensors are all densely laid out (a channel slice of a channels_last_3d
tensor is strided, and bf16 ``sigmoid``/``lerp`` on such slices are several times slower than on
dense tensors), ``tanh`` is evaluated through float32 (bitwise the same bf16 result, faster than
the bf16 kernel here), and the first view of a sequence, whose state is zero, convolves ``x``
alone with the input slices of the weights (the state's half of both convolutions is zero, and
the reset gate multiplies a zero state). ``elementwise="autograd"`` keeps the straightforward
formulation (autograd through plain torch ops) as the reference.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

MEMORIES = ("gru", "mean", "max")
GRU_NORMS = ("layer", "group", "none")
GRU_ELEMENTWISE = ("fused", "autograd")


def _format_of(x: torch.Tensor):
    """``x``'s memory format: ``torch.channels_last_3d`` or ``torch.contiguous_format``."""
    channels_last = x.dim() == 5 and x.shape[1] > 1 and x.stride(1) == 1
    return torch.channels_last_3d if channels_last else torch.contiguous_format


def _like(x: torch.Tensor, shape, fill: float = 0.0) -> torch.Tensor:
    """A float32 tensor of ``shape`` on ``x``'s device, in ``x``'s memory format (channels_last_3d too)."""
    return torch.full(shape, fill, dtype=torch.float32, device=x.device).contiguous(memory_format=_format_of(x))


def _sigmoid_backward(grad: torch.Tensor, y: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``grad * y * (1 - y)`` (``y = sigmoid(x)``), into ``out`` (which may be a strided view) if given."""
    if out is None:
        return torch.ops.aten.sigmoid_backward(grad, y)
    return torch.ops.aten.sigmoid_backward.grad_input(grad, y, grad_input=out)


def _tanh(a: torch.Tensor) -> torch.Tensor:
    """``tanh(a)`` in ``a``'s dtype. A bf16 input is evaluated in float32 and rounded once, which
    is what the bf16 kernel computes (bitwise equal, checked in tests/test_models.py) but ~2x faster
    on this CPU (measured: 1.0 against 2.3 ms for (4, 16, 32^3))."""
    if a.dtype in (torch.bfloat16, torch.float16):
        return torch.tanh(a.float()).to(a.dtype)
    return torch.tanh(a)


class _CatChannels(torch.autograd.Function):
    """``torch.cat([a, b], dim=1)`` whose backward hands back *dense* gradients (laid out like the
    inputs) instead of channel slices of the output's: bf16 additions that accumulate a strided
    slice run ~8x slower on this CPU than dense ones (measured: 3.8 against 0.47 ms at
    (4, 16, 32^3)), and the GRU's inputs receive several gradients (``x`` two, ``h`` three)."""

    @staticmethod
    def forward(ctx, a, b):
        ctx.split = a.shape[1]
        return torch.cat([a, b], dim=1)

    @staticmethod
    def backward(ctx, g):
        fmt = _format_of(g)
        return g[:, :ctx.split].contiguous(memory_format=fmt), g[:, ctx.split:].contiguous(memory_format=fmt)


class _SplitChannels(torch.autograd.Function):
    """``t (B, C, ...) -> (t[:, :k], t[:, k:])`` as dense tensors laid out like ``t`` (the inverse of
    :class:`_CatChannels`; its backward is one ``cat``)."""

    @staticmethod
    def forward(ctx, t, k: int):
        fmt = _format_of(t)
        return t[:, :k].contiguous(memory_format=fmt), t[:, k:].contiguous(memory_format=fmt)

    @staticmethod
    def backward(ctx, ga, gb):
        return torch.cat([ga, gb], dim=1), None


class _GateReset(torch.autograd.Function):
    """``g (B, 2 hidden, ...)`` gate pre-activations, ``h (B, hidden, ...)`` the state in the
    input's dtype -> ``(u, q)``: the update gate ``u = sigmoid(g[:, :hidden])`` in ``g``'s dtype as a
    dense tensor laid out like ``h``, and the reset state ``q = sigmoid(g[:, hidden:]) * h`` (type
    promotion: float32 for a float32 ``h``).

    One dense ``sigmoid`` over ``g``, both gates copied to dense tensors; the backward writes the
    two halves of ``dg`` in place."""

    @staticmethod
    def forward(ctx, g, h):
        C = h.shape[1]
        s = torch.sigmoid(g)
        u = torch.empty_like(h, dtype=s.dtype).copy_(s[:, :C])
        r = torch.empty_like(h, dtype=s.dtype).copy_(s[:, C:])
        ctx.save_for_backward(u, r, h)
        return u, r * h

    @staticmethod
    def backward(ctx, du, dq):
        u, r, h = ctx.saved_tensors
        C = h.shape[1]
        dg = torch.empty((h.shape[0], 2 * C) + tuple(h.shape[2:]), dtype=u.dtype, device=u.device,
                         memory_format=_format_of(h))
        _sigmoid_backward(du.to(u.dtype), u, out=dg[:, :C])
        _sigmoid_backward((dq * h).to(u.dtype), r, out=dg[:, C:])
        return dg, (dq * r).to(h.dtype)


class _TanhBlend(torch.autograd.Function):
    """``(a, h, u) -> u h + (1 - u) tanh(a)``: the candidate and the new state, as
    :meth:`ConvGRU3d._blend` computes it.

    ``h=None`` is the zero state. ``float32_blend=False``: one ``lerp`` in ``a``'s dtype (``h``
    and ``u`` in that dtype too; ``state_dtype="compute"``, or everything float32);
    ``float32_blend=True``: ``c + u (h - c)`` in float32 for a float32 ``h`` and a bf16 ``a``
    (``state_dtype="float32"`` under autocast).
    """

    @staticmethod
    def forward(ctx, a, h, u, float32_blend: bool):
        c = _tanh(a)
        if float32_blend:  # type promotion with the float32 (zero) state, as ConvGRU3d._blend
            cf = c.to(torch.promote_types(c.dtype, torch.float32))
            out = cf - u.to(cf.dtype) * cf if h is None else cf + u * (h - cf)
        else:
            out = torch.lerp(c, torch.zeros((), dtype=c.dtype, device=c.device) if h is None else h, u)
        ctx.float32_blend, ctx.zero_state = float32_blend, h is None
        if h is None:
            ctx.save_for_backward(c, u)
        else:
            ctx.save_for_backward(c, u, h)
        return out

    @staticmethod
    def backward(ctx, dout):
        c, u = ctx.saved_tensors[:2]
        h = None if ctx.zero_state else ctx.saved_tensors[2]
        dh = dout * u  # the old state's share
        da = torch.ops.aten.tanh_backward((dout - dh).to(c.dtype), c)  # dout (1 - u) tanh'
        if ctx.float32_blend:
            cf = c.to(dout.dtype)
            du = (dout * (h - cf) if h is not None else -(dout * cf)).to(u.dtype)
        else:
            du = (h - c).mul_(dout) if h is not None else (dout * c).neg_()
        return da, (None if h is None else dh.to(h.dtype)), du, None


class ConvGRU3d(nn.Module):
    """3D convolutional GRU, the paper's equations (1)-(2)::

        u, r = sigmoid(conv3d([x, h], [W_u, W_r]))
        h'   = u * h + (1 - u) * tanh(conv3d([x, r * h], W_h))

    Note the paper's convention: ``u`` weighs the *old* state (``u = 1`` keeps ``h``).

    Args:
        in_ch: channels of the input ``x``; hidden: channels of the state ``h``.
        kernel: odd cubic kernel size ("same" padding).
        norm: ``"none"`` gives exactly the equations above. ``"layer"`` (the authors' code uses a
            layer-normalized GRU) normalizes each of the three pre-activations (u, r and the
            candidate) over (C, D, H, W) per sample, with a per-channel affine, before the
            nonlinearity -- ``GroupNorm(1, hidden)``. ``"group"`` uses ``GroupNorm(4, hidden)``.

    Shapes: ``x (B, in_ch, D, H, W)``, ``h (B, hidden, D, H, W)`` -> ``(B, hidden, D, H, W)`` fp32.

    ``split_input`` (opt-in, same parameters): a convolution is linear in its input channels, so
    ``conv([x, h]) = conv_x(x) + conv_h(h)``. :func:`run_memory_folded` then convolves the inputs
    of *all* views at once and per view only the state (skipped at the first view, where the
    state is zero). In fp32 it matches the concatenated form to ~1e-6; under bf16 it rounds twice
    instead of once. Measured on this 2-core CPU (tests/benchmarks/bench_models.py --gru-split,
    cpu profile, B=4, T=4, bf16 + channels_last_3d): no consistent gain, grnn 0.307 / 0.320 s
    against 0.302 / 0.295 s per training step, LSM 0.471 / 0.499 against 0.404 / 0.526 (two runs;
    the machine's noise is larger than the difference). Off by default; a model switching to it
    would need a ``version`` bump, since its checkpoints were trained with the concatenated form.

    ``elementwise`` (not a parameter, not in the state dict): ``"fused"`` (default) computes the
    same equations with the gates' element-wise work in :class:`_GateReset` and
    :class:`_TanhBlend`, and :meth:`first_step` for the zero initial state (see the module
    docstring); ``"autograd"`` is the straightforward formulation, the reference the tests and
    tests/benchmarks/bench_models.py compare it with. ``norm != "none"`` always uses the latter.
    """

    def __init__(self, in_ch: int, hidden: int, kernel: int = 3, norm: str = "none", state_dtype: str = "float32",
                 split_input: bool = False, elementwise: str = "fused"):
        super().__init__()
        self.split_input = bool(split_input)
        if elementwise not in GRU_ELEMENTWISE:
            raise ValueError(f"elementwise must be one of {GRU_ELEMENTWISE}, got {elementwise!r}")
        self.elementwise = elementwise
        if state_dtype not in ("float32", "compute"):
            raise ValueError(f"state_dtype must be 'float32' or 'compute', got {state_dtype!r}")
        self.state_dtype = state_dtype
        if kernel % 2 != 1:
            raise ValueError(f"kernel must be odd for 'same' padding, got {kernel}")
        if norm not in GRU_NORMS:
            raise ValueError(f"unknown GRU norm {norm!r}; allowed: {', '.join(GRU_NORMS)}")
        self.in_ch, self.hidden, self.kernel, self.norm = in_ch, hidden, kernel, norm
        pad = kernel // 2
        self.gates = nn.Conv3d(in_ch + hidden, 2 * hidden, kernel, padding=pad)  # [W_u, W_r]
        self.candidate = nn.Conv3d(in_ch + hidden, hidden, kernel, padding=pad)  # W_h
        if norm == "none":
            self.norm_u = self.norm_r = self.norm_c = nn.Identity()
        else:
            groups = 1 if norm == "layer" else (4 if hidden % 4 == 0 else 1)
            self.norm_u = nn.GroupNorm(groups, hidden)
            self.norm_r = nn.GroupNorm(groups, hidden)
            self.norm_c = nn.GroupNorm(groups, hidden)

    def init_state(self, x: torch.Tensor) -> torch.Tensor:
        """Zeros ``(B, hidden, D, H, W)`` in float32, in ``x``'s memory format."""
        B, _, D, H, W = x.shape
        return _like(x, (B, self.hidden, D, H, W))

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One GRU update, equations (1)-(2); returns the new state (float32 by default).

        Under autocast the convolutions and gate nonlinearities run in bf16. With the float32
        state the blend ``u h + (1 - u) c = c + u (h - c)`` is evaluated in fp32 (type promotion),
        so the state does not lose precision from view to view; ``state_dtype="compute"`` keeps
        the state in the autocast dtype instead (one fused ``lerp``; measured: state error 0.003
        instead of 0.002 after 8 views at 32^3, logits unchanged).
        """
        hx = h.to(x.dtype) if x.dtype != h.dtype else h
        if self._fused:
            g = self.gates(_CatChannels.apply(x, hx))
            u, q = _GateReset.apply(g, hx)
            a = self.candidate(_CatChannels.apply(x, q.to(x.dtype)))
            f32 = self._float32_blend(a, h)
            return _TanhBlend.apply(a, h if f32 else hx.to(a.dtype), u.to(a.dtype), f32)
        u, r = self._gates(self.gates(torch.cat([x, hx], dim=1)))
        c = torch.tanh(self.norm_c(self.candidate(torch.cat([x, (r * hx).to(x.dtype)], dim=1))))
        return self._blend(c, h, hx, u)

    @property
    def _fused(self) -> bool:
        return self.elementwise == "fused" and self.norm == "none"

    def _float32_blend(self, a: torch.Tensor, h: torch.Tensor | None) -> bool:
        """Whether :meth:`_blend` evaluates in float32: a float32 state (``h=None``: the zero
        state of :meth:`init_state`, float32) and a lower-precision pre-activation ``a``."""
        h_dtype = torch.float32 if h is None else h.dtype
        return not (self.state_dtype == "compute" or h_dtype == a.dtype)

    def first_step(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`step` from the zero state (:meth:`init_state`): the new state, float32 by default.

        Fused: with ``h = 0`` the state's input channels of both convolutions and the reset gate
        (it multiplies ``h``) drop out, so one convolution of ``x`` alone with the input slices of
        the weights, ``[W_u; W_h][:, :in_ch]`` and biases ``[b_u; b_h]``, gives the update gate's
        and the candidate's pre-activations: the same terms as the full convolutions, about a
        third of their multiply-adds.
        """
        if not self._fused:
            return self.step(x, self.init_state(x))
        C, ci, pad = self.hidden, self.in_ch, self.kernel // 2
        w = torch.cat([self.gates.weight[:C, :ci], self.candidate.weight[:, :ci]], dim=0)
        b = torch.cat([self.gates.bias[:C], self.candidate.bias], dim=0)
        pre = F.conv3d(x, w, b, padding=pad)
        gu, a = _SplitChannels.apply(pre, C)  # dense halves: element-wise kernels on channel slices are slow
        u = torch.sigmoid(gu)
        return _TanhBlend.apply(a, None, u, self._float32_blend(a, None))

    def _gates(self, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gate pre-activations ``(B, 2 hidden, ...)`` -> ``(u, r)``."""
        if self.norm == "none":
            return torch.sigmoid(g).chunk(2, dim=1)  # one sigmoid over contiguous memory
        gu, gr = g.chunk(2, dim=1)
        return torch.sigmoid(self.norm_u(gu)), torch.sigmoid(self.norm_r(gr))

    def _blend(self, c: torch.Tensor, h: torch.Tensor, hx: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``u h + (1 - u) c`` in the state's dtype (``hx``: ``h`` in the compute dtype)."""
        if self.state_dtype == "compute" or h.dtype == c.dtype:
            return torch.lerp(c, hx.to(c.dtype), u.to(c.dtype))  # c + u (h - c)
        return c + u * (h - c)

    def read(self, h: torch.Tensor) -> torch.Tensor:
        return h

    def forward(self, x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        return self.first_step(x) if h is None else self.step(x, h)

    # -- split-input form (see ``split_input``) ----------------------------------------------------

    def input_terms(self, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The input's share of both convolutions, bias included, for any number of rows at once:
        ``xs (N, in_ch, D, H, W) -> (gates (N, 2 hidden, ...), candidate (N, hidden, ...))``."""
        pad, ci = self.kernel // 2, self.in_ch
        gx = F.conv3d(xs, self.gates.weight[:, :ci], self.gates.bias, padding=pad)
        cx = F.conv3d(xs, self.candidate.weight[:, :ci], self.candidate.bias, padding=pad)
        return gx, cx

    def step_terms(self, gx: torch.Tensor, cx: torch.Tensor, h: torch.Tensor | None) -> torch.Tensor:
        """One update from precomputed input terms; ``h=None`` means the zero initial state."""
        pad, ci = self.kernel // 2, self.in_ch
        if h is None:  # zero state: no state convolutions, and u * 0 + (1 - u) * c
            u, _ = self._gates(gx)
            c = torch.tanh(self.norm_c(cx))
            new = c - u.to(c.dtype) * c
            return new if self.state_dtype == "compute" else new.to(torch.promote_types(new.dtype, torch.float32))
        hx = h.to(gx.dtype) if h.dtype != gx.dtype else h
        u, r = self._gates(gx + F.conv3d(hx, self.gates.weight[:, ci:], None, padding=pad))
        c = cx + F.conv3d((r * hx).to(cx.dtype), self.candidate.weight[:, ci:], None, padding=pad)
        return self._blend(torch.tanh(self.norm_c(c)), h, hx, u)


class _PoolMemory(nn.Module):
    """Shared part of the pooling memories: an optional 1x1x1 projection ``in_ch -> hidden``."""

    def __init__(self, in_ch: int, hidden: int):
        super().__init__()
        self.in_ch, self.hidden = in_ch, hidden
        self.proj = nn.Identity() if in_ch == hidden else nn.Conv3d(in_ch, hidden, 1)

    def _x(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).float()


class MeanPoolMemory(_PoolMemory):
    """Running mean of the view features: ``read = (1/t) sum_s x_s``.

    State: a tuple ``(sum (B, hidden, D, H, W) fp32, count (scalar tensor))``.
    """

    def init_state(self, x: torch.Tensor):
        B, _, D, H, W = x.shape
        return _like(x, (B, self.hidden, D, H, W)), torch.zeros((), device=x.device)

    def step(self, x: torch.Tensor, state):
        total, count = state
        return total + self._x(x), count + 1

    def read(self, state) -> torch.Tensor:
        total, count = state
        return total / count.clamp(min=1)


class MaxPoolMemory(_PoolMemory):
    """Running element-wise max of the view features. State: ``(B, hidden, D, H, W)`` fp32.

    Before the first step the state is ``-inf``; ``read`` maps it to 0.
    """

    def init_state(self, x: torch.Tensor) -> torch.Tensor:
        B, _, D, H, W = x.shape
        return _like(x, (B, self.hidden, D, H, W), float("-inf"))

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return torch.maximum(h, self._x(x))

    def read(self, h: torch.Tensor) -> torch.Tensor:
        return torch.where(torch.isinf(h), torch.zeros_like(h), h)


def build_memory(kind: str, in_ch: int, hidden: int, norm: str = "none", state_dtype: str = "float32",
                 split_input: bool = False, elementwise: str = "fused") -> nn.Module:
    """``"gru"`` (:class:`ConvGRU3d`), ``"mean"`` or ``"max"``."""
    if kind == "gru":
        return ConvGRU3d(in_ch, hidden, 3, norm=norm, state_dtype=state_dtype, split_input=split_input,
                         elementwise=elementwise)
    if kind == "mean":
        return MeanPoolMemory(in_ch, hidden)
    if kind == "max":
        return MaxPoolMemory(in_ch, hidden)
    raise ValueError(f"unknown memory {kind!r}; allowed: {', '.join(MEMORIES)}")


def run_memory(memory: nn.Module, xs: torch.Tensor, state=None):
    """Run a memory over a sequence ``xs (B, T, C, D, H, W)`` from ``state`` (None: the initial one).

    Returns ``(reads (B, T, hidden, D, H, W) fp32, final state)``; pass the state back to continue
    the sequence one view at a time (the active-vision loop). The reads are a (non-contiguous)
    view of a time-major buffer; see :func:`run_memory_folded`, which the models use.
    """
    B, T = xs.shape[:2]
    folded = xs.transpose(0, 1).reshape((T * B,) + tuple(xs.shape[2:]))
    reads, state = run_memory_folded(memory, folded, B, state)
    return reads.reshape((T, B) + tuple(reads.shape[1:])).transpose(0, 1), state


def run_memory_folded(memory: nn.Module, xs: torch.Tensor, batch_size: int, state=None):
    """Time-major version: ``xs (T*B, C, D, H, W)`` -> ``(reads (T*B, hidden, D, H, W) fp32, state)``.

    Row ``t * B + b`` is view ``t`` of scene ``b``: the per-view slices are contiguous (in
    channels_last_3d too), so the loop copies nothing, and the reads go to a decoder as they are.
    """
    B = int(batch_size)
    T = xs.shape[0] // B
    if T * B != xs.shape[0]:
        raise ValueError(f"{xs.shape[0]} rows are not a multiple of the batch size {B}")
    if getattr(memory, "split_input", False):
        gx, cx = memory.input_terms(xs)  # every view's input share at once; per view only the state's
        outs = []
        for gxt, cxt in zip(gx.split(B, dim=0), cx.split(B, dim=0)):
            state = memory.step_terms(gxt, cxt, state)
            outs.append(memory.read(state))
        return torch.cat(outs, dim=0), state
    outs = []
    for t, xt in enumerate(xs.split(B, dim=0)):  # split (backward: one cat), not T slices (T zero-filled grads)
        if state is None and hasattr(memory, "first_step"):
            state = memory.first_step(xt)
        else:
            state = memory.step(xt, memory.init_state(xt) if state is None else state)
        outs.append(memory.read(state))
    return torch.cat(outs, dim=0), state
