"""The native simulation backend: highway-env's traffic simulation, exact and faster (issue #25).

One job: a ``Road``'s ``act`` and ``step`` (IDM, MOBIL's IDM terms, steering, the
bicycle model, the neighbour and closest-lane searches, the collision pre-check)
as stock computes them, on Python floats. The lane caches here
(:class:`_RoadCache`, :class:`NativeRoadNetwork`) exist only for those
computations; the scalar lane geometry they call is native_lanes.py.

Config key ``backend``: ``"native"`` (this module) or ``"highway"`` (stock
highway-env code). With ``"native"``, :func:`install_native` switches an env's
``Road`` to :class:`NativeRoad` after every reset. Its ``act`` and ``step``
run, for every vehicle of exactly highway-env's ``Vehicle`` or ``IDMVehicle``
class, a re-implementation of stock's per-vehicle code on Python floats:

* ``IDMVehicle.act``: ``follow_road``, ``steering_control``, the IDM
  ``acceleration`` / ``desired_gap`` and the neighbour search (MOBIL's
  ``change_lane_policy`` stays stock code; it calls the native
  ``neighbour_vehicles``);
* ``Vehicle.step``: ``clip_actions``, the bicycle model and
  ``on_state_update``'s closest-lane search (pruned by fast_lanes' proven
  bound, then exact distances);
* the collision loop: the spherical pre-check is computed as stock computes
  it; only pairs it does not rule out reach stock's ``handle_collisions``.

The vehicles stay highway-env objects with stock state (positions are the same
arrays, updated in place; headings stay numpy floats where stock's are), so
observations, rewards, terminations, rendering and resets are stock code.
Every float operation is stock's, in stock's order (native_lanes.py says why
that gives the same bits); ``tests/test_native_sim*.py`` compare whole
episodes step by step with the stock backend.

A road with another lane type, a ``Road`` subclass (intersection's
``RegulatedRoad``) or ``record_history`` is left to stock code; so is any
vehicle of another class (MDPVehicle, a user's subclass).
"""

from __future__ import annotations

import abc
import math
from typing import Any

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from drivefx_core.errors import ConfigError
from drivefx_core.scenarios.fast_lanes import (
    MIN_INDEXED_LANES,
    IndexedRoad,
    IndexedRoadNetwork,
    lane_box,
    on_lane_box,
)
from drivefx_core.scenarios.native_lanes import (
    LaneGeometry,
    distance_with_heading,
    geometry_of,
    heading_at,
    local_coordinates,
    on_lane,
    wrap_to_pi,
)

#: Env config key choosing the simulation backend, and its values.
BACKEND_KEY = "backend"
BACKENDS = ("native", "highway")

_tan, _arctan, _arcsin, _sin, _cos, _power = (
    np.tan, np.arctan, np.arcsin, np.sin, np.cos, np.power
)
_f64 = np.float64
_NO_BOX = (-math.inf, -math.inf, math.inf, math.inf)
#: side of the closest-lane search's grid cells [m] (a power of two), and cells kept
CELL = 4.0
CELLS_KEPT = 4096


def backend_of(config: Any) -> str:
    """``config[BACKEND_KEY]`` ("highway" when absent); ``ConfigError`` for another value."""
    value = config.get(BACKEND_KEY, "highway")
    if value not in BACKENDS:
        raise ConfigError(
            f"config[{BACKEND_KEY!r}]={value!r} is not valid: use 'native' (drivefx's exact, "
            f"faster simulation) or 'highway' (stock highway-env code)."
        )
    return value


#: isinstance answers per type, valid while abc's cache token is unchanged (RoadObject is an
#: ABC: a ``register`` call changes the token, and the answers are asked again)
_KINDS: dict[tuple[type, type], bool] = {}
_KINDS_TOKEN: list = [None]


