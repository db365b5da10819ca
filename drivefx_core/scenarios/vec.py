"""Vectorised scenario envs for stable-baselines3 (imports SB3 lazily)."""

from __future__ import annotations

import functools
import os
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.scenarios.make import check_options, make_env
from drivefx_core.scenarios.registry import DEFAULT_SCENARIO, get_scenario

#: info keys SB3's Monitor copies into ``info["episode"]`` at the end of an episode.
MONITOR_INFO_KEYWORDS: tuple[str, ...] = ("termination_reason",)


def make_monitored_env(
    name: str, seed: int | None, monitor_file: str | None, options: dict[str, Any]
):
    """One scenario env seeded with ``seed`` and wrapped in SB3's ``Monitor``.

    Module level (picklable by reference), so SubprocVecEnv workers can build it.
    """
    from stable_baselines3.common.monitor import Monitor

    env = make_env(name, seed=seed, **options)
    if seed is not None:
        env.action_space.seed(seed)
    return Monitor(env, filename=monitor_file, info_keywords=MONITOR_INFO_KEYWORDS)


def make_vec_env(
    name: str = DEFAULT_SCENARIO,
    n_envs: int = 1,
    seed: int = 0,
    *,
    monitor_dir: str | os.PathLike | None = None,
    start_method: str | None = None,
    **options: Any,
):
    """``n_envs`` copies of scenario ``name`` as an SB3 VecEnv, env ``i`` seeded ``seed + i``.

    ``DummyVecEnv`` for one env, ``SubprocVecEnv`` (``start_method``, SB3's
    default when None) for more. Each env is wrapped in ``Monitor`` (episode
    return, length and ``termination_reason`` in ``info["episode"]``; written to
    ``monitor_dir/<i>.monitor.csv`` when ``monitor_dir`` is given). ``options``
    are :func:`make_env` options (``stack_size``, ``config``, ``render_mode``).
    """
    scenario = get_scenario(name)
    if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
        raise ConfigError(
            f"n_envs={n_envs!r} is not valid: make_vec_env needs an integer >= 1; pass e.g. n_envs=4."
        )
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(
            f"seed={seed!r} is not valid: make_vec_env seeds env i with seed + i, so it must be "
            f"an integer; pass e.g. seed=0."
        )
    check_options(options)
    if monitor_dir is not None:
        os.makedirs(monitor_dir, exist_ok=True)
    env_fns = [
        functools.partial(
            make_monitored_env,
            scenario.name,
            seed + i,
            None if monitor_dir is None else os.path.join(os.fspath(monitor_dir), str(i)),
            dict(options),
        )
        for i in range(n_envs)
    ]
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if n_envs == 1:
        return DummyVecEnv(env_fns)
    return SubprocVecEnv(env_fns, start_method=start_method)
