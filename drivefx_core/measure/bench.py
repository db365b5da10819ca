"""Measured cost of extractors and scenarios: the engine of ``drivefx bench``.

One job: the measurements ``drivefx bench`` reports. Each section is one of them
(extractor cost, peak memory in a worker subprocess, env steps/s, end-to-end PPO), and they
share the machine record, the worker protocol and the partial-results dict a stopped bench
prints. Callers rely on the one namespace too: ``benchmarks/ratio_helpers.py`` swaps this
module's ``make_vec_env`` under :func:`ppo_throughput`, and tests replace its measurements
under :func:`run_bench`.

Everything here measures; nothing is estimated. Timings use
``time.perf_counter`` around the work, with ``torch.cuda.synchronize`` before
and after on CUDA, warm-up calls first, and the median of the repetitions.
Competing candidates are timed round-robin (:func:`drivefx_core.runtime.timing.interleaved`)
so a noisy neighbour slows them alike: compare ratios from one run, never
absolute numbers across runs.

What each number is:

* ``params``: parameters of the whole extractor (adapter, backbone, projection).
* ``flops``: FLOPs of one fp32 forward on one observation (torch's flop counter,
  a multiply-add is 2).
* ``latency_ms``: median wall time of a batch-1 forward under ``torch.no_grad``
  in eval mode (what a rollout step costs the policy with one env).
* ``train_obs_per_s``: observations per second of a training step at batch 64
  (PPO's minibatch): extractor forward, a linear head, backward, Adam step.
* ``memory``: on CPU, the peak resident set size of a fresh subprocess that
  builds the extractor and runs two training steps, minus its RSS right after
  the imports (parameters, gradients, Adam state, activations and the
  allocator's caches). On Linux the peak is ``VmHWM`` reset after the imports
  (``/proc/self/clear_refs``): ``ru_maxrss`` of a fork+exec'd child starts at
  the *parent's* RSS, so its delta reads 0 for small models. Elsewhere the
  ``ru_maxrss`` delta. On CUDA: ``torch.cuda.max_memory_allocated`` of the
  training steps (tensors only, no CUDA context).
* ``env``: vectorised env steps per second (all envs together) with random
  steering, resets included, ``DummyVecEnv`` for 1 env and ``SubprocVecEnv``
  for more; worker start-up is not timed.
* ``ppo``: end-to-end ``PPO.learn`` steps per second (rollouts + updates, SB3's
  batch 64 and 10 epochs, a short ``n_steps``); a first iteration with one
  epoch is a warm-up and is not timed. The split into rollout and update time is reported too.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from drivefx_core.castcache import RolloutCastCache
from drivefx_core.config import check_device
from drivefx_core.errors import ConfigError, UnknownExtractorError
from drivefx_core.extractor import build_extractor, calibrate_norm, policy_kwargs
from drivefx_core.introspect import count_parameters, flops_per_observation
from drivefx_core.options import PAPER_OBS_SHAPE, check_fused_adam, check_speed_options
from drivefx_core.registry import get_registry
from drivefx_core.runtime import (
    SPEED_DEFAULTS,
    interleaved,
    latency_fn,
    machine_info,
    policy_speed_kwargs,
    resolve_device,
    resolve_speed,
    set_threads,
    speed_kwargs,
    synchronize,
    time_call,
    train_step_fn,
)
from drivefx_core.scenarios import get_scenario, make_vec_env
from drivefx_core.scenarios.rendering import ensure_headless_video_driver

#: What ``drivefx bench`` measures without names: the paper's four and NatureCNN.
DEFAULT_EXTRACTORS: tuple[str, ...] = (
    "sam_msnet", "nature_cnn", "resnet18", "squeezenet1_1", "mobilenet_v3_small",
)
TRAIN_BATCH = 64  # PPO's default minibatch


# -- names and shapes --------------------------------------------------------------------


def resolve_names(names: Sequence[str] = ()) -> list[str]:
    """Registered names for ``names`` (fnmatch patterns allowed); all checked up front.

    An unknown plain name raises the registry's one-line error; a pattern that
    matches nothing raises :class:`UnknownExtractorError` too.
    """
    reg = get_registry()
    if not names:
        names = DEFAULT_EXTRACTORS
    out: list[str] = []
    for n in names:
        if any(ch in n for ch in "*?["):
            found = [s.name for s in reg.list(n)]
            if not found:
                raise UnknownExtractorError(
                    f"no extractor matches {n!r}; run `drivefx list-extractors` to see them all."
                )
        else:
            found = [reg.get(n).name]
        out += [f for f in found if f not in out]
    return out


def scenario_obs_shape(scenario: str = "paper", stack_size: int | None = None) -> tuple[int, int, int]:
    """``(stack, H, W)`` of a scenario's observation (without making the env)."""
    obs = get_scenario(scenario).env_config()["observation"]
    w, h = obs["observation_shape"]
    return (int(stack_size or obs.get("stack_size", 1) or 1), int(h), int(w))


