"""Classic RL encoders: ``nature_cnn`` (Mnih et al. 2015, SB3's NatureCNN) and ``impala_cnn``.

Both return a conv feature map; core flattens it and adds the ``Linear + ReLU``
projection to ``features_dim`` (for ``nature_cnn`` that projection is exactly
SB3's ``NatureCNN.linear``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from drivefx_core import BuildContext, ConfigError, ExtractorSpec, InputAdapterSpec, hookimpl

IMPALA_CHANNELS = (16, 32, 32)


if hasattr(torch, "get_autocast_dtype"):  # torch >= 2.4

    def _autocast_bf16_cpu() -> bool:
        return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") is torch.bfloat16

else:

    def _autocast_bf16_cpu() -> bool:
        return torch.is_autocast_cpu_enabled() and torch.get_autocast_cpu_dtype() is torch.bfloat16


class StemConv2d(nn.Conv2d):
    """``nn.Conv2d`` for a strided first layer; under bf16 autocast on CPU, run space-to-depth.

    A ``k x k`` convolution with stride ``s`` (``k`` a multiple of ``s``, no
    padding) is the same function as a ``k/s x k/s`` stride-1 convolution of
    the input rearranged into ``s x s`` blocks (``C * s * s`` channels) with the
    weight rearranged alike. For NatureCNN's first layer on one grey channel
    (8x8, stride 4) oneDNN's bf16 weight gradient takes 4.4-5.6 ms per
    64-frame minibatch here, against 0.8-1.4 ms for the rearranged 16-channel
    conv (forward about equal, 1.3 ms for the rearrangement): nature_cnn's bf16
    PPO update is 6-10% faster with it. In fp32 the plain conv is the faster one on
    this CPU, and on other devices nothing is known, so everywhere else this is
    ``nn.Conv2d``. Same parameters and state-dict keys; same values, float
    rounding order aside (tested against ``F.conv2d``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        (kh, kw), (sh, sw) = self.kernel_size, self.stride
        # the shape conditions, fixed at construction (forward only checks device and autocast)
        self._rearrangeable = (
            sh == sw > 1 and kh % sh == 0 and kw % sw == 0 and self.padding in ((0, 0), "valid")
            and self.dilation == (1, 1) and self.groups == 1 and self.padding_mode == "zeros"
        )

    def _space_to_depth_applies(self, x: torch.Tensor) -> bool:
        return self._rearrangeable and x.device.type == "cpu" and x.dim() == 4 and _autocast_bf16_cpu()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self._space_to_depth_applies(x):
            return super().forward(x)
        # the input in bf16 first, as autocast would cast it, so the rearranging copy is half the size
        return space_to_depth_conv(x.to(torch.bfloat16), self.weight, self.bias, self.stride[0])


def space_to_depth_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                        stride: int) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, stride)`` (no padding, kernel a multiple of ``stride``) as a
    stride-1 conv of ``stride x stride`` pixel blocks stacked as channels (``c * s * s + i * s + j``,
    stored channels_last) with the weight rearranged alike; differentiable in all inputs."""
    s = stride
    n_out, c, kh, kw = weight.shape
    b, _, h, w = x.shape
    ho, wo = (h - kh) // s + 1, (w - kw) // s + 1
    hc, wc = (ho - 1) * s + kh, (wo - 1) * s + kw  # the rows and columns the conv reads
    x = x[:, :, :hc, :wc].reshape(b, c, hc // s, s, wc // s, s).permute(0, 2, 4, 1, 3, 5)
    x = x.reshape(b, hc // s, wc // s, c * s * s).permute(0, 3, 1, 2)
    weight = weight.reshape(n_out, c, kh // s, s, kw // s, s).permute(0, 1, 3, 5, 2, 4)
    return F.conv2d(x, weight.reshape(n_out, c * s * s, kh // s, kw // s), bias)


def build_nature_cnn(ctx: BuildContext) -> nn.Sequential:
    """SB3's ``NatureCNN.cnn``: 32 8x8/4, 64 4x4/2, 64 3x3/1 convs, each with ReLU.

    The first conv is a :class:`StemConv2d` (faster under bf16 autocast on CPU).

    The layer indices (0, 2, 4) match SB3's ``cnn.*`` keys. SB3's trailing
    ``nn.Flatten`` is core's (``DrivefxExtractor.flatten``, layout-aware under
    channels_last): the same function.
    """
    return nn.Sequential(
        StemConv2d(ctx.in_channels, 32, kernel_size=8, stride=4, padding=0),
        nn.ReLU(),
        nn.Conv2d(32, 64, kernel_size=4, stride=2, padding=0),
        nn.ReLU(),
        nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=0),
        nn.ReLU(),
    )


class ImpalaResidual(nn.Module):
    """IMPALA residual block: ``x + conv(relu(conv(relu(x))))`` with 3x3 convs."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv0(torch.relu(x))
        y = self.conv1(torch.relu(y))
        return x + y


class ImpalaStage(nn.Module):
    """IMPALA stage: conv 3x3 -> max-pool 3x3 stride 2 (padding 1) -> two residual blocks."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        self.res0 = ImpalaResidual(out_channels)
        self.res1 = ImpalaResidual(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.res1(self.res0(self.pool(self.conv(x))))


class ImpalaCNN(nn.Module):
    """The IMPALA "deep" encoder (Espeholt et al. 2018): one :class:`ImpalaStage` per channel count, final ReLU."""

    def __init__(self, in_channels: int, channels: Sequence[int]) -> None:
        super().__init__()
        stages, c = [], in_channels
        for out in channels:
            stages.append(ImpalaStage(c, out))
            c = out
        self.stages = nn.Sequential(*stages)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.stages(x))


def build_impala_cnn(ctx: BuildContext, channels: Any = IMPALA_CHANNELS) -> ImpalaCNN:
    """IMPALA CNN with ``channels`` per stage (default ``(16, 32, 32)``); returns the ReLU'd map."""
    try:
        chans = tuple(channels)
    except TypeError:
        chans = ()
    if not chans or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in chans):
        raise ConfigError(
            f"impala_cnn option channels={channels!r} must be a list of positive integers, "
            f"e.g. channels={list(IMPALA_CHANNELS)}."
        )
    return ImpalaCNN(ctx.in_channels, chans)


@hookimpl
def register_extractors(register):
    """Register ``nature_cnn`` and ``impala_cnn``."""
    register(
        ExtractorSpec(
            name="nature_cnn",
            family="classic",
            summary="SB3 NatureCNN (DQN, Mnih et al. 2015): 3 convs, core adds Linear+ReLU",
            factory=build_nature_cnn,
            adapter=InputAdapterSpec(channels="native"),
        )
    )
    register(
        ExtractorSpec(
            name="impala_cnn",
            family="classic",
            summary="IMPALA CNN (Espeholt et al. 2018): 3 stages of conv, max-pool, 2 residual blocks",
            factory=build_impala_cnn,
            adapter=InputAdapterSpec(channels="native"),
            options={"channels": IMPALA_CHANNELS},
        )
    )
