"""Indexed lane look-ups (drivefx_core.scenarios.fast_lanes) against stock highway-env.

Real envs and real road networks of every scenario: the indexed look-up must
return stock's lane for every query (random points and headings around the
road, points on and beside every lane, exact ties), and whole episodes must be
identical step by step with and without it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from drivefx_core.errors import ConfigError
from drivefx_core.scenarios import list_scenarios, make_env
from drivefx_core.scenarios.fast_lanes import (
    IndexedRoadMixin,
    IndexedRoadNetwork,
    install_fast_lanes,
    lane_box,
    on_lane_box,
)

NAMES = [s.name for s in list_scenarios()]


def _lanes(network):
    return [
        lane for to_dict in network.graph.values() for lanes in to_dict.values() for lane in lanes
    ]


def _queries(network, rng, n_random: int, n_per_lane: int):
    """(position, heading) pairs: uniform over the road's extent, and along/beside every lane."""
    lanes = _lanes(network)
    points = np.array(
        [lane.position(s, 0.0) for lane in lanes for s in np.linspace(0.0, lane.length, 16)]
    )
    lo, hi = points.min(axis=0) - 30.0, points.max(axis=0) + 30.0
    queries = []
    for _ in range(n_random):
        heading = None if rng.random() < 0.1 else float(rng.uniform(-2 * math.pi, 2 * math.pi))
        queries.append((rng.uniform(lo, hi), heading))
    for lane in lanes:
        for _ in range(n_per_lane):
            s = float(rng.uniform(-10.0, lane.length + 10.0))
            r = float(rng.uniform(-1.5, 1.5) * lane.width_at(s))
            heading = float(lane.heading_at(s) + rng.normal(0.0, 0.3))
            queries.append((np.asarray(lane.position(s, r), dtype=float), heading))
    return queries


@pytest.fixture
def index_every_road(monkeypatch):
    """Exercise the indexed code on every road, also those small enough to go to stock's."""
    from drivefx_core.scenarios import fast_lanes

    monkeypatch.setattr(fast_lanes, "MIN_INDEXED_LANES", 0)


@pytest.mark.parametrize("name", NAMES)
def test_indexed_lookup_returns_stock_lane_for_every_query(name, index_every_road):
    # backend="highway": fast_lanes' own look-up (the native backend's network, a subclass
    # with native_sim's search, is checked on the same queries in test_native_sim_reset.py)
    env = make_env(name, seed=3, config={"fast_lanes": True, "backend": "highway"})
    env.reset()
    network = env.unwrapped.road.network
    assert type(network) is IndexedRoadNetwork
    rng = np.random.default_rng(0)
    queries = _queries(network, rng, n_random=1500, n_per_lane=40)
    mismatches = [
        (p, h)
        for p, h in queries
        if network.get_closest_lane_index(p, h) != RoadNetwork.get_closest_lane_index(network, p, h)
    ]
    assert not mismatches, (
        f"{len(mismatches)} of {len(queries)} look-ups differ, e.g. {mismatches[:3]}"
    )
    env.close()


@pytest.mark.parametrize("name", NAMES)
def test_box_bound_never_exceeds_stock_distance(name):
    """The proof's premise, checked numerically: distance_with_heading >= distance to the box."""
    env = make_env(name, seed=1)
    env.reset()
    network = env.unwrapped.road.network
    rng = np.random.default_rng(1)
    queries = _queries(network, rng, n_random=300, n_per_lane=10)
    bounded = 0
    for lane in _lanes(network):
        box = lane_box(lane)
        if box is None:
            assert type(lane) not in (StraightLane, CircularLane)
            continue
        bounded += 1
        xmin, ymin, xmax, ymax = box
        for p, h in queries:
            dx = max(xmin - p[0], 0.0, p[0] - xmax)
            dy = max(ymin - p[1], 0.0, p[1] - ymax)
            assert math.hypot(dx, dy) <= lane.distance_with_heading(p, h)
    assert bounded > 0
    env.close()


