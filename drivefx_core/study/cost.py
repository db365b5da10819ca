"""What an arm costs, measured once at planning: parameters, FLOPs and batch-1 latency.

``plan_study`` calls :func:`measure_cost` for every arm whose cost ``study.json`` does not
hold yet, and ``study.json`` records it per arm (``arms[i].cost``); the report reads it
from there and never builds a network itself.

The extractor is rebuilt (random weights, pretrained files not read) with the arm's
concrete options on the study's observation space, in fp32 eager mode (the speed options
precision/channels_last/compile are dropped: they change the time, not the network).
Latency is the median wall time of a batch-1 forward under ``no_grad`` in eval mode on the
CPU (:func:`drivefx_core.runtime.timing.latency_fn`) after warm-up calls, with the study's
``train.torch_threads``; it depends on the machine and its load when the study was planned,
so compare the arms of one study, not numbers across studies.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping
from typing import Any

from drivefx_core.errors import first_line
from drivefx_core.extractor import build_extractor, loading_saved_model
from drivefx_core.introspect import count_parameters, flops_per_observation
from drivefx_core.options import SPEED_DEFAULTS
from drivefx_core.runtime import latency_fn, threads

DEFAULT_LATENCY_REPS = 20


def measure_cost(extractor: str, obs_space: Any, kwargs: Mapping[str, Any],
                 latency_reps: int = DEFAULT_LATENCY_REPS,
                 torch_threads: int | None = None) -> dict[str, Any]:
    """``params``, ``trainable_params``, ``flops`` and ``latency_ms`` (median) of one extractor."""
    import torch

    kw = {k: v for k, v in kwargs.items() if k not in SPEED_DEFAULTS}
    with threads(torch_threads or None):
        torch.manual_seed(0)
        with loading_saved_model():  # the structure only: pretrained files are not needed
            ext = build_extractor(extractor, obs_space, **kw)
        total, trainable = count_parameters(ext)
        shape = tuple(int(s) for s in obs_space.shape)
        flops = flops_per_observation(ext, shape)
        fwd = latency_fn(ext, shape, "cpu")
        for _ in range(3):
            fwd()
        times = []
        for _ in range(max(3, int(latency_reps))):
            t0 = time.perf_counter()
            fwd()
            times.append(time.perf_counter() - t0)
        n_threads = torch.get_num_threads()
    return {
        "params": int(total),
        "trainable_params": int(trainable),
        "flops": int(flops),
        "latency_ms": round(1e3 * statistics.median(times), 4),
        "latency_reps": len(times),
        "device": "cpu",
        "torch_threads": n_threads,
        "obs_shape": list(shape),
        "extractor_kwargs": dict(kw),
    }


def arm_cost(extractor: str, obs_space: Any, kwargs: Mapping[str, Any],
             torch_threads: int | None = None) -> dict[str, Any]:
    """:func:`measure_cost`, or ``{"error": ...}`` when the arm cannot be measured (never raises:
    the study plans and trains anyway, and its report says the cost is missing)."""
    try:
        return measure_cost(extractor, obs_space, kwargs, torch_threads=torch_threads)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {first_line(exc)}"}


__all__ = ["DEFAULT_LATENCY_REPS", "arm_cost", "measure_cost"]
