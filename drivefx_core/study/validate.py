"""Extractor validation: everything about one extractor that can fail, checked before training."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any

from drivefx_core.config import Config
from drivefx_core.errors import (
    ConfigError,
    DrivefxError,
    did_you_mean,
    first_line,
)
from drivefx_core.extractor import (
    CORE_OPTIONS,
    DrivefxExtractor,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.model.weights import locate_weights
from drivefx_core.registry import get_registry


def _check_option_names(name: str, kwargs: Mapping[str, Any]) -> None:
    spec = get_registry().get(name)
    accepted = list(CORE_OPTIONS) + sorted(spec.options)
    for key in kwargs:
        if key not in accepted:
            raise ConfigError(
                f"extractor {name!r} has no option {key!r}.{did_you_mean(key, accepted)} "
                f"Its options: {', '.join(accepted)}. Set an option for one extractor only with "
                f"extractors.{name}.<option>=VALUE."
            )


def validate_extractor(name: str, kwargs: Mapping[str, Any], config: Config, obs_space: Any) -> None:
    """Everything about one extractor that can fail, checked without training.

    The registry name, option names (``policy_kwargs``), pretrained weights on disk,
    and one real build on the scenario's observation space (factories check values).
    """
    spec = get_registry().get(name)
    _check_option_names(spec.name, kwargs)
    checked = dict(kwargs)
    if checked.get("fused_adam") == "auto":  # a valid value; measured once at planning, not here
        checked["fused_adam"] = False
    policy_kwargs(spec.name, net_arch=config.net_arch(), **checked)
    if kwargs.get("pretrained") or kwargs.get("weights"):
        locate_weights(spec, kwargs.get("weights"))
    try:
        import torch

        # with pretrained weights, load them for real: a corrupt file or one of another
        # architecture is found here, not when each trial starts
        weights = bool(kwargs.get("pretrained") or kwargs.get("weights"))
        with torch.no_grad(), contextlib.nullcontext() if weights else loading_saved_model():
            DrivefxExtractor(obs_space, extractor=spec.name, **dict(kwargs))
    except DrivefxError:
        raise
    except Exception as exc:
        first = first_line(exc)
        raise ConfigError(
            f"extractor {name!r} cannot be built with options {dict(kwargs)}: "
            f"{type(exc).__name__}: {first}"
        ) from None
