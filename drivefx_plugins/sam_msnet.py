"""The paper's feature extractor: spatial attention in two multi-scale branches.

Chang, Wu and Ooi (Eng. Proc. 2025, 120, 27), sections 2.3 and 3. One block is::

    f = conv_kxk(x)                  # padding "same"
    a = SpatialAttention(f)          # CBAM's SAM: sigmoid(conv7x7([mean_c(f); max_c(f)]))
    y = maxpool2x2(relu(f + f * a))  # attention applied with a residual connection

Two parallel branches of three blocks (3x3 convs and 7x7 convs) are flattened,
concatenated and mapped by fully connected layers with ReLU to ``features_dim``.
Each branch ends in an adaptive average pool to a fixed grid (default 8x8) so the
fully connected input does not grow with the frame size; ``docs/extractors.md``
gives the reasons and the measured cost.

Registered names: ``sam_msnet`` and the ablations ``sam_msnet_nosam`` (no
attention), ``sam_msnet_3x3`` and ``sam_msnet_7x7`` (one branch only). They are one
class, :class:`SamMsNet`, with different option defaults. The blocks' hand-written autograd
fast paths (same maths, fewer passes over memory) live in :mod:`drivefx_plugins.sam_autograd`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from drivefx_core import BuildContext, ConfigError, ExtractorSpec, InputAdapterSpec, hookimpl
from drivefx_plugins import sam_kernels
from drivefx_plugins.sam_autograd import (
    _attend_and_pool,
    _ChannelMeanMax,
    _is_nhwc,
    _Layout,
    _SameConv,
)

DEFAULTS: dict[str, Any] = {
    "widths": (8, 16, 32),
    "branches": (3, 7),
    "use_sam": True,
    "hidden": (256,),
    "grid": (8, 8),
}

SAM_KERNEL = 7  # CBAM's spatial attention kernel


class MaxPool2dNHWC(nn.MaxPool2d):
    """``nn.MaxPool2d`` computed in channels_last, returned in the input's layout.

    CPU max-pooling of NCHW tensors runs a scalar loop (~30 ms for a
    (64, 8, 150, 150) map here), NHWC pooling vectorises over channels (~9 ms
    including the layout copy). Same values and the same gradient routing:
    the layout changes, not the arithmetic.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or _is_nhwc(x):
            return super().forward(x)
        pooled = super().forward(_Layout.apply(x, torch.channels_last))
        return _Layout.apply(pooled, torch.contiguous_format)


class SpatialAttention(nn.Module):
    """CBAM's spatial attention module (Woo et al. 2018), the paper's SAM.

    Average- and max-pools the features across channels, concatenates the two
    maps (average first), applies one 7x7 convolution to a single channel and a
    sigmoid. ``forward`` returns the attention map ``(B, 1, H, W)`` in [0, 1], not
    the re-weighted features, so a forward hook on this module captures the map.
    """

    def __init__(self, kernel_size: int = SAM_KERNEL) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=True)
        #: odd square kernel, "same" padding: the fused block (_AttendAndPool) applies
        self.fusable = kernel_size % 2 == 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # [mean_c(x); max_c(x)]; max() as CBAM's code (torch.max(x, 1)[0]), gradient
        # to the index max() picks. One fused backward (see _ChannelMeanMax).
        pooled = _ChannelMeanMax.apply(x)
        # Layout hint only: oneDNN runs this 2->1 channel conv ~5x faster (forward and
        # backward) in channels_last than in NCHW on CPU; the values are the same.
        pooled = pooled.contiguous(memory_format=torch.channels_last)
        conv = self.conv
        if conv.kernel_size[0] % 2 == 1 and conv.kernel_size[0] == conv.kernel_size[1]:
            # the module's parameters in the input's dtype (bf16 under autocast), cast by autograd
            w, b = conv.weight.to(pooled.dtype), conv.bias.to(pooled.dtype)
            return torch.sigmoid(_SameConv.apply(pooled, w, b))
        return torch.sigmoid(conv(pooled))


