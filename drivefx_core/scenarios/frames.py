"""Real frames of a scenario, as a network will see them: for checks and BatchNorm statistics.

:func:`sample_frames` plays a scenario with small random steering (the kind of
driving an untrained policy does) and returns the observations, resets
included. The signal check (:mod:`drivefx_core.signalcheck`) measures
extractors on them and ``norm="calibrate"`` estimates BatchNorm statistics from
them (:mod:`drivefx_core.model.norm`).

The steering comes from a local ``numpy`` generator and the env is seeded
explicitly, so sampling frames never touches the global numpy/torch RNGs a
trial's training depends on.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivefx_core.scenarios.make import make_env
from drivefx_core.scenarios.registry import DEFAULT_SCENARIO

#: Steering of the frame sampler: uniform in [-STEER, STEER] (the probe of issue #24).
STEER: float = 0.3
#: Env seeds of frame sampling start here: apart from training (``1000 * seed + i``,
#: below 1,000,000) and evaluation (1,000,000 upwards) seeds.
FRAME_SEED_BASE: int = 3_000_000


def sample_frames(
    scenario: str = DEFAULT_SCENARIO,
    n: int = 64,
    seed: int = 0,
    *,
    stride: int = 3,
    **env_options: Any,
) -> np.ndarray:
    """``n`` observations (uint8, ``(n, *observation_space.shape)``) of ``scenario``.

    Every ``stride``-th step of random steering in [-0.3, 0.3] is kept, so the
    frames are distinct but close to what a young policy sees; an episode that
    ends is reset (episode ``k`` on env seed ``FRAME_SEED_BASE + 1000 * seed + k``).
    ``env_options`` are :func:`~drivefx_core.scenarios.make.make_env`'s
    (``stack_size``, ``config``). The result is cached per arguments: treat it
    as read-only.
    """
    key = json.dumps({"scenario": scenario, "n": n, "seed": seed, "stride": stride,
                      "options": env_options}, sort_keys=True, default=str)
    return _sample(key)


@functools.lru_cache(maxsize=16)
def _sample(key: str) -> np.ndarray:
    args = json.loads(key)
    n, seed, stride = int(args["n"]), int(args["seed"]), max(1, int(args["stride"]))
    env = make_env(args["scenario"], **_options(args["options"]))
    try:
        rng = np.random.default_rng(FRAME_SEED_BASE + int(seed))
        episode = 0
        obs, _ = env.reset(seed=FRAME_SEED_BASE + 1000 * int(seed) + episode)
        frames = [np.array(obs, copy=True)]
        step = 0
        while len(frames) < n:
            action = rng.uniform(-STEER, STEER, size=env.action_space.shape).astype(np.float32)
            obs, _, terminated, truncated, _ = env.step(action)
            step += 1
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=FRAME_SEED_BASE + 1000 * int(seed) + episode)
                step = 0
            if step % stride == 0:
                frames.append(np.array(obs, copy=True))
    finally:
        env.close()
    out = np.stack(frames[:n])
    out.setflags(write=False)
    return out


def _options(options: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in dict(options).items() if v is not None}


__all__ = ["FRAME_SEED_BASE", "STEER", "sample_frames"]
