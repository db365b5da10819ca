"""Exact, faster lane look-ups for the highway-env simulation (project issue #5).

Every simulation step, every vehicle asks ``RoadNetwork.get_closest_lane_index``
for its lane. Stock highway-env answers by computing
``lane.distance_with_heading`` (numpy ``local_coordinates``, ``arctan2``,
``norm``, ``wrap_to_pi``) for *every* lane of the road and taking the first
minimum: 18 lanes on the racetrack, about 40 % of a paper-scenario step.

:class:`IndexedRoadNetwork` returns the *same* index with a few of those calls.
For each ``StraightLane`` and ``CircularLane`` it keeps the axis-aligned box of
the lane's centre line (a segment, or an arc with its axis extremes). Stock's
distance of a point to such a lane, ``|lateral| + (longitudinal beyond the
ends) + |heading difference|``, is at least the Euclidean distance from the
point to the centre line (triangle inequality: the lateral offset reaches the
line or circle, the longitudinal excess is an arc or segment length, which is
at least its chord), hence at least the distance to that box. So:

1. compute the box bound of every lane (plain float arithmetic),
2. evaluate stock's ``distance_with_heading`` on the lane with the smallest
   bound,
3. walk the lanes in stock's order and evaluate stock's distance only where
   the bound does not exceed the best distance so far, keeping stock's
   tie-break (the first lane in graph order among equal distances).

A lane skipped in 3 has ``distance >= bound > best``: it can be neither the
minimum nor tie with it, so the answer is stock's ``argmin``, computed by
stock's own distance function. Boxes are widened by a micrometre against
rounding. Lanes of other types (``SineLane``, ``PolyLane``, user lanes) get
bound 0 and are always evaluated; non-finite inputs fall back to stock's loop.

``tests/test_fast_lanes.py`` compares the look-up with stock's on random
queries around every scenario's road and whole episodes step by step. Switched
on by the env config key ``fast_lanes`` (``True`` in every drivefx scenario).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork

from drivefx_core.scenarios.options import config_flag

#: Env config key that switches the indexed look-up on.
FAST_LANES_KEY = "fast_lanes"

#: Absolute widening of every box [m]: far above float rounding at road scale (1e-12 m),
#: far below anything that changes which lanes are candidates.
_BOX_MARGIN = 1e-6

_UNBOUNDED = None  # box of a lane type without a proven bound: always evaluated

#: Roads with fewer lanes use stock's code: with a handful of lanes (highway: 3, all
#: parallel and as long as the road) the bound skips little and costs more than it saves
#: (measured 0.91x on highway with it, 1.19x on paper's 18 lanes).
MIN_INDEXED_LANES = 6


#: lane_box results by exactly the lane parameters it reads (every reset rebuilds
#: the same lanes as new objects); bounded
_BOX_MEMO: dict[tuple, tuple[float, float, float, float] | None] = {}
_BOX_MEMO_SIZE = 4096


def lane_box(lane: Any) -> tuple[float, float, float, float] | None:
    """``(xmin, ymin, xmax, ymax)`` of the centre line of ``lane``, or None (no bound).

    Only for the exact types whose stock distance is proven to dominate the
    Euclidean distance to their centre line (``StraightLane``, ``CircularLane``).
    Memoised by the parameters it reads (so the same floats give the same box).
    """
    kind = type(lane)
    if kind is StraightLane:
        key = (0, *(float(x) for x in lane.start), *(float(x) for x in lane.end))
    elif kind is CircularLane:
        key = (1, float(lane.start_phase), float(lane.end_phase), float(lane.length),
               *(float(x) for x in lane.center), float(lane.radius))
    else:
        return _UNBOUNDED
    if len(key) != (5 if kind is StraightLane else 7):  # not 2-D: no memo
        return _lane_box(lane)
    found = _BOX_MEMO.get(key, False)
    if found is False:
        found = _lane_box(lane)
        if len(_BOX_MEMO) >= _BOX_MEMO_SIZE:
            _BOX_MEMO.clear()
        _BOX_MEMO[key] = found
    return found


def _lane_box(lane: Any) -> tuple[float, float, float, float] | None:
    kind = type(lane)
    if kind is StraightLane:
        xs = (float(lane.start[0]), float(lane.end[0]))
        ys = (float(lane.start[1]), float(lane.end[1]))
    elif kind is CircularLane:
        lo, hi = sorted((float(lane.start_phase), float(lane.end_phase)))
        if not (math.isfinite(lo) and math.isfinite(hi)) or lane.length < 0:
            return _UNBOUNDED
        cx, cy, radius = float(lane.center[0]), float(lane.center[1]), float(lane.radius)
        if hi - lo >= 2 * math.pi:  # a full turn or more: the whole circle
            angles = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]
        else:  # the end points and the axis extremes (multiples of pi/2) on the arc
            first = math.ceil(lo / (math.pi / 2))
            last = math.floor(hi / (math.pi / 2))
            angles = [lo, hi, *(k * (math.pi / 2) for k in range(first, last + 1))]
        xs = tuple(cx + radius * math.cos(a) for a in angles)
        ys = tuple(cy + radius * math.sin(a) for a in angles)
    else:
        return _UNBOUNDED
    m = _BOX_MARGIN
    box = (min(xs) - m, min(ys) - m, max(xs) + m, max(ys) + m)
    return box if all(math.isfinite(v) for v in box) else _UNBOUNDED


class IndexedRoadNetwork(RoadNetwork):
    """A ``RoadNetwork`` whose ``get_closest_lane_index`` prunes lanes by a proven bound.

    Same answers as stock, in stock's order and tie-break. The index is built
    at the first look-up and rebuilt after ``add_lane``; code that edits
    ``graph`` directly must call :meth:`invalidate`.
    """

    def __init__(self) -> None:
        super().__init__()
        self._lanes: (
            list[tuple[LaneIndex, Any, tuple[float, float, float, float] | None]] | None
        ) = None

    @classmethod
    def adopt(cls, network: RoadNetwork) -> IndexedRoadNetwork:
        """An indexed network sharing ``network``'s graph (lanes are not copied)."""
        if isinstance(network, cls):
            return network
        indexed = cls()
        indexed.__dict__.update(network.__dict__)
        indexed._lanes = None
        return indexed

    def invalidate(self) -> None:
        """Forget the index (call after editing ``graph`` other than through ``add_lane``)."""
        self._lanes = None

    def add_lane(self, _from: str, _to: str, lane: Any) -> None:
        super().add_lane(_from, _to, lane)
        self._lanes = None

    def _index(self) -> list[tuple[LaneIndex, Any, tuple[float, float, float, float] | None]]:
        if self._lanes is None:
            self._lanes = [
                ((_from, _to, _id), lane, lane_box(lane))
                for _from, to_dict in self.graph.items()
                for _to, lanes in to_dict.items()
                for _id, lane in enumerate(lanes)
            ]
        return self._lanes

    def get_closest_lane_index(
        self, position: np.ndarray, heading: float | None = None
    ) -> LaneIndex:
        lanes = self._index()
        px, py = float(position[0]), float(position[1])
        if (
            len(lanes) < MIN_INDEXED_LANES
            or not (math.isfinite(px) and math.isfinite(py))
            or (heading is not None and not math.isfinite(heading))
        ):
            return super().get_closest_lane_index(position, heading)
        bounds = []
        for _, _, box in lanes:
            if box is None:
                bounds.append(0.0)
                continue
            xmin, ymin, xmax, ymax = box
            dx = xmin - px if px < xmin else (px - xmax if px > xmax else 0.0)
            dy = ymin - py if py < ymin else (py - ymax if py > ymax else 0.0)
            bounds.append(math.sqrt(dx * dx + dy * dy))
        first = min(range(len(bounds)), key=bounds.__getitem__)
        best_i, best_d = first, lanes[first][1].distance_with_heading(position, heading)
        if best_d != best_d:  # NaN: leave stock's argmin semantics to stock
            return super().get_closest_lane_index(position, heading)
        for i, (_, lane, _) in enumerate(lanes):
            if i == first or bounds[i] > best_d:
                continue
            d = lane.distance_with_heading(position, heading)
            if d != d:
                return super().get_closest_lane_index(position, heading)
            if d < best_d or (d == best_d and i < best_i):
                best_i, best_d = i, d
        return lanes[best_i][0]