def _isinstance_cached(obj: Any, cls: type) -> bool:
    token = abc.get_cache_token()
    if token != _KINDS_TOKEN[0]:
        _KINDS.clear()
        _KINDS_TOKEN[0] = token
    kind = obj.__class__
    key = (kind, cls)
    found = _KINDS.get(key)
    if found is None:
        found = isinstance(obj, cls)
        if type(obj) is kind:  # no __class__ trickery: the answer is the type's
            _KINDS[key] = found
    return found


def _is_landmark(obj: Any) -> bool:
    return _isinstance_cached(obj, Landmark)


def _is_vehicle(obj: Any) -> bool:
    return _isinstance_cached(obj, Vehicle)


def _clip(x: float, lo: float, hi: float) -> float:
    # np.clip of a scalar, NaN kept, as stock's np.clip calls
    return lo if x < lo else (hi if x > hi else x)


def _not_zero(x: float, eps: float = 1e-2) -> float:
    if abs(x) > eps:
        return x
    if x >= 0:
        return eps
    return -eps


class _RoadCache:
    """Per-road native data: lane geometries, closest-lane candidates, search lanes."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        self.geometry: dict[int, LaneGeometry] = {}
        self.lanes: list[tuple[tuple, LaneGeometry, tuple | None]] = []
        #: the indexed network's lane list this cache was built from (None: a plain network)
        self.index: list | None = None
        if isinstance(network, IndexedRoadNetwork):  # its lanes and boxes, in graph order
            indexed = self.index = network._index()
        else:
            indexed = [((_from, _to, _id), lane, lane_box(lane))
                       for _from, to_dict in network.graph.items()
                       for _to, lanes in to_dict.items()
                       for _id, lane in enumerate(lanes)]
        for index, lane, box in indexed:
            g = geometry_of(lane)
            if g is None:
                raise ValueError("lane type without native geometry")
            self.geometry[id(lane)] = g
            self.lanes.append((index, g, box))
        self.pruned = len(self.lanes) >= MIN_INDEXED_LANES and all(
            box is not None for _, _, box in self.lanes
        )
        self.search: dict[tuple[Any, bool], list[tuple[LaneGeometry, float, tuple]]] = {}
        #: lane index -> its position in ``lanes`` (stock's graph order)
        self.position_of = {index: i for i, (index, _, _) in enumerate(self.lanes)}
        #: grid cell -> lanes by lower bound (:meth:`_cell_candidates`)
        self.cells: dict[tuple[int, int], list[tuple[float, int]]] = {}

    def of(self, lane: Any) -> LaneGeometry:
        return self.geometry[id(lane)]

    def search_lanes(self, lane_index: Any, connected: bool) -> list[tuple[LaneGeometry, float, tuple]]:
        """Stock neighbour_vehicles' ``lanes_offsets`` for ``lane_index``: geometry, offset, box.

        The box is fast_lanes' :func:`on_lane_box` (every point ``on_lane(margin=1)``
        accepts lies in it; an unbounded lane gets an infinite box).
        """
        key = (lane_index, connected)
        found = self.search.get(key)
        if found is None:
            graph = self.network.graph
            lane = self.network.get_lane(lane_index)
            lanes = [(lane, 0)]
            if connected:
                _from, _to, _id = lane_index
                for next_lanes in graph.get(_to, {}).values():
                    if _id < len(next_lanes):
                        lanes.append((next_lanes[_id], lane.length))
                    elif next_lanes:
                        lanes.append((next_lanes[0], lane.length))
                for to_dict in graph.values():
                    if _from in to_dict:
                        prev_lanes = to_dict[_from]
                        if _id < len(prev_lanes):
                            prev_lane = prev_lanes[_id]
                        elif prev_lanes:
                            prev_lane = prev_lanes[0]
                        else:
                            continue
                        lanes.append((prev_lane, -prev_lane.length))
            found = [(self.of(ln), offset, on_lane_box(ln) or _NO_BOX) for ln, offset in lanes]
            self.search[key] = found
        return found

    def _cell_candidates(self, px: float, py: float) -> list[tuple[float, int]]:
        """``(bound, i)`` for every lane, by bound: a lower bound of the distance from any
        point of ``(px, py)``'s grid cell to lane ``i``'s box (so of its stock distance).

        Cells are :data:`CELL` m squares (a power of two: ``px / CELL`` and the cell's
        corners are exact); for a point in the cell, each of ``dx`` and ``dy`` to a box
        is at least the cell's, the same operations rounded the same way.
        """
        cx, cy = math.floor(px / CELL), math.floor(py / CELL)
        found = self.cells.get((cx, cy))
        if found is None:
            x0, y0 = cx * CELL, cy * CELL
            x1, y1 = x0 + CELL, y0 + CELL
            found = []
            for i, (_, _, (xmin, ymin, xmax, ymax)) in enumerate(self.lanes):
                dx = xmin - x1 if x1 < xmin else (x0 - xmax if x0 > xmax else 0.0)
                dy = ymin - y1 if y1 < ymin else (y0 - ymax if y0 > ymax else 0.0)
                found.append((math.sqrt(dx * dx + dy * dy), i))
            found.sort()
            if len(self.cells) >= CELLS_KEPT:
                self.cells.clear()
            self.cells[(cx, cy)] = found
        return found

    def closest_lane_index(self, position: np.ndarray, heading: Any, hint: Any = None) -> Any:
        """``RoadNetwork.get_closest_lane_index``: stock's argmin and tie-break, exact distances.

        ``hint``: a lane index to evaluate first (any lane gives the same answer).
        """
        px, py = float(position[0]), float(position[1])
        h = None if heading is None else float(heading)
        lanes = self.lanes
        if not (math.isfinite(px) and math.isfinite(py)) or (h is not None and not math.isfinite(h)):
            return RoadNetwork.get_closest_lane_index(self.network, position, heading)
        if not self.pruned:
            best_i, best_d = -1, math.inf
            for i, (_, g, _) in enumerate(lanes):
                d = distance_with_heading(g, px, py, h)
                if d != d:
                    return RoadNetwork.get_closest_lane_index(self.network, position, heading)
                if d < best_d:
                    best_i, best_d = i, d
            if best_i < 0:  # every distance infinite: stock's argmin says lane 0
                return RoadNetwork.get_closest_lane_index(self.network, position, heading)
            return lanes[best_i][0]
        # fast_lanes' proof: a lane's distance is at least the distance to its box. Start
        # from the lane of ``hint`` (the vehicle's lane before it moved: usually the answer),
        # then evaluate only lanes whose box bound does not exceed the best distance so far.
        # The bound is at least max(dx, dy), so a lane with dx or dy above it is skipped
        # before the square root. A skipped lane has distance > the final best (best only
        # falls), and every lane that ties with the final best is evaluated: stock's argmin
        # and its first-index tie-break.
        first = self.position_of.get(hint, -1) if hint is not None else -1
        if first < 0:  # no hint (a vehicle being placed): the lane whose box is nearest
            first, nearest = 0, math.inf
            for i, (_, _, (xmin, ymin, xmax, ymax)) in enumerate(lanes):
                dx = xmin - px if px < xmin else (px - xmax if px > xmax else 0.0)
                dy = ymin - py if py < ymin else (py - ymax if py > ymax else 0.0)
                bound = dx * dx + dy * dy
                if bound < nearest:
                    first, nearest = i, bound
        best_i, best_d = first, distance_with_heading(lanes[first][1], px, py, h)
        if best_d != best_d:
            return RoadNetwork.get_closest_lane_index(self.network, position, heading)
        sqrt = math.sqrt
        for bound, i in self._cell_candidates(px, py):
            if bound > best_d:  # every later lane's bound is larger still
                break
            if i == first:
                continue
            _, g, (xmin, ymin, xmax, ymax) = lanes[i]
            dx = xmin - px if px < xmin else (px - xmax if px > xmax else 0.0)
            if dx > best_d:
                continue
            dy = ymin - py if py < ymin else (py - ymax if py > ymax else 0.0)
            if dy > best_d or sqrt(dx * dx + dy * dy) > best_d:
                continue
            d = distance_with_heading(g, px, py, h)
            if d != d:
                return RoadNetwork.get_closest_lane_index(self.network, position, heading)
            if d < best_d or (d == best_d and i < best_i):
                best_i, best_d = i, d
        return lanes[best_i][0]


def _direction(obj: Any) -> tuple[float, float]:
    heading = obj.heading
    return float(_cos(heading)), float(_sin(heading))


class NativeRoadMixin:
    """``act``, ``step`` and ``neighbour_vehicles`` of a ``Road``, natively (see the module)."""

    _native: _RoadCache

    # ------------------------------------------------------------ neighbours
    #: while :meth:`act` runs (no position moves): each vehicle's position as floats, and
    #: its lane coordinates per lane geometry, computed once (None outside ``act``)
    _xy_memo: dict[int, tuple[float, float]] | None = None
    _lc_memo: dict[tuple[int, int], tuple[float, float]] | None = None
    _others: list[tuple[Any, tuple[float, float]]] | None = None

    def _local(self, g: LaneGeometry, v: Any) -> tuple[float, float]:
        """``local_coordinates`` of ``v``'s position on lane ``g`` (memoised within act)."""
        memo = self._lc_memo
        if memo is None:
            p = v.position
            return local_coordinates(g, float(p[0]), float(p[1]))
        key = (id(g), id(v))
        found = memo.get(key)
        if found is None:
            xy = self._xy_memo.get(id(v))
            if xy is None:  # not on the road (a caller's own vehicle): not memoised
                p = v.position
                return local_coordinates(g, float(p[0]), float(p[1]))
            found = memo[key] = local_coordinates(g, *xy)
        return found

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
        """Stock's ``(front, rear)`` neighbours of ``vehicle`` on ``lane_index``."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        cache = self._native
        searched = cache.search_lanes(lane_index, bool(self.neighbour_vehicles_connected_lanes))
        s = self._local(searched[0][0], vehicle)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        xy, memo, others = self._xy_memo, self._lc_memo, self._others
        if others is None:  # outside act: stock's loop over vehicles and objects
            others = [(v, None) for v in self.vehicles + self.objects if not _is_landmark(v)]
        for v, found_xy in others:
            if v is vehicle:
                continue
            if found_xy is not None:
                px, py = found_xy
            else:
                p = v.position
                px, py = float(p[0]), float(p[1])
            for g, offset, (x0, y0, x1, y1) in searched:
                # outside fast_lanes' on_lane box: stock's on_lane is False (NaN is not outside)
                if px < x0 or px > x1 or py < y0 or py > y1:
                    continue
                if memo is None or found_xy is None or xy is None:
                    s_v, lat_v = local_coordinates(g, px, py)
                else:
                    key = (id(g), id(v))
                    found = memo.get(key)
                    if found is None:
                        found = memo[key] = local_coordinates(g, px, py)
                    s_v, lat_v = found
                if not on_lane(g, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
                break
        return v_front, v_rear

    # ------------------------------------------------------------------- IDM
    def _lane_distance(self, ego: Any, other: Any) -> float:
        g = self._native.of(ego.lane)
        return self._local(g, other)[0] - self._local(g, ego)[0]

    def _acceleration(self, idm: Any, ego: Any, front: Any) -> float:
        """``IDMVehicle.acceleration(ego, front)`` with ``idm``'s parameters."""
        if not ego or not _is_vehicle(ego):
            return 0
        target = getattr(ego, "target_speed", 0)
        if ego.lane and ego.lane.speed_limit is not None:
            target = _clip(target, 0, ego.lane.speed_limit)
        acceleration = idm.COMFORT_ACC_MAX * (
            1 - _power(max(ego.speed, 0) / abs(_not_zero(target)), idm.DELTA)
        )
        if front:
            d = self._lane_distance(ego, front)
            acceleration -= idm.COMFORT_ACC_MAX * _power(
                self._desired_gap(idm, ego, front) / _not_zero(d), 2
            )
        return acceleration

    @staticmethod
    def _desired_gap(idm: Any, ego: Any, front: Any) -> float:
        d0 = idm.DISTANCE_WANTED
        tau = idm.TIME_WANTED
        ab = -idm.COMFORT_ACC_MAX * idm.COMFORT_ACC_MIN
        ec, es = _direction(ego)
        fc, fs = _direction(front)
        ev, fv = ego.speed, front.speed
        # np.dot(ego.velocity - front.velocity, ego.direction), velocity = speed * direction
        dv = (ev * ec - fv * fc) * ec + (ev * es - fv * fs) * es
        return d0 + ev * tau + ev * dv / (2 * math.sqrt(ab))

    def _steering_control(self, v: Any, target_lane_index: Any) -> float:
        g = self._native.of(self.network.get_lane(target_lane_index))
        lon, lat = self._local(g, v)
        speed = v.speed
        lane_future_heading = heading_at(g, lon + speed * v.TAU_PURSUIT)
        lateral_speed_command = -v.KP_LATERAL * lat
        heading_command = _arcsin(_clip(lateral_speed_command / _not_zero(speed), -1, 1))
        heading_ref = lane_future_heading + _clip(float(heading_command), -np.pi / 4, np.pi / 4)
        heading_rate_command = v.KP_HEADING * wrap_to_pi(heading_ref - float(v.heading))
        slip_angle = _arcsin(
            _clip(v.LENGTH / 2 / _not_zero(speed) * heading_rate_command, -1, 1)
        )
        steering_angle = float(_arctan(2 * _tan(slip_angle)))
        return float(_clip(steering_angle, -v.MAX_STEERING_ANGLE, v.MAX_STEERING_ANGLE))

    def _change_lane_policy(self, v: Any) -> None:
        """``IDMVehicle.change_lane_policy()``: stock's steps, MOBIL's IDM terms native."""
        if v.lane_index != v.target_lane_index:  # a change under way: stock code (rare)
            v.change_lane_policy()
            return
        if not v.LANE_CHANGE_DELAY < v.timer:  # utils.do_every
            return
        v.timer = 0
        network = self.network
        for lane_index in network.side_lanes(v.lane_index):
            if not network.get_lane(lane_index).is_reachable_from(v.position):
                continue
            if abs(v.speed) < 1:  # np.abs of a float
                continue
            if self._mobil(v, lane_index):
                v.target_lane_index = lane_index

    def _mobil(self, v: Any, lane_index: Any) -> bool:
        """``IDMVehicle.mobil(lane_index)`` with :meth:`_acceleration` for ``v.acceleration``."""
        accel = self._acceleration
        new_preceding, new_following = self.neighbour_vehicles(v, lane_index)
        new_following_a = accel(v, new_following, new_preceding)
        new_following_pred_a = accel(v, new_following, v)
        if new_following_pred_a < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
        old_preceding, old_following = self.neighbour_vehicles(v)
        self_pred_a = accel(v, v, new_preceding)
        if v.route and v.route[0][2] is not None:
            if np.sign(lane_index[2] - v.target_lane_index[2]) != np.sign(
                v.route[0][2] - v.target_lane_index[2]
            ) or self_pred_a < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                return False
        else:
            self_a = accel(v, v, old_preceding)
            old_following_a = accel(v, old_following, v)
            old_following_pred_a = accel(v, old_following, old_preceding)
            jerk = (
                self_pred_a
                - self_a
                + v.POLITENESS
                * (
                    new_following_pred_a
                    - new_following_a
                    + old_following_pred_a
                    - old_following_a
                )
            )
            if jerk < v.LANE_CHANGE_MIN_ACC_GAIN:
                return False
        return True

    def _idm_act(self, v: Any) -> None:
        """``IDMVehicle.act()``."""
        if v.crashed:
            return
        # follow_road: lane.after_end(position) with the native longitudinal coordinate
        g = self._native.of(self.network.get_lane(v.target_lane_index))
        lon = self._local(g, v)[0]
        if lon > g.length - g.vehicle_length / 2:
            v.target_lane_index = self.network.next_lane(
                v.target_lane_index, route=v.route, position=v.position,
                np_random=self.np_random,
            )
        if v.enable_lane_change:
            self._change_lane_policy(v)
        action = {}
        steering = self._steering_control(v, v.target_lane_index)
        action["steering"] = _clip(steering, -v.MAX_STEERING_ANGLE, v.MAX_STEERING_ANGLE)
        front, _rear = self.neighbour_vehicles(v, v.lane_index)
        acceleration = self._acceleration(v, v, front)
        if v.lane_index != v.target_lane_index:
            front, _rear = self.neighbour_vehicles(v, v.target_lane_index)
            acceleration = min(acceleration, self._acceleration(v, v, front))
        action["acceleration"] = _clip(acceleration, -v.ACC_MAX, v.ACC_MAX)
        v.action = action  # Vehicle.act(action): a non-empty dict is stored

    # ------------------------------------------------------------ kinematics
    def _vehicle_step(self, v: Any, dt: float) -> None:
        """``Vehicle.step(dt)`` (an IDMVehicle's timer is advanced by the caller)."""
        action = v.action
        speed = v.speed
        if v.crashed:  # clip_actions
            action["steering"] = 0
            action["acceleration"] = -1.0 * speed
        steering = action["steering"] = float(action["steering"])
        acceleration = action["acceleration"] = float(action["acceleration"])
        if speed > v.MAX_SPEED:
            acceleration = action["acceleration"] = min(acceleration, 1.0 * (v.MAX_SPEED - speed))
        elif speed < v.MIN_SPEED:
            acceleration = action["acceleration"] = max(acceleration, 1.0 * (v.MIN_SPEED - speed))
        beta = _arctan(1 / 2 * _tan(steering))
        heading = v.heading
        moved = heading + beta
        pos = v.position
        x = float(pos[0]) + speed * float(_cos(moved)) * dt
        y = float(pos[1]) + speed * float(_sin(moved)) * dt
        if v.impact is not None:
            x = x + float(v.impact[0])
            y = y + float(v.impact[1])
            v.crashed = True
            v.impact = None
        pos[0] = x  # in place, as stock's ``position +=``: other references see it
        pos[1] = y
        v.heading = heading + speed * _sin(beta) / (v.LENGTH / 2) * dt
        v.speed = speed + acceleration * dt
        # on_state_update
        v.lane_index = self._native.closest_lane_index(pos, v.heading, v.lane_index)
        v.lane = self.network.get_lane(v.lane_index)

    # ------------------------------------------------------------------ road
    def act(self) -> None:
        """Decide the actions of each entity on the road (stock order).

        No stock ``act`` of a ``Vehicle`` or ``IDMVehicle`` moves anything, so while
        only those are on the road, positions are read once and lane coordinates
        computed once per (lane, vehicle) (the same floats from the same calls).
        """
        vehicles = self.vehicles
        frozen = all(type(v) is IDMVehicle or type(v) is Vehicle for v in vehicles)
        if frozen:
            xy = self._xy_memo = {id(v): (float(v.position[0]), float(v.position[1]))
                                  for v in vehicles + self.objects}
            self._lc_memo = {}
            # what neighbour_vehicles loops over: vehicles and objects but landmarks, in order
            self._others = [(v, xy[id(v)]) for v in vehicles + self.objects if not _is_landmark(v)]
        try:
            for vehicle in vehicles:
                kind = type(vehicle)
                if kind is IDMVehicle:
                    self._idm_act(vehicle)
                else:
                    vehicle.act()
        finally:
            self._xy_memo = self._lc_memo = self._others = None

    def step(self, dt: float) -> None:
        """Step the dynamics of each entity, then collisions, as ``Road.step``."""
        for vehicle in self.vehicles:
            kind = type(vehicle)
            if kind is IDMVehicle:
                vehicle.timer += dt
                self._vehicle_step(vehicle, dt)
            elif kind is Vehicle:
                self._vehicle_step(vehicle, dt)
            else:
                vehicle.step(dt)
        vehicles, objects = self.vehicles, self.objects
        for i, vehicle in enumerate(vehicles):
            p = vehicle.position
            x, y = float(p[0]), float(p[1])
            reach = vehicle.diagonal
            ahead = vehicle.speed * dt
            for other in vehicles[i + 1:]:
                q = other.position
                d0 = float(q[0]) - x
                d1 = float(q[1]) - y
                # RoadObject._is_colliding's pre-check, computed as stock computes it
                if math.sqrt(d0 * d0 + d1 * d1) > (reach + other.diagonal) / 2 + ahead:
                    continue
                vehicle.handle_collisions(other, dt)
            for other in objects:
                vehicle.handle_collisions(other, dt)


