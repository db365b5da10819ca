"""Cost beside score: parameters, FLOPs and batch-1 latency of each arm's extractor.

Each extractor is rebuilt (random weights, pretrained files not read) with the
options its trials used, on the study's observation space, in fp32 eager mode
(the speed options precision/channels_last/compile are dropped: they change the
time, not the network). Latency is the median wall time of a batch-1 forward
under ``no_grad`` in eval mode on the CPU (``drivefx_core.measure.bench.latency_fn``),
after warm-up calls; it depends on the machine and its load, so compare the
arms of one report, not numbers across reports.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping
from typing import Any

from drivefx_core.config import Config
from drivefx_core.errors import first_line
from drivefx_core.evaluation import observation_space as config_observation_space
from drivefx_core.extractor import build_extractor, loading_saved_model
from drivefx_core.introspect import count_parameters, flops_per_observation
from drivefx_core.measure.bench import latency_fn
from drivefx_core.options import SPEED_DEFAULTS
from drivefx_core.report.data import ArmData, StudyData

DEFAULT_LATENCY_REPS = 20


def observation_space(study: StudyData, trial_config: Mapping[str, Any] | None = None):
    """The observation space of the study's scenario with its env settings."""
    return config_observation_space(Config.from_dict(dict(trial_config or study.config)))


def measure_cost(extractor: str, obs_space: Any, kwargs: Mapping[str, Any],
                 latency_reps: int = DEFAULT_LATENCY_REPS) -> dict[str, Any]:
    """``params``, ``trainable_params``, ``flops`` and ``latency_ms`` (median) of one extractor."""
    import torch

    kw = {k: v for k, v in kwargs.items() if k not in SPEED_DEFAULTS}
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
    return {
        "params": int(total),
        "trainable_params": int(trainable),
        "flops": int(flops),
        "latency_ms": round(1e3 * statistics.median(times), 4),
        "latency_reps": len(times),
        "device": "cpu",
        "torch_threads": torch.get_num_threads(),
        "obs_shape": list(shape),
        "extractor_kwargs": {k: v for k, v in kw.items()},
    }


def arm_costs(study: StudyData, latency_reps: int = DEFAULT_LATENCY_REPS) -> dict[str, dict[str, Any]]:
    """Cost of every arm; an arm that cannot be built gets ``{"error": ...}``."""
    out: dict[str, dict[str, Any]] = {}
    space = None
    space_error = None
    try:
        space = observation_space(study)
    except Exception as exc:  # the report goes on without costs
        space_error = f"observation space unavailable: {type(exc).__name__}: {exc}"
    arm: ArmData
    for arm in study.arms:
        if space is None:
            out[arm.label] = {"error": space_error}
            continue
        try:
            out[arm.label] = measure_cost(arm.extractor, space, arm.extractor_kwargs(study.config),
                                          latency_reps)
        except Exception as exc:
            first = first_line(exc)
            out[arm.label] = {"error": f"{type(exc).__name__}: {first}"}
    return out


__all__ = ["arm_costs", "measure_cost", "observation_space"]
