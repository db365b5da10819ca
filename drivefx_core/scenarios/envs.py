"""The drivefx environments: highway-env base envs with a shared image observation.

One job: turning highway-env's base envs into drivefx scenario envs. Everything here
is that contract and its inputs: the config a scenario env accepts (merged and
checked before highway-env sees it), the behaviour every scenario shares
(:class:`DrivefxEnvMixin`: spaces, observation copy, termination reasons, reward
terms, ``info``) and what each scenario changes (its subclass); the fast and exact
machinery it switches on lives in fast_render, fast_lanes, native_sim and
reset_cache.

Heavy module (imports highway_env and pygame): it is only imported when a
scenario env is made, through the entry-point strings in ``registry.py``.

Every env here:

* returns a *copy* of a ``(stack, 150, 150)`` uint8 grey image, channel first,
  rows = screen y (the stock ``GrayscaleObservation`` returns its internal,
  transposed ``(stack, W, H)`` buffer, the same object every step);
* paints the ego yellow and every other vehicle blue, converted to grey with
  :data:`~drivefx_core.scenarios.rendering.GREY_WEIGHTS`;
* refuses to start with an all-black observation (headless rendering broken);
* truncates after exactly ``round(duration * policy_frequency)`` steps and
  terminates on a crash, on leaving the road, or on reaching the goal;
* puts ``termination_reason``, ``crashed``, ``on_road``, ``reward_terms``,
  ``paper_reward``, ``stock_reward``, ``n_opponents`` ... in ``info``
  (docs/scenarios.md lists them).
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from drivefx_core.errors import ConfigError, DrivefxError, did_you_mean
from drivefx_core.scenarios.registry import get_scenario, steps_for
from drivefx_core.scenarios.rendering import (
    EGO_COLOR,
    OPPONENT_COLOR,
    ensure_headless_video_driver,
)

ensure_headless_video_driver()  # before highway_env imports pygame

from highway_env import utils  # noqa: E402
from highway_env.envs import racetrack_env  # noqa: E402
from highway_env.envs.common import abstract as abstract_env  # noqa: E402
from highway_env.envs.common.abstract import AbstractEnv  # noqa: E402
from highway_env.envs.common.action import ContinuousAction, DiscreteMetaAction  # noqa: E402
from highway_env.envs.common.observation import GrayscaleObservation  # noqa: E402
from highway_env.envs.highway_env import HighwayEnvFast  # noqa: E402
from highway_env.envs.intersection_env import IntersectionEnv  # noqa: E402
from highway_env.envs.merge_env import MergeEnv  # noqa: E402
from highway_env.envs.racetrack_env import ConnectedLaneRacetrackEnv  # noqa: E402
from highway_env.envs.roundabout_env import RoundaboutEnv  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle  # noqa: E402

from drivefx_core.scenarios.fast_lanes import (  # noqa: E402
    FAST_LANES_KEY,
    fast_lanes_enabled,
    install_fast_lanes,
)
from drivefx_core.scenarios.fast_render import (  # noqa: E402
    FAST_RENDER_KEY,
    fast_render_enabled,
    install_fast_rendering,
)
from drivefx_core.scenarios.native_lanes import STRAIGHT, local_coordinates, on_lane  # noqa: E402
from drivefx_core.scenarios.native_sim import (  # noqa: E402
    BACKEND_KEY,
    backend_of,
    install_native,
    install_native_network,
)
from drivefx_core.scenarios.reset_cache import TrackCache, fresh_box, road_key  # noqa: E402

#: The paper's reward constants, used for ``info["paper_reward"]`` in every
#: scenario (the ``paper`` scenario reads them from its config instead).
PAPER_REWARD = {
    "collision_reward": -1.0,
    "off_road_reward": -1.0,
    "lane_centering_reward": 2.0,
    "lane_centering_cost": 4.0,
    "action_reward": -0.3,
}

#: Config keys drivefx adds on top of highway-env's.
DRIVEFX_CONFIG_KEYS = frozenset(
    {
        "duration",
        "terminate_off_road",
        "off_road_reward",
        "opponents_range",
        "opponent_speed_range",
        "ego_speed",
        FAST_RENDER_KEY,
        FAST_LANES_KEY,
        BACKEND_KEY,
    }
)

OBSERVATION_KEYS = frozenset(
    {"type", "observation_shape", "stack_size", "weights", "scaling", "centering_position"}
)


def _merge_config(scenario_name: str, base_keys: set[str], stack_size: Any, overrides: Any) -> dict:
    """The scenario's config with ``overrides`` merged in, validated."""
    config = get_scenario(scenario_name).env_config()
    if (
        not isinstance(stack_size, int | np.integer)
        or isinstance(stack_size, bool)
        or stack_size < 1
    ):
        raise ConfigError(
            f"stack_size={stack_size!r} for scenario {scenario_name!r} is not valid: it must be an "
            f"integer >= 1; pass e.g. stack_size=4."
        )
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, Mapping):
        raise ConfigError(
            f"config={overrides!r} for scenario {scenario_name!r} is not valid: it must be a dict "
            f"of highway-env settings; pass e.g. config={{'duration': 60}}."
        )
    allowed = base_keys | set(config) | DRIVEFX_CONFIG_KEYS
    for key, value in overrides.items():
        if key not in allowed:
            raise ConfigError(
                f"Config key {key!r} is not a setting of scenario {scenario_name!r} (highway-env "
                f"would ignore it silently); fix the key.{did_you_mean(str(key), sorted(allowed))}"
            )
        if key == "observation":
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"config['observation']={value!r} is not valid: it must be a dict of "
                    f"GrayscaleObservation settings; pass e.g. {{'scaling': 3.0}}."
                )
            for sub in value:
                if sub not in OBSERVATION_KEYS:
                    raise ConfigError(
                        f"config['observation'][{sub!r}] is not a GrayscaleObservation setting; "
                        f"use one of {sorted(OBSERVATION_KEYS)}."
                        f"{did_you_mean(str(sub), sorted(OBSERVATION_KEYS))}"
                    )
            if value.get("type", "GrayscaleObservation") != "GrayscaleObservation":
                raise ConfigError(
                    f"config['observation']['type']={value['type']!r} is not supported: drivefx "
                    f"scenarios always observe grey images; drop the 'type' key."
                )
            if "stack_size" in value and value["stack_size"] != stack_size:
                raise ConfigError(
                    "config['observation']['stack_size'] conflicts with the stack_size option; "
                    "set the frame stack with stack_size=N only."
                )
            config["observation"].update(copy.deepcopy(dict(value)))
        elif key == "action":
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"config['action']={value!r} is not valid: it must be a dict of highway-env "
                    f"action settings; pass e.g. {{'steering_range': [-0.5, 0.5]}}."
                )
            action = dict(value)
            if "type" in action and action["type"] != config["action"]["type"]:
                config["action"] = copy.deepcopy(action)
            else:
                config["action"].update(copy.deepcopy(action))
        else:
            config[key] = copy.deepcopy(value)
    config["observation"]["stack_size"] = int(stack_size)
    shape = config["observation"]["observation_shape"]
    if isinstance(shape, list | tuple):  # anything else: _check_values names it
        config["observation"]["observation_shape"] = tuple(shape)
    return config


