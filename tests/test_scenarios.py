"""Scenarios: real highway-env rendering, rewards, seeding, vec envs and the CLI (no mocks)."""

from __future__ import annotations

import ast
import json
import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from click.testing import CliRunner
from gymnasium.utils.env_checker import check_env as gym_check_env

import drivefx_core.scenarios as scenarios
from drivefx_core.cli.scenarios import scenarios_command
from drivefx_core.errors import ConfigError, DrivefxError, UnknownScenarioError
from drivefx_core.scenarios import (
    TERMINATION_REASONS,
    get_scenario,
    list_scenarios,
    make_env,
    make_vec_env,
)

REPO = Path(__file__).resolve().parents[1]
NAMES = [s.name for s in list_scenarios()]


def _run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **env}
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=full_env,
        cwd=REPO,
        timeout=120,
    )


def _zero_action(env) -> np.ndarray:
    return np.zeros(env.action_space.shape, dtype=np.float32)


def _centre_ego(env, lateral: float = 0.0, others: int = 0):
    """Put the paper ego on the first straight (s = 25 m), keep ``others`` opponents."""
    u = env.unwrapped
    ego = u.vehicle
    lane = u.road.network.get_lane(("a", "b", 0))
    ego.position = lane.position(25.0, lateral)
    ego.heading = lane.heading_at(25.0)
    ego.on_state_update()
    u.road.vehicles = [ego] + [v for v in u.road.vehicles if v is not ego][:others]
    return u, ego, lane


# --------------------------------------------------------------------------- registry


def test_import_registers_ids_without_simulator():
    code = (
        "import sys, gymnasium, drivefx_core.scenarios as s\n"
        "print(all(x.env_id in gymnasium.registry for x in s.list_scenarios()))\n"
        "print(sorted(m for m in ('highway_env', 'pygame') if m in sys.modules))\n"
    )
    proc = _run_python(code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True", "[]"], proc.stdout
    # the light modules import no simulator and no torch at module level
    heavy = {"torch", "stable_baselines3", "highway_env", "pygame"}
    for name in ("__init__.py", "registry.py", "rendering.py", "vec.py"):
        tree = ast.parse((REPO / "drivefx_core" / "scenarios" / name).read_text())
        for node in tree.body:
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            assert not {m.split(".")[0] for m in mods} & heavy, (name, mods)


def test_scenario_table_and_entry_points():
    assert NAMES[0] == "paper" and {"highway", "merge", "roundabout", "intersection"} <= set(NAMES)
    for s in list_scenarios():
        spec = gym.spec(s.env_id)
        assert isinstance(spec.entry_point, str) and spec.entry_point == s.entry_point
        assert s.max_episode_steps == round(s.duration_s * s.policy_frequency)
        assert s.steps_to_seconds(s.max_episode_steps) == pytest.approx(s.duration_s)
        assert get_scenario(s.env_id) is s
        assert pickle.loads(pickle.dumps(s)) == s and json.dumps(s.to_dict())
        with pytest.raises(TypeError, match="read-only"):
            s.config["duration"] = 1
    assert get_scenario("paper").max_episode_steps == 1500


def test_unknown_scenario_and_bad_options():
    with pytest.raises(UnknownScenarioError, match="Did you mean: paper") as exc:
        get_scenario("papr")
    assert isinstance(exc.value, KeyError) and "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="Did you mean: stack_size"):
        make_env("paper", stak_size=2)
    with pytest.raises(ConfigError, match="Did you mean: duration"):
        make_env("paper", config={"duratoin": 10})
    with pytest.raises(ConfigError, match="stack_size"):
        make_env("paper", stack_size=0)


# --------------------------------------------------------------------------- env checkers


@pytest.mark.parametrize("name", NAMES)
def test_env_checkers(name):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env_id = get_scenario(name).env_id
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped)  # includes the rgb_array render check
        sb3_check_env(env.unwrapped, warn=True)
    assert not caught, [str(w.message) for w in caught]
    assert env.observation_space == gym.spaces.Box(0, 255, (1, 150, 150), np.uint8)
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.any()
    env.close()


# --------------------------------------------------------------------------- rendering


def test_observation_is_a_fresh_non_blank_image():
    env = make_env("paper", seed=0)
    obs, _ = env.reset()
    assert obs.shape == (1, 150, 150) and obs.dtype == np.uint8 and obs.flags.c_contiguous
    assert obs.any() and len(np.unique(obs)) >= 4  # road, markings, ego, opponents
    obs2, *_ = env.step(_zero_action(env))
    assert obs2 is not obs and not np.shares_memory(obs, obs2)
    assert not np.shares_memory(obs2, env.unwrapped.observation_type.obs)
    kept = obs2.copy()
    env.step(_zero_action(env))
    assert np.array_equal(obs2, kept)  # stepping does not overwrite what the caller holds


def test_stack_size_fills_the_stack_with_real_frames():
    env = make_env("paper", seed=0, stack_size=3)
    assert env.observation_space.shape == (3, 150, 150)
    obs, _ = env.reset()
    assert all(frame.any() for frame in obs) and np.array_equal(obs[0], obs[2])
    obs, *_ = env.step(_zero_action(env))
    assert obs.shape == (3, 150, 150) and not np.array_equal(obs[1], obs[2])


