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


def _all_stock(name: str, config: dict):
    """``make(backend)``: "highway" is stock highway-env throughout (no fast drawing or look-ups)."""
    def make(backend):
        fast = backend == "native"
        return make_env(name, config={**config, "backend": backend, "fast_render": fast,
                                      "fast_lanes": fast})
    return make


@pytest.mark.parametrize("config, seed", [(PROTOCOL, 2024), ({}, 8080)])
def test_everything_fast_equals_all_stock_code(config, seed):
    """Native simulation, cached road stripes and vehicle sprites, memoised reward terms
    against stock highway-env's own simulation and drawing, whole episodes with resets."""
    result = compare_backends(_all_stock("paper", config), steps=120, seed=seed,
                              actions_seed=seed, scale=0.5)
    assert result.identical, (result.difference, result.where)
    assert result.episodes >= 2


def _traffic_frames(monkeypatch, wrong=None, steps=150, scaling=2.0):
    """Vehicle layers drawn by fast_render.display_traffic and by stock, per step."""
    import pygame
    from highway_env.road.graphics import RoadGraphics

    from drivefx_core.scenarios import fast_render

    if wrong is not None:
        monkeypatch.setattr(fast_render, *wrong)
    env = make_env("paper", config={"observation": {"observation_shape": [64, 64],
                                                    "scaling": scaling}})
    env.reset(seed=77)
    rng = np.random.default_rng(77)
    surf = env.unwrapped.observation_type.viewer.sim_surface
    differing = 0
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-0.6, 0.6, (1,)).astype(np.float32))
        if term or trunc:
            env.reset()
        frames = []
        for draw in (lambda: RoadGraphics.display_traffic(env.unwrapped.road, surf, 15, True),
                     lambda: fast_render.display_traffic(env.unwrapped.road, surf, 15, True)):
            surf.fill((0, 0, 0))
            draw()
            frames.append(pygame.surfarray.array3d(surf))
        differing += not np.array_equal(*frames)
    return differing


@pytest.mark.parametrize("scaling", [2.0, 5.5])
def test_vehicle_sprites_are_stock_pixels(monkeypatch, scaling):
    assert _traffic_frames(monkeypatch, scaling=scaling) == 0


def test_a_wrong_sprite_key_is_detected(monkeypatch):
    """A rotation memo keyed on the angle rounded to 1 degree draws other pixels."""
    from drivefx_core.scenarios import fast_render

    rotation = fast_render._rotation
    fast_render._SPRITES.clear()
    wrong = ("_rotation", lambda image, key, angle: rotation(image, key, float(round(angle))))
    assert _traffic_frames(monkeypatch, wrong=wrong, steps=60) > 0
    fast_render._SPRITES.clear()


def test_reward_terms_memo_equals_fresh_terms():
    env = make_env("paper", config={**PROTOCOL, "backend": "native"})
    env.reset(seed=5)
    u = env.unwrapped
    rng = np.random.default_rng(5)
    for _ in range(30):
        action = rng.uniform(-1, 1, (1,)).astype(np.float32)
        _, reward, term, trunc, info = env.step(action)
        assert u._terms_memo is None  # only within a step
        assert info["reward_terms"] == u._compute_paper_terms(action)
        assert reward == info["paper_reward"] == u._paper_reward(action)
        assert info["stock_reward"] == u._stock_reward(action)
        if term or trunc:
            env.reset()


def test_dummy_vec_env_steps_as_subproc():
    """train.vec_env='dummy': both envs in this process, the same episodes as SubprocVecEnv."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    with pytest.raises(ConfigError, match="vec_env"):
        make_vec_env("paper", n_envs=2, vec_env="threads")
    dummy = make_vec_env("paper", n_envs=2, seed=21, vec_env="dummy", config=PROTOCOL)
    subproc = make_vec_env("paper", n_envs=2, seed=21, start_method="fork", config=PROTOCOL)
    try:
        assert isinstance(dummy, DummyVecEnv) and dummy.num_envs == 2
        assert np.array_equal(dummy.reset(), subproc.reset())
        rng = np.random.default_rng(21)
        dones = 0
        for _ in range(40):
            actions = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
            obs_d, rew_d, done_d, info_d = dummy.step(actions)
            obs_s, rew_s, done_s, info_s = subproc.step(actions)
            assert np.array_equal(obs_d, obs_s)
            assert rew_d.dtype == rew_s.dtype == np.float64  # PPO bootstraps on these
            assert np.array_equal(rew_d, rew_s) and np.array_equal(done_d, done_s)
            for a, b in zip(info_d, info_s, strict=True):
                assert a["reward_terms"] == b["reward_terms"]
                assert a["termination_reason"] == b["termination_reason"]
                assert np.array_equal(a.get("terminal_observation", 0), b.get("terminal_observation", 0))
            dones += int(done_d.sum())
        assert dones >= 2
    finally:
        dummy.close()
        subproc.close()


def test_train_vec_env_is_a_cosmetic_config_key():
    from drivefx_core.config import Config, fingerprint_settings

    assert Config.from_dict({}).train.vec_env == "subproc"
    dummy = Config.from_dict({"train": {"n_envs": 2, "vec_env": "dummy"}})
    assert dummy.train.vec_env == "dummy"
    subproc = Config.from_dict({"train": {"n_envs": 2}})
    assert fingerprint_settings(dummy) == fingerprint_settings(subproc)  # same episodes
    with pytest.raises(ConfigError, match="train.vec_env"):
        Config.from_dict({"train": {"vec_env": "threads"}})


def test_lane_change_decisions_are_compared(monkeypatch):
    """The comparisons see MOBIL: native opponents that never change lanes are detected."""
    monkeypatch.setattr(NativeRoadMixin, "_change_lane_policy", lambda self, v: None)
    config = {**PROTOCOL, "duration": 60}
    result = compare_backends(_maker("paper", config), steps=400, seed=4242, actions_seed=1,
                              scale=0.3, keep_lane=True)
    assert not result.identical
