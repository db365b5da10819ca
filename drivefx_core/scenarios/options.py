"""Boolean env config keys of drivefx's fast paths (``fast_render``, ``fast_lanes``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from drivefx_core.errors import ConfigError


def config_flag(config: Any, key: str, when_true: str, when_false: str) -> bool:
    """``config[key]`` (False when absent); a one-line ``ConfigError`` unless it is a bool.

    ``when_true`` / ``when_false`` say what each value does, for the error message.
    """
    value = config.get(key, False)
    if not isinstance(value, bool | np.bool_):
        raise ConfigError(
            f"config[{key!r}]={value!r} is not valid: it must be True ({when_true}) "
            f"or False ({when_false})."
        )
    return bool(value)
