"""drivefx_core.interrupt: what a trial's status says stopped it."""

from __future__ import annotations

import os
import signal
import time

import pytest

import drivefx_core.interrupt as interrupt
from drivefx_core.interrupt import Interrupted, describe, stop_on_signals


def test_a_stop_that_surfaces_as_another_exception_is_named_by_its_signal():
    """A SIGTERM raised inside a callback torch's autograd engine runs comes back as a
    RuntimeError; the trial must still say SIGTERM (CI saw "stopped by RuntimeError")."""
    assert describe(RuntimeError("boom")) == "RuntimeError"  # no signal: the error itself
    try:
        with stop_on_signals():
            with pytest.raises(Interrupted) as got:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)  # the handler raises at once: never slept in full
            assert describe(got.value) == "SIGTERM"
            surfaced = describe(RuntimeError("wrapped by autograd"))
            assert surfaced.startswith("SIGTERM") and "RuntimeError" in surfaced, surfaced
    finally:
        interrupt._received.clear()  # the signal was this test's: later runs in this process must not see it
    assert describe(RuntimeError("boom")) == "RuntimeError"
