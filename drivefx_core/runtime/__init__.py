"""The runtime layer: machine facts, timing, the calibration cache and the speed decisions.

* :mod:`~drivefx_core.runtime.machine`: the CPU's flags and model, bf16 support, devices,
  torch's thread counts (:func:`machine_info`, :func:`threads`).
* :mod:`~drivefx_core.runtime.timing`: synchronised wall time, round-robin timing, the timed
  closures (a PPO-like training step, a batch-1 forward).
* :mod:`~drivefx_core.runtime.cache`: the one calibration cache, ``$DRIVEFX_CACHE_DIR/speed.json``.
* :mod:`~drivefx_core.runtime.decide`: what ``"auto"`` becomes (:func:`resolve_speed`,
  :func:`resolve_fused_adam`, :func:`resolve_auto_options`), measured and cached.

``drivefx_core.speed`` re-exports these names for older imports.
"""

from __future__ import annotations

from drivefx_core.options import AUTO_OPTIONS, PRECISIONS, SPEED_DEFAULTS, check_speed_options
from drivefx_core.runtime.cache import (
    CACHE_ENV_VAR,
    CACHE_FILE,
    CACHE_FORMAT,
    cache_dir,
    cache_path,
)
from drivefx_core.runtime.decide import (
    CALIBRATION_BATCH,
    CALIBRATION_MARGIN,
    CALIBRATION_REPEATS,
    FUSED_ADAM_REPEATS,
    cache_key,
    calibrate,
    candidates,
    label,
    measure_fused_adam,
    policy_speed_kwargs,
    resolve_auto_options,
    resolve_fused_adam,
    resolve_speed,
    speed_kwargs,
    speed_request,
)
from drivefx_core.runtime.machine import (
    CPU_BF16_FLAGS,
    bf16_supported,
    cpu_bf16_flags,
    cpu_capability,
    cpu_flags,
    cpu_model,
    device_name,
    machine_info,
    resolve_device,
    set_threads,
    threads,
)
from drivefx_core.runtime.timing import (
    interleaved,
    latency_fn,
    synchronize,
    time_call,
    train_step_fn,
)

__all__ = [
    "AUTO_OPTIONS",
    "CACHE_ENV_VAR",
    "CACHE_FILE",
    "CACHE_FORMAT",
    "CALIBRATION_BATCH",
    "CALIBRATION_MARGIN",
    "CALIBRATION_REPEATS",
    "CPU_BF16_FLAGS",
    "FUSED_ADAM_REPEATS",
    "PRECISIONS",
    "SPEED_DEFAULTS",
    "bf16_supported",
    "cache_dir",
    "cache_key",
    "cache_path",
    "calibrate",
    "candidates",
    "check_speed_options",
    "cpu_bf16_flags",
    "cpu_capability",
    "cpu_flags",
    "cpu_model",
    "device_name",
    "interleaved",
    "label",
    "latency_fn",
    "machine_info",
    "measure_fused_adam",
    "policy_speed_kwargs",
    "resolve_auto_options",
    "resolve_device",
    "resolve_fused_adam",
    "resolve_speed",
    "set_threads",
    "speed_kwargs",
    "speed_request",
    "synchronize",
    "threads",
    "time_call",
    "train_step_fn",
]
