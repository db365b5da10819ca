"""Fast rendering (drivefx_core.scenarios.fast_render) against stock highway-env drawing.

Real envs, real pygame drawing, no mocks. Frames of fast and stock envs are
compared step by step on the same seeds and actions and must be bit-identical
(docs/scenarios.md, "Fast rendering": the measured difference is 0).
"""

from __future__ import annotations

import numpy as np
import pygame
import pytest

from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.scenarios import get_scenario, list_scenarios, make_env, make_vec_env

NAMES = [s.name for s in list_scenarios()]


def _pair(name: str, seed: int):
    stock = make_env(name, seed=seed, config={"fast_render": False})
    fast = make_env(name, seed=seed, config={"fast_render": True})
    return stock, fast


def _compare_episodes(name: str, seed: int, steps: int) -> dict:
    """Run stock and fast envs side by side; count frames and the pixels that differ."""
    from drivefx_core.scenarios import fast_render

    stock, fast = _pair(name, seed)
    assert type(fast.unwrapped.observation_type) is fast_render.FastGrayscaleObservation
    rng = np.random.default_rng(seed)
    differing, frames, episodes = 0, 0, 0

    def check(a, b):
        nonlocal differing, frames
        assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
        differing, frames = differing + int(np.count_nonzero(a != b)), frames + 1

    (oa, ia), (ob, ib) = stock.reset(), fast.reset()
    check(oa, ob)
    assert ia["n_opponents"] == ib["n_opponents"]
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, stock.action_space.shape).astype(np.float32)
        oa, ra, ta, tra, ia = stock.step(action)
        ob, rb, tb, trb, ib = fast.step(action)
        check(oa, ob)
        # rendering must not change dynamics
        assert (ra, ta, tra, ia["termination_reason"]) == (rb, tb, trb, ib["termination_reason"])
        assert ia["reward_terms"] == ib["reward_terms"]
        assert np.array_equal(stock.unwrapped.vehicle.position, fast.unwrapped.vehicle.position)
        if ta or tra:
            episodes += 1
            (oa, _), (ob, _) = stock.reset(), fast.reset()
            check(oa, ob)
    stock.close()
    fast.close()
    return {"differing_pixels": differing, "frames": frames, "episodes": episodes}


# --------------------------------------------------------------------------- option


def test_fast_render_is_a_recorded_scenario_option():
    from highway_env.envs.common.graphics import EnvViewer
    from highway_env.envs.common.observation import GrayscaleObservation

    from drivefx_core.scenarios import fast_render

    for s in list_scenarios():
        assert s.config["fast_render"] is True and s.to_dict()["config"]["fast_render"] is True
    env = make_env("paper", seed=0)
    assert env.unwrapped.config["fast_render"] is True
    env.reset()
    obs_type = env.unwrapped.observation_type  # a new one after every reset
    assert type(obs_type) is fast_render.FastGrayscaleObservation
    assert type(obs_type.viewer) is fast_render.FastEnvViewer
    stock = make_env("paper", seed=0, config={"fast_render": False})
    stock.reset()
    assert type(stock.unwrapped.observation_type) is GrayscaleObservation
    assert type(stock.unwrapped.observation_type.viewer) is EnvViewer
    with pytest.raises(ConfigError, match="fast_render"):
        make_env("paper", config={"fast_render": "yes"})
    # the static road is built once per geometry: resets (new, identical roads) reuse it
    first = fast_render.static_road_for(env.unwrapped.road)
    env.reset()
    assert fast_render.static_road_for(env.unwrapped.road) is first


# --------------------------------------------------------------------------- fidelity


@pytest.mark.parametrize(
    ("name", "seeds", "steps"),
    [("paper", (0, 1, 2), 150)] + [(n, (0,), 100) for n in NAMES if n != "paper"],
)
def test_frames_match_stock_step_by_step(name, seeds, steps):
    for seed in seeds:
        r = _compare_episodes(name, seed, steps)
        print(f"{name} seed {seed}: {r}")
        assert r["episodes"] >= 1 and r["frames"] > steps
        assert r["differing_pixels"] == 0, r  # bit-identical, every frame


def _world_surface(size: tuple[int, int], scaling: float):
    from highway_env.road.graphics import WorldSurface

    surface = WorldSurface(size, 0, pygame.Surface(size))
    surface.scaling = scaling
    surface.centering_position = [0.5, 0.5]
    return surface


@pytest.mark.parametrize("name", NAMES)
def test_road_painter_equals_stock_road_drawing(name):
    """Road only, at random and pixel-aligned origins, three scalings and two surface sizes."""
    from highway_env.road.graphics import RoadGraphics

    from drivefx_core.scenarios import fast_render

    env = make_env(name, seed=0)
    env.reset()
    road = env.unwrapped.road
    static = fast_render.static_road_for(road)
    boxes = static.bbox_lo[static.striped_lanes], static.bbox_hi[static.striped_lanes]
    lo, hi = np.min(boxes[0], axis=0) - 40.0, np.max(boxes[1], axis=0) + 40.0
    hi[0] = min(hi[0], lo[0] + 600.0)  # highway lanes are 10 km long
    rng = np.random.default_rng(7)
    drawn = 0
    for size, scaling in [((150, 150), 2.5), ((150, 150), 5.5), ((600, 150), 10.0)]:
        surface = _world_surface(size, scaling)
        for k in range(40):
            centre = rng.uniform(lo, hi)
            if k % 2:  # origins on exact pixel boundaries: the hardest case for rounding
                centre = np.round(centre * scaling) / scaling
            surface.move_display_window_to(centre)
            RoadGraphics.display(road, surface)
            expected = pygame.surfarray.array3d(surface)
            drawn += static.paint(surface)
            got = pygame.surfarray.array3d(surface)
            assert np.array_equal(expected, got), (name, size, scaling, centre)
    assert drawn > 0
    env.close()


