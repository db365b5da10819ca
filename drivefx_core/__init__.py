"""drivefx: which CNN feature extractor should a driving agent use?

Public API (everything a plugin or a script needs):

- :class:`ExtractorSpec`, :class:`InputAdapterSpec`, :class:`PretrainedWeights`,
  :class:`BuildContext` -- the extractor interface (:mod:`drivefx_core.spec`);
- :data:`hookimpl` and the ``register_extractors`` hook (:mod:`drivefx_core.hookspecs`);
- :func:`get_registry` -- the plugin registry (:mod:`drivefx_core.registry`);
- :class:`DrivefxExtractor`, :func:`policy_kwargs`, :func:`build_extractor`,
  :func:`calibrate_norm` -- SB3 glue.

Importing drivefx_core also registers the driving scenarios as gymnasium ids.
The SB3 glue is imported on first use (PEP 562): it loads torch and SB3 (about
1.5 s), which ``drivefx --help`` and the plugin interface do not need.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from drivefx_core import scenarios  # noqa: F401  (registers gymnasium ids; light import)
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.hookspecs import hookimpl
from drivefx_core.registry import Registry, get_registry, get_spec
from drivefx_core.spec import BuildContext, ExtractorSpec, InputAdapterSpec, PretrainedWeights
from drivefx_core.version import __version__  # noqa: F401

if TYPE_CHECKING:  # for type checkers and IDEs; at run time __getattr__ imports them
    from drivefx_core.extractor import (
        DrivefxExtractor,
        build_extractor,
        calibrate_norm,
        loading_saved_model,
        policy_kwargs,
    )

#: public names of drivefx_core.extractor (torch, SB3), imported on first access
_LAZY = ("DrivefxExtractor", "build_extractor", "calibrate_norm", "loading_saved_model", "policy_kwargs")


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'drivefx_core' has no attribute {name!r}")
    from drivefx_core import extractor  # a literal import: the architecture test follows it

    value = getattr(extractor, name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = [
    "BuildContext",
    "ConfigError",
    "DrivefxError",
    "DrivefxExtractor",
    "ExtractorSpec",
    "InputAdapterSpec",
    "PretrainedWeights",
    "Registry",
    "build_extractor",
    "calibrate_norm",
    "get_registry",
    "get_spec",
    "hookimpl",
    "loading_saved_model",
    "policy_kwargs",
]