class NativeRoadNetwork(IndexedRoadNetwork):
    """fast_lanes' ``IndexedRoadNetwork`` whose closest-lane look-up is the native one.

    ``get_closest_lane_index`` is :meth:`_RoadCache.closest_lane_index` (stock's
    argmin and tie-break, stock's float operations; the one every native vehicle
    step uses), so vehicles placed at a reset find their lane natively too. The
    cache is built at the first look-up and rebuilt whenever the index is (after
    ``add_lane`` or ``invalidate``); the roads on this network share it.
    """

    _native: _RoadCache | None = None

    def native_cache(self) -> _RoadCache:
        """The :class:`_RoadCache` of the current lanes (rebuilt with the index)."""
        index = self._index()
        cache = self._native
        if cache is None or cache.index is not index:
            cache = self._native = _RoadCache(self)
        return cache

    def invalidate(self) -> None:
        super().invalidate()
        self._native = None

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> Any:
        return self.native_cache().closest_lane_index(position, heading)


def install_native_network(network: Any) -> bool:
    """Switch fast_lanes' ``IndexedRoadNetwork`` ``network`` to :class:`NativeRoadNetwork`.

    Only an exact ``IndexedRoadNetwork`` whose lanes all have native geometry is
    switched (its class, in place; the graph and lanes are not touched). Returns
    whether ``network`` is native now.
    """
    if type(network) is NativeRoadNetwork:
        return True
    if type(network) is not IndexedRoadNetwork:
        return False
    try:
        cache = _RoadCache(network)
    except ValueError:
        return False
    network.__class__ = NativeRoadNetwork
    network._native = cache
    return True