def test_dummy_video_driver_is_overridden_in_a_fresh_process():
    code = (
        "import os\n"
        "from drivefx_core.scenarios import make_env\n"
        "obs, _ = make_env('paper', seed=0).reset()\n"
        "print(int(obs.max()), int((obs > 0).mean() * 100), os.environ['SDL_VIDEODRIVER'])\n"
    )
    proc = _run_python(code, SDL_VIDEODRIVER="dummy")
    assert proc.returncode == 0, proc.stderr
    peak, percent_lit, driver = proc.stdout.split()
    assert int(peak) == 255 and int(percent_lit) > 50 and driver == "offscreen"
    assert "SDL_VIDEODRIVER=dummy" in proc.stderr  # the override is logged


def test_all_black_observation_is_refused(monkeypatch):
    env = make_env("paper", seed=0)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # a viewer made now draws nothing
    with pytest.raises(DrivefxError, match="all-black.*SDL_VIDEODRIVER"):
        env.reset()


def _grey_levels(name: str) -> dict[str, int]:
    """Grey levels of ego, an opponent 12 m ahead, road and markings in a real frame."""
    env = make_env(name, seed=0)
    env.reset()
    u = env.unwrapped
    ego = u.vehicle
    opp = next(v for v in u.road.vehicles if v is not ego)
    s, _ = ego.lane.local_coordinates(ego.position)
    opp.position = ego.lane.position(s + 12.0, 0.0)
    opp.heading = ego.lane.heading_at(s + 12.0)
    u.road.vehicles, u.road.objects = [ego, opp], []
    frame = u.observe_frame()

    def body(vehicle) -> int:
        r, c = u.pixel_of(vehicle.position)
        return int(np.median(frame[r - 1 : r + 2, c - 1 : c + 2]))

    values, counts = np.unique(frame, return_counts=True)
    env.close()
    return {
        "ego": body(ego),
        "opponent": body(opp),
        "road": int(values[counts.argmax()]),
        "marking": int(frame.max()),
    }


@pytest.mark.parametrize("name", ["paper", "intersection"])
def test_grey_levels_keep_ego_opponents_road_and_markings_apart(name):
    g = _grey_levels(name)
    assert g == {"ego": 200, "opponent": 150, "road": 100, "marking": 255}, g
    levels = sorted(g.values())
    assert min(b - a for a, b in zip(levels, levels[1:], strict=False)) >= 30
    assert abs(g["ego"] - g["opponent"]) >= 30


# --------------------------------------------------------------------------- reward


def test_collision_step_gives_minus_one_and_ends():
    env = make_env("paper", seed=0)
    env.reset()
    u, ego, lane = _centre_ego(env, others=1)
    opp = u.road.vehicles[1]
    opp.position, opp.heading = lane.position(28.0, 0.0), lane.heading_at(28.0)
    _, reward, terminated, truncated, info = env.step(_zero_action(env))
    assert info["crashed"] and terminated and not truncated
    assert reward == -1.0 and info["termination_reason"] == "crash"
    # stock racetrack maps (-1 + 2 * centering) from [-1, 1] to [0, 1]: a crash scores
    # the lane-centering term (1.0 when centred), not -1; it is kept in info
    assert info["racetrack_reward"] == info["stock_reward"]
    assert info["racetrack_reward"] == pytest.approx(info["reward_terms"]["lane_centering"])
    assert info["racetrack_reward"] > 0


def test_centred_step_gives_two_and_full_steering_costs_point_three():
    env = make_env("paper", seed=0)
    env.reset()
    _centre_ego(env)
    _, reward, terminated, _, info = env.step(_zero_action(env))
    assert not terminated and info["termination_reason"] is None
    assert reward == pytest.approx(2.0, abs=1e-6)
    assert info["reward_terms"]["steering"] == 0.0
    env.reset()
    _centre_ego(env)
    _, reward, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    terms = info["reward_terms"]
    assert terms["steering"] == 1.0
    assert reward == pytest.approx(2.0 * terms["lane_centering"] - 0.3, abs=1e-9)
    assert info["paper_reward"] == reward


def test_off_road_ends_with_minus_one():
    env = make_env("paper", seed=0)
    env.reset()
    _centre_ego(env, lateral=15.0)  # 10 m outside the outer lane
    _, reward, terminated, _, info = env.step(_zero_action(env))
    assert terminated and not info["on_road"] and info["termination_reason"] == "off_road"
    assert reward == -1.0 and info["racetrack_reward"] == 0.0


def test_time_limit_truncates_at_the_exact_step():
    env = make_env("paper", seed=0, config={"duration": 1})
    env.reset()
    _centre_ego(env)
    for step in range(1, 6):
        _, _, terminated, truncated, info = env.step(_zero_action(env))
        assert not terminated and truncated == (step == 5)
    assert info["termination_reason"] == "time_limit" and info["episode_step"] == 5
    assert set(TERMINATION_REASONS) == {"crash", "off_road", "time_limit", "arrived"}


