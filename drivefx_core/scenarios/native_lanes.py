"""Exact scalar lane geometry for the native simulation backend (project issue #25).

highway-env's ``StraightLane`` and ``CircularLane`` answer every geometric
question with small numpy arrays (``position - start``, ``np.dot``,
``np.linalg.norm``) and numpy scalars; each call costs microseconds of
interpreter and array overhead for a handful of float operations. This module
keeps each lane's parameters as Python floats (:class:`LaneGeometry`, built
once per lane) and evaluates the *same* IEEE double operations in the *same*
order, so every answer equals stock's bit for bit:

* ``+ - * /``, comparisons and ``sqrt`` are correctly rounded in Python and
  numpy alike; ``np.dot`` of two 2-vectors is ``a0*b0 + a1*b1`` and
  ``np.linalg.norm`` of a 2-vector is ``sqrt(d0*d0 + d1*d1)`` (numpy computes
  ``sqrt(x.dot(x))``); Python's float ``%`` and numpy's ``remainder`` are both
  ``fmod`` with the same sign fix-up.
* transcendental functions are *not* replaced: on this stack ``math.atan2``,
  ``math.asin``, ``math.atan``, ``math.tan`` and ``pow`` differ from numpy's
  (SIMD) kernels in the last bit for a few percent of inputs (measured), so
  the native code calls the numpy ufunc that stock calls (``np.arctan2`` on
  Python floats costs 0.3 us, still far below stock's array overhead).

Only the two exact lane types are covered; :func:`geometry_of` returns None
for any other lane (sine, poly, user lanes), and the backend then leaves the
whole road to stock code.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from highway_env.road.lane import CircularLane, StraightLane

STRAIGHT, CIRCULAR = 0, 1

_atan2 = np.arctan2
_PI = np.pi  # == math.pi; stock's utils.wrap_to_pi uses np.pi
_TWO_PI = 2 * np.pi


class LaneGeometry(NamedTuple):
    """One lane's parameters as floats (fields unused by a kind are 0)."""

    kind: int
    x0: float  # StraightLane: start; CircularLane: center
    y0: float
    dx: float  # StraightLane: direction
    dy: float
    lx: float  # StraightLane: direction_lateral
    ly: float
    heading: float  # StraightLane: its constant heading
    radius: float  # CircularLane
    start_phase: float
    direction: int  # CircularLane: +1 clockwise, -1 counter-clockwise
    length: float
    width: float
    vehicle_length: float  # the lane's VEHICLE_LENGTH (on_lane, after_end margins)
    lane: Any


def geometry_of(lane: Any) -> LaneGeometry | None:
    """The :class:`LaneGeometry` of a stock ``StraightLane``/``CircularLane``, else None."""
    kind = type(lane)
    if kind is StraightLane:
        return LaneGeometry(
            STRAIGHT, float(lane.start[0]), float(lane.start[1]),
            float(lane.direction[0]), float(lane.direction[1]),
            float(lane.direction_lateral[0]), float(lane.direction_lateral[1]),
            float(lane.heading), 0.0, 0.0, 0, float(lane.length), float(lane.width),
            float(lane.VEHICLE_LENGTH), lane,
        )
    if kind is CircularLane and lane.direction in (1, -1):
        return LaneGeometry(
            CIRCULAR, float(lane.center[0]), float(lane.center[1]), 0.0, 0.0, 0.0, 0.0, 0.0,
            float(lane.radius), float(lane.start_phase), int(lane.direction),
            float(lane.length), float(lane.width), float(lane.VEHICLE_LENGTH), lane,
        )
    return None


def wrap_to_pi(x: float) -> float:
    """highway-env's ``utils.wrap_to_pi`` on a float (same ``%`` semantics as numpy)."""
    return ((x + _PI) % _TWO_PI) - _PI


def local_coordinates(g: LaneGeometry, px: float, py: float) -> tuple[float, float]:
    """``lane.local_coordinates((px, py))``: (longitudinal, lateral) as floats."""
    d0 = px - g.x0
    d1 = py - g.y0
    if g.kind == STRAIGHT:
        return d0 * g.dx + d1 * g.dy, d0 * g.lx + d1 * g.ly
    phi = float(_atan2(d1, d0))
    phi = g.start_phase + wrap_to_pi(phi - g.start_phase)
    r = math.sqrt(d0 * d0 + d1 * d1)
    return g.direction * (phi - g.start_phase) * g.radius, g.direction * (g.radius - r)


def heading_at(g: LaneGeometry, longitudinal: float) -> float:
    """``lane.heading_at(longitudinal)``."""
    if g.kind == STRAIGHT:
        return g.heading
    phi = g.direction * longitudinal / g.radius + g.start_phase
    return phi + _PI / 2 * g.direction


def on_lane(g: LaneGeometry, longitudinal: float, lateral: float, margin: float = 0) -> bool:
    """``lane.on_lane(position, longitudinal, lateral, margin)``."""
    return (
        abs(lateral) <= g.width / 2 + margin
        and -g.vehicle_length <= longitudinal < g.length + g.vehicle_length
    )


def distance_with_heading(g: LaneGeometry, px: float, py: float, heading: float | None) -> float:
    """``lane.distance_with_heading((px, py), heading)`` (heading weight 1)."""
    s, r = local_coordinates(g, px, py)
    if heading is None:
        return abs(r) + max(s - g.length, 0) + max(0 - s, 0)
    angle = abs(wrap_to_pi(heading - heading_at(g, s)))
    return abs(r) + max(s - g.length, 0) + max(0 - s, 0) + 1.0 * angle
