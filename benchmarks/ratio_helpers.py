"""Helpers only benchmarks/bench_ratios.py uses: PPO updates timed alone, runs in fresh processes.

``drivefx bench`` (drivefx_core.measure.bench) measures what a user compares; these
time one part of training in isolation (SB3's real ``PPO.train()`` on a filled
rollout buffer) or whole runs in a fresh process with settings fixed at process
start (``OMP_WAIT_POLICY``, thread counts), for the ratios in docs/performance.md.
Run as ``python benchmarks/ratio_helpers.py WORKER JSON`` by the functions below.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from drivefx_core import policy_kwargs
from drivefx_core.allocator import apply_allocator
from drivefx_core.measure.bench import TRAIN_BATCH, ppo_throughput, run_worker
from drivefx_core.model.extractor import image_space
from drivefx_core.options import PAPER_OBS_SHAPE
from drivefx_core.speed import interleaved, policy_speed_kwargs, resolve_device

#: How run_worker starts this file's workers.
PROGRAM = (str(Path(__file__).resolve()),)


class ImageSpaceEnv(gym.Env):
    """Stand-in env with a scenario's spaces (uint8 image, 1-D steering), to construct PPO."""

    def __init__(self, obs_shape: Sequence[int] = PAPER_OBS_SHAPE) -> None:
        self.observation_space = image_space(obs_shape)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, np.uint8), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.uint8), 0.0, True, False, {}


def ppo_update_fn(
    obs_shape: Sequence[int],
    policy_kwargs: Mapping[str, Any],
    *,
    samples: int = 256,
    batch_size: int = TRAIN_BATCH,
    device: Any = "auto",
    seed: int = 0,
) -> tuple[Callable[[], None], Any]:
    """``(fn, model)``: ``fn()`` runs SB3's real ``PPO.train()`` for one epoch over ``samples``.

    The rollout buffer is filled once with random images and actions, so only the
    update is timed: minibatch sampling, ``evaluate_actions``, the losses,
    backward, gradient clipping and the Adam step, exactly as in ``learn``.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    dev = resolve_device(device)
    venv = DummyVecEnv([lambda: ImageSpaceEnv(obs_shape)])
    model = PPO("CnnPolicy", venv, n_steps=samples, batch_size=batch_size, n_epochs=1, device=dev,
                seed=seed, verbose=0, policy_kwargs=dict(policy_kwargs))
    model.set_logger(configure(None, []))
    buf = model.rollout_buffer
    buf.reset()
    rng = np.random.default_rng(seed)
    buf.observations[:] = rng.integers(0, 256, size=buf.observations.shape, dtype=np.uint8)
    buf.actions[:] = rng.uniform(-1, 1, size=buf.actions.shape).astype(np.float32)
    buf.rewards[:] = rng.normal(size=buf.rewards.shape).astype(np.float32)
    buf.values[:] = rng.normal(size=buf.values.shape).astype(np.float32)
    buf.log_probs[:] = rng.normal(-1.0, 0.1, size=buf.log_probs.shape).astype(np.float32)
    buf.episode_starts[:] = 0.0
    buf.pos, buf.full = buf.buffer_size, True
    buf.compute_returns_and_advantage(last_values=torch.zeros(1, device=dev), dones=np.zeros(1))

    def fn() -> None:
        model.train()

    return fn, model


# -- workers and their fresh processes ---------------------------------------------------


def _update_worker(args: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    if args.get("threads"):
        torch.set_num_threads(int(args["threads"]))
    apply_allocator(args.get("allocator", "system"))
    fn, _ = ppo_update_fn(tuple(args["obs_shape"]), policy_kwargs(args["extractor"], **args.get("speed", {})),
                          samples=int(args["samples"]), device=args["device"])
    times = interleaved({"update": fn}, int(args["repeats"]), args["device"], warmup=1)["update"]
    return {"seconds": times, "threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}


def _ppo_worker(args: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    if args.get("threads"):
        torch.set_num_threads(int(args["threads"]))
    kw = dict(args)
    name, scenario = kw.pop("extractor"), kw.pop("scenario")
    kw.pop("threads", None)
    apply_allocator(kw.pop("allocator", "system"))
    vec_env = kw.pop("vec_env", None)
    if vec_env is not None:  # train.vec_env for the bench's envs (drivefx_core.scenarios.vec)
        import functools

        from drivefx_core.measure import bench
        from drivefx_core.scenarios import make_vec_env

        bench.make_vec_env = functools.partial(make_vec_env, vec_env=vec_env)
    out = ppo_throughput(name, scenario, **kw)
    if vec_env is not None:
        out["vec_env"] = "DummyVecEnv" if kw.get("n_envs", 1) == 1 or vec_env == "dummy" else "SubprocVecEnv"
    out.update(threads=torch.get_num_threads(), omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"))
    return out


def ppo_in_subprocess(
    extractor: str,
    scenario: str = "paper",
    *,
    env: Mapping[str, str] | None = None,
    threads: int | None = None,
    timeout: float = 1800,
    **kwargs: Any,
) -> dict[str, Any]:
    """:func:`ppo_throughput` in a fresh process with extra ``env`` variables (e.g. ``OMP_WAIT_POLICY``).

    ``allocator="keep"`` in ``kwargs`` gives the process drivefx's ``train.allocator``
    default (:mod:`drivefx_core.allocator`); without it the process keeps glibc's own.
    """
    if "device" in kwargs:
        kwargs["device"] = str(resolve_device(kwargs["device"]))
    if kwargs.get("speed"):
        kwargs["speed"] = policy_speed_kwargs(kwargs["speed"]) | {"label": kwargs["speed"].get("label")}
    args = {"extractor": extractor, "scenario": scenario, "threads": threads, **kwargs}
    return run_worker("ppo-worker", args, env, timeout, PROGRAM)


def update_in_subprocess(
    extractor: str,
    obs_shape: Sequence[int],
    *,
    samples: int = 128,
    repeats: int = 2,
    device: Any = "cpu",
    speed: Mapping[str, Any] | None = None,
    threads: int | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float = 900,
    allocator: str = "system",
) -> dict[str, Any]:
    """PPO update timing (:func:`ppo_update_fn`) in a fresh process with extra ``env`` variables.

    For settings fixed at process start, such as ``OMP_WAIT_POLICY``, which
    OpenMP reads once when torch loads it.
    """
    args = {"extractor": extractor, "obs_shape": list(obs_shape), "samples": samples, "repeats": repeats,
            "device": str(resolve_device(device)), "speed": policy_speed_kwargs(speed) if speed else {},
            "threads": threads, "allocator": allocator}
    return run_worker("update-worker", args, env, timeout, PROGRAM)


WORKERS = {"update-worker": _update_worker, "ppo-worker": _ppo_worker}


def _main(argv: Sequence[str]) -> int:
    if len(argv) == 2 and argv[0] in WORKERS:
        print(json.dumps(WORKERS[argv[0]](json.loads(argv[1]))), flush=True)
        return 0
    print(f"usage: python benchmarks/ratio_helpers.py {{{'|'.join(WORKERS)}}} JSON", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