def image_space(obs_shape: Sequence[int]) -> gym.spaces.Box:
    return gym.spaces.Box(0, 255, tuple(int(s) for s in obs_shape), np.uint8)


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


# -- extractor measurements ----------------------------------------------------------------


def measure_memory(
    extractor: str,
    obs_shape: Sequence[int],
    device: Any = "cpu",
    extractor_kwargs: Mapping[str, Any] | None = None,
    batch_size: int = TRAIN_BATCH,
    steps: int = 2,
    timeout: float = 600,
) -> dict[str, Any]:
    """Peak memory of training steps (see the module doc for what is measured)."""
    dev = resolve_device(device)
    args = {
        "extractor": extractor, "obs_shape": list(obs_shape), "device": str(dev),
        "extractor_kwargs": dict(extractor_kwargs or {}), "batch_size": batch_size, "steps": steps,
    }
    if dev.type == "cuda":
        return _memory_worker(args)
    try:
        return run_worker("memory-worker", args, None, timeout)
    except WorkerFailed as exc:
        return {"error": f"memory worker failed (exit {exc.returncode}): {exc.detail}"}


def _proc_status_mb(field: str) -> float | None:
    """``VmRSS``/``VmHWM`` of this process from ``/proc/self/status`` in MiB (None elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux >= 4.0: ``5 > /proc/self/clear_refs``)."""
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _maxrss_mb() -> float:
    # Linux reports kilobytes (macOS bytes)
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 / 1024 if sys.platform == "darwin" else r / 1024


def _memory_worker(args: Mapping[str, Any]) -> dict[str, Any]:
    import torch

    get_registry().get(args["extractor"])  # plugin imports are not the model's memory
    dev = resolve_device(args["device"])
    obs_shape = tuple(args["obs_shape"])
    out: dict[str, Any] = {"device": dev.type, "batch_size": int(args["batch_size"])}
    if dev.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev)
    # ru_maxrss of a fork+exec'd child starts at the parent's RSS (the kernel carries the
    # high-water mark over exec), so on Linux the peak is VmHWM, reset after the imports.
    hwm = _reset_peak_rss() and _proc_status_mb("VmHWM") is not None
    rss0 = _proc_status_mb("VmRSS") if hwm else _maxrss_mb()
    ext = build_extractor(args["extractor"], image_space(obs_shape), **args["extractor_kwargs"])
    step = train_step_fn(ext, dev, int(args["batch_size"]), obs_shape)
    for _ in range(int(args["steps"])):
        step()
    synchronize(dev)
    peak = _proc_status_mb("VmHWM") if hwm else _maxrss_mb()
    if dev.type == "cuda":
        gpu = torch.cuda.max_memory_allocated(dev) - base
        out.update(kind="cuda max_memory_allocated", train_peak_mb=round(gpu / 2**20, 1))
    else:
        out.update(
            kind="VmHWM after reset" if hwm else "ru_maxrss delta",
            after_imports_mb=round(rss0, 1),
            peak_rss_mb=round(peak, 1),
            train_peak_mb=round(peak - rss0, 1),
        )
    return out


