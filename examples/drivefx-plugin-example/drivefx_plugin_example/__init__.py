"""An example drivefx plugin: ``example_tiny_cnn``, a two-layer strided CNN.

It shows everything a plugin needs: a factory that builds an ``nn.Module`` from
a :class:`~drivefx_core.BuildContext`, an :class:`~drivefx_core.ExtractorSpec`,
and the ``register_extractors`` hook.
"""

from __future__ import annotations

from torch import nn

from drivefx_core import BuildContext, ExtractorSpec, InputAdapterSpec, hookimpl


def build_tiny_cnn(ctx: BuildContext, width: int = 16) -> nn.Module:
    """Two strided convs and a global pool: ``(B, C, H, W) -> (B, 2 * width)``.

    :param ctx: input channels and size the backbone receives.
    :param width: channels of the first conv (the second has twice as many).
    """
    return nn.Sequential(
        nn.Conv2d(ctx.in_channels, width, kernel_size=5, stride=3),
        nn.ReLU(),
        nn.Conv2d(width, 2 * width, kernel_size=3, stride=2),
        nn.ReLU(),
        nn.AdaptiveAvgPool2d(4),
    )


@hookimpl
def register_extractors(register):
    """Register the example extractor."""
    register(
        ExtractorSpec(
            name="example_tiny_cnn",
            family="example",
            summary="Two strided convs + 4x4 pool: the smallest useful pixel encoder.",
            factory=build_tiny_cnn,
            adapter=InputAdapterSpec(channels="native"),
            options={"width": 16},
        )
    )