def test_circular_box_holds_the_whole_arc():
    for start, end, clockwise in [
        (0.0, math.pi / 2, True),
        (-math.pi, 0.3, True),
        (2.0, -2.5, False),
        (math.pi / 2, -math.pi / 2, False),
        (0.0, 3 * math.pi, True),
    ]:
        lane = CircularLane([10.0, -5.0], 20.0, start, end, clockwise=clockwise)
        xmin, ymin, xmax, ymax = lane_box(lane)
        arc = np.array([lane.position(s, 0.0) for s in np.linspace(0.0, lane.length, 2001)])
        assert (arc[:, 0] >= xmin).all() and (arc[:, 0] <= xmax).all()
        assert (arc[:, 1] >= ymin).all() and (arc[:, 1] <= ymax).all()
        # tight: the box is the arc's own extent, up to the sampling and the margin
        assert abs(arc[:, 0].min() - xmin) < 1e-3 and abs(arc[:, 1].max() - ymax) < 1e-3


def test_small_roads_use_stock_code(monkeypatch):
    """Under MIN_INDEXED_LANES lanes every lane is evaluated, as stock does; above, fewer."""
    from drivefx_core.scenarios import fast_lanes

    calls = []
    real = StraightLane.distance_with_heading
    monkeypatch.setattr(
        StraightLane,
        "distance_with_heading",
        lambda self, *a, **k: calls.append(self) or real(self, *a, **k),
    )
    net = IndexedRoadNetwork()
    for i in range(fast_lanes.MIN_INDEXED_LANES - 1):
        net.add_lane("a", "b", StraightLane([0, 10 * i], [100, 10 * i]))
    p = np.array([50.0, 1.0])
    assert net.get_closest_lane_index(p, 0.0) == ("a", "b", 0)
    assert len(calls) == fast_lanes.MIN_INDEXED_LANES - 1
    net.add_lane("a", "b", StraightLane([0, 100], [100, 100]))  # now indexed
    calls.clear()
    assert net.get_closest_lane_index(p, 0.0) == ("a", "b", 0)
    assert len(calls) < fast_lanes.MIN_INDEXED_LANES


def test_ties_go_to_the_first_lane_in_graph_order_like_stock(index_every_road):
    stock, indexed = RoadNetwork(), IndexedRoadNetwork()
    for net in (stock, indexed):
        net.add_lane("a", "b", StraightLane([0, 0], [100, 0]))
        net.add_lane("c", "d", StraightLane([0, 0], [100, 0]))  # the same lane again
        net.add_lane("e", "f", StraightLane([0, 8], [100, 8]))
    for p in ([50.0, 0.0], [50.0, 4.0], [50.0, 6.0], [-20.0, 4.0]):
        for h in (None, 0.0, 0.5):
            assert indexed.get_closest_lane_index(np.array(p), h) == stock.get_closest_lane_index(
                np.array(p), h
            )
    assert indexed.get_closest_lane_index(np.array([50.0, 4.0]), 0.0) == ("a", "b", 0)


def test_index_follows_added_lanes_and_falls_back_on_non_finite_input(index_every_road):
    net = IndexedRoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [100, 0]))
    assert net.get_closest_lane_index(np.array([50.0, 30.0]), 0.0) == ("a", "b", 0)
    net.add_lane("b", "c", StraightLane([0, 30], [100, 30]))  # rebuilds the index
    assert net.get_closest_lane_index(np.array([50.0, 30.0]), 0.0) == ("b", "c", 0)
    for p, h in (([np.nan, 0.0], 0.0), ([1.0, 2.0], float("nan")), ([np.inf, 0.0], None)):
        assert net.get_closest_lane_index(np.array(p), h) == RoadNetwork.get_closest_lane_index(
            net, np.array(p), h
        )


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("connected", [True, False])
def test_neighbours_are_stock_neighbours(name, connected, index_every_road):
    env = make_env(name, seed=4)
    env.reset()
    road = env.unwrapped.road
    assert isinstance(road, IndexedRoadMixin)
    road.neighbour_vehicles_connected_lanes = connected
    rng = np.random.default_rng(2)
    indexes = [
        (f, t, i)
        for f, to in road.network.graph.items()
        for t, ls in to.items()
        for i in range(len(ls))
    ]
    for _ in range(40):  # a crowded road: vehicles on random lanes, some off the road
        lane_index = indexes[rng.integers(len(indexes))]
        lane = road.network.get_lane(lane_index)
        s = float(rng.uniform(-8.0, lane.length + 8.0))
        position = lane.position(s, float(rng.uniform(-4.0, 4.0)))
        road.vehicles.append(Vehicle(road, position, lane.heading_at(s)))
    checked = 0
    for vehicle in road.vehicles:
        for lane_index in [None, *(indexes[k] for k in rng.integers(len(indexes), size=6))]:
            got = road.neighbour_vehicles(vehicle, lane_index)
            assert got == Road.neighbour_vehicles(road, vehicle, lane_index)
            checked += got != (None, None)
    assert checked > 50  # the comparison saw real neighbours, not only empty answers
    env.close()


