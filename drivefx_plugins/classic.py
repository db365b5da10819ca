"""Classic RL encoders: ``nature_cnn`` (Mnih et al. 2015, SB3's NatureCNN) and ``impala_cnn``.

Both return a conv feature map; core flattens it and adds the ``Linear + ReLU``
projection to ``features_dim`` (for ``nature_cnn`` that projection is exactly
SB3's ``NatureCNN.linear``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from drivefx_core import BuildContext, ConfigError, ExtractorSpec, InputAdapterSpec, hookimpl

IMPALA_CHANNELS = (16, 32, 32)



def build_nature_cnn(ctx: BuildContext) -> nn.Sequential:
    """SB3's ``NatureCNN.cnn``: 32 8x8/4, 64 4x4/2, 64 3x3/1 convs, each with ReLU.

    The layer indices (0, 2, 4) match SB3's ``cnn.*`` keys. SB3's trailing
    ``nn.Flatten`` is core's (``DrivefxExtractor.flatten``, layout-aware under
    channels_last): the same function.
    """
    return nn.Sequential(
        nn.Conv2d(ctx.in_channels, 32, kernel_size=8, stride=4, padding=0),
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
