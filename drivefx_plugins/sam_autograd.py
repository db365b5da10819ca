"""sam_msnet's autograd fast paths: the same maths as the paper model, fewer passes over memory.

Hand-written ``torch.autograd.Function``s for the spatial-attention block of
:mod:`drivefx_plugins.sam_msnet` (the paper model, which calls them): the channel
mean/max pooling with one fused backward (:class:`_ChannelMeanMax`), the SAM's "same"
convolution with a faster input gradient (:class:`_SameConv`), a layout change with its
gradient in the input's layout (:class:`_Layout`), and attention + residual + max-pool in
one node (:class:`_AttendAndPool`; :class:`_AttendAndPoolCpu` runs it through the C++
kernels of :mod:`drivefx_plugins.sam_kernels`). Each is tested against plain torch ops
(values, gradients, ``gradcheck``). No ``nn.Module`` lives here: saved models name the
modules of :mod:`drivefx_plugins.sam_msnet` by import path, and those stay there.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from drivefx_plugins import sam_kernels


def _channel_mean(x: torch.Tensor) -> torch.Tensor:
    """``x.mean(1, keepdim=True)``, without ``mean``'s full-size float32 copy for bf16 inputs.

    For bf16, ``mean`` first copies the whole tensor to float32 (~8x the time of
    the reduction itself here). ``sum`` accumulates bf16 in float32 without that
    copy and rounds once; dividing by a power of two is exact, so for the block
    widths 8, 16, 32... the result is bit-identical to ``mean`` (tested).
    """
    c = x.shape[1]
    if x.dtype is torch.bfloat16 and c & (c - 1) == 0:
        return x.sum(dim=1, keepdim=True) / c
    return x.mean(dim=1, keepdim=True)


_HALF = (torch.bfloat16, torch.float16)


def _gather(x: torch.Tensor, dim: int, index: torch.Tensor) -> torch.Tensor:
    """``x.gather(dim, index)``; 2-byte floats gather their bits as int16 (~2.5x faster on CPU)."""
    if x.dtype in _HALF:
        return x.view(torch.int16).gather(dim, index).view(x.dtype)
    return x.gather(dim, index)


def _add_at_unique(x: torch.Tensor, dim: int, index: torch.Tensor, src: torch.Tensor) -> None:
    """``x.scatter_add_(dim, index, src)`` for indices unique along ``dim``, in place.

    CPU ``scatter_add_``/``scatter_`` on bf16 run ~17x slower than the same
    ``scatter_`` on the int16 bits; with unique indices (the positions a 2x2
    stride-2 max-pool picked) adding is gather + add + scatter, same values.
    """
    if x.dtype in _HALF:
        total = _gather(x, dim, index) + src
        x.view(torch.int16).scatter_(dim, index, total.view(torch.int16))
    else:
        x.scatter_add_(dim, index, src)


def _mean_max_grad(x: torch.Tensor, mx: torch.Tensor, g_pooled: torch.Tensor,
                   memory_format: torch.memory_format = torch.preserve_format) -> torch.Tensor:
    """Gradient of ``x`` through ``[mean_c(x); max_c(x)]`` given ``g_pooled`` (B, 2, H, W).

    ``g_mean / C`` everywhere plus ``g_max`` at the first channel equal to the
    maximum ``mx`` (the index ``max(dim)`` returns), written channel by channel
    with ``where``: no indices kept, no ``scatter_add_`` (which copies the map).
    """
    c = x.shape[1]
    g_mean = g_pooled[:, :1] / c
    g_both = g_mean + g_pooled[:, 1:]
    grad = torch.empty_like(x, memory_format=memory_format)
    free = None  # pixels whose max channel is still to be found
    for k in range(c):
        hit = x[:, k : k + 1] == mx
        if free is None:
            free = ~hit
        else:
            hit &= free
            if k < c - 1:
                free ^= hit  # hit is inside free: free & ~hit
        torch.where(hit, g_both, g_mean, out=grad[:, k : k + 1])
    return grad


def _same_conv_grads(g: torch.Tensor, x: torch.Tensor, w: torch.Tensor, need_x: bool = True,
                     need_w: bool = True, need_b: bool = True) -> tuple[torch.Tensor | None, ...]:
    """Gradients of ``F.conv2d(x, w, b, padding=k // 2)`` (stride 1, odd k) for output grad ``g``.

    The input gradient of a "same" correlation is the same-size correlation of
    ``g`` with the flipped, transposed kernel: oneDNN's forward computes it ~2x
    faster than its backward-data for the SAM's 2 -> 1 channels. Weight and
    bias gradients are oneDNN's backward-weights.
    """
    p = w.shape[-1] // 2
    gx = F.conv2d(g, w.flip(-1, -2).transpose(0, 1), padding=p) if need_x else None
    gw = gb = None
    if need_w or need_b:
        _, gw, gb = torch.ops.aten.convolution_backward(
            g, x, w, [w.shape[0]], [1, 1], [p, p], [1, 1], False, [0, 0], 1, [False, need_w, need_b]
        )
    return gx, gw, gb


class _ChannelMeanMax(torch.autograd.Function):
    """``cat([x.mean(1, keepdim=True), x.max(1, keepdim=True).values], 1)`` with a lean backward.

    Same forward values and the same gradient as autograd's (the mean's share
    ``g_mean / C`` everywhere plus ``g_max`` at the first channel holding the
    maximum, the index ``max(dim)`` returns), computed with cheap kernels:
    ``amax`` instead of ``max(dim)`` with indices (~13x faster on CPU), and a
    backward that writes the gradient channel by channel with ``where`` instead
    of zeros + ``scatter_add_`` (which copies the full tensor twice). It saves
    ``x`` (already saved by the block's multiplication) and the max map.
    NaN inputs give NaN outputs either way; their gradient route may differ.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        with _in_input_dtype(x):
            mx = x.amax(dim=1, keepdim=True)
            ctx.save_for_backward(x, mx)
            return torch.cat([_channel_mean(x), mx], dim=1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: torch.Tensor) -> torch.Tensor:
        x, mx = ctx.saved_tensors
        return _mean_max_grad(x, mx, g)


def _in_input_dtype(x: torch.Tensor) -> Any:
    """Autocast off: the block's hand-written forwards compute in their input's dtype.

    Their backwards assume every saved map has one dtype (the caller casts the
    weights to the map's). Autocast's per-op lists would break that: CUDA's runs
    ``sum`` in float32 (the channel mean of a bf16 map would come out float32
    and meet bf16 gradients in ``convolution_backward``), and CPU's would run the
    attention conv of a float32 map in bf16. The C++ path does the same.
    """
    return torch.autocast(x.device.type, enabled=False)


def _is_nhwc(x: torch.Tensor) -> bool:
    return not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)


