"""The input adapter module built from an :class:`~drivefx_core.spec.InputAdapterSpec`."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from drivefx_core.errors import ObservationSpaceError
from drivefx_core.spec import InputAdapterSpec


class InputAdapter(nn.Module):
    """Resize, channel handling and normalisation between SB3's [0, 1] image and the backbone.

    It holds no parameters, so it never changes a state dict.
    """

    def __init__(
        self,
        spec: InputAdapterSpec,
        in_channels: int,
        *,
        resize: bool = False,
        normalise: tuple[float, float] | None = None,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.size = spec.native_size if resize and spec.native_size else None
        self.repeat = spec.channels == "repeat"
        if self.repeat and in_channels != 1:
            raise ObservationSpaceError(
                f"adapter 'repeat' turns 1 grey channel into RGB but the observation has "
                f"{in_channels} channels; use stack_size=1 or an extractor with channels='native'."
            )
        self.out_channels = 3 if self.repeat else in_channels
        self.normalise = normalise

    def output_hw(self, height: int, width: int) -> tuple[int, int]:
        """Spatial size the backbone receives."""
        return self.size if self.size else (height, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.size is not None and tuple(x.shape[-2:]) != tuple(self.size):
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False)
        if self.repeat:
            x = x.expand(-1, 3, -1, -1)
        if self.normalise is not None:
            mean, std = self.normalise
            x = (x - mean) / std
        return x

    def extra_repr(self) -> str:
        return f"size={self.size}, repeat={self.repeat}, normalise={self.normalise}"
