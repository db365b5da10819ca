"""What resets reuse (drivefx_core.scenarios.reset_cache), against stock highway-env.

The paper env keeps its racetrack network across resets, the native backend looks
vehicles' lanes up natively when they are placed, and the spaces are copied from
templates. Real envs, stock code on the other side: episodes through many resets
must stay identical, a network edited or a setting changed between resets must
not be reused, envs of other configs in one process must stay exact, and a cache
made to skip its check must be caught.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium import spaces
from highway_env.envs import racetrack_env
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from drivefx_core.scenarios import make_env, reset_cache
from drivefx_core.scenarios.fidelity import _same, reset_info, vehicle_states
from drivefx_core.scenarios.native_sim import NativeRoadMixin, NativeRoadNetwork

P64 = {"observation": {"observation_shape": [64, 64], "scaling": 2.0}, "duration": 30}


def _stock(config: dict, seed: int):
    """highway-env's code throughout: its simulation, drawing and look-ups."""
    return make_env("paper", seed=seed, config={**config, "backend": "highway",
                                                "fast_render": False, "fast_lanes": False})


def _native(config: dict, seed: int):
    return make_env("paper", seed=seed, config={**config, "backend": "native"})


class Lockstep:
    """Pairs of envs stepped with the same actions; every output and vehicle compared."""

    def __init__(self, *pairs, actions_seed: int = 0) -> None:
        self.pairs = pairs
        self.rng = np.random.default_rng(actions_seed)
        self.resets = 0

    def check(self, a, b, what: str) -> None:
        assert _same(a, b), what

    def reset(self, pair, **kwargs) -> None:
        (oa, ia), (ob, ib) = (env.reset(**kwargs) for env in pair)
        self.check(oa, ob, "reset observation")
        self.check(reset_info(ia), reset_info(ib), "reset info")
        self.check(vehicle_states(pair[0]), vehicle_states(pair[1]), "vehicles after reset")
        self.resets += 1

    def run(self, steps: int, reset: bool = True) -> None:
        if reset:
            for pair in self.pairs:
                self.reset(pair)
        for _ in range(steps):
            for pair in self.pairs:  # interleaved: caches of one env must not leak into another
                action = self.rng.uniform(-1, 1, (1,)).astype(np.float32)
                out = [env.step(action) for env in pair]
                for k, what in enumerate(("observation", "reward", "terminated", "truncated", "info")):
                    self.check(out[0][k], out[1][k], what)
                self.check(vehicle_states(pair[0]), vehicle_states(pair[1]), "vehicles")
                if out[0][2] or out[0][3]:
                    self.reset(pair)


def test_the_network_is_reused_across_resets_and_episodes_stay_exact():
    native, stock = _native(P64, 5), _stock(P64, 5)
    run = Lockstep((stock, native), actions_seed=5)
    run.reset((stock, native))
    first = native.unwrapped.road.network
    assert type(first) is NativeRoadNetwork
    run.run(150, reset=False)
    assert run.resets >= 8
    assert native.unwrapped.road.network is first  # kept through every reset
    assert native.unwrapped._track.hits >= run.resets
    roads = {id(native.unwrapped.road)}
    native.reset()
    roads.add(id(native.unwrapped.road))
    assert len(roads) == 2  # the Road itself is new at every reset
    assert native.unwrapped.road.np_random is native.unwrapped.np_random


def _edits():
    def widen(network):
        network.graph["a"]["b"][0].width = 6.0

    def move_in_place(network):
        network.graph["c"]["d"][1].start[0] += 1  # an int array edited in place

    def add_lane(network):
        network.add_lane("z", "y", StraightLane([0, 200], [50, 200]))

    def drop_lane(network):
        network.graph["i"]["a"].pop()

    def line_types(network):
        lane = network.graph["a"]["b"][1]
        lane.line_types = list(lane.line_types)
        network_state_before = reset_cache.network_state(network)
        lane.line_types[0] = 0  # a list edited in place after the rebinding
        return network_state_before

    return [widen, move_in_place, add_lane, drop_lane, line_types]


