"""The optimizer speed option: SB3's Adam or torch's fused Adam (project issue #5).

SB3 builds ``torch.optim.Adam(params, lr, eps=1e-5)``. On CPU torch then runs
its per-parameter loop: for every parameter tensor about ten element-wise
passes (``lerp_``, ``mul_``, ``addcmul_``, ``sqrt``, ``div``, ``addcdiv_``...).
For an extractor with a few million parameters that is a third of the PPO
update at batch 64 (nature_cnn: 3.7M parameters, 17 ms of a 52 ms minibatch
with bf16 convolutions, profiled). ``Adam(fused=True)`` (torch >= 2.4 on CPU,
and CUDA) does the same update in one pass per tensor.

``fused_adam`` is a drivefx speed option like ``precision``: ``False`` (default,
SB3 as it is), ``True``, or ``"auto"``, which times the optimizer step over
the extractor's parameters both ways and keeps fused Adam only when it is
clearly faster (cached like the other decisions, in ``$DRIVEFX_CACHE_DIR``).
**Numerics:** the same Adam update, with float rounding in another order.
:func:`optimizer_kwargs` always keeps SB3's ``eps=1e-5``: handing SB3 any
``optimizer_kwargs`` drops its own default (1e-8 would silently apply).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

from drivefx_core.errors import ConfigError

#: Values of the ``fused_adam`` option.
FUSED_ADAM_VALUES = (False, True, "auto")
#: SB3's Adam epsilon (``ActorCriticPolicy`` sets it when given no optimizer_kwargs).
SB3_ADAM_EPS = 1e-5
#: Timed optimizer steps per variant in the "auto" measurement (after one warm-up).
REPEATS = 5


def check_fused_adam(value: Any) -> None:
    """``ConfigError`` unless ``value`` is False, True or "auto"."""
    if not (isinstance(value, bool) or value == "auto"):
        raise ConfigError(
            f"fused_adam={value!r} is not valid: use false (SB3's Adam), true (torch's fused "
            f"Adam) or 'auto' (measured on this machine)."
        )


def optimizer_kwargs(fused: bool) -> dict[str, Any] | None:
    """SB3 ``policy_kwargs["optimizer_kwargs"]``: None (SB3's own) or fused Adam with SB3's eps."""
    return {"eps": SB3_ADAM_EPS, "fused": True} if fused else None


def _adam_step_fns(params: Sequence[Any]) -> dict[str, Any]:
    import torch

    fns = {}
    for fused in (False, True):
        copies = [p.detach().clone().requires_grad_(True) for p in params]
        for c in copies:
            c.grad = torch.randn_like(c)
        opt = torch.optim.Adam(copies, lr=3e-4, eps=SB3_ADAM_EPS, fused=fused or None)
        fns["fused" if fused else "loop"] = opt.step
    return fns


def measure_fused_adam(
    extractor: str,
    obs_shape: Sequence[int] = (1, 150, 150),
    device: Any = "auto",
    extractor_kwargs: Mapping[str, Any] | None = None,
    repeats: int = REPEATS,
) -> dict[str, Any]:
    """Time Adam's step over ``extractor``'s parameters, SB3's loop against fused.

    Returns ``{"fused_adam": bool, "seconds": {"loop": [...], "fused": [...]},
    "params": n}``; fused wins only when its fastest step is more than
    ``speed.CALIBRATION_MARGIN`` faster than the loop's fastest.
    """
    from drivefx_core.speed import CALIBRATION_MARGIN, _build, interleaved, resolve_device

    dev = resolve_device(device)
    module = _build(extractor, obs_shape, dict(extractor_kwargs or {})).to(dev)
    params = [p for p in module.parameters() if p.requires_grad]
    times = interleaved(_adam_step_fns(params), repeats, dev, warmup=1)
    fused = min(times["fused"]) < (1.0 - CALIBRATION_MARGIN) * min(times["loop"])
    return {"fused_adam": bool(fused), "seconds": times, "params": sum(p.numel() for p in params)}


def resolve_fused_adam(
    value: Any,
    extractor: str,
    obs_shape: Sequence[int] = (1, 150, 150),
    device: Any = "auto",
    extractor_kwargs: Mapping[str, Any] | None = None,
    *,
    use_cache: bool = True,
) -> tuple[bool, dict[str, Any]]:
    """``(fused, record)`` for the option ``value``; "auto" is measured once, then cached.

    ``record`` says what ran: ``{"requested", "fused_adam", "source"
    ("explicit" | "cache" | "measured"), "measurement"}``.
    """
    from drivefx_core.speed import (
        _jsonable,
        _read_cache,
        _write_cache_entry,
        cache_path,
        machine_info,
        resolve_device,
    )

    check_fused_adam(value)
    if value != "auto":
        return bool(value), {"requested": value, "fused_adam": bool(value), "source": "explicit",
                             "measurement": None}
    dev = resolve_device(device)
    m = machine_info(dev)
    fields = {"what": "fused_adam", "extractor": extractor,
              "obs_shape": [int(s) for s in obs_shape],
              "extractor_kwargs": _jsonable(dict(extractor_kwargs or {})),
              **{k: m[k] for k in ("device", "device_name", "torch", "cpu_capability", "threads")}}
    key = "optim-" + hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:20]
    path = cache_path()
    entry = _read_cache(path).get(key) if use_cache else None
    source = "cache"
    if not entry or "fused_adam" not in entry:
        entry = {**measure_fused_adam(extractor, obs_shape, dev, extractor_kwargs), "key": fields}
        source = "measured"
        if use_cache:
            _write_cache_entry(path, key, entry)
    fused = bool(entry["fused_adam"])
    return fused, {"requested": value, "fused_adam": fused, "source": source, "measurement": entry}