def fast_lanes_enabled(config: Any) -> bool:
    """``config[FAST_LANES_KEY]`` (False when absent); ``ConfigError`` unless it is a bool."""
    return config_flag(config, FAST_LANES_KEY, "indexed, exact lane look-ups",
                       "stock highway-env look-ups")


#: Slack added to the on-lane margin of ``Road.neighbour_vehicles`` (1 m) when deciding
#: which vehicles can be on a lane [m]: only ever keeps more vehicles than needed.
_ON_LANE_SLACK = 2.0


def on_lane_box(lane: Any) -> tuple[float, float, float, float] | None:
    """A box holding every point ``lane.on_lane(..., margin=1)`` accepts, or None (no bound).

    On-lane points are within ``width / 2 + 1`` of the centre line's circle or
    line, at most ``VEHICLE_LENGTH`` (as arc or segment length) beyond its
    ends, so within that distance of :func:`lane_box`'s box.
    """
    box = lane_box(lane)
    if box is None:
        return None
    grow = float(lane.width) / 2 + float(lane.VEHICLE_LENGTH) + _ON_LANE_SLACK
    return (box[0] - grow, box[1] - grow, box[2] + grow, box[3] + grow)


def _all_lanes(network: RoadNetwork) -> list:
    if isinstance(network, IndexedRoadNetwork):
        return network._index()
    return [
        lane for to_dict in network.graph.values() for lanes in to_dict.values() for lane in lanes
    ]