def test_road_painter_falls_back_to_stock_for_other_lane_types():
    from highway_env.road.graphics import RoadGraphics
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import Road, RoadNetwork

    from drivefx_core.scenarios import fast_render

    class TiltedLane(StraightLane):  # not a type the painter vectorises
        pass

    net = RoadNetwork()
    net.add_lane("a", "b", TiltedLane([0, 0], [80, 30], line_types=(LineType.STRIPED,) * 2))
    net.add_lane(
        "a",
        "b",
        StraightLane([0, 4], [80, 34], line_types=(LineType.CONTINUOUS, LineType.CONTINUOUS_LINE)),
    )
    road = Road(network=net)
    lanes = fast_render._lanes(road)
    assert fast_render.road_signature(lanes) is None  # not memoised by geometry
    static = fast_render.static_road_for(road)
    assert static.fallback_lanes == [0] and static.line_lanes == [1]
    surface = _world_surface((150, 150), 2.5)
    for centre in ([10.0, 5.0], [40.0, 17.0], [75.2, 30.4]):
        surface.move_display_window_to(np.array(centre))
        RoadGraphics.display(road, surface)
        expected = pygame.surfarray.array3d(surface)
        static.paint(surface)
        assert np.array_equal(expected, pygame.surfarray.array3d(surface))


@pytest.mark.parametrize(
    "weights",
    [(0.5, 0.5, 0.0), (0.25, 0.5, 0.25), (1.0, 0.0, 0.0), (0.75, 0.75, 0.5), (0.0, 0.0, 0.0)],
)
def test_integer_grey_conversion_equals_stock_dot(weights):
    from drivefx_core.scenarios import fast_render

    k = fast_render.integer_grey_weights(weights)
    assert k is not None
    rgb = np.random.default_rng(0).integers(0, 256, (150, 120, 3), dtype=np.uint8)
    rgb[:3, :3] = 255  # saturated corners: stock clips at 255
    surface = pygame.surfarray.make_surface(rgb)
    expected = (
        np.dot(pygame.surfarray.array3d(surface), list(weights)).clip(0, 255).astype(np.uint8)
    )
    got = fast_render.surface_to_grey(surface, k)
    assert got.dtype == np.uint8 and np.array_equal(got, expected)
    surface.fill((1, 2, 3))  # the view was released: the surface can be drawn on again


def test_inexact_weights_use_stock_conversion():
    from drivefx_core.scenarios import fast_render

    for weights in ([0.2989, 0.587, 0.114], [1.5, -0.5, 0.0], [0.5, 0.5]):
        assert fast_render.integer_grey_weights(weights) is None
    config = {"observation": {"weights": [0.2989, 0.587, 0.114]}}
    stock = make_env("paper", seed=4, config={**config, "fast_render": False})
    fast = make_env("paper", seed=4, config={**config, "fast_render": True})
    assert np.array_equal(stock.reset()[0], fast.reset()[0])
    action = np.array([0.2], dtype=np.float32)
    assert np.array_equal(stock.step(action)[0], fast.step(action)[0])


# --------------------------------------------------------------------------- guards, vec envs


def test_all_black_guard_still_fires_with_fast_render(monkeypatch):
    env = make_env("paper", seed=0, config={"fast_render": True})
    env.reset()
    monkeypatch.setenv(
        "SDL_VIDEODRIVER", "dummy"
    )  # the viewer made at the next reset draws nothing
    with pytest.raises(DrivefxError, match="all-black.*SDL_VIDEODRIVER"):
        env.reset()


def test_subproc_vec_env_renders_fast_and_matches_stock():
    # stock twins in worker processes too: intersection changes IDMVehicle's class
    # constants process-wide, so a stock env in this (pytest) process may drive differently
    from stable_baselines3.common.vec_env import SubprocVecEnv

    fast = make_vec_env("paper", n_envs=2, seed=5)
    stock = make_vec_env("paper", n_envs=2, seed=5, config={"fast_render": False})
    try:
        assert isinstance(fast, SubprocVecEnv)
        assert [c["fast_render"] for c in fast.get_attr("config")] == [True, True]
        assert [c["fast_render"] for c in stock.get_attr("config")] == [False, False]
        assert np.array_equal(fast.reset(), stock.reset())
        rng = np.random.default_rng(0)
        for _ in range(20):  # SB3 resets finished envs in both the same way
            actions = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
            obs_f, rew_f, done_f, _ = fast.step(actions)
            obs_s, rew_s, done_s, _ = stock.step(actions)
            assert np.array_equal(obs_f, obs_s)
            assert np.array_equal(rew_f, rew_s) and np.array_equal(done_f, done_s)
    finally:
        fast.close()
        stock.close()
    assert get_scenario("paper").config["fast_render"] is True
