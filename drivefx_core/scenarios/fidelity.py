"""Step-by-step comparison of two scenario envs: the native backend's fidelity check.

:func:`compare_backends` runs the same actions through an env of each backend
and reports the first difference in observation bytes, reward, termination,
truncation, ``info`` or any vehicle's state (position, heading, speed, lane,
target lane, action, crashed). ``tests/test_native_sim*.py`` and
``benchmarks/bench_ratios.py`` use it; so can a user who doubts a backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


def vehicle_states(env: Any) -> list[tuple]:
    """Every vehicle's dynamical state, exactly (floats as their bit patterns' values)."""
    road = env.unwrapped.road
    states = []
    for v in road.vehicles:
        action = getattr(v, "action", {}) or {}
        states.append((
            type(v).__name__, tuple(float(x) for x in v.position), float(v.heading),
            float(v.speed), v.lane_index, getattr(v, "target_lane_index", None),
            tuple(sorted((k, float(x)) for k, x in action.items())), bool(v.crashed),
            float(getattr(v, "timer", 0.0)),
        ))
    return states


#: reset()'s info keys computed from ``action_space.sample()`` of a space highway-env makes
#: anew at every reset, unseeded: they differ between two stock envs too.
_SAMPLED_KEYS = ("action", "paper_reward", "stock_reward", "racetrack_reward")
_SAMPLED_TERMS = {"rewards": "action_reward", "reward_terms": "steering"}


def reset_info(info: dict) -> dict:
    """``info`` of a reset without the terms of highway-env's unseeded random action."""
    kept = {k: v for k, v in info.items() if k not in _SAMPLED_KEYS}
    for key, term in _SAMPLED_TERMS.items():
        if isinstance(kept.get(key), dict):
            kept[key] = {k: v for k, v in kept[key].items() if k != term}
    return kept


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float | np.floating) and isinstance(b, float | np.floating):
        return float(a) == float(b) or (a != a and b != b)
    return a == b


@dataclass
class Comparison:
    """What :func:`compare_backends` saw: steps, episodes, and the first difference."""

    steps: int = 0
    episodes: int = 0
    difference: str | None = None
    where: dict[str, Any] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        return self.difference is None


def lane_keeping(env: Any, rng: np.random.Generator, noise: float) -> np.ndarray:
    """A steering action that follows the ego's lane (true state), plus uniform noise.

    Long races, so the opponents' IDM following, MOBIL lane changes and
    collisions all happen (random steering ends most races within seconds).
    """
    v = env.unwrapped.vehicle
    s, lateral = v.lane.local_coordinates(v.position)
    error = (v.lane.heading_at(s + 5.0) - v.heading + np.pi) % (2 * np.pi) - np.pi
    steer = 1.2 * error - 0.25 * lateral + noise * rng.uniform(-1.0, 1.0)
    return np.array([np.clip(steer, -1.0, 1.0)], dtype=np.float32)


def compare_backends(make: Any, steps: int, seed: int = 0, actions_seed: int = 0,
                     scale: float = 1.0, keep_lane: bool = False) -> Comparison:
    """Run ``make("highway")`` and ``make("native")`` side by side for ``steps`` steps.

    ``make(backend)`` returns an env; both are reset with ``seed`` once and
    then by their own RNG at every episode end, as a training run does. Actions
    are uniform in the action space (``actions_seed``).
    """
    stock, native = make("highway"), make("native")
    result = Comparison()
    rng = np.random.default_rng(actions_seed)
    try:
        obs_a, info_a = stock.reset(seed=seed)
        obs_b, info_b = native.reset(seed=seed)
        info_a, info_b = reset_info(info_a), reset_info(info_b)
        for step in range(steps + 1):
            checks = {"observation": (obs_a, obs_b), "info": (info_a, info_b),
                      "vehicles": (vehicle_states(stock), vehicle_states(native))}
            for name, (a, b) in checks.items():
                if not _same(a, b):
                    result.difference = name
                    result.where = {"step": step, "episode": result.episodes}
                    return result
            if step == steps:
                break
            low, high = stock.action_space.low, stock.action_space.high
            if keep_lane:
                action = lane_keeping(stock, rng, scale)
            else:
                action = (scale * rng.uniform(low, high)).astype(stock.action_space.dtype)
            obs_a, rew_a, term_a, trunc_a, info_a = stock.step(action)
            obs_b, rew_b, term_b, trunc_b, info_b = native.step(action)
            result.steps += 1
            if (rew_a, term_a, trunc_a) != (rew_b, term_b, trunc_b):
                result.difference = "reward/terminated/truncated"
                result.where = {"step": step + 1, "stock": (rew_a, term_a, trunc_a),
                                "native": (rew_b, term_b, trunc_b)}
                return result
            if term_a or trunc_a:
                result.episodes += 1
                obs_a, info_a = stock.reset()
                obs_b, info_b = native.reset()
                info_a, info_b = reset_info(info_a), reset_info(info_b)
    finally:
        stock.close()
        native.close()
    return result
