"""Fast, pixel-exact grey observations for the drivefx scenarios (project issue #5).

One job: drawing one grey observation frame with highway-env's pixels, faster. Its
parts are the stages of that one frame, in order (the road, the vehicles, the grey
conversion and the frame stack) and share the frame's surface, its pixel
conversions and the memo discipline (keyed on exactly what stock draws from); none
is used without the others.

Stock highway-env redraws the whole road every frame: ``RoadGraphics.display``
walks every lane, computes ~55 stripe positions per lane side one by one in
Python (``lane.position``, ``vec2pix``) and calls ``pygame.draw.line`` for each,
although nearly all of them are off screen and the road never changes within
an episode: ~55-60 % of a racetrack step. ``GrayscaleObservation`` then copies
the surface and converts it with a float64 ``np.dot``.

This module draws the *same pixels* with much less work:

* :class:`StaticRoad` (built once per road geometry and memoised across resets,
  since every reset rebuilds an identical road) holds each lane side's line
  style and lane parameters, and each lane's world bounding box over every
  stripe stock can draw.
* :meth:`StaticRoad.paint` replaces ``RoadGraphics.display``. Lanes whose box
  misses the view are skipped (stock draws them entirely off screen). For the
  others it takes stock's stripe window (``s0`` from stock's
  ``lane.local_coordinates(surface.origin)``, so the stripe phase and the set
  of stripes are stock's), evaluates stock's stripe, clipping and
  ``lane.position`` expressions vectorised with the same float operations in
  the same order (``StraightLane``, ``SineLane``, ``CircularLane``), converts
  to pixels as ``WorldSurface.pos2pix`` does (``int`` of ``(x - origin) *
  scaling``, truncation toward zero, the origin follows the ego) and calls
  ``pygame.draw.line`` with stock's endpoints and width for every stripe that
  can touch the surface. Lines are opaque, one colour and not anti-aliased, so
  order does not matter and a skipped line would have drawn nothing.
  ``CONTINUOUS_LINE`` sides and lanes of other types are drawn by stock code.
* :class:`FastEnvViewer` is highway-env's ``EnvViewer`` with that painter;
  vehicles, road objects and everything else dynamic are drawn by stock code.
* :class:`FastGrayscaleObservation` converts to grey with integers when that is
  exact: for non-negative weights that are multiples of 1/256 (the drivefx
  weights (0.5, 0.5, 0) are) every product and sum of stock's float64 dot is
  exact, so ``sum(k_i * c_i) >> 8`` gives stock's bytes. Other weights use
  stock's conversion.

Frames are bit-identical to stock rendering (``tests/test_fast_render.py``
compares them step by step, and road-only frames at random and pixel-aligned
origins). Switched on by the env config key ``fast_render`` (``True`` in every
drivefx scenario; docs/scenarios.md, "Fast rendering"). Only the observation
viewer changes: ``env.render()`` stays stock.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
import pygame
from highway_env.envs.common.graphics import EnvViewer, ObservationGraphics
from highway_env.envs.common.observation import GrayscaleObservation
from highway_env.road.graphics import LaneGraphics, RoadGraphics, WorldSurface
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.vehicle.graphics import VehicleGraphics

from drivefx_core.scenarios.native_lanes import geometry_of, local_coordinates
from drivefx_core.scenarios.options import config_flag

#: Env config key that switches fast rendering on.
FAST_RENDER_KEY = "fast_render"

#: Static road geometries kept per process (one per distinct road and stripe style).
MEMO_SIZE = 16
_MEMO: OrderedDict[tuple, StaticRoad] = OrderedDict()
#: stripe windows whose world segments a StaticRoad keeps (a few KB each)
SEGMENT_MEMO_SIZE = 4096


def _lanes(road: Any) -> list[AbstractLane]:
    """Every lane of ``road`` in stock ``RoadGraphics.display`` order."""
    graph = road.network.graph
    return [lane for tos in graph.values() for lanes in tos.values() for lane in lanes]


def _stripe_style() -> tuple[float, float, float]:
    return (LaneGraphics.STRIPE_SPACING, LaneGraphics.STRIPE_LENGTH, LaneGraphics.STRIPE_WIDTH)


def _lane_signature(lane: AbstractLane) -> tuple | None:
    """Hashable geometry of a lane of a known, fully described type (else None)."""
    kind = type(lane)
    common = (float(lane.width), tuple(int(t) for t in lane.line_types), float(lane.length))
    if kind is StraightLane:
        return ("straight", *map(float, lane.start), *map(float, lane.end), *common)
    if kind is SineLane:
        return (
            "sine",
            *map(float, lane.start),
            *map(float, lane.end),
            float(lane.amplitude),
            float(lane.pulsation),
            float(lane.phase),
            *common,
        )
    if kind is CircularLane:
        return (
            "circular",
            *map(float, lane.center),
            float(lane.radius),
            float(lane.start_phase),
            float(lane.end_phase),
            bool(lane.clockwise),
            *common,
        )
    return None


def road_signature(lanes: list[AbstractLane]) -> tuple | None:
    """Hashable geometry of a whole road (None if a lane type is not known here)."""
    parts = []
    for lane in lanes:
        sig = _lane_signature(lane)
        if sig is None:
            return None
        parts.append(sig)
    return (_stripe_style(), tuple(parts))


_STRAIGHT, _SINE, _CIRCULAR = 0, 1, 2
_KINDS = {StraightLane: _STRAIGHT, SineLane: _SINE, CircularLane: _CIRCULAR}


class StaticRoad:
    """Static stripe data of one road, and a painter equal to ``RoadGraphics.display``.

    Built once per road geometry: per lane side, its line style and lane
    parameters, and per lane the world bounding box of every stripe stock can
    draw (used to skip lanes that cannot reach the view). Every frame, the
    stripes of the lanes near the view are computed from stock's own window
    (``s0`` from ``lane.local_coordinates(surface.origin)``) with stock's float
    expressions, vectorised, so their pixels are stock's.
    """

    def __init__(self, lanes: list[AbstractLane]) -> None:
        spacing, stripe_length, _ = _stripe_style()
        self.lanes = list(lanes)
        self.spacing, self.stripe_length = spacing, stripe_length
        #: lanes of other types: drawn by stock ``LaneGraphics.display`` every frame
        self.fallback_lanes: list[int] = []
        #: CONTINUOUS_LINE sides (one line whose ends follow the window): stock code
        self.line_sides: dict[int, list[int]] = {}
        side_lane, side_kind, extent, lat, length, params = [], [], [], [], [], []
        n_lanes = len(self.lanes)
        bbox_lo = np.full((n_lanes, 2), np.inf)
        bbox_hi = np.full((n_lanes, 2), -np.inf)
        for i, lane in enumerate(self.lanes):
            kind = _KINDS.get(type(lane))
            if kind is None:
                self.fallback_lanes.append(i)
                continue
            lane_length = float(lane.length)
            for side in range(2):
                line_type = lane.line_types[side]
                if line_type == LineType.CONTINUOUS_LINE:
                    self.line_sides.setdefault(i, []).append(side)
                    continue
                if line_type == LineType.STRIPED:
                    ext = stripe_length  # LaneGraphics.striped_line
                elif line_type == LineType.CONTINUOUS:
                    ext = spacing  # LaneGraphics.continuous_curve: chords one spacing long
                else:
                    continue
                side_lat = (side - 0.5) * lane.width_at(0.0)  # constant for these lane types
                side_lane.append(i)
                side_kind.append(kind)
                extent.append(ext)
                lat.append(side_lat)
                length.append(lane_length)
                params.append(self._params(lane, kind))
                # every stripe this side can ever show: its stock endpoints, for the box
                for j in range(int(np.ceil(lane_length / spacing)) + 1 if lane_length > 0 else 0):
                    s_start = min(max(j * spacing, 0.0), lane_length)
                    s_end = min(max(j * spacing + ext, 0.0), lane_length)
                    if abs(s_start - s_end) > 0.5 * stripe_length:
                        for s in (s_start, s_end):
                            point = np.asarray(lane.position(s, side_lat), dtype=float)
                            bbox_lo[i] = np.minimum(bbox_lo[i], point)
                            bbox_hi[i] = np.maximum(bbox_hi[i], point)
        # stripe ends drawn per frame differ from these by float rounding at most
        self.bbox_lo, self.bbox_hi = bbox_lo - 1e-6, bbox_hi + 1e-6
        self.striped_lanes = np.flatnonzero(np.isfinite(bbox_lo[:, 0]))
        #: ``(lane, xmin, ymin, xmax, ymax)`` of the striped lanes, as floats, in lane order
        self.boxes = [(int(i), *map(float, self.bbox_lo[i]), *map(float, self.bbox_hi[i]))
                      for i in self.striped_lanes]
        self.line_lanes = sorted(self.line_sides)
        self.side_lane = np.asarray(side_lane, dtype=np.int64)
        self.side_kind = np.asarray(side_kind, dtype=np.int64)
        self.extent = np.asarray(extent, dtype=np.float64)
        self.lat = np.asarray(lat, dtype=np.float64)
        self.length = np.asarray(length, dtype=np.float64)
        self.params = np.asarray(params, dtype=np.float64).reshape(len(side_lane), 9)
        self._steps: dict[int, np.ndarray] = {}
        self._segments: OrderedDict[tuple, np.ndarray] = OrderedDict()
        #: native geometry of each lane (None: stock ``local_coordinates``)
        self.geometry = [geometry_of(lane) for lane in self.lanes]

    @staticmethod
    def _params(lane: AbstractLane, kind: int) -> list[float]:
        if kind == _CIRCULAR:
            return [
                *map(float, lane.center),
                float(lane.radius),
                float(lane.direction),
                float(lane.start_phase),
                0.0,
                0.0,
                0.0,
                0.0,
            ]
        amp, puls, phase = (
            (float(lane.amplitude), float(lane.pulsation), float(lane.phase))
            if kind == _SINE
            else (0.0, 0.0, 0.0)
        )
        return [
            *map(float, lane.start),
            *map(float, lane.direction),
            *map(float, lane.direction_lateral),
            amp,
            puls,
            phase,
        ]

    def _positions(self, kind: int, p: np.ndarray, s: np.ndarray, lat: np.ndarray):
        """World (x, y) of lane coordinates (s, lat): stock ``lane.position``, vectorised.

        Same float operations in the same order as highway-env's
        ``StraightLane``/``SineLane``/``CircularLane.position``.
        """
        if kind == _CIRCULAR:
            cx, cy, radius, direction, start_phase = (p[:, k : k + 1] for k in range(5))
            phi = direction * s / radius + start_phase
            r = radius - lat * direction
            return cx + r * np.cos(phi), cy + r * np.sin(phi)
        sx, sy, dx, dy, lx, ly, amp, puls, phase = (p[:, k : k + 1] for k in range(9))
        if kind == _SINE:
            lat = lat + amp * np.sin(puls * s + phase)
        return sx + s * dx + lat * lx, sy + s * dy + lat * ly

    def _world_segments(self, near: list[int], s0: dict[int, float], stripes_count: int) -> np.ndarray:
        """World ends ``(x0, y0, x1, y1)`` of every stripe stock draws for the lanes ``near``.

        They depend on the stripe windows ``s0`` only (not on the origin's fraction), so they
        are computed once per window set and kept (:data:`SEGMENT_MEMO_SIZE`); the same
        arrays, from the same float expressions, as computing them every frame.
        """
        key = (stripes_count, tuple(near), tuple([s0[i] for i in near]))
        memo = self._segments
        world = memo.get(key)
        if world is not None:
            memo.move_to_end(key)
            return world
        windows = np.zeros(len(self.lanes))
        for i, value in s0.items():
            windows[i] = value
        s0 = windows
        steps = self._steps.get(stripes_count)
        if steps is None:
            steps = self._steps[stripes_count] = np.arange(stripes_count) * self.spacing
        near_mask = np.zeros(len(self.lanes), dtype=bool)
        near_mask[near] = True
        chosen = near_mask[self.side_lane]
        segments: list[np.ndarray] = []
        for kind in (_STRAIGHT, _SINE, _CIRCULAR):
            idx = np.flatnonzero(chosen & (self.side_kind == kind))
            if not len(idx):
                continue
            # stock striped_line / continuous_curve and draw_stripes, for many sides at once
            starts = s0[self.side_lane[idx]][:, None] + steps
            ends = starts + self.extent[idx][:, None]
            lane_length = self.length[idx][:, None]
            starts = np.clip(starts, 0, lane_length)
            ends = np.clip(ends, 0, lane_length)
            drawn = np.abs(starts - ends) > 0.5 * self.stripe_length
            lat = self.lat[idx][:, None]
            p = self.params[idx]
            x0, y0 = self._positions(kind, p, starts, lat)
            x1, y1 = self._positions(kind, p, ends, lat)
            segments.append(np.stack([x0[drawn], y0[drawn], x1[drawn], y1[drawn]], axis=1))
        world = np.concatenate(segments) if len(segments) > 1 else segments[0]
        world.setflags(write=False)
        memo[key] = world
        while len(memo) > SEGMENT_MEMO_SIZE:
            memo.popitem(last=False)
        return world

    # ----------------------------------------------------------------- paint
    def paint(self, surface: Any) -> int:
        """Draw the road on ``surface`` as ``RoadGraphics.display`` does; return lines drawn."""
        surface.fill(surface.GREY)
        width_px, height_px = surface.get_width(), surface.get_height()
        scaling = surface.scaling
        origin = surface.origin
        spacing = self.spacing
        stripes_count = int(2 * (height_px + width_px) / (spacing * scaling))
        line_width = max(surface.pix(LaneGraphics.STRIPE_WIDTH), 1)
        margin = line_width + 2  # px: a line this far outside cannot touch the surface
        for i in self.fallback_lanes:
            LaneGraphics.display(self.lanes[i], surface)

        # lanes whose stripes can reach the view (world rectangle, with margin), in lane order
        ox, oy = float(origin[0]), float(origin[1])
        vx0, vy0 = ox - margin / scaling, oy - margin / scaling
        vx1 = vx0 + (width_px + 2 * margin) / scaling
        vy1 = vy0 + (height_px + 2 * margin) / scaling
        near = [i for i, lx, ly, hx, hy in self.boxes
                if hx >= vx0 and hy >= vy0 and lx <= vx1 and ly <= vy1]
        s0: dict[int, float] = {}
        geometry = self.geometry
        half = stripes_count // 2
        for i in (near if not self.line_lanes else sorted({*near, *self.line_lanes})):
            g = geometry[i]
            # stock LaneGraphics.display: the stripe window follows the surface origin
            # (native_lanes gives stock's local_coordinates bit for bit on these lane types)
            if g is not None:
                s_origin = local_coordinates(g, ox, oy)[0]
            else:
                s_origin, _ = self.lanes[i].local_coordinates(origin)
            s0[i] = (int(s_origin) // spacing - half) * spacing
            for side in self.line_sides.get(i, ()):
                LaneGraphics.continuous_line(self.lanes[i], surface, stripes_count, s0[i], side)
        if not near:
            return 0
        world = self._world_segments(near, s0, stripes_count)
        # stock WorldSurface.pos2pix: int((x - origin_x) * scaling), truncation toward zero
        seg = ((world - np.array([origin[0], origin[1], origin[0], origin[1]])) * scaling).astype(
            np.int64
        )
        xa, ya, xb, yb = seg.T
        outside = (
            ((xa < -margin) & (xb < -margin))
            | ((ya < -margin) & (yb < -margin))
            | ((xa > width_px + margin) & (xb > width_px + margin))
            | ((ya > height_px + margin) & (yb > height_px + margin))
        )
        white = surface.WHITE
        draw_line = pygame.draw.line
        visible = seg[~outside].tolist()
        for xs, ys, xe, ye in visible:
            draw_line(surface, white, (xs, ys), (xe, ye), line_width)
        return len(visible)


def static_road_for(road: Any, lanes: list[AbstractLane] | None = None) -> StaticRoad:
    """The :class:`StaticRoad` of ``road``, memoised by geometry when the lanes allow it."""
    return _static_road_by_geometry(_lanes(road) if lanes is None else lanes)


def _static_road_by_geometry(lanes: list[AbstractLane]) -> StaticRoad:
    key = road_signature(lanes)
    if key is None:
        return StaticRoad(lanes)
    static = _MEMO.get(key)
    if static is None:
        static = StaticRoad(lanes)
        _MEMO[key] = static
        while len(_MEMO) > MEMO_SIZE:
            _MEMO.popitem(last=False)
    else:
        _MEMO.move_to_end(key)
    return static


#: attribute of a RoadNetwork holding ``(lanes, StaticRoad)`` of the viewer that painted it
_NETWORK_PAINTER = "_drivefx_static_road"


def _same_lanes(cached: list | None, lanes: list) -> bool:
    return (cached is not None and len(cached) == len(lanes)
            and all(a is b for a, b in zip(cached, lanes, strict=True)))


class FastEnvViewer(EnvViewer):
    """highway-env's ``EnvViewer`` drawing the static road from a :class:`StaticRoad`."""

    _static_road: StaticRoad | None = None
    _static_lanes: list[AbstractLane] | None = None

    def paint_road(self) -> None:
        road = self.env.road
        if road is None:
            self.sim_surface.fill(self.sim_surface.GREY)
            return
        lanes = _lanes(road)
        if not _same_lanes(self._static_lanes, lanes) or self._static_road is None:
            # a network kept across resets (reset_cache.py) keeps its painter with it:
            # the next reset's viewer skips road_signature
            network = road.network
            kept = getattr(network, "__dict__", {}).get(_NETWORK_PAINTER)
            if kept is not None and _same_lanes(kept[0], lanes):
                self._static_road = kept[1]
            else:
                self._static_road = static_road_for(road, lanes)
                if hasattr(network, "__dict__"):
                    network.__dict__[_NETWORK_PAINTER] = (lanes, self._static_road)
            self._static_lanes = lanes
        self._static_road.paint(self.sim_surface)

    def display(self) -> None:
        """Stock ``EnvViewer.display`` with the road painted by :meth:`paint_road`."""
        if not self.enabled:
            return
        self.sim_surface.move_display_window_to(self.window_position())
        self.paint_road()
        if self.vehicle_trajectory:
            VehicleGraphics.display_trajectory(
                self.vehicle_trajectory, self.sim_surface, offscreen=self.offscreen
            )
        RoadGraphics.display_road_objects(self.env.road, self.sim_surface, offscreen=self.offscreen)
        if EnvViewer.agent_display:
            EnvViewer.agent_display(self.agent_surface, self.sim_surface)
            if not self.offscreen:
                if self.config["screen_width"] > self.config["screen_height"]:
                    self.screen.blit(self.agent_surface, (0, self.config["screen_height"]))
                else:
                    self.screen.blit(self.agent_surface, (self.config["screen_width"], 0))
        display_traffic(
            self.env.road,
            self.sim_surface,
            simulation_frequency=self.env.config["simulation_frequency"],
            offscreen=self.offscreen,
        )
        ObservationGraphics.display(self.env.observation_type, self.sim_surface)
        if not self.offscreen:
            self.screen.blit(self.sim_surface, (0, 0))
            if self.env.config["real_time_rendering"]:
                self.clock.tick(self.env.config["simulation_frequency"])
            pygame.display.flip()
        if self.SAVE_IMAGES and self.directory:
            pygame.image.save(
                self.sim_surface, str(self.directory / f"highway-env_{self.frame}.png")
            )
            self.frame += 1


# ------------------------------------------------------------------- vehicles
#: sprites kept per process: unrotated vehicle surfaces and their rotations
SPRITE_MEMO_SIZE = 1024
_SPRITES: OrderedDict[tuple, Any] = OrderedDict()
_TIRED = None  # (Vehicle, BicycleVehicle): the classes stock draws tires for


def _memo_get(key: tuple) -> Any:
    found = _SPRITES.get(key)
    if found is not None:
        _SPRITES.move_to_end(key)
    return found


def _memo_put(key: tuple, value: Any) -> Any:
    _SPRITES[key] = value
    while len(_SPRITES) > SPRITE_MEMO_SIZE:
        _SPRITES.popitem(last=False)
    return value


def _rotation(image: Any, key: tuple, angle: float) -> tuple[Any, float, float, float, float]:
    """Stock ``blit_rotate``'s rotated image and its offsets, for ``image`` (memo ``key``)."""
    full = ("rot", key, angle)
    found = _memo_get(full)
    if found is not None:
        return found
    # VehicleGraphics.blit_rotate, the same pygame calls (origin_pos None)
    w, h = image.get_size()
    box = [pygame.math.Vector2(p) for p in [(0, 0), (w, 0), (w, -h), (0, -h)]]
    box_rotate = [p.rotate(angle) for p in box]
    min_x = min(box_rotate, key=lambda p: p[0])[0]
    max_y = max(box_rotate, key=lambda p: p[1])[1]
    origin_pos = w / 2, h / 2
    pivot = pygame.math.Vector2(origin_pos[0], -origin_pos[1])
    pivot_move = pivot.rotate(angle) - pivot
    rotated = pygame.transform.rotate(image, angle)
    return _memo_put(full, (rotated, origin_pos[0], origin_pos[1], min_x, max_y,
                            pivot_move[0], pivot_move[1]))


def _blit_rotate(surf: Any, image: Any, key: tuple, pos: Any, angle: float) -> None:
    """``VehicleGraphics.blit_rotate(surf, image, pos, angle)``: the same blit."""
    rotated, ox, oy, min_x, max_y, move_x, move_y = _rotation(image, key, angle)
    surf.blit(rotated, (pos[0] - ox + min_x - move_x, pos[1] - oy - max_y + move_y))


def _tires(v: Any, surface: Any) -> tuple[Any, tuple, list]:
    """Stock ``VehicleGraphics.display``'s tire surface (memoised) and the four tire positions."""
    pix = surface.pix
    tire_length, tire_width = 1, 0.3
    length = v.LENGTH + 2 * tire_length
    tire_positions = [
        [pix(tire_length), pix(length / 2 - v.WIDTH / 2)],
        [pix(tire_length), pix(length / 2 + v.WIDTH / 2)],
        [pix(length - tire_length), pix(length / 2 - v.WIDTH / 2)],
        [pix(length - tire_length), pix(length / 2 + v.WIDTH / 2)],
    ]
    tire_key = ("tire", surface.scaling)
    tire_surface = _memo_get(tire_key)
    if tire_surface is None:
        tire_surface = pygame.Surface((pix(tire_length), pix(tire_length)), pygame.SRCALPHA)
        tire_rect = (0, pix(tire_length / 2 - tire_width / 2), pix(tire_length), pix(tire_width))
        pygame.draw.rect(tire_surface, VehicleGraphics.BLACK, tire_rect, 0)
        _memo_put(tire_key, tire_surface)
    return tire_surface, tire_key, tire_positions


def _vehicle_body(v: Any, surface: Any, color: tuple, tires: bool) -> Any:
    """Stock ``VehicleGraphics.display``'s vehicle surface up to its steered tires.

    The body and headlights, and with ``tires`` the two unsteered tires (angle 0);
    stock's calls in stock's order.
    """
    pix = surface.pix
    cls = VehicleGraphics
    tire_length = 1
    headlight_length, headlight_width = 0.72, 0.6
    length = v.LENGTH + 2 * tire_length
    vehicle_surface = pygame.Surface((pix(length), pix(length)), flags=pygame.SRCALPHA)
    rect = (pix(tire_length), pix(length / 2 - v.WIDTH / 2), pix(v.LENGTH), pix(v.WIDTH))
    rect_headlight_left = (
        pix(tire_length + v.LENGTH - headlight_length),
        pix(length / 2 - (1.4 * v.WIDTH) / 3),
        pix(headlight_length),
        pix(headlight_width),
    )
    rect_headlight_right = (
        pix(tire_length + v.LENGTH - headlight_length),
        pix(length / 2 + (0.6 * v.WIDTH) / 5),
        pix(headlight_length),
        pix(headlight_width),
    )
    pygame.draw.rect(vehicle_surface, color, rect, 0)
    pygame.draw.rect(vehicle_surface, cls.lighten(color), rect_headlight_left, 0)
    pygame.draw.rect(vehicle_surface, cls.lighten(color), rect_headlight_right, 0)
    pygame.draw.rect(vehicle_surface, cls.BLACK, rect, 1)
    if tires:
        tire_surface, tire_key, tire_positions = _tires(v, surface)
        for tire_position in tire_positions[:2]:
            _blit_rotate(vehicle_surface, tire_surface, tire_key, tire_position, np.rad2deg(-0))
    return vehicle_surface


def _vehicle_sprite(v: Any, surface: Any, color: tuple, tires: bool) -> tuple[Any, tuple]:
    """The unrotated surface stock ``VehicleGraphics.display`` builds for ``v``, memoised.

    It depends on the pixel sizes (``surface.pix`` of the vehicle's length and
    width), the colour and, for vehicles stock draws tires on, the steering angle;
    the memo key is exactly those inputs, so a hit returns the same pixels.
    """
    steering = v.action["steering"] if tires else None
    key = ("vehicle", surface.scaling, v.LENGTH, v.WIDTH, color, tires, steering)
    found = _memo_get(key)
    if found is not None:
        return found, key
    if tires:
        # stock draws the body, then tires at angles 0, 0, steering, steering: the surface
        # after the first two depends on neither the steering nor the angle, so it is kept
        # and copied (pixels and format), and only the steered tires are blitted on the copy
        base_key = ("vehicle-base", surface.scaling, v.LENGTH, v.WIDTH, color)
        base = _memo_get(base_key)
        if base is None:
            base = _memo_put(base_key, _vehicle_body(v, surface, color, tires=True))
        vehicle_surface = base.copy()
        tire_surface, tire_key, tire_positions = _tires(v, surface)
        for tire_position in tire_positions[2:]:
            _blit_rotate(vehicle_surface, tire_surface, tire_key, tire_position,
                         np.rad2deg(-steering))
    else:
        vehicle_surface = _vehicle_body(v, surface, color, tires=False)
    return _memo_put(key, vehicle_surface), key


def display_vehicle(v: Any, surface: Any) -> None:
    """Stock ``VehicleGraphics.display(v, surface, offscreen=True)``, with memoised sprites.

    The same pygame surfaces, rotations and blits as stock: a sprite or rotation is
    reused only for exactly the inputs stock builds it from (sizes, colour, tire
    angle, rotation angle as the float pygame receives).
    """
    if not surface.is_visible(v.position):
        return
    global _TIRED
    if _TIRED is None:
        from highway_env.vehicle.dynamics import BicycleVehicle
        from highway_env.vehicle.kinematics import Vehicle

        _TIRED = (Vehicle, BicycleVehicle)
    color = VehicleGraphics.get_color(v, False)
    sprite, key = _vehicle_sprite(v, surface, color, type(v) in _TIRED)
    h = v.heading if abs(v.heading) > 2 * np.pi / 180 else 0
    position = [*surface.pos2pix(v.position[0], v.position[1])]
    _blit_rotate(surface, sprite, key, position, np.rad2deg(-h))


#: the stock functions display_vehicle stands for (a patched one is called instead)
_STOCK_DISPLAY = VehicleGraphics.__dict__["display"]
_STOCK_BLIT_ROTATE = VehicleGraphics.__dict__["blit_rotate"]
_STOCK_PIX = WorldSurface.pix


def display_traffic(road: Any, surface: Any, simulation_frequency: int, offscreen: bool) -> None:
    """``RoadGraphics.display_traffic``, with :func:`display_vehicle` where it is exact."""
    stock = (
        not offscreen
        or road.record_history
        or VehicleGraphics.__dict__.get("display") is not _STOCK_DISPLAY
        or VehicleGraphics.__dict__.get("blit_rotate") is not _STOCK_BLIT_ROTATE
        or type(surface).pix is not _STOCK_PIX
    )
    if stock:
        RoadGraphics.display_traffic(road, surface, simulation_frequency=simulation_frequency,
                                     offscreen=offscreen)
        return
    for v in road.vehicles:
        display_vehicle(v, surface)


def integer_grey_weights(weights: Any) -> tuple[int, int, int] | None:
    """``k`` with ``weights == k / 256`` (k >= 0), for which integer grey is exact; else None."""
    try:
        w = np.asarray(weights, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None
    if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        return None
    k = w * 256.0
    if np.any(k != np.round(k)) or np.any(k > 65535):
        return None
    return int(k[0]), int(k[1]), int(k[2])


def _weights_key(weights: Any) -> Any:
    """A value that changes whenever ``weights``' contents do (a list or array edited in place)."""
    try:
        return tuple(np.asarray(weights, dtype=np.float64).ravel().tolist())
    except (TypeError, ValueError):
        return None


def surface_to_grey(surface: pygame.Surface, k: tuple[int, int, int]) -> np.ndarray | None:
    """(W, H) uint8 grey of ``surface`` with weights ``k / 256``, or None if it cannot be read.

    Equal to stock ``np.dot(rgb, k / 256).clip(0, 255).astype(uint8)``: every
    product and sum is exact in float64, so the dot is ``sum(k_i c_i) / 256``.
    """
    try:
        rgb = pygame.surfarray.pixels3d(surface)  # (W, H, 3) view, locks the surface
    except (ValueError, pygame.error):
        return None
    try:
        if k == (128, 128, 0):  # drivefx GREY_WEIGHTS: (R + G) / 2
            acc = rgb[..., 0].astype(np.uint16)
            acc += rgb[..., 1]
            acc >>= 1
            return acc.astype(np.uint8)
        acc32 = np.zeros(rgb.shape[:2], dtype=np.uint32)
        for channel, factor in enumerate(k):
            if factor:
                acc32 += rgb[..., channel].astype(np.uint32) * np.uint32(factor)
        acc32 >>= 8
        np.minimum(acc32, 255, out=acc32)
        return acc32.astype(np.uint8)
    finally:
        del rgb  # release the surface lock before anything draws on it again


class FastGrayscaleObservation(GrayscaleObservation):
    """``GrayscaleObservation`` with an exact integer grey conversion where possible."""

    #: ``(weights, k)`` of the last conversion: the weights object rarely changes
    _grey_k: tuple[Any, Any, Any] | None = None

    def observe(self) -> np.ndarray:
        """Stock ``observe``: a new stack array, the older frames moved up, the new one last.

        ``np.roll(obs, -1, axis=0)`` then writing the last frame is, element for
        element, the frames ``1..`` moved to ``0..`` and the new frame last (the rolled
        first frame is overwritten); a new array of the same layout, as ``roll`` makes.
        """
        new_obs = self._render_to_grayscale()
        obs = self.obs
        if not isinstance(obs, np.ndarray) or obs.ndim != 3:  # not stock's buffer: stock code
            return super().observe()
        rolled = np.empty_like(obs)
        rolled[:-1] = obs[1:]
        rolled[-1, :, :] = new_obs
        self.obs = rolled
        return rolled

    def _render_to_grayscale(self) -> np.ndarray:
        weights = self.weights
        cached = self._grey_k
        if cached is not None and cached[0] is weights and cached[2] == _weights_key(weights):
            k = cached[1]
        else:
            k = integer_grey_weights(weights)
            self._grey_k = (weights, k, _weights_key(weights))
        if k is None:
            return super()._render_to_grayscale()
        self.viewer.observer_vehicle = self.observer_vehicle
        self.viewer.display()
        grey = surface_to_grey(self.viewer.sim_surface, k)
        if grey is None:  # unusual surface format: stock conversion of what was drawn
            raw_rgb = np.moveaxis(self.viewer.get_image(), 0, 1)
            return np.dot(raw_rgb[..., :3], self.weights).clip(0, 255).astype(np.uint8)
        return grey


def fast_render_enabled(config: Any) -> bool:
    """``config[FAST_RENDER_KEY]`` (False when absent); ``ConfigError`` unless it is a bool."""
    return config_flag(config, FAST_RENDER_KEY, "fast, bit-identical drawing",
                       "stock highway-env drawing")


def install_fast_rendering(env: Any) -> bool:
    """Switch ``env``'s grey observation to fast rendering; return whether it was switched.

    Call after every ``define_spaces`` (highway-env makes a new observation
    type and viewer there). Only a stock ``GrayscaleObservation`` with a stock
    ``EnvViewer`` is switched (their classes are swapped for the subclasses
    above; no state changes).
    """
    obs = getattr(env, "observation_type", None)
    if type(obs) is GrayscaleObservation:
        obs.__class__ = FastGrayscaleObservation
    if type(obs) is not FastGrayscaleObservation:
        return False
    if type(obs.viewer) is EnvViewer:
        obs.viewer.__class__ = FastEnvViewer
    return type(obs.viewer) is FastEnvViewer
