"""Config assembly: a study's config from a file, a Config or a dict, and what its trials share."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

from drivefx_core.config import (
    Config,
    deep_merge,
    fingerprint_settings,
    load_config,
    normalise_overrides,
)

ConfigSource = str | os.PathLike | Config | Mapping[str, Any] | None


def build_config(
    config: ConfigSource = None,
    *,
    sets: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> Config:
    """A validated config from a file path, a :class:`Config`, or a dict, plus overrides."""
    if isinstance(config, Config):
        base: Any = config.to_dict()
        path = None
    elif isinstance(config, Mapping):
        base, path = dict(config), None
    else:
        base, path = None, config
    if base is not None:
        Config.from_dict(base, source="config")
        merged = deep_merge(base, normalise_overrides(overrides)) if overrides else base
        return load_config(None, sets, merged, flags)
    return load_config(path, sets, overrides, flags)


def study_settings(config: Config) -> dict[str, Any]:
    """What every trial of a study shares; a rerun must match it exactly.

    ``extractor.norm`` is left out: it matters only to BatchNorm arms, whose trial
    settings name it (:func:`drivefx_core.study.validate.with_norm`), so a change of
    the mode (or of drivefx's default) is caught trial by trial and leaves studies
    of arms without BatchNorm resumable. Records written before this rule held it:
    :func:`comparable_settings` drops it from them too.
    """
    return comparable_settings({**fingerprint_settings(config), "extractor": asdict(config.extractor)})


def comparable_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """A study's recorded settings as :func:`study_settings` writes them now (``extractor.norm`` out)."""
    out = dict(settings)
    if isinstance(out.get("extractor"), Mapping):
        out["extractor"] = {k: v for k, v in out["extractor"].items() if k != "norm"}
    return out
