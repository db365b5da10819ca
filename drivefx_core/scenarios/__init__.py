"""Driving scenarios: the paper's racetrack task and generalisation variants.

Importing this package registers every scenario as a gymnasium env id
(``drivefx/Paper-v0``, ``drivefx/Highway-v0``, ...) through entry-point strings:
it imports neither highway_env, pygame nor torch. Those load when an env is made.

>>> from drivefx_core.scenarios import make_env
>>> env = make_env("paper", seed=0, stack_size=4)
>>> obs, info = env.reset()          # obs: uint8 (4, 150, 150)
"""

from __future__ import annotations

from drivefx_core.scenarios.make import MAKE_ENV_OPTIONS, check_options, make_env
from drivefx_core.scenarios.registry import (
    DEFAULT_SCENARIO,
    OBSERVATION_SCALING,
    OBSERVATION_SHAPE,
    TERMINATION_REASONS,
    Scenario,
    get_scenario,
    list_scenarios,
    register_scenarios,
)
from drivefx_core.scenarios.rendering import GREY_WEIGHTS, ensure_headless_video_driver
from drivefx_core.scenarios.vec import make_vec_env

__all__ = [
    "DEFAULT_SCENARIO",
    "GREY_WEIGHTS",
    "MAKE_ENV_OPTIONS",
    "OBSERVATION_SCALING",
    "OBSERVATION_SHAPE",
    "TERMINATION_REASONS",
    "Scenario",
    "check_options",
    "ensure_headless_video_driver",
    "get_scenario",
    "list_scenarios",
    "make_env",
    "make_vec_env",
]

register_scenarios()
