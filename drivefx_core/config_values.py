"""One config value checked and converted, with a one-line message that names its key.

:mod:`drivefx_core.config` derives each field's converter from its annotation
(:func:`converter`, :data:`BY_TYPE`) and runs its range check with :func:`require`;
a wrong value raises :class:`~drivefx_core.errors.ConfigError` before anything trains.
:func:`check_device` is the one check that asks the machine (torch's CUDA devices).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from drivefx_core.errors import ConfigError


def _type_name(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def as_int(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
            return int(v)
        raise ConfigError(f"{key} must be an integer, got {v!r} ({_type_name(v)}).")
    return v


def as_float(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key} must be a number, got {v!r} ({_type_name(v)}).")
    f = float(v)
    if not math.isfinite(f):
        raise ConfigError(f"{key} must be finite, got {v!r}.")
    return f


def as_bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{key} must be true or false, got {v!r} ({_type_name(v)}).")
    return v


def as_str(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{key} must be a non-empty string, got {v!r} ({_type_name(v)}).")
    return v


def as_int_list(key: str, v: Any, *, allow_empty: bool = True) -> list[int]:
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, (list, tuple)):
        raise ConfigError(f"{key} must be a list of integers such as [64, 64], got {v!r}.")
    out = [as_int(f"{key}[{i}]", x) for i, x in enumerate(v)]
    if not allow_empty and not out:
        raise ConfigError(f"{key} must not be empty.")
    if any(x < 1 for x in out):
        raise ConfigError(f"{key} must hold positive layer sizes, got {v!r}.")
    return out


def as_dict(key: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{key} must be a table of keys, got {v!r} ({_type_name(v)}).")
    return dict(v)


def as_str_list(key: str, v: Any) -> list[str]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) and x for x in v):
        raise ConfigError(f"{key} must be a list of extractor names, got {v!r}.")
    return list(v)


def optional(conv):
    """``conv`` that lets ``None`` through (a key whose annotation is ``X | None``)."""

    def inner(key: str, v: Any):
        return None if v is None else conv(key, v)

    return inner


def require(cond: bool, key: str, rule: str, v: Any) -> None:
    """Raise ``{key} must be {rule}, got {v!r}.`` unless ``cond``."""
    if not cond:
        raise ConfigError(f"{key} must be {rule}, got {v!r}.")


def check_device(device: str, what: str = "ppo.device") -> None:
    """Refuse a CUDA device this machine does not have (SB3 would train on the CPU silently).

    Called where the trial runs and at planning for local runs; not in
    :meth:`~drivefx_core.config.Config.from_dict`, so a trial trained on a GPU can still be
    read and evaluated on a CPU machine.
    """
    if device in (None, "auto"):
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}.") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(
                f"{what}={device!r} but torch sees no CUDA GPU on this machine (SB3 would train on "
                "the CPU and record 'cuda'); use 'auto' or 'cpu'."
            )
        if dev.index is not None and dev.index >= count:
            raise ConfigError(f"{what}={device!r} but this machine has {count} CUDA GPU(s) (cuda:0..{count - 1}).")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}.")


def as_device(key: str, v: Any) -> str:
    """A device name torch accepts, or ``auto`` (whether this machine has it: :func:`check_device`)."""
    v = as_str(key, v)
    if v == "auto":
        return v
    import torch

    try:
        torch.device(v)
    except (RuntimeError, ValueError):
        raise ConfigError(f"{key} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {v!r}.") from None
    return v


#: converters by the annotation of a field (``X | None``: ``None`` or an X), or by its ``kind``
BY_TYPE: dict[str, Any] = {
    "int": as_int, "float": as_float, "bool": as_bool, "str": as_str, "list[int]": as_int_list,
    "list[str]": as_str_list, "dict[str,Any]": as_dict, "device": as_device,
}


def converter(f: dataclasses.Field) -> Any:
    """The converter of a config field: by its metadata's ``kind``, else by its annotation."""
    kind = f.metadata.get("kind") or str(f.type).replace(" ", "")
    if kind.endswith("|None"):
        return optional(BY_TYPE[kind[: -len("|None")]])
    return BY_TYPE[kind]
