"""What a reset rebuilds identically, kept and reused exactly (issue #25).

One job: reuse across resets. Two things every highway-env reset makes anew
although they come out the same: the road network and the gymnasium spaces.

**The road network.**
highway-env's racetrack builds the same 18 lanes and ``RoadNetwork`` at every
reset (``RacetrackEnv._make_road``: fixed coordinates, no config key, no random
draw), and drivefx then rebuilds everything derived from them: fast_lanes'
lane index and boxes, the native backend's lane geometries, the road
painter's memo key. A :class:`TrackCache` keeps the network of an env's first
reset and hands the *same* network (its lanes, index and native caches) to the
next reset when nothing that makes it has changed; the ``Road`` itself (its
vehicles, RNG and settings) is still made anew by the caller at every reset.

Reuse is keyed on everything the network depends on (:func:`road_key`: the
function that builds it and the highway-env classes it calls, the env's
``fast_lanes`` and ``backend``) and checked against the network's contents
(:func:`network_state` / :func:`unchanged`: the graph's dicts and lists, every
lane and each of its attributes by identity, the bytes of its arrays,
``reversed_lane_indices``): a network edited since it was built (a lane
widened, moved or added, by hand or by another module) is never reused; the
env builds a fresh one with stock code. Nothing random is drawn while a
network is built, so reusing it leaves the env's RNG stream as stock's.

**The spaces.** ``define_spaces`` runs twice per reset and builds three
gymnasium ``Box`` es each time (~50 us each: checks and broadcasts).
:func:`fresh_box` returns a new ``Box`` equal in every attribute to the one
the same constructor call makes (its arrays copied, its RNG unseeded, as a new
space's is), copied from a template built once by that call.
"""

from __future__ import annotations

import enum
import operator
from typing import Any

import numpy as np

#: attribute values that cannot change in place (a rebinding is seen by identity)
_IMMUTABLE = (int, float, complex, str, bytes, bool, type(None), np.generic, enum.Enum)


def _value_state(value: Any) -> Any:
    """What to compare ``value`` with later, beyond its identity; _UNKNOWN if it cannot be."""
    if isinstance(value, _IMMUTABLE):
        return None
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            return _UNKNOWN
        return ("array", value.dtype.str, value.shape, value.tobytes())
    # line_types: a tuple or a list of LineType ints
    if isinstance(value, list | tuple) and all(isinstance(v, _IMMUTABLE) for v in value):
        return ("sequence", tuple(value))
    return _UNKNOWN


_UNKNOWN = object()


def network_state(network: Any) -> tuple | None:
    """A snapshot of ``network``'s graph and lanes for :func:`unchanged` (None: not possible).

    The graph's dicts and lists and every lane are kept by identity, with each lane
    attribute's value (by identity) and, for arrays and lists that can change in
    place, a copy of their contents. Caches a network keeps about itself
    (fast_lanes' index, the native lane geometries, the road painter) are left
    out: they are derived from the graph and rebuilt with it.
    """
    graph = network.graph
    structure, lanes_state, arrays, sequences = [], [], [], []
    for _from, to_dict in graph.items():
        for _to, lanes in to_dict.items():
            structure.append((_from, _to, to_dict, lanes, tuple(lanes)))
            for lane in lanes:
                d = vars(lane)
                for v in d.values():
                    extra = _value_state(v)
                    if extra is _UNKNOWN:
                        return None
                    if extra is not None and extra[0] == "array":
                        arrays.append((v, *extra[1:]))
                    elif extra is not None:
                        sequences.append((v, extra[1]))
                lanes_state.append((lane, type(lane), d, tuple(d), tuple(d.values())))
    reversed_indices = getattr(network, "reversed_lane_indices", None)
    return (type(network), graph, tuple(graph), tuple(len(d) for d in graph.values()),
            structure, lanes_state, arrays, sequences,
            None if reversed_indices is None else frozenset(reversed_indices))


