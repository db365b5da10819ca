"""Numbers: the one formatter of counts for people, the one check of a positive integer."""

from __future__ import annotations

from typing import Any

from drivefx_core.errors import ConfigError


def human(n: Any) -> str:
    """1234567 -> '1.23M'; ``n/a`` for a missing number."""
    if not isinstance(n, (int, float)):
        return "n/a"
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.2f}{unit}"
    return str(int(n))


def check_positive_int(value: Any, what: str, *, none: bool = False) -> Any:
    """``value`` if it is an integer >= 1 (or None with ``none``); else a one-line ``ConfigError``."""
    if value is None and none:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise not_positive_int(what, value)
    return value


def not_positive_int(what: str, value: Any) -> ConfigError:
    """The one-line error for ``what`` given ``value`` where a positive integer belongs."""
    return ConfigError(f"{what} must be a positive integer, got {value!r}.")
