"""How the process's C allocator treats freed memory: keep it (drivefx's default) or give it back.

glibc's ``malloc`` serves every block above its mmap threshold (128 KiB, rising
to at most 32 MiB) with a fresh ``mmap`` and unmaps it again on ``free``, and it
trims the top of the heap whenever more than twice that is free. A PPO update at
150x150 allocates and frees the same activation maps (tens of MB each at batch
64) for every minibatch, so every map is new memory: the kernel zero-fills it
page by page on first touch. resnet18's bf16 update took ~80k of these page
faults per epoch of 128 samples (a GB of fresh pages), about a tenth of its time
(docs/performance.md, "Freed memory").

``keep`` sets ``M_MMAP_MAX=0`` (no block gets its own mapping) and
``M_TRIM_THRESHOLD`` to the maximum (the heap is never trimmed), so freed maps are
reused as they are. Results are bit-identical (the same arithmetic on other
addresses); the cost is that the process holds its peak memory until it exits,
which is what drivefx's memory checks assume anyway. ``system`` leaves glibc's
behaviour. Elsewhere than glibc (macOS, musl) both are the same: the system's.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from typing import Any

from drivefx_core.errors import ConfigError

#: The values of ``train.allocator``.
ALLOCATORS: tuple[str, ...] = ("keep", "system")
DEFAULT_ALLOCATOR = "keep"

# <malloc.h>: the mallopt parameters used here.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_INT_MAX = 2**31 - 1


def check_allocator(value: Any) -> None:
    """One-line ``ConfigError`` unless ``value`` is one of :data:`ALLOCATORS`."""
    if value not in ALLOCATORS:
        raise ConfigError(
            f"train.allocator={value!r} is not valid; use 'keep' (reuse freed memory, the default) "
            "or 'system' (the C library's own behaviour)."
        )


@functools.lru_cache(maxsize=1)
def _mallopt() -> Any | None:
    """glibc's ``mallopt`` (None where the C library has none)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        fn = libc.mallopt
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return fn


def apply_allocator(mode: str = DEFAULT_ALLOCATOR) -> bool:
    """Set the process's allocator behaviour; True when ``keep`` took effect.

    ``keep`` holds for the rest of the process (glibc has no way back that would
    return what is already kept), so ``system`` after ``keep`` changes nothing:
    it is meant for a process that never asked for ``keep``.
    """
    check_allocator(mode)
    if mode != "keep":
        return False
    mallopt = _mallopt()
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _INT_MAX))


__all__ = ["ALLOCATORS", "DEFAULT_ALLOCATOR", "apply_allocator", "check_allocator"]