def bench_extractor(
    extractor: str,
    obs_shape: Sequence[int] = PAPER_OBS_SHAPE,
    *,
    device: Any = "auto",
    repeats: int = 5,
    batch_size: int = TRAIN_BATCH,
    speed: Mapping[str, Any] | None = None,
    memory: bool = True,
    extractor_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Parameters, FLOPs, batch-1 latency, training throughput and peak memory of one extractor.

    ``speed``: the resolved speed settings (:func:`~drivefx_core.runtime.decide.resolve_speed`),
    default fp32 / NCHW / eager.
    """
    dev = resolve_device(device)
    kw = dict(extractor_kwargs or {})
    skw = speed_kwargs(speed) if speed else dict(SPEED_DEFAULTS)
    space = image_space(obs_shape)
    plain = build_extractor(extractor, space, **kw)
    total, trainable = count_parameters(plain)
    flops = flops_per_observation(plain, tuple(obs_shape))
    del plain
    ext = build_extractor(extractor, space, **kw, **skw)
    fwd = latency_fn(ext, obs_shape, dev)
    for _ in range(3):
        fwd()
    lat = [time_call(fwd, dev) for _ in range(max(5, 4 * repeats))]
    train_ext = build_extractor(extractor, space, **kw, **skw)
    step = train_step_fn(train_ext, dev, batch_size, obs_shape,
                         fused_adam=bool((speed or {}).get("fused_adam", False)))
    train = interleaved({"train": step}, repeats, dev, warmup=1)["train"]
    row: dict[str, Any] = {
        "extractor": extractor,
        "obs_shape": list(obs_shape),
        "device": dev.type,
        "speed": policy_speed_kwargs(speed) if speed else {**SPEED_DEFAULTS, "fused_adam": False},
        "speed_label": (speed or {}).get("label", "fp32"),
        "params": total,
        "trainable_params": trainable,
        "flops": flops,
        "latency_ms": round(1e3 * median(lat), 3),
        "latency_ms_all": [round(1e3 * t, 3) for t in lat],
        "train_batch": batch_size,
        "train_obs_per_s": round(batch_size / median(train), 2),
        "train_seconds_all": [round(t, 4) for t in train],
    }
    if memory:
        row["memory"] = measure_memory(extractor, obs_shape, dev, {**kw, **skw}, batch_size)
    return row


# -- environment throughput --------------------------------------------------------------


def _stock_env(env_id: str, config: Mapping[str, Any], seed: int):
    """A stock highway-env env (module level: SubprocVecEnv workers pickle it by reference)."""
    ensure_headless_video_driver()
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)
    from stable_baselines3.common.monitor import Monitor

    env = gym.make(env_id, config=dict(config))
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return Monitor(env)


def stock_config(scenario: str = "paper") -> tuple[str, dict[str, Any]]:
    """``(stock env id, config)``: the scenario's highway-env config minus drivefx's own keys."""
    sc = get_scenario(scenario)
    cfg = sc.env_config()
    for k in ("off_road_reward", "opponents_range"):  # drivefx-only keys (envs.DRIVEFX_CONFIG_KEYS)
        cfg.pop(k, None)
    cfg["observation"]["observation_shape"] = tuple(cfg["observation"]["observation_shape"])
    return sc.base_env, cfg


def make_bench_vec_env(scenario: str = "paper", n_envs: int = 1, seed: int = 0, *, stock: bool = False,
                       config: Mapping[str, Any] | None = None, stack_size: int | None = None):
    """The scenario's VecEnv (drivefx), or the stock highway-env base env with the same config."""
    if not stock:
        opts: dict[str, Any] = {}
        if config:
            opts["config"] = dict(config)
        if stack_size:
            opts["stack_size"] = stack_size
        return make_vec_env(scenario, n_envs, seed=seed, **opts)
    import functools

    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    env_id, cfg = stock_config(scenario)
    cfg.update(dict(config or {}))
    if stack_size:
        cfg["observation"]["stack_size"] = stack_size
    fns = [functools.partial(_stock_env, env_id, cfg, seed + i) for i in range(n_envs)]
    return DummyVecEnv(fns) if n_envs == 1 else SubprocVecEnv(fns)


def env_step_fn(venv, steps: int, seed: int = 0) -> Callable[[], int]:
    """A closure stepping ``venv`` ``steps`` times with random steering; returns env steps done."""
    rng = np.random.default_rng(seed)
    space = venv.action_space
    n = venv.num_envs

    def run() -> int:
        for _ in range(steps):
            a = rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)
            venv.step(a)
        return steps * n

    return run