class _Layout(torch.autograd.Function):
    """``x`` in memory format ``fmt``; the gradient goes back in ``x``'s own format."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, fmt: torch.memory_format) -> torch.Tensor:
        ctx.nhwc = _is_nhwc(x)
        return x.contiguous(memory_format=fmt)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, None]:
        fmt = torch.channels_last if ctx.nhwc else torch.contiguous_format
        return g.contiguous(memory_format=fmt), None


class _SameConv(torch.autograd.Function):
    """``F.conv2d(x, w, b, padding=k // 2)`` (stride 1, odd k) with a faster input gradient.

    For the SAM's 2 -> 1 channel conv, oneDNN's backward-data is slow (few
    channels); the input gradient of a "same" correlation is the same-size
    correlation of the output gradient with the flipped, transposed kernel,
    which oneDNN's forward computes ~2x faster. Weight and bias gradients stay
    oneDNN's backward-weights. Same gradients, float rounding aside.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        ctx.padding = w.shape[-1] // 2
        with _in_input_dtype(x):
            return F.conv2d(x, w, b, padding=ctx.padding)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w = ctx.saved_tensors
        gx, gw, gb = _same_conv_grads(g, x, w, *ctx.needs_input_grad)
        if gx is not None and _is_nhwc(x):
            gx = gx.contiguous(memory_format=torch.channels_last)
        return gx, gw, gb


class _AttendAndPool(torch.autograd.Function):
    """``maxpool2x2(f * (1 + sigmoid(conv([mean_c f; max_c f]))))`` in one autograd node.

    The SAM's attention, its residual application and the max-pool, with a
    backward written out by hand so that the full-size maps are touched a few
    times instead of a dozen (the block is memory-bound at 150x150):

    * the product ``y = f * s`` (``s = 1 + a``) is pooled but not kept; its
      gradient is non-zero only at the pooled positions, so the gradients of
      ``f`` through ``y`` (``g * s``) and of ``s`` (``sum_c g * f``) are
      computed there from gathered values, at a quarter of the size, and
      scattered (``f``'s into the attention gradient map, ``s``'s summed
      over channels into one map);
    * the attention path's gradient of ``f`` (mean share plus the maximum at
      its first channel, as in :class:`_ChannelMeanMax`) is written once, and
      the pooled-path gradient added into it in place.

    Same values and gradients as the unfused modules (float rounding order
    aside; tested against the formula, with ties). Pooling runs in
    channels_last (see :class:`MaxPool2dNHWC`), floor mode.
    """

    @staticmethod
    def forward(ctx: Any, f: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.nhwc = _is_nhwc(f)
        # channel reductions and the first-max routing are fast on NCHW, pooling on NHWC:
        # a channels_last f is copied to NCHW once here (and its gradient back once)
        f = f.contiguous()
        with _in_input_dtype(f):
            mx = f.amax(dim=1, keepdim=True)
            pooled = torch.cat([_channel_mean(f), mx], dim=1).contiguous(memory_format=torch.channels_last)
            pad = w.shape[-1] // 2
            a = torch.sigmoid(F.conv2d(pooled, w, b, padding=pad))
            y = torch.empty_like(f, memory_format=torch.channels_last)
            torch.mul(f, 1.0 + a, out=y)
            out, idx = F.max_pool2d(y, 2, return_indices=True)  # channels_last, like y
            del y
        ctx.save_for_backward(f, mx, pooled, w, a, idx.contiguous())
        return out if ctx.nhwc else out.contiguous()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f, mx, pooled, w, a, idx = ctx.saved_tensors
        bsz, c, h, wd = f.shape
        idx3 = idx.view(bsz, c, -1)  # flat h * W + w per (sample, channel) plane
        g3 = g.contiguous().view(bsz, c, -1)
        f3 = f.view(bsz, c, h * wd)
        s3 = (1.0 + a).reshape(bsz, 1, h * wd)
        # gradient of s = 1 + a: sum over channels of g * f at the pooled positions
        g_s = torch.zeros_like(s3).scatter_add_(  # sums over channels: real accumulation
            2, idx3.reshape(bsz, 1, -1), (g3 * _gather(f3, 2, idx3)).reshape(bsz, 1, -1)
        )
        g_z = g_s.view_as(a) * a * (1.0 - a)  # through the sigmoid
        g_pooled, g_w, g_b = _same_conv_grads(g_z, pooled, w)
        # attention path: mean share everywhere, max share at the first max channel
        grad = _mean_max_grad(f, mx, g_pooled, torch.contiguous_format)
        # pooled path: g * s at the pooled positions
        # (each pooled position is in its own 2x2 window: indices unique per plane)
        _add_at_unique(grad.view(bsz, c, -1), 2, idx3, g3 * _gather(s3.expand(bsz, c, -1), 2, idx3))
        if ctx.nhwc:
            grad = grad.contiguous(memory_format=torch.channels_last)
        return grad, g_w, g_b


class _AttendAndPoolCpu(torch.autograd.Function):
    """:class:`_AttendAndPool` with its full-size passes in C++ (:mod:`.sam_kernels`).

    Forward: one pass for ``[mean_c f; max_c f]`` (keeping the first maximum's
    channel as int16), oneDNN's 7x7 conv and the sigmoid, one pass for
    ``maxpool2x2(f * (1 + a))`` (keeping each output's window position as
    uint8). Backward: one pass for the attention conv's output gradient, the
    conv's gradients as in :class:`_AttendAndPool`, one pass writing ``f``'s
    gradient. The kernels take NCHW maps: a channels_last ``f`` is copied to
    NCHW once and its gradient back once (their channels_last loops, tried
    first, were slower than the copies).
    """

    @staticmethod
    def forward(ctx: Any, f: torch.Tensor, w: torch.Tensor, b: torch.Tensor, ops: Any) -> torch.Tensor:
        # the kernels run on NCHW maps: a channels_last f is copied once (its gradient back once)
        ctx.nhwc = _is_nhwc(f)
        f = f.contiguous()
        pooled, arg = ops.mean_max(f)
        # in f's dtype whatever autocast would choose: the kernels take one dtype throughout
        w = w.to(f.dtype)
        with torch.autocast(f.device.type, enabled=False):
            a = torch.sigmoid(F.conv2d(pooled, w, b.to(f.dtype), padding=w.shape[-1] // 2))
        a = a.contiguous()
        out, pos = ops.attend_pool(f, a)
        ctx.ops = ops
        ctx.save_for_backward(f, pooled, w, a, arg, pos)
        return out.contiguous(memory_format=torch.channels_last) if ctx.nhwc else out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        f, pooled, w, a, arg, pos = ctx.saved_tensors
        ops = ctx.ops
        g = g.contiguous()
        g_z = ops.attention_grad(g, f, a, pos)
        _, need_w, need_b, _ = ctx.needs_input_grad
        g_pooled, g_w, g_b = _same_conv_grads(g_z, pooled, w, True, need_w, need_b)
        grad = None
        if ctx.needs_input_grad[0]:
            grad = ops.feature_grad(g, f, a, arg, pos, g_pooled.contiguous())
            if ctx.nhwc:
                grad = grad.contiguous(memory_format=torch.channels_last)
        return grad, g_w, g_b, None


def _compiling() -> bool:
    is_compiling = getattr(torch.compiler, "is_compiling", None)  # torch >= 2.3
    return bool(is_compiling and is_compiling())


def _attend_and_pool(f: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``maxpool2x2(f * (1 + sigmoid(conv([mean_c f; max_c f]))))``, the fastest way available.

    The C++ kernels for CPU tensors when they are built (see :mod:`.sam_kernels`),
    else, and on CUDA and under ``torch.compile`` (which traces torch ops), the
    torch ops of :class:`_AttendAndPool`.
    """
    if f.device.type == "cpu" and not _compiling():
        ops = sam_kernels.cpu_ops()
        if ops is not None:
            return _AttendAndPoolCpu.apply(f, w, b, ops)
    return _AttendAndPool.apply(f, w, b)