#: highway-env action types a drivefx scenario can drive with (PPO handles Box and Discrete).
ACTION_TYPES = ("ContinuousAction", "DiscreteAction", "DiscreteMetaAction")
#: smallest observation side in pixels (the largest is what memory holds: drivefx_core.memory)
MIN_OBSERVATION_SIDE = 8
_MAX_DURATION_S = 86_400.0
#: px per metre below which highway-env's VehicleGraphics draws nothing of a car (measured:
#: no ego or opponent pixel at 1.45 px/m, the ego at 1.5; docs/scenarios.md)
VEHICLES_VISIBLE_SCALING = 1.5


class VehiclesInvisibleWarning(UserWarning):
    """The observation's scaling is too small for highway-env to draw vehicles."""

_MAX_FREQUENCY_HZ = 1000.0


def _positive_number(what: str, value: Any, upper: float, fix: str) -> None:
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    if not ok or not (0 < float(value) <= upper):
        raise ConfigError(f"{what}={value!r} is not valid: it must be a number in (0, {upper:g}]; {fix}.")


def _check_frames_fit(stack: Any, shape: Sequence[int]) -> None:
    """Refuse frames this machine cannot hold, before highway-env allocates them."""
    from drivefx_core.memory import check_env_fits

    w, h = (int(x) for x in shape)
    check_env_fits((int(stack), w, h),
                   what=f"observation_shape={[w, h]} with stack_size={int(stack)}")