def env_throughput(
    scenario: str = "paper",
    n_envs: int = 1,
    steps: int = 200,
    *,
    seed: int = 0,
    repeats: int = 1,
    stock: bool = False,
    config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Env steps per second (all envs together) of ``n_envs`` copies of the scenario."""
    venv = make_bench_vec_env(scenario, n_envs, seed, stock=stock, config=config)
    try:
        venv.reset()
        run = env_step_fn(venv, steps, seed)
        env_step_fn(venv, max(2, steps // 10), seed + 1)()  # warm-up
        times = [time_call(run, "cpu") for _ in range(max(1, repeats))]
    finally:
        venv.close()
    t = median(times)
    return {
        "scenario": scenario,
        "stock": stock,
        "n_envs": n_envs,
        "vec_env": "DummyVecEnv" if n_envs == 1 else "SubprocVecEnv",
        "steps": steps * n_envs,
        "seconds_all": [round(x, 3) for x in times],
        "steps_per_s": round(steps * n_envs / t, 2),
    }


# -- PPO ----------------------------------------------------------------------------------


def _ppo_timer():
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutTimer(BaseCallback):
        """Timestamps of every rollout's start and end (the update follows each end)."""

        def __init__(self) -> None:
            super().__init__()
            self.starts: list[float] = []
            self.ends: list[float] = []

        def _on_rollout_start(self) -> None:
            self.starts.append(time.perf_counter())

        def _on_rollout_end(self) -> None:
            self.ends.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    return RolloutTimer()


def ppo_throughput(
    extractor: str,
    scenario: str = "paper",
    *,
    n_envs: int = 1,
    rollout: int = 128,
    iterations: int = 1,
    n_epochs: int = 10,
    batch_size: int = TRAIN_BATCH,
    device: Any = "auto",
    speed: Mapping[str, Any] | None = None,
    extractor_kwargs: Mapping[str, Any] | None = None,
    env_config: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """End-to-end ``PPO.learn`` steps per second; one warm-up iteration (1 epoch), then ``iterations`` timed.

    ``rollout`` is the steps of one rollout over all envs (``n_steps = rollout // n_envs``);
    SB3's other defaults stay (batch 64, 10 epochs), so the rollout/update balance
    per step is that of a full-size run.
    """
    from stable_baselines3 import PPO

    dev = resolve_device(device)
    n_steps = max(2, rollout // n_envs)
    skw = policy_speed_kwargs(speed) if speed else {}
    venv = make_bench_vec_env(scenario, n_envs, seed, config=env_config)
    try:
        model = PPO(
            "CnnPolicy", venv, n_steps=n_steps, batch_size=min(batch_size, n_steps * n_envs),
            n_epochs=n_epochs, device=dev, seed=seed, verbose=0,
            policy_kwargs=policy_kwargs(extractor, **dict(extractor_kwargs or {}), **skw),
        )
        # norm=calibrate: statistics from this scenario's frames, as a trial's are
        calibrate_norm(model, scenario=scenario, seed=seed, **({"config": env_config} if env_config else {}))
        per_iter = n_steps * n_envs
        # warm-up iteration (oneDNN primitives, first renders) with one epoch: not timed
        model.n_epochs = 1
        model.learn(total_timesteps=per_iter)
        model.n_epochs = n_epochs
        timer, cast_cache = _ppo_timer(), RolloutCastCache()  # as a trial trains
        synchronize(dev)
        t_start = time.perf_counter()
        try:
            model.learn(total_timesteps=per_iter * iterations, callback=[cast_cache, timer],
                        reset_num_timesteps=False)
        finally:
            cast_cache.release()
        synchronize(dev)
        t_end = time.perf_counter()
    finally:
        venv.close()
    timed = t_end - t_start
    rollout_s = sum(e - s for s, e in zip(timer.starts, timer.ends, strict=False))
    return {
        "extractor": extractor,
        "scenario": scenario,
        "n_envs": n_envs,
        "vec_env": "DummyVecEnv" if n_envs == 1 else "SubprocVecEnv",
        "n_steps": n_steps,
        "n_epochs": n_epochs,
        "timed_steps": per_iter * iterations,
        "seconds": round(timed, 3),
        "rollout_seconds": round(rollout_s, 3),
        "update_seconds": round(timed - rollout_s, 3),
        "steps_per_s": round(per_iter * iterations / timed, 3),
        "speed": skw or dict(SPEED_DEFAULTS),
        "device": dev.type,
    }


# -- what `drivefx bench` measures ------------------------------------------------------


def run_bench(
    names: tuple[str, ...] = (),
    *,
    scenario: str = "paper",
    device: str = "auto",
    precision: str = "fp32",
    channels_last: bool | str = False,
    compile: bool = False,
    fused_adam: bool | str = False,
    threads: int | None = None,
    repeats: int | None = None,
    quick: bool = False,
    env: bool = True,
    ppo: bool = True,
    memory: bool = True,
    max_envs: int | None = None,
    ppo_envs: int = 1,
    ppo_rollout: int | None = None,
    log=None,
    into: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Everything ``drivefx bench`` measures, as a JSON-able dict (arguments checked first).

    ``into``: a dict filled as the measurements come in, so a caller stopped by Ctrl-C
    still has the ones taken so far.
    """
    # -- validate everything before measuring anything
    extractors = resolve_names(names)
    scenario = get_scenario(scenario).name
    check_speed_options(precision, channels_last, compile)
    check_fused_adam(fused_adam)
    for n, v in (("--repeats", repeats), ("--max-envs", max_envs), ("--ppo-envs", ppo_envs),
                 ("--ppo-rollout", ppo_rollout), ("--threads", threads)):
        if v is not None and v < 1:
            raise ConfigError(f"{n}={v} must be a positive integer.")
    check_device(device, "--device")  # one line for 'banana' or a GPU this machine lacks
    dev = resolve_device(device)
    if threads:
        set_threads(threads)
    repeats = repeats or (2 if quick else 5)
    max_envs = max_envs or (os.cpu_count() or 1)
    rollout = ppo_rollout or (64 if quick else 128)
    env_steps = 40 if quick else 200
    obs_shape = scenario_obs_shape(scenario)
    log = log or (lambda msg: None)

    result: dict[str, Any] = {
        "scenario": scenario,
        "obs_shape": list(obs_shape),
        "requested_speed": {"precision": precision, "channels_last": channels_last, "compile": compile,
                            "fused_adam": fused_adam},
        "repeats": repeats,
        "quick": quick,
        "machine": machine_info(dev),
        "extractors": [],
        "env": [],
        "ppo": [],
    }
    if into is not None:
        into.update(result)
        result = into
    speeds: dict[str, dict[str, Any]] = {}
    for name in extractors:
        log(f"extractor {name} ...")
        speeds[name] = resolve_speed(name, obs_shape, precision, channels_last, dev, compile=compile,
                                     fused_adam=fused_adam)
        result["extractors"].append(
            bench_extractor(name, obs_shape, device=dev, repeats=repeats,
                                  speed=speeds[name], memory=memory)
        )
        result["extractors"][-1]["speed_settings"] = speeds[name]
    if env:
        for n in range(1, max_envs + 1):
            log(f"env {scenario} x{n} ...")
            result["env"].append(env_throughput(scenario, n, env_steps, repeats=1 if quick else 2))
    if ppo:
        for name in extractors:
            log(f"ppo {name} ...")
            result["ppo"].append(
                ppo_throughput(name, scenario, n_envs=ppo_envs, rollout=rollout, device=dev,
                                     speed=speeds[name])
            )
    return result


# -- worker subprocesses ------------------------------------------------------------------


class WorkerFailed(RuntimeError):
    """A worker process printed no result: its exit status and the last line of its stderr."""

    def __init__(self, worker: str, returncode: int, detail: str) -> None:
        super().__init__(f"{worker} failed (exit {returncode}): {detail}")
        self.returncode = returncode
        self.detail = detail


def run_worker(worker: str, args: Mapping[str, Any], env: Mapping[str, str | None] | None,
               timeout: float, program: Sequence[str] = ("-m", "drivefx_core.measure.bench")) -> dict[str, Any]:
    """Run ``worker`` of ``program`` (default: this module's) in a fresh Python process.

    ``env`` values of None unset a variable. Returns the last JSON line the worker
    prints; raises :class:`WorkerFailed` when there is none.
    """
    full_env = dict(os.environ)
    for k, v in dict(env or {}).items():
        if v is None:
            full_env.pop(k, None)
        else:
            full_env[k] = v
    full_env.setdefault("SDL_VIDEODRIVER", "offscreen")
    proc = subprocess.run(
        [sys.executable, *program, worker, json.dumps(args)],
        capture_output=True, text=True, timeout=timeout, env=full_env,
    )
    for line in reversed(proc.stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    err = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise WorkerFailed(worker, proc.returncode, err)


WORKERS = {"memory-worker": _memory_worker}


def _main(argv: Sequence[str]) -> int:
    if len(argv) == 2 and argv[0] in WORKERS:
        print(json.dumps(WORKERS[argv[0]](json.loads(argv[1]))), flush=True)
        return 0
    print(f"usage: python -m drivefx_core.measure.bench {{{'|'.join(WORKERS)}}} JSON", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
