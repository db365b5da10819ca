"""Machine facts: the CPU's flags and model, bf16 support, devices, torch's thread counts.

Read once per process (``/proc/cpuinfo`` is cached); :func:`machine_info` is what a speed
decision and ``drivefx bench`` record about where they measured.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
from collections.abc import Iterator
from typing import Any

from drivefx_core.errors import ConfigError

CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


# -- the machine ---------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[frozenset[str], str]:
    flags: set[str] = set()
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
        for line in f:
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "flags" and not flags:
                flags = set(value.split())
            elif key == "model name" and value.strip():
                model = value.strip()
    return frozenset(flags), model


def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of ``/proc/cpuinfo`` (empty where there is none)."""
    return _cpuinfo()[0]


def cpu_model() -> str:
    return _cpuinfo()[1]


def cpu_capability() -> str:
    """torch's dispatch level for this CPU (``AVX512``, ``AVX2``, ``DEFAULT`` ...)."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # very old torch
        return "unknown"


def cpu_bf16_flags() -> list[str]:
    """The native-bf16 CPU flags present (``avx512_bf16``, ``amx_bf16``)."""
    return sorted(f for f in CPU_BF16_FLAGS if f in cpu_flags())


def resolve_device(device: Any = "auto"):
    """``torch.device`` for ``"auto"`` (CUDA when available, as SB3), a name or a device."""
    import torch

    if isinstance(device, torch.device):
        return device
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={device!r} but torch sees no CUDA device; use device='cpu' or 'auto'.")
    return dev


def bf16_supported(device: Any = "cpu") -> bool:
    """Native bf16 maths on ``device``: CUDA ``is_bf16_supported()``; CPU AVX512-BF16 or AMX.

    On a CPU without them autocast still runs bf16, emulated and slow, so "auto"
    does not try it there.
    """
    import torch

    dev = resolve_device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if dev.type != "cpu":
        return False
    if cpu_bf16_flags():
        return True
    with contextlib.suppress(Exception):
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()) and "AVX512" in cpu_capability()
    return False


def device_name(device: Any) -> str:
    import torch

    dev = resolve_device(device)
    if dev.type == "cuda":
        return torch.cuda.get_device_name(dev)
    return cpu_model()


def machine_info(device: Any = "auto") -> dict[str, Any]:
    """What a speed decision depends on besides the model: device, torch, CPU, threads."""
    import torch

    dev = resolve_device(device)
    return {
        "device": dev.type,
        "device_name": device_name(dev),
        "torch": torch.__version__,
        "cpu_capability": cpu_capability(),
        "cpu_bf16_flags": cpu_bf16_flags(),
        "bf16_supported": bf16_supported(dev),
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }


# -- threads ---------------------------------------------------------------------


def set_threads(n: int | None = None, interop: int | None = None) -> dict[str, int]:
    """Set torch's intra-op (``n``) and inter-op threads; return the previous values.

    ``None`` leaves a count alone; ``0`` means torch's default (one per core).
    ``torch.set_num_interop_threads`` works only before torch's first parallel
    work; later it is skipped and the current value is kept (and returned).
    Process-wide: SubprocVecEnv workers are separate processes and unaffected.
    """
    import torch

    prev = {"num_threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads()}
    for name, value in (("n", n), ("interop", interop)):
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
            raise ConfigError(f"set_threads: {name}={value!r} must be an integer >= 0 (0 = torch default).")
    if n is not None:
        torch.set_num_threads(n or (os.cpu_count() or 1))
    if interop is not None:
        with contextlib.suppress(RuntimeError):  # "cannot set ... after parallel work has started"
            torch.set_num_interop_threads(interop or (os.cpu_count() or 1))
    return prev


@contextlib.contextmanager
def threads(n: int | None = None) -> Iterator[None]:
    """``with threads(1):`` runs the block with ``n`` intra-op threads, then restores them."""
    import torch

    prev = torch.get_num_threads()
    if n is not None:
        set_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


