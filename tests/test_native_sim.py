"""The native simulation backend (drivefx_core.scenarios.native_sim) against stock highway-env.

Whole episodes, step by step, on seeds nobody tuned: observation bytes, rewards,
terminations, ``info`` and every vehicle's state must be equal, through resets
and in SubprocVecEnv workers; and the comparison must notice a wrong constant.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivefx_core.errors import ConfigError
from drivefx_core.scenarios import make_env, make_vec_env, native_lanes, native_sim
from drivefx_core.scenarios.fidelity import compare_backends, reset_info, vehicle_states
from drivefx_core.scenarios.native_sim import NativeRoadMixin

PROTOCOL = {"observation": {"observation_shape": [64, 64], "scaling": 2.0}, "duration": 30}


def _maker(name: str, config: dict):
    return lambda backend: make_env(name, config={**config, "backend": backend})


@pytest.mark.parametrize("seed", [7, 90210])
def test_random_steering_episodes_are_identical(seed):
    """Random steering: short races, so many resets (the protocol's 64x64 frames)."""
    result = compare_backends(_maker("paper", PROTOCOL), steps=250, seed=seed, actions_seed=seed)
    assert result.identical, (result.difference, result.where)
    assert result.episodes >= 5


def test_lane_keeping_races_are_identical_with_traffic():
    """Long races: opponents follow, change lanes and crash while the ego keeps its lane."""
    config = {**PROTOCOL, "duration": 60}
    result = compare_backends(_maker("paper", config), steps=400, seed=4242, actions_seed=1,
                              scale=0.3, keep_lane=True)
    assert result.identical, (result.difference, result.where)
    assert result.episodes >= 2


def test_default_150px_observation_is_identical():
    result = compare_backends(_maker("paper", {}), steps=60, seed=31337, actions_seed=2, scale=0.2)
    assert result.identical, (result.difference, result.where)


def test_highway_scenario_is_identical():
    """highway's road (straight lanes, IDM traffic, no connected-lane search) is native too."""
    env = make_env("highway", config={"backend": "native"})
    env.reset(seed=0)
    assert isinstance(env.unwrapped.road, NativeRoadMixin)
    result = compare_backends(_maker("highway", PROTOCOL), steps=40, seed=555, actions_seed=3,
                              scale=0.1)
    assert result.identical, (result.difference, result.where)


@pytest.mark.parametrize(
    "module, name, wrong",
    [
        # pi one ulp too large in wrap_to_pi: headings and lanes drift in the last bit
        (native_lanes, "_PI", float(np.nextafter(np.pi, 4.0))),
        # math.atan2 instead of numpy's arctan2: differs in the last bit for ~8% of inputs
        (native_lanes, "_atan2", __import__("math").atan2),
        # the bicycle model's tan through libm instead of numpy
        (native_sim, "_tan", __import__("math").tan),
    ],
)
def test_a_wrong_constant_is_detected(monkeypatch, module, name, wrong):
    monkeypatch.setattr(module, name, wrong)
    result = compare_backends(_maker("paper", PROTOCOL), steps=200, seed=7, actions_seed=7)
    assert not result.identical
    assert result.difference in ("vehicles", "observation", "info", "reward/terminated/truncated")


def test_vehicle_states_see_one_ulp():
    env = make_env("paper", config={**PROTOCOL, "backend": "native"})
    env.reset(seed=3)
    before = vehicle_states(env)
    vehicle = env.unwrapped.road.vehicles[-1]
    vehicle.heading = np.nextafter(vehicle.heading, 10.0)
    assert vehicle_states(env) != before


def test_subproc_vec_env_is_identical():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    native = make_vec_env("paper", n_envs=2, seed=12, start_method="fork",
                          config={**PROTOCOL, "backend": "native"})
    stock = make_vec_env("paper", n_envs=2, seed=12, start_method="fork",
                         config={**PROTOCOL, "backend": "highway"})
    try:
        assert isinstance(native, SubprocVecEnv)
        assert [c["backend"] for c in native.get_attr("config")] == ["native", "native"]
        assert [type(r).__name__ for r in native.get_attr("road")] == ["NativeIndexedRoad"] * 2
        assert np.array_equal(native.reset(), stock.reset())
        rng = np.random.default_rng(8)
        dones = 0
        for _ in range(40):  # SB3 resets finished envs in both the same way
            actions = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
            obs_n, rew_n, done_n, info_n = native.step(actions)
            obs_s, rew_s, done_s, info_s = stock.step(actions)
            assert np.array_equal(obs_n, obs_s)
            assert np.array_equal(rew_n, rew_s) and np.array_equal(done_n, done_s)
            for a, b, done in zip(info_n, info_s, done_n, strict=True):
                if not done:
                    assert a["reward_terms"] == b["reward_terms"]
                    assert a["termination_reason"] == b["termination_reason"]
            dones += int(done_n.sum())
        assert dones >= 2
    finally:
        native.close()
        stock.close()


def test_reset_info_drops_only_the_unseeded_sample():
    env = make_env("paper", config={**PROTOCOL, "backend": "native"})
    _, info = env.reset(seed=0)
    kept = reset_info(info)
    assert "action" not in kept and "steering" not in kept["reward_terms"]
    assert kept["reward_terms"]["lane_centering"] == info["reward_terms"]["lane_centering"]
    assert kept["n_opponents"] == info["n_opponents"]


def test_backend_is_a_validated_config_key():
    with pytest.raises(ConfigError, match="backend"):
        make_env("paper", config={"backend": "fast"})
    env = make_env("paper", config={"backend": "highway"})
    env.reset(seed=0)
    assert not isinstance(env.unwrapped.road, NativeRoadMixin)


@pytest.mark.parametrize("name", ["merge", "roundabout", "intersection"])
def test_roads_without_exact_native_code_stay_stock(name):
    """Sine lanes (merge, roundabout) and the intersection's RegulatedRoad: stock code."""
    env = make_env(name, config={"backend": "native"})
    env.reset(seed=0)
    assert not isinstance(env.unwrapped.road, NativeRoadMixin)
    env.step(env.action_space.sample())