@pytest.mark.parametrize("edit", _edits(), ids=lambda f: f.__name__)
def test_an_edited_network_is_never_reused(edit):
    """An edit between resets: the next reset builds racetrack's network anew, as stock does."""
    native, stock = _native(P64, 9), _stock(P64, 9)
    run = Lockstep((stock, native), actions_seed=9)
    run.run(15)
    network = native.unwrapped.road.network
    edit(network)
    run.reset((stock, native))
    assert native.unwrapped.road.network is not network
    run.run(40, reset=False)


def test_a_cache_that_skips_its_check_is_caught(monkeypatch):
    """The comparison sees a stale network: reuse without the contents check differs from stock."""
    monkeypatch.setattr(reset_cache, "unchanged", lambda network, state: True)
    native, stock = _native(P64, 9), _stock(P64, 9)
    run = Lockstep((stock, native), actions_seed=9)
    run.run(5)
    for lane in (lane for to in native.unwrapped.road.network.graph.values()
                 for lanes in to.values() for lane in lanes):
        lane.width = 2.0  # every lane narrower: the ego is soon off the road
    with pytest.raises(AssertionError):
        run.reset((stock, native))
        run.run(60, reset=False)


@pytest.mark.parametrize("change", [
    {"backend": "highway"},
    {"fast_lanes": False},
    {"show_trajectories": True},
    {"observation": {"observation_shape": (150, 150), "scaling": 2.5}},
])
def test_a_setting_changed_at_reset_is_not_served_stale(change):
    """reset(options={'config': ...}): the network, spaces and viewer follow the new settings."""
    native, stock = _native(P64, 21), _stock(P64, 21)
    run = Lockstep((stock, native), actions_seed=21)
    run.run(20)
    before = native.unwrapped.road.network

    def options(env, drivefx_keys: bool) -> dict:
        config = {k: v for k, v in change.items() if drivefx_keys or k == "show_trajectories"}
        if "observation" in change:  # configure() replaces the whole sub-dict
            config["observation"] = {**env.unwrapped.config["observation"], **change["observation"]}
        return {"config": config}

    (oa, _), (ob, _) = stock.reset(options=options(stock, False)), native.reset(options=options(native, True))
    assert np.array_equal(oa, ob)
    road = native.unwrapped.road
    if "observation" in change:
        assert native.observation_space.shape == oa.shape == (1, 150, 150)
        assert native.unwrapped.observation_type.viewer.sim_surface.get_size() == (150, 150)
        assert road.network is before  # the road does not depend on the frames
    else:
        assert road.network is not before
        if "fast_lanes" in change:
            assert type(road.network) is RoadNetwork
        else:
            assert not isinstance(road, NativeRoadMixin)
    run.run(40, reset=False)


def test_envs_of_other_configs_in_one_process_stay_exact():
    """Two frame sizes, opponents and traffic settings, stepped interleaved in one process."""
    other = {"opponents_range": [4, 5], "opponent_speed_range": [7.0, 9.5], "ego_speed": 9.0}
    # the render perturbations' kind of change: stock's grey weights (float conversion), zoom
    render = {**P64, "observation": {"observation_shape": [64, 64], "scaling": 3.0,
                                     "weights": [0.2989, 0.587, 0.114]}}
    pairs = [
        (_stock(P64, 3), _native(P64, 3)),
        (_stock({}, 4), _native({}, 4)),
        (_stock({**P64, **other}, 3), _native({**P64, **other}, 3)),
        (_stock(render, 3), _native(render, 3)),
    ]
    run = Lockstep(*pairs, actions_seed=3)
    run.run(80)
    networks = {id(pair[1].unwrapped.road.network) for pair in pairs}
    assert len(networks) == len(pairs)  # one network per env, never shared


def test_a_patched_lane_class_builds_a_new_network(monkeypatch):
    native, stock = _native(P64, 13), _stock(P64, 13)
    run = Lockstep((stock, native), actions_seed=13)
    run.run(10)
    before = native.unwrapped.road.network

    class MyLane(StraightLane):
        pass

    monkeypatch.setattr(racetrack_env, "StraightLane", MyLane)
    run.reset((stock, native))
    network = native.unwrapped.road.network
    assert network is not before
    assert type(network.graph["a"]["b"][0]) is MyLane
    assert not isinstance(native.unwrapped.road, NativeRoadMixin)  # no native geometry: stock code
    run.run(30, reset=False)