def _check_values(scenario_name: str, config: Mapping[str, Any], action_types: tuple[str, ...]) -> None:
    """The values highway-env would crash on (or run with, meaninglessly), as one-line errors."""
    _positive_number("config['duration']", config.get("duration"), _MAX_DURATION_S,
                     "pass the episode length in seconds, e.g. duration=60")
    for key in ("policy_frequency", "simulation_frequency"):
        if key in config:
            _positive_number(f"config[{key!r}]", config[key], _MAX_FREQUENCY_HZ, f"pass e.g. {key}=5")
    obs = config["observation"]
    shape = obs.get("observation_shape")
    if not isinstance(shape, list | tuple) or len(shape) != 2 or not all(
        isinstance(x, int | np.integer) and not isinstance(x, bool) and x >= MIN_OBSERVATION_SIDE
        for x in shape
    ):
        raise ConfigError(
            f"config['observation']['observation_shape']={shape!r} is not valid: it must be two "
            f"integers [W, H] of at least {MIN_OBSERVATION_SIDE} pixels; pass e.g. [64, 64]."
        )
    _check_frames_fit(obs.get("stack_size", 1), shape)
    if "scaling" in obs:
        _positive_number("config['observation']['scaling']", obs["scaling"], 1000.0,
                         "pass pixels per metre, e.g. scaling=3.0")
        if float(obs["scaling"]) < VEHICLES_VISIBLE_SCALING:
            warnings.warn(
                f"config['observation']['scaling']={obs['scaling']!r} px/m: below "
                f"{VEHICLES_VISIBLE_SCALING} highway-env draws no vehicle at all (a 2 m wide car is "
                f"under 3 px, and nothing of it reaches the image); the agent sees only the road. "
                f"Use scaling >= {VEHICLES_VISIBLE_SCALING} unless that is what you want.",
                VehiclesInvisibleWarning, stacklevel=4,
            )
    weights = obs.get("weights")
    if weights is not None and (not isinstance(weights, list | tuple) or len(weights) != 3 or not all(
            isinstance(w, int | float) and not isinstance(w, bool) and math.isfinite(w) for w in weights)):
        raise ConfigError(
            f"config['observation']['weights']={weights!r} is not valid: it must be 3 numbers (R, G, B); "
            "pass e.g. [0.5, 0.5, 0.0]."
        )
    kind = config["action"].get("type")
    if kind not in action_types:
        others = "" if set(action_types) == set(ACTION_TYPES) else \
            f" ({', '.join(t for t in ACTION_TYPES if t not in action_types)} does not work here)"
        raise ConfigError(
            f"config['action']['type']={kind!r} is not supported by scenario {scenario_name!r}; use one "
            f"of {', '.join(action_types)}{others}."
        )


def _space_of(kind: Any) -> Any:
    """``kind.space()``; for stock ``GrayscaleObservation``/``ContinuousAction`` the same Box
    from :func:`~drivefx_core.scenarios.reset_cache.fresh_box` (their ``space`` calls)."""
    space = type(kind).space
    if space is GrayscaleObservation.space:
        return fresh_box(0, 255, tuple(kind.shape), np.uint8)
    if space is ContinuousAction.space:
        return fresh_box(-1.0, 1.0, (kind.size,), np.float32)
    return kind.space()


