"""The extractor interface: what a plugin declares about one backbone.

A plugin describes each backbone with an :class:`ExtractorSpec` and hands it to
the ``register`` callback of the ``register_extractors`` hook (see
:mod:`drivefx_core.hookspecs`). Everything drivefx needs to build, adapt,
load and describe the backbone is data on the spec, so core never special-cases
a family.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:  # annotations only: the plugin interface must not load torch (drivefx --help)
    from torch import nn

ChannelMode = Literal["native", "repeat"]

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_.\-/]*$")


@dataclass(frozen=True)
class BuildContext:
    """What a factory is told about the tensor it will receive.

    :param in_channels: channels after the input adapter (the frame stack, or 3
        when the adapter repeats a grey frame to RGB).
    :param height: image height after the adapter (after resizing, if any).
    :param width: image width after the adapter.
    :param features_dim: the size SB3 expects; only factories of specs with
        ``owns_projection=True`` must produce exactly this many features.
    """

    in_channels: int
    height: int
    width: int
    features_dim: int


@dataclass(frozen=True)
class InputAdapterSpec:
    """How a uint8 ``(C, H, W)`` observation becomes the backbone's input.

    The steps always run in this order: scale to [0, 1] (done by SB3's
    ``preprocess_obs`` because drivefx policies keep ``normalize_images=True``),
    optional resize to ``native_size``, channel handling, normalisation with the
    pretrained weights' statistics reduced to grey (only when pretrained
    weights are loaded).

    :param channels: ``"native"``: the backbone is built with ``in_channels=C``
        and a pretrained first conv is adapted by summing its RGB kernels (timm's
        ``adapt_input_conv``), spread over a frame stack; ``"repeat"``: a 1-channel
        frame is repeated to 3 channels and the backbone stays RGB.
    :param native_size: the ``(H, W)`` the backbone was designed for; used only
        when the user asks for ``resize=True``.
    """

    channels: ChannelMode = "native"
    native_size: tuple[int, int] | None = None

    def steps(self, *, resize: bool, normalise: tuple[float, float] | None) -> list[str]:
        """Human-readable pipeline, as ``drivefx describe`` shows it."""
        out = ["uint8 -> float in [0, 1] (SB3 preprocess_obs, /255)"]
        if resize and self.native_size:
            out.append(f"resize to {self.native_size[0]}x{self.native_size[1]} (bilinear)")
        if self.channels == "repeat":
            out.append("grey -> 3 channels by repeating")
        else:
            out.append("C channels fed natively (pretrained first conv: RGB kernels summed)")
        if normalise:
            out.append(f"normalise: (x - {normalise[0]:.3f}) / {normalise[1]:.3f} (ImageNet stats, grey)")
        return out

    def describe(self) -> str:
        """One-line summary for tables."""
        chans = "in_chans=C" if self.channels == "native" else "grey->RGB"
        size = f", native {self.native_size[0]}px" if self.native_size else ""
        return chans + size


@dataclass(frozen=True)
class PretrainedWeights:
    """Where a backbone's pretrained weights come from and how they fit.

    drivefx never downloads: it looks in ``candidates()`` (a library cache, the
    ``DRIVEFX_WEIGHTS_DIR`` folder) or uses the file the user passes as
    ``weights=PATH``.

    :param tag: short name of the weights, e.g. ``"imagenet"``.
    :param source: where they originally come from (shown to users).
    :param mean: RGB mean the weights were trained with (reduced to grey by core).
    :param std: RGB std the weights were trained with.
    :param first_conv: state-dict key of the first conv's weight, adapted to the
        number of input channels; ``None`` if the backbone needs no adaptation.
    :param drop_prefixes: state-dict key prefixes that the backbone does not have
        (the ImageNet classifier), ignored when loading.
    :param candidates: returns the files to try, in order.
    :param file_names: file names looked for in ``DRIVEFX_WEIGHTS_DIR``.
    """

    tag: str
    source: str
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    first_conv: str | None = None
    drop_prefixes: tuple[str, ...] = ()
    candidates: Callable[[], Sequence[str]] = field(default=lambda: ())
    file_names: tuple[str, ...] = ()

    @property
    def grey_stats(self) -> tuple[float, float]:
        """Mean and std reduced to one grey channel (average over RGB)."""
        return sum(self.mean) / 3.0, sum(self.std) / 3.0


@dataclass(frozen=True)
class ExtractorSpec:
    """One registered backbone.

    :param name: registry name, lower case (``resnet18``, ``timm/resnet10t``).
    :param family: grouping shown in tables (``paper``, ``classic``, ``torchvision``, ``timm``...).
    :param summary: one line describing the backbone.
    :param factory: ``factory(ctx: BuildContext, **options) -> nn.Module`` mapping a
        float ``(B, ctx.in_channels, ctx.height, ctx.width)`` tensor to features
        of any shape (core flattens them and projects to ``features_dim``).
    :param adapter: the preprocessing from the 1-channel input.
    :param pretrained: the pretrained weights, if any exist.
    :param options: options the factory accepts, with their defaults.
    :param owns_projection: the factory already maps to ``ctx.features_dim``
        (ending in a non-linearity), so core adds no projection.
    :param plugin: the plugin that registered it (filled in by the registry).
    :param distribution: the installed distribution of that plugin (filled in).
    :param version: that distribution's version (filled in).
    """

    name: str
    family: str
    summary: str
    factory: Callable[..., nn.Module]
    adapter: InputAdapterSpec = field(default_factory=InputAdapterSpec)
    pretrained: PretrainedWeights | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    owns_projection: bool = False
    plugin: str = ""
    distribution: str = ""
    version: str = ""

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise ValueError(
                f"extractor name {self.name!r} is not valid: use lower-case letters, digits and _ . - /"
            )
        if not callable(self.factory):
            raise TypeError(f"extractor {self.name!r}: factory must be callable")

    def with_origin(self, plugin: str, distribution: str, version: str) -> ExtractorSpec:
        """A copy that records which plugin registered it."""
        return replace(self, plugin=plugin, distribution=distribution, version=version)