def _queries(network, rng, n_random: int, n_per_lane: int):
    lanes = [lane for to in network.graph.values() for ls in to.values() for lane in ls]
    points = np.array([lane.position(s, 0.0) for lane in lanes for s in np.linspace(0, lane.length, 8)])
    lo, hi = points.min(axis=0) - 30.0, points.max(axis=0) + 30.0
    queries = [(rng.uniform(lo, hi), None if rng.random() < 0.1 else float(rng.uniform(-7, 7)))
               for _ in range(n_random)]
    for lane in lanes:
        for _ in range(n_per_lane):
            s = float(rng.uniform(-10.0, lane.length + 10.0))
            r = float(rng.uniform(-1.5, 1.5) * lane.width_at(s))
            queries.append((np.asarray(lane.position(s, r), dtype=float),
                            float(lane.heading_at(s) + rng.normal(0.0, 0.3))))
            queries.append((np.asarray(lane.position(s, 0.0), dtype=float), lane.heading_at(s)))
    return queries


def test_native_network_lookup_is_stock_lookup():
    """Vehicles placed at a reset find their lane through native_sim's search: stock's answers."""
    env = _native(P64, 3)
    env.reset()
    network = env.unwrapped.road.network
    assert type(network) is NativeRoadNetwork
    queries = _queries(network, np.random.default_rng(0), n_random=1500, n_per_lane=30)
    queries += [(np.array([math.nan, 0.0]), 0.0), (np.array([1.0, 2.0]), math.inf)]
    mismatches = [(p, h) for p, h in queries
                  if network.get_closest_lane_index(p, h) != RoadNetwork.get_closest_lane_index(network, p, h)]
    assert not mismatches, mismatches[:3]
    # stepping vehicles search from their previous lane (any lane must give stock's answer)
    cache, rng = network.native_cache(), np.random.default_rng(1)
    hints = [index for index, _, _ in cache.lanes]
    mismatches = [(p, h, hint) for p, h in queries for hint in [hints[rng.integers(len(hints))]]
                  if cache.closest_lane_index(p, h, hint) != RoadNetwork.get_closest_lane_index(network, p, h)]
    assert not mismatches, mismatches[:3]
    assert len(cache.cells) > 10  # the grid of candidate lists was used


def test_native_network_cache_follows_added_lanes():
    env = _native(P64, 3)
    env.reset()
    network = env.unwrapped.road.network
    cache = network.native_cache()
    far = np.array([0.0, 500.0])
    network.add_lane("z", "y", StraightLane([-50, 500], [50, 500]))
    assert network.native_cache() is not cache
    assert network.get_closest_lane_index(far, 0.0) == ("z", "y", 0)


@pytest.mark.parametrize("args", [
    (0, 255, (1, 64, 64), np.uint8),
    (-1.0, 1.0, (1,), np.float32),
    (-0.0, 1.0, (2,), np.float32),
    (0.0, 1.0, (2,), np.float32),
    (np.float32(-2), 3, (3, 2), np.float64),
])
def test_fresh_box_is_the_constructors_box(args):
    low, high, shape, dtype = args
    made = spaces.Box(low, high, shape=shape, dtype=dtype)
    first, second = reset_cache.fresh_box(*args), reset_cache.fresh_box(*args)
    assert first is not second and first.low is not second.low
    for box in (first, second):
        assert type(box) is spaces.Box and box == made
        assert vars(box).keys() == vars(made).keys()
        for key, value in vars(made).items():
            got = vars(box)[key]
            if isinstance(value, np.ndarray):
                assert got.dtype == value.dtype and got.tobytes() == value.tobytes()
            else:
                assert got == value
        assert box._np_random is None  # unseeded, as a new space
    first.seed(1)
    assert second._np_random is None
    assert np.signbit(reset_cache.fresh_box(-0.0, 1.0, (2,), np.float32).low).all()
    assert not np.signbit(reset_cache.fresh_box(0.0, 1.0, (2,), np.float32).low).any()