class DrivefxEnvMixin:
    """Behaviour shared by every drivefx scenario env (put it first in the bases)."""

    SCENARIO: ClassVar[str]
    #: "paper": the scalar reward is the paper's; "stock": the base env's.
    REWARD: ClassVar[str] = "stock"
    #: base-env config keys this scenario replaces, with the fix to suggest.
    REPLACED_KEYS: ClassVar[Mapping[str, str]] = {}
    #: action types the scenario's vehicles can be driven with
    ACTION_TYPES: ClassVar[tuple[str, ...]] = ACTION_TYPES

    def __init__(
        self,
        config: dict | None = None,
        render_mode: str | None = None,
        stack_size: int = 1,
        seed: int | None = None,
    ) -> None:
        ensure_headless_video_driver(render_mode)
        for key, fix in self.REPLACED_KEYS.items():
            if config and key in config:
                raise ConfigError(
                    f"Config key {key!r} has no effect in scenario {self.SCENARIO!r}: drivefx "
                    f"replaces it; {fix}."
                )
        base_keys = set(super().default_config())  # type: ignore[misc]
        full_config = _merge_config(self.SCENARIO, base_keys, stack_size, config)
        _check_values(self.SCENARIO, full_config, self.ACTION_TYPES)
        backend_of(full_config)  # a wrong backend name fails here, not at the first reset
        # instance copy: AbstractEnv.update_metadata writes into the class dict otherwise
        self.metadata = {
            "render_modes": ["human", "rgb_array"],
            "render_fps": 2 * full_config["policy_frequency"],
        }
        self.stack_size = int(stack_size)
        self._pending_seed = seed
        self._constructed = False
        self._episode_steps = 0
        self._max_steps = steps_for(full_config["duration"], full_config["policy_frequency"])
        self.n_opponents = 0
        super().__init__(config=full_config, render_mode=render_mode)  # type: ignore[call-arg]
        self._constructed = True

    # ----------------------------------------------------------------- spaces
    def define_spaces(self) -> None:
        if type(self)._base_define_spaces() is AbstractEnv.define_spaces:
            # AbstractEnv.define_spaces, with the spaces of the stock types from fresh_box
            # (equal new Boxes, unseeded, as the stock calls make them; reset_cache.py)
            self.observation_type = abstract_env.observation_factory(self, self.config["observation"])
            self.action_type = abstract_env.action_factory(self, self.config["action"])
            self.observation_space = _space_of(self.observation_type)
            self.action_space = _space_of(self.action_type)
        else:
            super().define_spaces()  # type: ignore[misc]
        if fast_render_enabled(self.config):  # a new viewer comes with every call
            install_fast_rendering(self)
        w, h = self.observation_type.observation_shape
        self.observation_space = fresh_box(0, 255, (int(self.observation_type.shape[0]), int(h), int(w)),
                                           np.uint8)

    @classmethod
    def _base_define_spaces(cls) -> Any:
        """The ``define_spaces`` function this class's stock base would run."""
        return getattr(super(), "define_spaces", None)

    @property
    def max_episode_steps(self) -> int:
        return self._max_steps

    # ------------------------------------------------------------ observation
    def _image(self, stack: np.ndarray) -> np.ndarray:
        # highway-env's buffer is (stack, W, H); return a fresh (stack, H, W) image array
        return np.ascontiguousarray(stack.transpose(0, 2, 1))

    def observe_frame(self) -> np.ndarray:
        """Render the current scene to one (H, W) grey frame, leaving the stack alone."""
        return np.ascontiguousarray(self.observation_type._render_to_grayscale().T)

    def pixel_of(self, position: Any) -> tuple[int, int]:
        """(row, col) of world ``position`` [m] in the last rendered observation frame."""
        col, row = self.observation_type.viewer.sim_surface.pos2pix(position[0], position[1])
        return int(row), int(col)

    def _paint_vehicles(self) -> None:
        if self.road is None:
            return
        for vehicle in self.road.vehicles:
            vehicle.color = EGO_COLOR if vehicle in self.controlled_vehicles else OPPONENT_COLOR

    # ---------------------------------------------------------------- running
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = self._pending_seed
        if self._constructed:  # the first reset by the caller uses the seed up (or overrides it)
            self._pending_seed = None
        self._episode_steps = 0
        self._terms_memo = []
        try:
            obs, info = super().reset(seed=seed, options=options)  # type: ignore[misc]
        finally:
            self._terms_memo = None
        self._max_steps = steps_for(self.config["duration"], self.config["policy_frequency"])
        buffer = self.observation_type.obs
        buffer[:-1] = buffer[-1]  # start with a full stack of the first frame, not black frames
        if not buffer[-1].any():
            raise DrivefxError(
                f"Scenario {self.SCENARIO!r} rendered an all-black first observation: highway-env "
                f"drew nothing (SDL_VIDEODRIVER={self._sdl_driver()!r}; 'dummy' disables drawing); "
                f"unset SDL_VIDEODRIVER or set it to 'offscreen' before making the env."
            )
        info["termination_reason"] = None
        return self._image(buffer), info

    @staticmethod
    def _sdl_driver() -> str | None:
        return os.environ.get("SDL_VIDEODRIVER")

    def _reset(self) -> None:
        super()._reset()  # type: ignore[misc]
        if fast_lanes_enabled(self.config):  # same answers as stock: installing after the
            install_fast_lanes(self.road)  # vehicles are placed changes nothing
        if backend_of(self.config) == "native":  # exact: same states as stock (native_sim.py)
            install_native(self.road)
        self.n_opponents = len([v for v in self.road.vehicles if v not in self.controlled_vehicles])
        self._paint_vehicles()
        if self._terms_memo:  # a new scene: no terms of the old one
            self._terms_memo.clear()

    def _simulate(self, action=None) -> None:
        if self._terms_memo:  # terms of the state before the simulation are stale
            self._terms_memo.clear()
        super()._simulate(action)  # type: ignore[misc]
        self._paint_vehicles()  # vehicles spawned since the last step (intersection)

    def step(self, action):
        self._episode_steps += 1
        self._terms_memo = []  # set after the simulation: see _simulate
        try:
            obs, reward, terminated, truncated, info = super().step(action)  # type: ignore[misc]
        finally:
            self._terms_memo = None
        terminated, truncated = bool(terminated), bool(truncated)
        reason = None
        if terminated:
            if self.vehicle.crashed:
                reason = "crash"
            elif self._off_road_ends():
                reason = "off_road"
            else:
                reason = "arrived"
        elif truncated:
            reason = "time_limit"
        info["termination_reason"] = reason
        info["episode_step"] = self._episode_steps
        return self._image(obs), float(reward), terminated, truncated, info

    def _off_road_ends(self) -> bool:
        return bool(self.config.get("terminate_off_road", True) and not self._ego_on_road())

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or self._off_road_ends() or self._has_arrived())

    def _is_truncated(self) -> bool:
        return self._episode_steps >= self._max_steps

    def _has_arrived(self) -> bool:
        return False

    # ----------------------------------------------------------------- reward
    def _steering(self, action: Any) -> float:
        """|steering| in [0, 1] of ``action`` (0 when the action does not steer)."""
        at = self.action_type
        if type(at) is ContinuousAction and at.lateral and action is not None:
            values = np.asarray(action, dtype=float).ravel()
            if values.size:
                # np.clip of a float64 scalar: the same comparisons (NaN and -0.0 kept)
                v = float(values[-1])
                return abs(v if -1.0 <= v <= 1.0 or v != v else (-1.0 if v < -1.0 else 1.0))
        return 0.0

    def _paper_weights(self) -> Mapping[str, float]:
        return PAPER_REWARD

    #: the last ``(action, terms)`` of :meth:`_paper_terms` within one step or reset
    #: (None outside them): reward, ``info`` and stock's reward read the same terms
    _terms_memo: list | None = None

    def _paper_terms(self, action: Any) -> dict[str, float]:
        """The paper's reward terms, unweighted (same keys in every scenario).

        Within one :meth:`step` or :meth:`reset` (nothing moves between the reward
        and ``info``) the terms of the same action object are computed once.
        """
        memo = self._terms_memo
        if memo is not None:
            if memo and memo[0] is action:
                return dict(memo[1])
            terms = self._compute_paper_terms(action)
            memo[:] = [action, terms]
            return dict(terms)
        return self._compute_paper_terms(action)

    def _ego_lane_coordinates(self) -> tuple[Any, Any, Any]:
        """``(longitudinal, lateral, on_road)`` of the ego on its lane, as stock computes them.

        ``lane.local_coordinates(position)`` and ``vehicle.on_road`` (``lane.on_lane``); on
        a native road with the lane's native geometry, native_lanes' same float operations
        (Python floats where stock returns them, numpy floats where stock's circular
        lane does), else stock's calls.
        """
        vehicle = self.vehicle
        lane = vehicle.lane
        native = getattr(self.road, "_native", None)
        g = None if native is None else native.geometry.get(id(lane))
        if g is None or g.lane is not lane:
            s, lateral = lane.local_coordinates(vehicle.position)
            return s, lateral, vehicle.on_road
        p = vehicle.position
        s, lateral = local_coordinates(g, float(p[0]), float(p[1]))
        if g.kind != STRAIGHT:  # stock CircularLane.local_coordinates returns numpy floats
            s, lateral = np.float64(s), np.float64(lateral)
        return s, lateral, on_lane(g, s, lateral)

    def _ego_on_road(self) -> bool:
        """``vehicle.on_road``, from this step's reward terms when they are computed already."""
        memo = self._terms_memo
        if memo:
            return bool(memo[1]["on_road"])
        return bool(self._ego_lane_coordinates()[2])

    def _compute_paper_terms(self, action: Any) -> dict[str, float]:
        vehicle = self.vehicle
        _, lateral, on_road = self._ego_lane_coordinates()
        cost = self._paper_weights()["lane_centering_cost"]
        return {
            "lane_centering": float(1.0 / (1.0 + cost * lateral**2)),
            "steering": self._steering(action),
            "collision": float(vehicle.crashed),
            "on_road": float(on_road),
        }

    def _paper_reward(self, action: Any) -> float:
        w = self._paper_weights()
        terms = self._paper_terms(action)
        if terms["collision"]:
            return float(w["collision_reward"])
        if not terms["on_road"]:
            return float(w["off_road_reward"])
        return float(
            w["lane_centering_reward"] * terms["lane_centering"]
            + w["action_reward"] * terms["steering"]
        )

    def _stock_reward(self, action: Any) -> float:
        return float(super()._reward(action))  # type: ignore[misc]

    def _reward(self, action: Any) -> float:
        if self.REWARD == "paper":
            return self._paper_reward(action)
        return self._stock_reward(action)

    def _info(self, obs: Any, action: Any = None) -> dict:
        info = super()._info(obs, action)  # type: ignore[misc]
        info["crashed"] = bool(self.vehicle.crashed)
        info["on_road"] = self._ego_on_road()
        info["reward_terms"] = self._paper_terms(action)
        info["paper_reward"] = self._paper_reward(action)
        info["stock_reward"] = self._stock_reward(action)
        info["n_opponents"] = self.n_opponents
        info["scenario"] = self.SCENARIO
        info["policy_frequency"] = self.config["policy_frequency"]
        return info

    def _is_discrete_meta(self) -> bool:
        return isinstance(self.action_type, DiscreteMetaAction)


