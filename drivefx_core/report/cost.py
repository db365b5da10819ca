"""Cost beside score: parameters, FLOPs and batch-1 latency of each arm's extractor, as recorded.

The cost is measured once, when the study is planned (:mod:`drivefx_core.study.cost`), and
``study.json`` holds it per arm (``arms[i].cost``). The report only reads it: an arm without
a recorded cost (a study planned before drivefx recorded it) gets ``{"missing": ...,
"command": ...}``, the command that measures it, and nothing is built or timed here.
"""

from __future__ import annotations

import shlex
from typing import Any

from drivefx_core.report.data import StudyData

NOT_RECORDED = "not recorded (the study was planned before drivefx recorded costs in study.json)"


def measure_command(extractor: str) -> str:
    """The command that measures one extractor's parameters, FLOPs and latency on this machine."""
    return f"drivefx bench {shlex.quote(extractor)} --no-env --no-ppo --no-memory"


def arm_costs(study: StudyData) -> dict[str, dict[str, Any]]:
    """Cost of every arm from ``study.json``: the recorded dict, or ``missing`` with the command."""
    recorded = {a.get("label"): a.get("cost") for a in study.record.get("arms", []) if isinstance(a, dict)}
    out: dict[str, dict[str, Any]] = {}
    for arm in study.arms:
        c = recorded.get(arm.label)
        if isinstance(c, dict) and ("error" in c or "params" in c):
            out[arm.label] = dict(c)
        else:
            out[arm.label] = {"missing": NOT_RECORDED, "command": measure_command(arm.extractor)}
    return out


__all__ = ["NOT_RECORDED", "arm_costs", "measure_command"]
