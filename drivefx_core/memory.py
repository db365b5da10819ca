"""Is there room for it? Every size a user can type, bounded by what this machine can hold.

Observation sizes, frame stacks, ``train.n_envs``, ``ppo.n_steps``, ``ppo.batch_size``
and ``--jobs`` all multiply into memory. A request far beyond the machine used to
be found by the kernel's OOM killer (``describe --size 100000`` took all 24 GiB and
was killed) or by an allocation failing with a traceback minutes in. Here each
request's bytes are estimated from its sizes before anything is allocated, and a
request that cannot fit is refused in one line that names the setting, the need,
what the machine has free, and the fix.

The estimates are deliberately simple (what the big arrays take, plus a measured
fixed cost per process); they decide only what certainly cannot fit, so they
err on the generous side: a request refused here would have failed anyway.

:func:`available_bytes` is the one place that asks the machine; :func:`check_fits`
is the one place that refuses.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

from drivefx_core.errors import ConfigError

GiB = 1 << 30
MiB = 1 << 20

#: resident memory of one trial process before its arrays: Python, torch, SB3,
#: highway-env and pygame (measured 0.8-0.95 GiB RSS for 64x64 trials, 2026-12)
TRIAL_PROCESS_BYTES = 700 * MiB
#: resident memory of one SubprocVecEnv worker (Python, gymnasium, highway-env, pygame)
ENV_WORKER_BYTES = 150 * MiB
#: float32 values a forward pass keeps for backward per input element: nature_cnn's
#: conv and ReLU outputs come to about 8 at 64-512 px (bigger backbones keep more,
#: so this is a floor, like every estimate here)
ACTIVATION_VALUES_PER_INPUT = 8
#: per pixel of one env: the uint8 RGB screen (3), pygame's 32-bit surface (4),
#: the float64 grey image and its temporaries (8 x 3)
_RENDER_BYTES_PER_PIXEL = 3 + 4 + 24


def available_bytes() -> int | None:
    """Memory this process can still take, in bytes (``None`` when the machine does not say).

    ``MemAvailable`` from ``/proc/meminfo`` (free plus reclaimable cache), lowered to
    what a cgroup (a container's memory limit) still allows; elsewhere the free pages
    from ``os.sysconf``.
    """
    free = _meminfo_available()
    if free is None:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            free = None
    room = _cgroup_room()
    if room is not None:
        free = room if free is None else min(free, room)
    return free


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_room() -> int | None:
    """What the cgroup v2 (or v1) memory limit still leaves, or ``None`` without a limit."""
    for limit_path, usage_path in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            with open(limit_path, encoding="ascii") as fh:
                limit = fh.read().strip()
            with open(usage_path, encoding="ascii") as fh:
                usage = int(fh.read().strip())
        except (OSError, ValueError):
            continue
        if limit == "max" or not limit.isdigit() or int(limit) >= 1 << 60:
            return None  # no limit (v1 writes a huge number)
        return max(0, int(limit) - usage)
    return None


def gib(n: float) -> str:
    """``12.5 GiB`` (``0.03 GiB`` for small amounts, never ``0.00``)."""
    v = n / GiB
    return f"{v:,.0f} GiB" if v >= 100 else f"{v:.2f} GiB" if v < 10 else f"{v:.1f} GiB"


def check_fits(what: str, need: float, fix: str, *, free: int | None = None) -> None:
    """Refuse (``ConfigError``, one line) when ``need`` bytes exceed the memory free now.

    :param what: the request, as the user typed it (``--size 100000``).
    :param need: its estimated bytes.
    :param fix: what to do instead (``pass a smaller --size``).
    :param free: bytes free (default: :func:`available_bytes`; unknown: nothing refused).
    """
    free = available_bytes() if free is None else free
    if free is None or need <= free:
        return
    raise ConfigError(
        f"{what} needs about {gib(need)} of memory, and this machine has {gib(free)} free; {fix}."
    )


def _elements(shape: Sequence[int]) -> int:
    return math.prod(int(x) for x in shape)


def forward_bytes(obs_shape: Sequence[int], batch: int = 1) -> int:
    """One forward and backward pass of ``batch`` observations: float32 input plus activations."""
    return int(batch) * _elements(obs_shape) * 4 * (2 + ACTIVATION_VALUES_PER_INPUT)


def parameter_bytes(n_params: int) -> int:
    """Training ``n_params`` float32 parameters: weights, gradients and Adam's two moments."""
    return int(n_params) * 4 * 4


def env_bytes(obs_shape: Sequence[int]) -> int:
    """One env drawing ``obs_shape`` = (stack, W, H) frames: the stacked frames, the
    observation space's bounds, and the rendering surfaces of one frame."""
    stack, w, h = (int(x) for x in obs_shape)
    return 3 * stack * w * h + _RENDER_BYTES_PER_PIXEL * w * h


def trial_bytes(obs_shape: Sequence[int], *, n_envs: int, n_steps: int, batch_size: int,
                itemsize: int = 1) -> int:
    """One training trial: its process, its envs, PPO's rollout buffer and one minibatch.

    SB3's rollout buffer holds ``n_steps x n_envs`` observations in the frames' dtype
    (``itemsize`` bytes: uint8 frames, 1); a minibatch, at most the whole rollout, is
    made float32 for the forward pass.
    """
    rollout = int(n_steps) * int(n_envs)
    workers = int(n_envs) if n_envs > 1 else 0  # one env runs in the trial's own process
    return (
        TRIAL_PROCESS_BYTES
        + workers * ENV_WORKER_BYTES
        + (int(n_envs) + 1) * env_bytes(obs_shape)  # training envs and the evaluation env
        + rollout * _elements(obs_shape) * int(itemsize)
        + forward_bytes(obs_shape, min(int(batch_size), rollout))
    )


def check_env_fits(obs_shape: Sequence[int], *, what: str) -> None:
    """An env with (stack, W, H) frames fits (checked before highway-env allocates them)."""
    check_fits(what, env_bytes(obs_shape) + forward_bytes(obs_shape),
               "pass a smaller observation_shape or stack_size (the paper uses 4 frames of 150x150)")


def check_trial_fits(obs_shape: Sequence[int], *, n_envs: int, n_steps: int, batch_size: int,
                     jobs: int = 1, itemsize: int = 1) -> None:
    """``jobs`` trials of this size fit at once; the refusal names every size that counts."""
    one = trial_bytes(obs_shape, n_envs=n_envs, n_steps=n_steps, batch_size=batch_size,
                      itemsize=itemsize)
    stack, w, h = (int(x) for x in obs_shape)
    what = (f"training with {stack} frame(s) of {w}x{h} px, train.n_envs={n_envs}, "
            f"ppo.n_steps={n_steps}, ppo.batch_size={batch_size}")
    if jobs > 1:
        what += f" in {jobs} trials at once (--jobs {jobs})"
    check_fits(what, one * max(1, int(jobs)),
               "lower one of them (the rollout buffer holds n_steps x n_envs observations)"
               + (", or run fewer --jobs" if jobs > 1 else ""))


__all__ = [
    "available_bytes",
    "check_env_fits",
    "check_fits",
    "check_trial_fits",
    "env_bytes",
    "forward_bytes",
    "gib",
    "parameter_bytes",
    "trial_bytes",
]