class PaperEnv(DrivefxEnvMixin, ConnectedLaneRacetrackEnv):
    """racetrack-v1 as the paper sets it up (steering only, 1-5 opponents, paper reward)."""

    SCENARIO = "paper"
    REWARD = "paper"
    REPLACED_KEYS = {"other_vehicles": "set config={'opponents_range': [low, high]} instead"}
    # the racetrack ego is a plain Vehicle: DiscreteMetaAction needs lane-following controllers
    ACTION_TYPES = ("ContinuousAction", "DiscreteAction")

    def _paper_weights(self) -> Mapping[str, float]:
        return {key: float(self.config[key]) for key in PAPER_REWARD}

    #: module globals racetrack's ``_make_road`` builds the network with (reset_cache.road_key)
    _ROAD_GLOBALS = ("RoadNetwork", "StraightLane", "CircularLane", "LineType", "np")
    #: this env's racetrack network, reused by the next reset when unchanged (reset_cache.py)
    _track: TrackCache | None = None

    def _make_road(self) -> None:
        """racetrack's road; its network (fixed lanes, no random draw) reused across resets.

        The network is built by stock code at the first reset and whenever
        :class:`~drivefx_core.scenarios.reset_cache.TrackCache` refuses the kept one
        (another builder, patched lane classes, other ``fast_lanes``/``backend``
        settings, or contents edited since). The ``Road`` is new at every reset, made
        with stock's arguments, so its RNG, vehicles and settings are this reset's.
        """
        fast = fast_lanes_enabled(self.config)
        native = fast and backend_of(self.config) == "native" and not self.config["show_trajectories"]
        builder = super()._make_road
        key = road_key(getattr(builder, "__func__", builder), racetrack_env, self._ROAD_GLOBALS,
                       fast, native)
        if self._track is None:
            self._track = TrackCache()
        found = self._track.get(key)
        if found is not None:
            network, self.lane = found
            # racetrack_env's own Road call, with this reset's RNG and settings
            self.road = racetrack_env.Road(
                network=network,
                np_random=self.np_random,
                record_history=self.config["show_trajectories"],
                neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
            )
        else:
            builder()
            if fast:  # before the vehicles: each new vehicle's lane look-up is then the
                install_fast_lanes(self.road)  # indexed one (same answers)
            if native:  # and the native one (native_sim: the same answers again)
                install_native_network(self.road.network)
            self._track.put(key, self.road.network, self.lane)
        if fast:
            install_fast_lanes(self.road)  # the new Road's class (the network is indexed already)

    def _rewards(self, action: Any) -> dict[str, float]:
        """racetrack's terms, with |steering| of the clipped action."""
        terms = self._paper_terms(action)
        return {
            "lane_centering_reward": terms["lane_centering"],
            "action_reward": terms["steering"],
            "collision_reward": terms["collision"],
            "on_road_reward": terms["on_road"],
        }

    def _info(self, obs: Any, action: Any = None) -> dict:
        info = super()._info(obs, action)
        info["racetrack_reward"] = info["stock_reward"]
        return info

    def _make_vehicles(self) -> None:
        """racetrack's scene with a uniform number of opponents in ``opponents_range``.

        Stock racetrack places 1 front vehicle plus ``integers(other_vehicles)``
        more and silently drops any within 20 m of another, so the count is not
        uniform. Here the count is drawn first (uniform, env RNG) and positions
        are re-drawn until every opponent fits. Opponents start at a uniform speed in
        ``opponent_speed_range`` (default [6, 9] m/s, which IDM keeps as target, capped by
        the track's 10 m/s limit); the ego at ``ego_speed`` (default: the lane's 10 m/s).
        Both keys are unset in the scenario: drivefx's robustness perturbations set them.
        """
        rng = self.np_random
        low, high = (int(v) for v in self.config["opponents_range"])
        if not 0 <= low <= high:
            raise ConfigError(
                f"opponents_range={self.config['opponents_range']!r} is not valid: it must be "
                f"[low, high] with 0 <= low <= high; pass e.g. [1, 5]."
            )
        target = int(rng.integers(low, high + 1))
        v_low, v_high = (float(v) for v in self.config.get("opponent_speed_range", (6.0, 9.0)))
        if not 0 <= v_low <= v_high:
            raise ConfigError(
                f"opponent_speed_range={self.config['opponent_speed_range']!r} is not valid: it must "
                f"be [low, high] m/s with 0 <= low <= high; pass e.g. [6, 9]."
            )

        self.controlled_vehicles = []
        lane_index = ("a", "b", int(rng.integers(2)))
        ego = self.action_type.vehicle_class.make_on_lane(
            self.road, lane_index, speed=self.config.get("ego_speed"), longitudinal=rng.uniform(20, 50)
        )
        self.controlled_vehicles.append(ego)
        self.road.vehicles.append(ego)
        if target == 0:
            return

        front = IDMVehicle.make_on_lane(
            self.road,
            ("b", "c", lane_index[-1]),
            longitudinal=rng.uniform(
                low=0.0, high=self.road.network.get_lane(("b", "c", 0)).length
            ),
            speed=v_low + rng.uniform(high=v_high - v_low),
        )
        self.road.vehicles.append(front)
        placed, attempts = 1, 0
        while placed < target and attempts < 200:
            attempts += 1
            rand_lane_index = self.road.network.random_lane_index(rng)
            vehicle = IDMVehicle.make_on_lane(
                self.road,
                rand_lane_index,
                longitudinal=rng.uniform(
                    low=0.0, high=self.road.network.get_lane(rand_lane_index).length
                ),
                speed=v_low + rng.uniform(high=v_high - v_low),
            )
            if all(np.linalg.norm(vehicle.position - v.position) >= 20 for v in self.road.vehicles):
                self.road.vehicles.append(vehicle)
                placed += 1