class NativeRoad(NativeRoadMixin, Road):
    """highway-env's ``Road`` with the native simulation."""


class NativeIndexedRoad(NativeRoadMixin, IndexedRoad):
    """fast_lanes' ``IndexedRoad`` with the native simulation."""


#: The road classes :func:`install_native` switches, and what to.
NATIVE_ROADS: dict[type, type] = {Road: NativeRoad, IndexedRoad: NativeIndexedRoad}


def install_native(road: Any) -> bool:
    """Switch ``road`` to the native simulation; return whether it was switched.

    Only a stock ``Road`` (or fast_lanes' ``IndexedRoad``) whose lanes are all
    stock ``StraightLane``/``CircularLane`` and that records no history is
    switched (its class is swapped in place; no state changes). Call after the
    road and its vehicles are made (every reset makes a new road).
    """
    if road is None or type(road) not in NATIVE_ROADS or road.record_history:
        return False
    network = road.network
    try:
        # a NativeRoadNetwork's cache is the one of its current lanes (kept across resets
        # that reuse the network, rebuilt when its lanes change)
        cache = (network.native_cache() if isinstance(network, NativeRoadNetwork)
                 else _RoadCache(network))
    except ValueError:
        return False
    road._native = cache
    road.__class__ = NATIVE_ROADS[type(road)]
    return True
