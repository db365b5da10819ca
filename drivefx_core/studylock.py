"""Is a study folder being run? ``study.lock``, held with the kernel's ``flock``.

A pid in a lock file says who wrote it, not whether that run still runs: after a
crash the system gives the pid to another program (a shell, ``sleep``, another
Python), and a pid check alone would keep the study locked for no reason. The run
therefore also holds an ``flock`` on ``study.lock`` for as long as it runs; the
kernel drops it when the process ends, however it ends (SIGKILL, OOM killer), and
no other program can hold it by chance. A lock file that records ``"flock": true``
and is not held is left over from a run that is gone.

Locks written before this (no ``flock`` key) fall back to the pid, its start time,
and the program's command line, which must name drivefx.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: no flock; the pid checks decide
    fcntl = None  # type: ignore[assignment]


def _open(path: Path) -> int | None:
    """A read-only descriptor of ``path`` to flock, or ``None`` (no flock here, or unreadable)."""
    if fcntl is None:
        return None
    try:
        return os.open(path, os.O_RDONLY)
    except OSError:
        return None


def hold(path: Path) -> int | None:
    """Take ``path``'s flock for this process (an open descriptor to keep; ``None``: no flock here)."""
    if (fd := _open(path)) is None:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def release(fd: int | None) -> None:
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)  # closing drops the flock


def is_held(path: Path) -> bool | None:
    """Whether some live process holds ``path``'s flock (``None``: cannot tell here)."""
    if (fd := _open(path)) is None:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return None  # a file system without flock
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def runs_drivefx(pid: int) -> bool | None:
    """Whether process ``pid``'s command line names drivefx (``None``: no ``/proc`` here).

    The console script (``.../bin/drivefx``), ``python -m drivefx_core...`` and the
    ``--jobs`` workers all do; a pid reused by another program does not.
    """
    try:
        with open(f"/proc/{int(pid)}/cmdline", "rb") as fh:
            cmd = fh.read()
    except FileNotFoundError:
        return False if Path("/proc/self").exists() else None
    except OSError:
        return None
    return b"drivefx" in cmd


__all__ = ["hold", "is_held", "release", "runs_drivefx"]
