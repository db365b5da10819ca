"""The paper's ImageNet baselines from torchvision: ``resnet18``, ``mobilenet_v3_small``, ``squeezenet1_1``.

Each is built with ``weights=None``; its first conv is replaced by one with
``ctx.in_channels`` inputs (same out channels, kernel, stride, padding, bias) and
its classifier removed, so the backbone returns pooled features and its state-dict
keys are torchvision's minus the classifier. ImageNet weights are never
downloaded: they are read from torchvision's own cache
(``$TORCH_HOME/hub/checkpoints/<file of the weights URL>``), from
``$DRIVEFX_WEIGHTS_DIR`` or from ``weights=PATH``.

torchvision is imported inside the factories and the weights lookup only, so
listing extractors does not pay for it. The mean/std below are those of each
``<Weights>.IMAGENET1K_V1.transforms()`` (a test checks they still are).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from drivefx_core import BuildContext, ExtractorSpec, InputAdapterSpec, PretrainedWeights, hookimpl

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
ADAPTER = InputAdapterSpec(channels="native", native_size=(224, 224))


def _replace_first_conv(conv: nn.Conv2d, in_channels: int) -> nn.Conv2d:
    """A fresh conv like ``conv`` but with ``in_channels`` inputs."""
    return nn.Conv2d(
        in_channels,
        conv.out_channels,
        kernel_size=conv.kernel_size,
        stride=conv.stride,
        padding=conv.padding,
        dilation=conv.dilation,
        groups=conv.groups,
        bias=conv.bias is not None,
        padding_mode=conv.padding_mode,
    )


def build_resnet18(ctx: BuildContext) -> nn.Module:
    """torchvision ResNet-18 with ``conv1`` for ``ctx.in_channels`` and ``fc=Identity``: 512 features."""
    from torchvision.models import resnet18

    model = resnet18(weights=None)
    model.conv1 = _replace_first_conv(model.conv1, ctx.in_channels)
    model.fc = nn.Identity()
    return model


def build_mobilenet_v3_small(ctx: BuildContext) -> nn.Module:
    """torchvision MobileNetV3-Small, ``features[0][0]`` for ``ctx.in_channels``, ``classifier=Identity``.

    Returns the 576 features after its global average pool.
    """
    from torchvision.models import mobilenet_v3_small

    model = mobilenet_v3_small(weights=None)
    model.features[0][0] = _replace_first_conv(model.features[0][0], ctx.in_channels)
    model.classifier = nn.Identity()
    return model


def build_squeezenet1_1(ctx: BuildContext) -> nn.Module:
    """torchvision SqueezeNet 1.1, ``features[0]`` for ``ctx.in_channels``.

    The classifier (dropout, 1x1 conv to 1000 classes, ReLU, pool) becomes a global
    average pool + flatten, so it returns 512 features, not a 512xhxw map.
    """
    from torchvision.models import squeezenet1_1

    model = squeezenet1_1(weights=None)
    model.features[0] = _replace_first_conv(model.features[0], ctx.in_channels)
    model.classifier = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
    return model


def _torch_hub_file(weights_enum: str) -> Callable[[], list[str]]:
    """Where torchvision caches ``<weights_enum>.IMAGENET1K_V1`` (honours ``TORCH_HOME``)."""

    def candidates() -> list[str]:
        import torchvision.models

        url = getattr(torchvision.models, weights_enum).IMAGENET1K_V1.url
        return [os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(url))]

    return candidates


@dataclass(frozen=True)
class _Model:
    name: str
    factory: Callable[..., nn.Module]
    weights_enum: str
    first_conv: str
    classifier: str
    summary: str


MODELS = (
    _Model(
        "resnet18",
        build_resnet18,
        "ResNet18_Weights",
        "conv1.weight",
        "fc.",
        "torchvision ResNet-18 (He et al. 2016), 512 pooled features",
    ),
    _Model(
        "mobilenet_v3_small",
        build_mobilenet_v3_small,
        "MobileNet_V3_Small_Weights",
        "features.0.0.weight",
        "classifier.",
        "torchvision MobileNetV3-Small (Howard et al. 2019), 576 pooled features",
    ),
    _Model(
        "squeezenet1_1",
        build_squeezenet1_1,
        "SqueezeNet1_1_Weights",
        "features.0.weight",
        "classifier.",
        "torchvision SqueezeNet 1.1 (Iandola et al. 2016), 512 pooled features",
    ),
)


def pretrained_for(m: _Model) -> PretrainedWeights:
    """The ImageNet weights description of one torchvision model."""
    return PretrainedWeights(
        tag="imagenet",
        source=f"torchvision {m.weights_enum}.IMAGENET1K_V1",
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
        first_conv=m.first_conv,
        drop_prefixes=(m.classifier,),
        candidates=_torch_hub_file(m.weights_enum),
        file_names=(f"{m.name}.safetensors", f"{m.name}.pth"),
    )


@hookimpl
def register_extractors(register):
    """Register the three torchvision backbones."""
    for m in MODELS:
        register(
            ExtractorSpec(
                name=m.name,
                family="torchvision",
                summary=m.summary,
                factory=m.factory,
                adapter=ADAPTER,
                pretrained=pretrained_for(m),
            )
        )