class HighwayScenarioEnv(DrivefxEnvMixin, HighwayEnvFast):
    SCENARIO = "highway"


class MergeScenarioEnv(DrivefxEnvMixin, MergeEnv):
    SCENARIO = "merge"

    def _rewards(self, action: Any) -> dict[str, float]:
        # stock merge counts ``action in [0, 2]`` as a lane change: meaningless for
        # a continuous action (and an error for a 2-vector), so it is 0 here.
        scaled_speed = utils.lmap(self.vehicle.speed, self.config["reward_speed_range"], [0, 1])
        return {
            "collision_reward": float(self.vehicle.crashed),
            "right_lane_reward": self.vehicle.lane_index[2] / 1,
            "high_speed_reward": float(scaled_speed),
            "lane_change_reward": float(self._is_discrete_meta() and action in [0, 2]),
            "merging_speed_reward": float(
                sum(
                    (vehicle.target_speed - vehicle.speed) / vehicle.target_speed
                    for vehicle in self.road.vehicles
                    if vehicle.lane_index == ("b", "c", 2)
                    and isinstance(vehicle, ControlledVehicle)
                )
            ),
        }

    def _stock_reward(self, action: Any) -> float:
        # Stock merge cannot leave the road (its ego changes lanes by DiscreteMetaAction), so
        # its reward has no on-road factor; with continuous steering drivefx multiplies by
        # on_road as highway, roundabout, intersection and racetrack do.
        return float(super()._stock_reward(action) * float(self.vehicle.on_road))

    def _has_arrived(self) -> bool:
        return bool(self.vehicle.position[0] > 370)


