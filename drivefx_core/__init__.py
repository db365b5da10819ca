"""drivefx: which CNN feature extractor should a driving agent use?

Public API (everything a plugin or a script needs):

- :class:`ExtractorSpec`, :class:`InputAdapterSpec`, :class:`PretrainedWeights`,
  :class:`BuildContext` -- the extractor interface (:mod:`drivefx_core.spec`);
- :data:`hookimpl` and the ``register_extractors`` hook (:mod:`drivefx_core.hookspecs`);
- :func:`get_registry` -- the plugin registry (:mod:`drivefx_core.registry`);
- :class:`DrivefxExtractor`, :func:`policy_kwargs`, :func:`build_extractor` -- SB3 glue.

Importing drivefx_core also registers the driving scenarios as gymnasium ids.
"""

from drivefx_core import scenarios  # noqa: F401  (registers gymnasium ids; light import)
from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.extractor import (
    DrivefxExtractor,
    build_extractor,
    loading_saved_model,
    policy_kwargs,
)
from drivefx_core.hookspecs import hookimpl
from drivefx_core.registry import Registry, get_registry, get_spec
from drivefx_core.spec import BuildContext, ExtractorSpec, InputAdapterSpec, PretrainedWeights
from drivefx_core.version import __version__  # noqa: F401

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
    "get_registry",
    "get_spec",
    "hookimpl",
    "loading_saved_model",
    "policy_kwargs",
]