def unchanged(network: Any, state: tuple) -> bool:
    """Whether ``network`` holds what it held when ``state = network_state(network)`` was taken."""
    cls, graph, froms, sizes, structure, lanes_state, arrays, sequences, reversed_indices = state
    if type(network) is not cls or network.graph is not graph or tuple(graph) != froms:
        return False
    if tuple(len(d) for d in graph.values()) != sizes:
        return False
    for _from, _to, to_dict, lanes, members in structure:
        if graph.get(_from) is not to_dict or to_dict.get(_to) is not lanes:
            return False
        if len(lanes) != len(members) or not all(map(operator.is_, lanes, members)):
            return False
    for lane, kind, d, keys, values in lanes_state:
        if type(lane) is not kind or vars(lane) is not d or len(d) != len(keys):
            return False
        if tuple(d) != keys or not all(map(operator.is_, d.values(), values)):
            return False
    for array, dtype, shape, data in arrays:
        if array.tobytes() != data or array.shape != shape or array.dtype.str != dtype:
            return False
    for seq, copy in sequences:
        if tuple(seq) != copy:
            return False
    now_reversed = getattr(network, "reversed_lane_indices", None)
    return (None if now_reversed is None else frozenset(now_reversed)) == reversed_indices


class TrackCache:
    """One env's road network kept for the next reset (see the module docstring)."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.network: Any = None
        self.state: tuple | None = None
        self.extra: Any = None
        self.hits = 0
        self.builds = 0

    def get(self, key: tuple) -> tuple[Any, Any] | None:
        """``(network, extra)`` stored under ``key`` if its contents are unchanged, else None."""
        if self.network is None or key != self.key:
            return None
        if not unchanged(self.network, self.state):
            self.clear()
            return None
        self.hits += 1
        return self.network, self.extra

    def put(self, key: tuple, network: Any, extra: Any = None) -> None:
        """Keep ``network`` (as it is now) for resets with the same ``key``."""
        self.builds += 1
        state = network_state(network)
        if state is None:  # a lane attribute that could change unseen: never reused
            self.clear()
            return
        self.key, self.network, self.state, self.extra = key, network, state, extra

    def clear(self) -> None:
        self.key = self.network = self.state = self.extra = None


def road_key(builder: Any, module: Any, names: tuple[str, ...], *settings: Any) -> tuple:
    """The reuse key of a network made by ``builder`` (a function) in ``module``.

    ``names``: the module globals ``builder`` calls (the objects themselves, compared
    by identity: a patched ``StraightLane`` or ``RoadNetwork`` makes another network);
    ``settings``: the env settings that change what is built on top of it.
    """
    return (builder, *(getattr(module, name, None) for name in names), *settings)


#: Box templates by their constructor arguments; bounded
_BOXES: dict[tuple, Any] = {}
_BOXES_SIZE = 64


def fresh_box(low: Any, high: Any, shape: tuple, dtype: Any) -> Any:
    """``gymnasium.spaces.Box(low, high, shape=shape, dtype=dtype)`` for scalar bounds, faster.

    The first call per arguments builds the Box with that very call and keeps it as
    a template; every call returns a new object with the template's attributes,
    its arrays copied and ``_np_random`` None (unseeded: the first ``sample()``
    seeds from entropy, as a new space's does). Arguments other than Python or
    numpy scalars and an int tuple shape go straight to the constructor.
    """
    from gymnasium import spaces

    scalar = (int, float, np.integer, np.floating)
    if not (isinstance(low, scalar) and isinstance(high, scalar) and isinstance(shape, tuple)
            and all(type(d) is int for d in shape)):
        return spaces.Box(low, high, shape=shape, dtype=dtype)
    key = (spaces.Box, type(low), repr(low), type(high), repr(high), shape, np.dtype(dtype).str)
    template = _BOXES.get(key)
    if template is None:
        template = spaces.Box(low, high, shape=shape, dtype=dtype)
        if len(_BOXES) >= _BOXES_SIZE:
            _BOXES.clear()
        _BOXES[key] = template
    box = object.__new__(type(template))
    state = dict(vars(template))
    for name, value in state.items():
        if isinstance(value, np.ndarray):
            state[name] = value.copy()
    state["_np_random"] = None
    box.__dict__.update(state)
    return box
