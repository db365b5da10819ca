"""Stop a run on SIGTERM or SIGHUP the way Ctrl-C stops it.

``timeout``, ``docker stop``, Slurm, Kubernetes, systemd and Ray stop work with
SIGTERM first; a closed terminal or SSH session sends SIGHUP. Inside
:func:`stop_on_signals` both raise :class:`Interrupted`, a ``KeyboardInterrupt``,
in the main thread, so they take exactly the path of Ctrl-C: the running trial is
marked ``interrupted``, a checkpoint is written when one can be, the study lock is
released, and the CLI exits with the conventional status ``128 + signal number``
(143 for SIGTERM, 129 for SIGHUP).

Two things used to swallow or bypass the signal: SDL's own handler (installed when
pygame's display initialises; ``drivefx_core.scenarios.rendering`` sets
``SDL_NO_SIGNAL_HANDLERS=1`` first) and Ray's ``ray.init``, which replaces the
driver's SIGTERM handler with ``sys.exit`` (the Ray executor reinstalls ours).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

#: Signals that stop a run like Ctrl-C (SIGINT keeps Python's own handler).
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)
)

_received: list[int] = []  # signals our handler caught during the current outermost block
_depth = [0]  # nesting of stop_on_signals blocks (the CLI's, then the Ray executor's)


class Interrupted(KeyboardInterrupt):
    """A stop signal (SIGTERM, SIGHUP) turned into a ``KeyboardInterrupt``.

    :param signum: the signal number.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = int(signum)

    @property
    def exit_status(self) -> int:
        """The shell convention for a process stopped by a signal: ``128 + signum``."""
        return 128 + self.signum


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15 (``signal N`` for a number without a name)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def received() -> int | None:
    """The first stop signal our handler caught in this process, or ``None``."""
    return _received[0] if _received else None


def _handler(signum: int, _frame) -> None:
    first = not _received
    _received.append(signum)
    if first:
        raise Interrupted(signum)
    # a second signal while the first one is being handled (checkpoint, status):
    # let that cleanup finish; SIGKILL or Ctrl-C still stop it at once


def _replaceable(handler) -> bool:
    """Ours to replace: the default, or a handler set outside Python (SDL's, for one).

    ``SIG_IGN`` is respected (``nohup`` ignores SIGHUP on purpose), and so is any
    Python handler the caller installed (unless ``force``).
    """
    return handler in (signal.SIG_DFL, None)


@contextlib.contextmanager
def stop_on_signals(*, force: bool = False) -> Iterator[None]:
    """Within the block, SIGTERM/SIGHUP raise :class:`Interrupted`; handlers restored after.

    Only in the main thread (Python delivers signals there; elsewhere this is a
    no-op). ``force`` also replaces Python handlers set by others (Ray's).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _depth[0] == 0:
        _received.clear()  # a new run in this process: an old signal is handled already
    previous = {}
    for sig in STOP_SIGNALS:
        old = signal.getsignal(sig)
        if old is _handler or old == signal.SIG_IGN or not (force or _replaceable(old)):
            continue
        previous[sig] = old
        signal.signal(sig, _handler)
    _depth[0] += 1
    try:
        yield
    finally:
        _depth[0] -= 1
        for sig, old in previous.items():
            with contextlib.suppress(TypeError, ValueError):
                # None (a handler set outside Python) cannot be reinstalled: default
                signal.signal(sig, signal.SIG_DFL if old is None else old)


def describe(exc: BaseException) -> str:
    """What stopped a trial, for ``status.json`` (``SIGTERM``, ``Ctrl-C``, ...)."""
    if isinstance(exc, Interrupted):
        return signal_name(exc.signum)
    if isinstance(exc, KeyboardInterrupt):
        # Ray's ray.cancel raises a plain KeyboardInterrupt inside the task
        return signal_name(received()) if received() else "KeyboardInterrupt (Ctrl-C or ray.cancel)"
    if isinstance(exc, SystemExit):
        return f"SystemExit({exc.code}) (a Ray worker receiving SIGTERM exits this way)"
    if received() is not None:
        # the stop surfaced as another exception: raised inside a callback that torch's
        # autograd engine (or a C extension) calls, it comes back as a RuntimeError
        return f"{signal_name(received())} (raised as {type(exc).__name__} where it landed)"
    return type(exc).__name__


__all__ = ["STOP_SIGNALS", "Interrupted", "describe", "received", "signal_name", "stop_on_signals"]
