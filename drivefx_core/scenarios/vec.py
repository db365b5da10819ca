"""Vectorised scenario envs for stable-baselines3 (imports SB3 lazily)."""

from __future__ import annotations

import contextlib
import functools
import os
from typing import Any

from drivefx_core.errors import ConfigError
from drivefx_core.scenarios.make import check_options, make_env
from drivefx_core.scenarios.registry import DEFAULT_SCENARIO, get_scenario

#: info keys SB3's Monitor copies into ``info["episode"]`` at the end of an episode.
MONITOR_INFO_KEYWORDS: tuple[str, ...] = ("termination_reason",)

#: Where ``make_vec_env`` runs several envs (config key ``train.vec_env``).
VEC_ENVS = ("subproc", "dummy")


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
    vec_env: str = "subproc",
    **options: Any,
):
    """``n_envs`` copies of scenario ``name`` as an SB3 VecEnv, env ``i`` seeded ``seed + i``.

    ``DummyVecEnv`` for one env; for more, ``vec_env`` (config key
    ``train.vec_env``) says where they run: ``"subproc"`` (default) a
    ``SubprocVecEnv`` with one worker process per env (``start_method``, SB3's
    default when None), ``"dummy"`` a ``DummyVecEnv`` stepping them one after
    the other in this process (no pipes, one process; the policy's forward is
    batched over the envs either way). Both give the same observations, rewards
    and episodes for the same seeds (tests/test_native_sim.py). Each env is wrapped in
    ``Monitor`` (episode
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
    if vec_env not in VEC_ENVS:
        raise ConfigError(
            f"vec_env={vec_env!r} is not valid: use 'subproc' (one worker process per env) or "
            f"'dummy' (every env in this process)."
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
    from stable_baselines3.common.vec_env import DummyVecEnv

    if n_envs == 1:
        return DummyVecEnv(env_fns)
    if vec_env == "dummy":
        return _float64_dummy_vec_env()(env_fns)
    return _bounded_subproc_vec_env()(env_fns, start_method=start_method)


@functools.cache
def _float64_dummy_vec_env() -> type:
    """SB3's ``DummyVecEnv`` returning float64 rewards, as ``SubprocVecEnv`` does.

    ``DummyVecEnv`` keeps rewards in a float32 buffer, ``SubprocVecEnv`` stacks the
    envs' Python floats (float64). PPO adds ``gamma * V(terminal obs)`` to the reward
    of a truncated episode before the rollout buffer casts it to float32, so the two
    could round differently there. With float64 rewards the in-process envs give
    SubprocVecEnv's rollouts bit for bit (``train.vec_env`` is cosmetic to the
    fingerprint). One env keeps SB3's plain ``DummyVecEnv`` (committed results).
    """
    import numpy as np
    from stable_baselines3.common.vec_env import DummyVecEnv

    class Float64DummyVecEnv(DummyVecEnv):
        def __init__(self, env_fns: list) -> None:
            super().__init__(env_fns)
            self.buf_rews = np.zeros((self.num_envs,), dtype=np.float64)

    return Float64DummyVecEnv


#: seconds close() waits for SubprocVecEnv workers before it terminates them
CLOSE_DEADLINE_S = 5.0


@functools.cache
def _bounded_subproc_vec_env() -> type:
    """SB3's ``SubprocVecEnv`` whose ``close()`` is bounded (a stop never hangs in it).

    SB3's ``close()`` waits without a limit: for each worker's pending reply when a step
    was in flight, then for each worker to exit. A stop signal that lands inside
    ``step_wait`` between two workers' replies leaves ``waiting`` set with one reply
    already read, so that wait never ends (SG08: 2 of 7 SIGTERMs hung until SIGKILL).
    Here every wait shares one deadline, and workers still alive after it are terminated.
    """
    import multiprocessing.connection as mpc
    import time

    from stable_baselines3.common.vec_env import SubprocVecEnv

    class BoundedSubprocVecEnv(SubprocVecEnv):
        def close(self) -> None:
            if self.closed:
                return
            deadline = time.monotonic() + CLOSE_DEADLINE_S
            left = lambda: max(0.0, deadline - time.monotonic())  # noqa: E731
            if self.waiting:  # drain the replies that arrive in time; a reply read already never does
                pending = list(self.remotes)
                while pending and left() > 0:
                    for remote in mpc.wait(pending, timeout=left()):
                        pending.remove(remote)
                        with contextlib.suppress(EOFError, OSError):
                            remote.recv()
                self.waiting = False
            for remote in self.remotes:
                with contextlib.suppress(OSError):  # a worker already gone: its pipe is broken
                    remote.send(("close", None))
            for process in self.processes:
                process.join(left())
            for process in self.processes:
                if process.is_alive():
                    process.terminate()
                    process.join(1.0)
                    if process.is_alive():
                        process.kill()
                        process.join(1.0)
            for remote in self.remotes:
                remote.close()
            self.closed = True

    return BoundedSubprocVecEnv
