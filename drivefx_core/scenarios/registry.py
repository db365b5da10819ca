"""The scenario table: names, gymnasium ids and highway-env configurations.

Light on purpose: importing it registers every scenario with gymnasium through
entry-point *strings*, so neither highway_env, pygame nor torch is imported.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium

from drivefx_core.errors import UnknownScenarioError, did_you_mean
from drivefx_core.scenarios.rendering import GREY_WEIGHTS

DEFAULT_SCENARIO = "paper"

#: Every value ``info["termination_reason"]`` takes on a terminal step.
#: "arrived" only occurs in scenarios with a goal (merge: ramp passed,
#: intersection: exit reached); "time_limit" comes with ``truncated=True``.
TERMINATION_REASONS: tuple[str, ...] = ("crash", "off_road", "time_limit", "arrived")

#: Observation every scenario shares (only ``centering_position`` differs).
OBSERVATION_SHAPE = (150, 150)
#: Pixels per metre: 150 px show 60 m x 60 m, vehicles are 12 x 5 px.
OBSERVATION_SCALING = 2.5

#: Draw observations with drivefx_core.scenarios.fast_render (bit-identical to stock
#: highway-env drawing, ~2x the env steps/s); config key ``fast_render``.
FAST_RENDER = True

#: Find each vehicle's lane with drivefx_core.scenarios.fast_lanes (same answers as
#: stock highway-env, fewer distance evaluations); config key ``fast_lanes``.
FAST_LANES = True

#: Simulate traffic with drivefx_core.scenarios.native_sim (the same states as stock
#: highway-env, bit for bit; config key ``backend``: "native" or "highway").
BACKEND = "native"

SIMULATION_FREQUENCY = 15  # Hz, highway-env's default
POLICY_FREQUENCY = 5  # decisions per second, racetrack's default: one step = 0.2 s

_STEERING_ONLY = {
    "type": "ContinuousAction",
    "longitudinal": False,
    "lateral": True,
}


def _observation(centering: tuple[float, float]) -> dict[str, Any]:
    return {
        "type": "GrayscaleObservation",
        "observation_shape": OBSERVATION_SHAPE,
        "stack_size": 1,
        "weights": list(GREY_WEIGHTS),
        "scaling": OBSERVATION_SCALING,
        "centering_position": list(centering),
    }


class FrozenDict(dict):
    """A read-only dict: hashable-free, but picklable, deep-copyable and JSON-serialisable."""

    def _readonly(self, *args: Any, **kwargs: Any) -> None:
        raise TypeError(
            "Scenario configs are read-only; use scenario.env_config() for a mutable copy."
        )

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _readonly  # type: ignore[assignment]
    __ior__ = _readonly  # type: ignore[assignment]

    def __reduce__(self):
        return (type(self), (dict(self),))


def _freeze(value: Any) -> Any:
    if isinstance(value, Mapping):
        return FrozenDict({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """Plain, mutable, JSON-friendly copy of a frozen config value."""
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [thaw(v) for v in value]
    return copy.copy(value)


@dataclass(frozen=True)
class Scenario:
    """One driving task: a drivefx env built on a highway-env base env."""

    name: str
    env_id: str
    summary: str
    base_env: str
    entry_point: str
    action: str
    action_space: str
    reward: str
    policy_frequency: int
    simulation_frequency: int
    duration_s: float
    config: Mapping[str, Any] = field(compare=False, hash=False, repr=False)

    def __post_init__(self) -> None:
        # keys every scenario shares, derived from the fields so they cannot disagree
        duration = int(self.duration_s) if float(self.duration_s).is_integer() else self.duration_s
        common = {
            "simulation_frequency": self.simulation_frequency,
            "policy_frequency": self.policy_frequency,
            "duration": duration,
            "terminate_off_road": True,
            "fast_render": FAST_RENDER,
            "fast_lanes": FAST_LANES,
            "backend": BACKEND,
        }
        object.__setattr__(self, "config", _freeze({**common, **self.config}))

    @property
    def max_episode_steps(self) -> int:
        """Time limit in env steps (the episode is truncated at this step)."""
        return steps_for(self.duration_s, self.policy_frequency)

    @property
    def seconds_per_step(self) -> float:
        return 1.0 / self.policy_frequency

    def steps_to_seconds(self, steps: float) -> float:
        """Convert a number of env steps (e.g. an episode length) to seconds."""
        return steps / self.policy_frequency

    def env_config(self) -> dict[str, Any]:
        """A fresh, mutable copy of the highway-env config."""
        return thaw(self.config)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "summary": self.summary,
            "base_env": self.base_env,
            "entry_point": self.entry_point,
            "action": self.action,
            "action_space": self.action_space,
            "reward": self.reward,
            "policy_frequency": self.policy_frequency,
            "simulation_frequency": self.simulation_frequency,
            "duration_s": self.duration_s,
            "max_episode_steps": self.max_episode_steps,
            "config": self.env_config(),
        }


def steps_for(duration_s: float, policy_frequency: float) -> int:
    """Number of steps in ``duration_s`` seconds (rounded, at least 1)."""
    return max(1, int(math.floor(duration_s * policy_frequency + 0.5)))


_ENVS = "drivefx_core.scenarios.envs"

_SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario(
            name="paper",
            env_id="drivefx/Paper-v0",
            summary=(
                "The paper's task: racetrack, steering only at 10 m/s, 1-5 opponents; "
                "reward -1 crash, 2 x lane centering, -0.3 x |steering|."
            ),
            base_env="racetrack-v1",
            entry_point=f"{_ENVS}:PaperEnv",
            action="continuous steering in [-1, 1] -> [-45, 45] deg; speed fixed at 10 m/s",
            action_space="Box(-1.0, 1.0, (1,), float32)",
            reward="paper: -1 crash or off road (ends), else 2*centering - 0.3*|steering|",
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=SIMULATION_FREQUENCY,
            duration_s=300.0,
            config={
                "observation": _observation((0.5, 0.5)),
                "action": dict(_STEERING_ONLY),
                "collision_reward": -1.0,
                "off_road_reward": -1.0,
                "lane_centering_cost": 4.0,
                "lane_centering_reward": 2.0,
                "action_reward": -0.3,
                "opponents_range": [1, 5],
            },
        ),
        Scenario(
            name="highway",
            env_id="drivefx/Highway-v0",
            summary="3-lane highway, 20 vehicles, steering only at the initial 25 m/s.",
            base_env="highway-fast-v0",
            entry_point=f"{_ENVS}:HighwayScenarioEnv",
            action="continuous steering in [-1, 1] -> [-45, 45] deg; speed fixed at 25 m/s",
            action_space="Box(-1.0, 1.0, (1,), float32)",
            reward="stock highway-fast: lmap(-1 crash + 0.1 right lane + 0.4 speed) x on_road",
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=SIMULATION_FREQUENCY,
            duration_s=30.0,
            config={
                "observation": _observation((0.3, 0.5)),
                "action": dict(_STEERING_ONLY),
            },
        ),
        Scenario(
            name="merge",
            env_id="drivefx/Merge-v0",
            summary="2-lane highway with a merging ramp, steering only at 30 m/s; ends past x=370 m.",
            base_env="merge-v0",
            entry_point=f"{_ENVS}:MergeScenarioEnv",
            action="continuous steering in [-1, 1] -> [-45, 45] deg; speed fixed at 30 m/s",
            action_space="Box(-1.0, 1.0, (1,), float32)",
            reward="stock merge (normalised; lane-change term 0) x on_road",
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=SIMULATION_FREQUENCY,
            duration_s=20.0,
            config={
                "observation": _observation((0.3, 0.5)),
                "action": dict(_STEERING_ONLY),
            },
        ),
        Scenario(
            name="roundabout",
            env_id="drivefx/Roundabout-v0",
            summary="2-lane roundabout with 4 entering/circulating vehicles; throttle and steering.",
            base_env="roundabout-v0",
            entry_point=f"{_ENVS}:RoundaboutScenarioEnv",
            action="continuous [acceleration, steering] in [-1, 1]^2 -> [-5, 5] m/s^2, "
            "[-45, 45] deg; speed kept in [0, 16] m/s",
            action_space="Box(-1.0, 1.0, (2,), float32)",
            reward="stock roundabout: lmap(-1 crash + 0.2 speed/16 m/s) x on_road",
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=SIMULATION_FREQUENCY,
            duration_s=11.0,
            config={
                "observation": _observation((0.5, 0.5)),
                "action": {
                    "type": "ContinuousAction",
                    "longitudinal": True,
                    "lateral": True,
                    "speed_range": [0.0, 16.0],
                },
            },
        ),
        Scenario(
            name="intersection",
            env_id="drivefx/Intersection-v0",
            summary="4-way intersection with spawning traffic; throttle and steering; ends at an exit.",
            base_env="intersection-v0",
            entry_point=f"{_ENVS}:IntersectionScenarioEnv",
            action="continuous [acceleration, steering] in [-1, 1]^2 -> [-5, 5] m/s^2, "
            "[-45, 45] deg; speed kept in [0, 12] m/s",
            action_space="Box(-1.0, 1.0, (2,), float32)",
            reward="stock highway-env intersection (-5 crash, speed, +1 arrived)",
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=SIMULATION_FREQUENCY,
            duration_s=13.0,
            config={
                "observation": _observation((0.5, 0.5)),
                "action": {
                    "type": "ContinuousAction",
                    "longitudinal": True,
                    "lateral": True,
                    "speed_range": [0.0, 12.0],
                },
            },
        ),
    ]
}


def list_scenarios() -> list[Scenario]:
    """Every scenario, the default (``paper``) first."""
    return list(_SCENARIOS.values())


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name`` (or registered as gymnasium id ``name``)."""
    if isinstance(name, Scenario):
        return name
    if name in _SCENARIOS:
        return _SCENARIOS[name]
    for scenario in _SCENARIOS.values():
        if scenario.env_id == name:
            return scenario
    choices = list(_SCENARIOS)
    raise UnknownScenarioError(
        f"Unknown scenario {name!r}: no scenario has that name or env id "
        f"(known: {', '.join(choices)}); pass one of them.{did_you_mean(str(name), choices)}"
    )


def register_scenarios() -> None:
    """Register every scenario with gymnasium (idempotent, imports no simulator)."""
    for scenario in _SCENARIOS.values():
        if scenario.env_id not in gymnasium.registry:
            gymnasium.register(id=scenario.env_id, entry_point=scenario.entry_point)