def test_stock_rewards_work_with_continuous_actions():
    env = make_env("roundabout", seed=0)
    env.reset()
    _, _, _, _, slow = env.step(np.array([-1.0, 0.0], dtype=np.float32))
    _, _, _, _, fast = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert 0 < slow["rewards"]["high_speed_reward"] < fast["rewards"]["high_speed_reward"]
    assert fast["rewards"]["lane_change_reward"] == 0.0
    env = make_env("merge", seed=0)
    env.reset()
    _, reward, _, _, info = env.step(np.array([0.0], dtype=np.float32))
    assert info["rewards"]["lane_change_reward"] == 0.0 and reward == info["stock_reward"]


# --------------------------------------------------------------------------- opponents, seeds


def test_opponent_count_is_uniform_from_one_to_five():
    env = make_env("paper", seed=0)
    counts = []
    for seed in range(100):
        _, info = env.reset(seed=seed)
        counts.append(info["n_opponents"])
        assert info["n_opponents"] == len(env.unwrapped.road.vehicles) - 1
    assert set(counts) == {1, 2, 3, 4, 5}
    # uniform (20 expected each); stock racetrack gives ~2 resets in 100 with 5 opponents
    assert min(counts.count(n) for n in range(1, 6)) >= 7, [counts.count(n) for n in range(1, 6)]
    _, info = make_env("paper", seed=0, config={"opponents_range": [3, 3]}).reset()
    assert info["n_opponents"] == 3
    with pytest.raises(ConfigError, match="opponents_range"):
        make_env("paper", config={"other_vehicles": 3})


def test_same_seed_same_episode():
    a, b, c = make_env("paper", seed=11), make_env("paper", seed=11), make_env("paper", seed=12)
    oa, ia = a.reset()
    ob, ib = b.reset()
    oc, _ = c.reset()
    assert np.array_equal(oa, ob) and ia["n_opponents"] == ib["n_opponents"]
    assert not np.array_equal(oa, oc)
    for steer in (0.3, -0.2, 0.1):
        sa, *_ = a.step(np.array([steer], dtype=np.float32))
        sb, *_ = b.step(np.array([steer], dtype=np.float32))
        assert np.array_equal(sa, sb)
    # an explicit seed wins over make_env's, and the next seedless reset continues the RNG
    assert np.array_equal(c.reset(seed=11)[0], oa)
    assert not np.array_equal(c.reset()[0], make_env("paper", seed=12).reset()[0])


def test_vec_envs_are_monitored_and_seeded_per_env():
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    single = make_vec_env("paper", n_envs=1, seed=5)
    assert isinstance(single, DummyVecEnv) and isinstance(single.envs[0], Monitor)
    first = single.reset()
    single.close()
    vec = make_vec_env("paper", n_envs=2, seed=5)
    try:
        assert isinstance(vec, SubprocVecEnv)
        obs = vec.reset()
        assert obs.shape == (2, 1, 150, 150) and obs.dtype == np.uint8
        assert np.array_equal(obs[0], first[0])  # env 0 has seed 5 in both
        expected, _ = make_env("paper", seed=6).reset()
        assert np.array_equal(obs[1], expected)  # env 1 has seed 6
        obs, rewards, dones, infos = vec.step(np.zeros((2, 1), dtype=np.float32))
        assert obs.shape == (2, 1, 150, 150) and rewards.shape == (2,)
        assert all("termination_reason" in info for info in infos)
    finally:
        vec.close()


# --------------------------------------------------------------------------- CLI


def test_cli_lists_scenarios_as_json_and_table():
    result = CliRunner().invoke(scenarios_command, ["--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert [d["name"] for d in data] == NAMES
    paper = data[0]
    assert paper["env_id"] == "drivefx/Paper-v0" and paper["base_env"] == "racetrack-v1"
    assert paper["policy_frequency"] == 5 and paper["max_episode_steps"] == 1500
    assert paper["config"]["observation"]["weights"] == list(scenarios.GREY_WEIGHTS)
    table = CliRunner().invoke(scenarios_command, [])
    assert table.exit_code == 0 and "drivefx/Intersection-v0" in table.output


_IDM_CONSTANTS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA")


def test_intersection_does_not_retune_other_scenarios_traffic():
    """highway-env's own IDMVehicle keeps its defaults after drivefx's intersection ran.

    The defaults come from a fresh interpreter that imports highway-env only: in a full
    run this process has built intersection envs long before this test, so a value read
    here first could already be the retuned one.
    """
    import subprocess
    import sys

    from highway_env.vehicle.behavior import IDMVehicle

    code = ("import json; from highway_env.vehicle.behavior import IDMVehicle as V; "
            f"print(json.dumps([getattr(V, k) for k in {list(_IDM_CONSTANTS)!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    defaults = dict(zip(_IDM_CONSTANTS, json.loads(proc.stdout.strip().splitlines()[-1]), strict=True))
    env = make_env("intersection", seed=0)
    env.reset()
    for _ in range(3):
        env.step(env.action_space.sample())
    env.close()
    assert {k: getattr(IDMVehicle, k) for k in _IDM_CONSTANTS} == defaults