class IndexedRoadMixin:
    """Makes a ``Road``'s ``neighbour_vehicles`` only looks at vehicles that can be on its lanes.

    Stock ``neighbour_vehicles`` projects *every* vehicle and object on the
    searched lanes (the lane, and with ``neighbour_vehicles_connected_lanes``
    the lanes before and after it). A vehicle outside every searched lane's
    :func:`on_lane_box` fails stock's ``on_lane`` test on each of them and
    changes nothing, so it is dropped before stock's loop runs on the others,
    in their order: same neighbours, same tie-breaks. Lanes without a box
    disable the filter for that call.
    """

    def _search_boxes(
        self, lane_index: LaneIndex
    ) -> list[tuple[float, float, float, float]] | None:
        cache = self.__dict__.setdefault("_drivefx_search_boxes", {})
        if lane_index not in cache and len(_all_lanes(self.network)) < MIN_INDEXED_LANES:
            cache[lane_index] = None  # a small road: stock's loop
        if lane_index not in cache:
            _from, _to, _id = lane_index
            lanes = [self.network.get_lane(lane_index)]
            if self.neighbour_vehicles_connected_lanes:  # a superset of the lanes stock searches
                lanes += [
                    lane for lanes_ in self.network.graph.get(_to, {}).values() for lane in lanes_
                ]
                lanes += [
                    lane
                    for to_dict in self.network.graph.values()
                    for lane in to_dict.get(_from, [])
                ]
            boxes = [on_lane_box(lane) for lane in lanes]
            cache[lane_index] = None if any(b is None for b in boxes) else boxes
        return cache[lane_index]

    def neighbour_vehicles(self, vehicle: Any, lane_index: LaneIndex = None) -> tuple[Any, Any]:
        """Stock's ``(front, rear)`` neighbours of ``vehicle`` on ``lane_index`` (default: its lane)."""
        lane_index = lane_index or vehicle.lane_index
        boxes = self._search_boxes(lane_index) if lane_index else None
        if boxes is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        near = []
        for v in self.vehicles + self.objects:
            x, y = float(v.position[0]), float(v.position[1])
            if any(b[0] <= x <= b[2] and b[1] <= y <= b[3] for b in boxes) or not (
                math.isfinite(x) and math.isfinite(y)
            ):
                near.append(v)
        # stock's loop over the vehicles that can be on a searched lane, in stock's order
        vehicles, objects = self.vehicles, self.objects
        self.vehicles, self.objects = near, []
        try:
            return super().neighbour_vehicles(vehicle, lane_index)
        finally:
            self.vehicles, self.objects = vehicles, objects

    def invalidate(self) -> None:
        """Forget the cached lane boxes (call after changing the road's lanes)."""
        self.__dict__.pop("_drivefx_search_boxes", None)


class IndexedRoad(IndexedRoadMixin, Road):
    """highway-env's ``Road`` with :class:`IndexedRoadMixin`'s neighbour search."""


class IndexedRegulatedRoad(IndexedRoadMixin, RegulatedRoad):
    """highway-env's ``RegulatedRoad`` (intersection) with :class:`IndexedRoadMixin`'s search."""


#: The stock road classes :func:`install_fast_lanes` switches, and what to.
INDEXED_ROADS: dict[type, type] = {Road: IndexedRoad, RegulatedRoad: IndexedRegulatedRoad}


def install_fast_lanes(road: Any) -> bool:
    """Switch ``road`` to the indexed look-ups; return whether anything changed.

    The network becomes an :class:`IndexedRoadNetwork` over the same lanes and
    the road an :class:`IndexedRoad` or :class:`IndexedRegulatedRoad` (its class
    is switched in place: vehicles keep their reference to it). Other
    subclasses of ``Road`` or ``RoadNetwork`` (a user's) are left alone.
    """
    if road is None:
        return False
    changed = False
    if type(road.network) is RoadNetwork:
        road.network = IndexedRoadNetwork.adopt(road.network)
        changed = True
    if type(road) in INDEXED_ROADS:
        road.__class__ = INDEXED_ROADS[type(road)]
        changed = True
    elif isinstance(road, IndexedRoadMixin) and changed:
        road.invalidate()
    return changed
