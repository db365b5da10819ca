"""SG08: a stop with ``train.n_envs=2`` must never hang in ``SubprocVecEnv.close()``.

SB3's close waits without a limit for a pending reply of every worker. A stop signal
that lands inside ``step_wait`` after one worker's reply was read leaves ``waiting``
set, and that reply never comes again: 2 of 7 SIGTERMs hung until an outer SIGKILL.
These tests put the vec env in exactly that state (and in "a worker already gone")
and require close() to return within 10 s with no worker left.
``benchmarks/sigterm_n_envs2.py`` sends real SIGTERMs to real runs, 20 times.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

OPTS = {"config": {"observation": {"observation_shape": [32, 32]}, "duration": 5}}


def _closed_within(venv, seconds: float) -> bool:
    done = threading.Event()

    def close():
        venv.close()
        done.set()

    threading.Thread(target=close, daemon=True).start()
    return done.wait(seconds)


@pytest.fixture
def venv():
    from drivefx_core.scenarios import make_vec_env

    v = make_vec_env("paper", n_envs=2, seed=0, **OPTS)
    v.reset()
    yield v
    for p in v.processes:  # never leave a worker behind, whatever the test did
        if p.is_alive():
            p.kill()


def test_close_after_a_stop_inside_step_wait_is_bounded(venv):
    venv.step_async(np.zeros((2, 1), dtype=np.float32))
    venv.remotes[0].recv()  # step_wait read worker 0's reply, then the signal arrived
    assert venv.waiting
    t0 = time.monotonic()
    assert _closed_within(venv, 10.0), "SubprocVecEnv.close() hung on a reply read already"
    assert time.monotonic() - t0 < 10.0
    assert not any(p.is_alive() for p in venv.processes)


def test_close_with_a_worker_already_gone_is_bounded(venv):
    venv.step_async(np.zeros((2, 1), dtype=np.float32))
    venv.processes[1].kill()
    venv.processes[1].join(5)
    assert _closed_within(venv, 10.0)
    assert not any(p.is_alive() for p in venv.processes)


def test_close_of_a_worker_stuck_in_a_step_terminates_it(venv, monkeypatch):
    """A worker that never answers (stuck in C code) is terminated after the deadline."""
    import drivefx_core.scenarios.vec as vec

    monkeypatch.setattr(vec, "CLOSE_DEADLINE_S", 1.0)
    import os
    import signal

    os.kill(venv.processes[0].pid, signal.SIGSTOP)  # frozen: no reply, no exit on "close"
    venv.step_async(np.zeros((2, 1), dtype=np.float32))
    assert _closed_within(venv, 10.0)
    assert not any(p.is_alive() for p in venv.processes)