def test_on_lane_box_holds_every_on_lane_point():
    rng = np.random.default_rng(3)
    for lane in (
        StraightLane([0, 0], [30, 40], width=4),
        CircularLane([0, 0], 25, 0.2, 2.0),
        CircularLane([5, 5], 10, 1.0, -2.0, clockwise=False, width=6),
    ):
        xmin, ymin, xmax, ymax = on_lane_box(lane)
        for _ in range(2000):
            p = rng.uniform(-60, 60, size=2)
            if lane.on_lane(p, margin=1):
                assert xmin <= p[0] <= xmax and ymin <= p[1] <= ymax


@pytest.mark.parametrize("name", NAMES)
def test_episodes_are_identical_with_and_without_fast_lanes(name, index_every_road, monkeypatch):
    """Stock against the indexed search (forced on every road, so no env falls back to stock's)."""
    from drivefx_core.scenarios import fast_lanes

    indexed_calls = []
    real_boxes = fast_lanes.IndexedRoadMixin._search_boxes
    monkeypatch.setattr(fast_lanes.IndexedRoadMixin, "_search_boxes",
                        lambda self, *a: indexed_calls.append(1) or real_boxes(self, *a))
    # backend="highway": this compares fast_lanes with stock code (native_sim has its own search)
    stock = make_env(name, seed=11, config={"fast_lanes": False, "backend": "highway"})
    fast = make_env(name, seed=11, config={"fast_lanes": True, "backend": "highway"})
    (oa, _), (ob, _) = stock.reset(), fast.reset()
    assert type(stock.unwrapped.road.network) is RoadNetwork
    assert not isinstance(stock.unwrapped.road, IndexedRoadMixin)
    assert type(fast.unwrapped.road.network) is IndexedRoadNetwork
    assert isinstance(fast.unwrapped.road, IndexedRoadMixin)
    rng = np.random.default_rng(5)
    episodes = 0
    for _ in range(120):  # 11-41 episodes per scenario with these random actions
        assert np.array_equal(oa, ob)
        lanes_a = [v.lane_index for v in stock.unwrapped.road.vehicles]
        lanes_b = [v.lane_index for v in fast.unwrapped.road.vehicles]
        assert lanes_a == lanes_b
        action = rng.uniform(-1.0, 1.0, stock.action_space.shape).astype(np.float32)
        oa, ra, ta, tra, ia = stock.step(action)
        ob, rb, tb, trb, ib = fast.step(action)
        assert (ra, ta, tra, ia["termination_reason"]) == (rb, tb, trb, ib["termination_reason"])
        if ta or tra:
            episodes += 1
            (oa, _), (ob, _) = stock.reset(), fast.reset()
    stock.close()
    fast.close()
    assert episodes >= 1  # resets were compared too
    assert indexed_calls  # the indexed neighbour search ran, not only stock's loop


def test_fast_lanes_is_a_validated_recorded_scenario_option():
    for s in list_scenarios():
        assert s.config["fast_lanes"] is True
    with pytest.raises(ConfigError, match="fast_lanes"):
        make_env("paper", config={"fast_lanes": "yes"}).reset()
    env = make_env("paper", seed=0)
    env.reset()
    road = env.unwrapped.road
    assert install_fast_lanes(road) is False  # already indexed
    env.close()