class RoundaboutScenarioEnv(DrivefxEnvMixin, RoundaboutEnv):
    SCENARIO = "roundabout"

    def _rewards(self, action: Any) -> dict[str, float]:
        # Stock roundabout, made to work with a continuous action:
        # * its speed term is speed_index / 2 over target speeds [0, 8, 16]; a plain Vehicle has
        #   no speed_index and falls back to MDPVehicle's default [20, 30] m/s grid, giving 0 at
        #   every roundabout speed. The continuous analogue is speed / 16 clipped to [0, 1].
        # * its lane-change term tests ``action in [0, 2]`` (an error for a 2-vector): 0 here.
        if self._is_discrete_meta():
            high_speed = MDPVehicle.get_speed_index(self.vehicle) / (
                MDPVehicle.DEFAULT_TARGET_SPEEDS.size - 1
            )
        else:
            top = (self.config["action"].get("speed_range") or [0.0, 16.0])[1]
            high_speed = float(np.clip(self.vehicle.speed / top, 0.0, 1.0))
        return {
            "collision_reward": float(self.vehicle.crashed),
            "high_speed_reward": float(high_speed),
            "lane_change_reward": float(self._is_discrete_meta() and action in [0, 2]),
            "on_road_reward": float(self.vehicle.on_road),
        }


class IntersectionIDMVehicle(IDMVehicle):
    """The intersection's traffic.

    intersection-v0 tunes its traffic by assigning class constants
    (``DISTANCE_WANTED``, ``COMFORT_ACC_*``) on ``other_vehicles_type``; on
    highway-env's own ``IDMVehicle`` that changes every other scenario in the
    process. This subclass takes those assignments instead.
    """


class IntersectionScenarioEnv(DrivefxEnvMixin, IntersectionEnv):
    SCENARIO = "intersection"

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config["other_vehicles_type"] = f"{__name__}.IntersectionIDMVehicle"
        return config

    def _has_arrived(self) -> bool:
        return bool(self.has_arrived(self.vehicle))