class SamBlock(nn.Module):
    """The paper's building block: conv -> SAM with residual -> ReLU -> 2x2 max-pool.

    ``out = maxpool(relu(f + f * sam(f)))`` with ``f = conv(x)``; without SAM
    (``use_sam=False``) it is ``maxpool(relu(f))``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, use_sam: bool) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, padding="same")
        self.sam = SpatialAttention() if use_sam else None
        self.act = nn.ReLU()
        self.pool = MaxPool2dNHWC(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.conv(x)
        sam = self.sam
        if sam is not None and sam.fusable and not (sam._forward_hooks or sam._forward_pre_hooks):
            # attention, residual and pool in one node; hooks on the SAM (attention maps
            # for reports) need the module's own forward, below
            conv = sam.conv
            w, b = conv.weight.to(f.dtype), conv.bias.to(f.dtype)
            return self.act(_attend_and_pool(f, w, b))
        if sam is not None:
            f = f * (1.0 + sam(f))  # = f + f * a, one pass over f instead of two
        # relu and a max-pool commute (relu is monotone; equal values and gradients):
        # relu on the 4x smaller pooled map saves a full-size pass forward and backward.
        return self.act(self.pool(f))


class SamMsNet(nn.Module):
    """Multi-scale SAM network: one branch of :class:`SamBlock` per kernel size, then FCs.

    :param in_channels: input channels (frame stack).
    :param features_dim: size of the output features (after the last ReLU).
    :param widths: output channels of the blocks of each branch (one block per entry).
    :param branches: kernel size of each branch, e.g. ``(3, 7)``.
    :param use_sam: put a :class:`SpatialAttention` in every block.
    :param hidden: widths of the hidden fully connected layers before the output layer.
    :param grid: ``(h, w)`` each branch's map is average-pooled to before flattening;
        ``None`` flattens the full map (the fully connected input then scales with the image).
    :param height: input height, used to size the first fully connected layer.
    :param width: input width.
    """

    def __init__(
        self,
        in_channels: int,
        features_dim: int,
        *,
        widths: Sequence[int],
        branches: Sequence[int],
        use_sam: bool,
        hidden: Sequence[int],
        grid: tuple[int, int] | None,
        height: int,
        width: int,
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleDict()
        for k in branches:
            blocks, c = [], in_channels
            for w in widths:
                blocks.append(SamBlock(c, w, k, use_sam))
                c = w
            self.branches[f"k{k}"] = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(grid) if grid is not None else nn.Identity()
        h, w = height, width
        for _ in widths:
            h, w = h // 2, w // 2
        if grid is not None:
            h, w = grid
        if h < 1 or w < 1:
            raise ConfigError(
                f"sam_msnet: {len(widths)} blocks halve a {height}x{width} image to nothing; "
                "use fewer widths or a larger observation."
            )
        n_in = len(branches) * widths[-1] * h * w
        layers: list[nn.Module] = []
        for n_out in (*hidden, features_dim):
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
            n_in = n_out
        self.head = nn.Sequential(*layers)

    def runtime_info(self, device: torch.device) -> dict[str, Any]:
        """How the attention blocks run on ``device``: ``{"sam_block": "cpp" | "torch"}``.

        On CPU this builds the C++ kernels if needed (see :mod:`.sam_kernels`);
        recorded by drivefx in each trial's ``status.json``.
        """
        if not any(b.sam is not None for branch in self.branches.values() for b in branch):
            return {}
        cpp = device.type == "cpu" and sam_kernels.cpu_ops() is not None
        return {"sam_block": "cpp" if cpp else "torch"}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [torch.flatten(self.pool(branch(x)), 1) for branch in self.branches.values()]
        return self.head(torch.cat(feats, dim=1))


def _int_tuple(name: str, value: Any, *, allow_empty: bool = False) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value,)
    try:
        out = tuple(value)
    except TypeError:
        out = ()
        ok = False
    else:
        ok = all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in out)
    if not ok or (not out and not allow_empty):
        raise ConfigError(
            f"sam_msnet option {name}={value!r} must be a list of positive integers, e.g. "
            f"{name}={list(DEFAULTS[name])}."
        )
    return out


def _grid(value: Any) -> tuple[int, int] | None:
    if value is None or value == 0:
        return None
    g = _int_tuple("grid", value)
    if len(g) == 1:
        g = (g[0], g[0])
    if len(g) != 2:
        raise ConfigError(f"sam_msnet option grid={value!r} must be (h, w), an int or null.")
    return g  # type: ignore[return-value]


def build_sam_msnet(
    ctx: BuildContext,
    widths: Sequence[int] = DEFAULTS["widths"],
    branches: Sequence[int] = DEFAULTS["branches"],
    use_sam: bool = DEFAULTS["use_sam"],
    hidden: Sequence[int] = DEFAULTS["hidden"],
    grid: Any = DEFAULTS["grid"],
) -> SamMsNet:
    """Build :class:`SamMsNet` for ``ctx``; ends in ReLU with ``ctx.features_dim`` outputs."""
    if not isinstance(use_sam, bool):
        raise ConfigError(f"sam_msnet option use_sam={use_sam!r} must be true or false.")
    kernels = _int_tuple("branches", branches)
    if len(set(kernels)) != len(kernels):
        raise ConfigError(f"sam_msnet option branches={branches!r} repeats a kernel size.")
    return SamMsNet(
        ctx.in_channels,
        ctx.features_dim,
        widths=_int_tuple("widths", widths),
        branches=kernels,
        use_sam=use_sam,
        hidden=_int_tuple("hidden", hidden, allow_empty=True),
        grid=_grid(grid),
        height=ctx.height,
        width=ctx.width,
    )


_VARIANTS = {
    "sam_msnet": ({}, "paper's net: SAM blocks in 3x3 and 7x7 branches, FC to features_dim"),
    "sam_msnet_nosam": ({"use_sam": False}, "sam_msnet ablation without spatial attention"),
    "sam_msnet_3x3": ({"branches": (3,)}, "sam_msnet ablation: the 3x3 branch only"),
    "sam_msnet_7x7": ({"branches": (7,)}, "sam_msnet ablation: the 7x7 branch only"),
}


@hookimpl
def register_extractors(register):
    """Register ``sam_msnet`` and its three ablations."""
    for name, (overrides, summary) in _VARIANTS.items():
        register(
            ExtractorSpec(
                name=name,
                family="paper",
                summary=summary,
                factory=build_sam_msnet,
                adapter=InputAdapterSpec(channels="native"),
                options={**DEFAULTS, **overrides},
                owns_projection=True,
            )
        )
