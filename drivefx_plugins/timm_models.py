"""timm backbones: a curated set of small CNNs, plus ``timm/<any model>`` on demand.

Every backbone is ``timm.create_model(model, pretrained=False, in_chans=C,
num_classes=0)``, which returns pooled features; its state-dict keys are those of
the 1000-class model minus the classifier (``pretrained_cfg["classifier"]``).

Pretrained weights: timm's come from the Hugging Face hub, which cannot be
reached here, and drivefx never downloads. Put the file (``model.safetensors``
from ``timm/<model>.<tag>``, or any ``torch.save(model.state_dict())`` of the
1000-class model) in ``$DRIVEFX_WEIGHTS_DIR`` as ``timm_<model>.safetensors`` /
``timm_<model>.pth``, or pass ``weights=PATH``. The first conv is adapted by
summing RGB kernels (as timm's ``adapt_input_conv``).

timm is slow to import, so the curated specs are static data (a test checks them
against ``timm.models.get_pretrained_cfg``) and timm is imported only when a
model is built or a non-curated ``timm/<model>`` name is resolved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from drivefx_core import BuildContext, ExtractorSpec, InputAdapterSpec, PretrainedWeights, hookimpl

PREFIX = "timm/"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class CuratedModel:
    """What drivefx needs from a timm model's default ``pretrained_cfg``, kept as data."""

    model: str
    tag: str
    first_conv: str
    classifier: str
    summary: str
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD


CURATED = (
    CuratedModel("resnet10t", "c3_in1k", "conv1.0", "fc", "timm ResNet-10-T (deep stem), 512 features"),
    CuratedModel(
        "mobilenetv3_small_050", "lamb_in1k", "conv_stem", "classifier",
        "timm MobileNetV3-Small x0.5, 1024 features",
    ),
    CuratedModel(
        "mobilenetv3_small_100", "lamb_in1k", "conv_stem", "classifier",
        "timm MobileNetV3-Small x1.0, 1024 features",
    ),
    CuratedModel("lcnet_050", "ra2_in1k", "conv_stem", "classifier", "timm PP-LCNet x0.5, 1280 features"),
    CuratedModel("mnasnet_small", "lamb_in1k", "conv_stem", "classifier", "timm MnasNet-Small, 1280 features"),
    CuratedModel("regnetx_002", "pycls_in1k", "stem.conv", "head.fc", "timm RegNetX-200MF, 368 features"),
    CuratedModel("tinynet_e", "in1k", "conv_stem", "classifier", "timm TinyNet-E (EfficientNet family), 1280 features"),
)


class TimmFactory:
    """``factory(ctx)`` that creates one timm model with ``ctx.in_channels`` inputs and no classifier.

    Models with a fixed input size (ViTs and the like) are created with
    ``img_size=(ctx.height, ctx.width)``.
    """

    def __init__(self, model: str, fixed_input_size: bool = False) -> None:
        self.model = model
        self.fixed_input_size = fixed_input_size
        self.__doc__ = f"timm.create_model({model!r}, pretrained=False, in_chans=C, num_classes=0)."

    def __call__(self, ctx: BuildContext) -> nn.Module:
        import timm

        kwargs: dict[str, Any] = {}
        if self.fixed_input_size:
            kwargs["img_size"] = (ctx.height, ctx.width)
        return timm.create_model(
            self.model, pretrained=False, in_chans=ctx.in_channels, num_classes=0, **kwargs
        )

    def __repr__(self) -> str:
        return f"TimmFactory({self.model!r})"


def _as_tuple(value: Any) -> tuple[str, ...]:
    if not value:
        return ()
    return tuple(value) if isinstance(value, (tuple, list)) else (value,)


def _pretrained(
    name: str, model: str, tag: str, hub_id: str | None, first_conv: Any, classifier: Any,
    mean: Any, std: Any,
) -> PretrainedWeights:
    convs = _as_tuple(first_conv)
    safe = name.replace("/", "_")
    return PretrainedWeights(
        tag=tag,
        source=f"timm {hub_id or f'timm/{model}.{tag}'} (Hugging Face hub, not downloaded: "
        f"put it in $DRIVEFX_WEIGHTS_DIR as {safe}.safetensors or pass weights=PATH)",
        mean=tuple(float(v) for v in mean[:3]) if len(mean) >= 3 else IMAGENET_MEAN,
        std=tuple(float(v) for v in std[:3]) if len(std) >= 3 else IMAGENET_STD,
        first_conv=f"{convs[0]}.weight" if convs else None,
        drop_prefixes=tuple(f"{c}." for c in _as_tuple(classifier)),
        candidates=lambda: (),  # $DRIVEFX_WEIGHTS_DIR only (core looks there by file_names)
        file_names=(f"{safe}.safetensors", f"{safe}.pth"),
    )


def curated_spec(m: CuratedModel) -> ExtractorSpec:
    """The spec of one curated model, built without importing timm."""
    name = PREFIX + m.model
    return ExtractorSpec(
        name=name,
        family="timm",
        summary=m.summary,
        factory=TimmFactory(m.model),
        adapter=InputAdapterSpec(channels="native", native_size=(224, 224)),
        pretrained=_pretrained(
            name, m.model, m.tag, f"timm/{m.model}.{m.tag}", m.first_conv, m.classifier, m.mean, m.std
        ),
    )


def resolved_spec(model: str) -> ExtractorSpec | None:
    """A spec for any model timm can create (``model`` may carry a ``.tag``), or ``None``."""
    import timm
    from timm.models import get_pretrained_cfg

    if not timm.is_model(model):
        return None
    cfg = get_pretrained_cfg(model)
    cfg = cfg.to_dict() if cfg is not None else {}
    size = cfg.get("input_size") or (3, 224, 224)
    has_weights = bool(cfg.get("url") or cfg.get("hf_hub_id") or cfg.get("file"))
    name = PREFIX + model
    pretrained = None
    if has_weights:
        pretrained = _pretrained(
            name, model.split(".")[0], cfg.get("tag") or "default", cfg.get("hf_hub_id"),
            cfg.get("first_conv"), cfg.get("classifier"),
            cfg.get("mean") or IMAGENET_MEAN, cfg.get("std") or IMAGENET_STD,
        )
    try:
        spec = ExtractorSpec(
            name=name,
            family="timm",
            summary=f"timm {model} (resolved on demand)",
            factory=TimmFactory(model, fixed_input_size=bool(cfg.get("fixed_input_size"))),
            adapter=InputAdapterSpec(channels="native", native_size=(int(size[-2]), int(size[-1]))),
            pretrained=pretrained,
        )
    except ValueError:  # a timm name drivefx cannot use as an extractor name
        return None
    return spec  # the registry records the origin (plugin, distribution) and caches it


@hookimpl
def register_extractors(register):
    """Register the curated timm backbones (no timm import)."""
    for m in CURATED:
        register(curated_spec(m))


@hookimpl
def resolve_extractor(name):
    """``timm/<model>`` for any model timm knows; ``None`` for anything else."""
    if not isinstance(name, str) or not name.startswith(PREFIX):
        return None
    model = name[len(PREFIX):]
    if not model or model != model.lower() or "/" in model:
        return None
    return resolved_spec(model)
