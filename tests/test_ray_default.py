"""``--executor ray`` without a cluster: the executor starts its own local Ray and shuts it down.

tests/test_ray.py runs its trials on a cluster its fixture started (the executor then
uses it as is); this module is the user's default path, with Ray not initialised in
this process: ``RayExecutor`` must start a local cluster, run the trial in a worker,
shut the cluster down afterwards, and start none when every trial is already done.
"""

from __future__ import annotations

import json
import os

import pytest
from test_study import _overrides

from drivefx_core.executors.ray_executor import RayExecutor
from drivefx_core.study import compare

pytestmark = pytest.mark.slow

ray = pytest.importorskip("ray")


@pytest.fixture
def no_cluster():
    """Ray not initialised here (test_ray.py's module cluster is shut down after its module)."""
    if ray.is_initialized():
        ray.shutdown()
    yield
    if ray.is_initialized():  # a failed test must not leave its cluster to the next one
        ray.shutdown()


@pytest.fixture
def init_calls(monkeypatch):
    """Every ``ray.init`` call, passed through to the real one."""
    calls = []
    real = ray.init

    def counting(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(ray, "init", counting)
    return calls


def test_executor_starts_and_shuts_down_its_own_local_cluster(no_cluster, init_calls, tmp_path):
    out = tmp_path / "study"
    during = []

    def on_result(res):
        during.append((res.state, res.skipped, ray.is_initialized()))

    summary = compare(["nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides(),
                      executor=RayExecutor(num_cpus=2), on_result=on_result)
    assert summary.missing == [] and summary.rows[0].seeds_done == 1
    assert during == [("done", False, True)]  # ran while the cluster was up...
    assert not ray.is_initialized()  # ...which is gone again
    assert len(init_calls) == 1 and init_calls[0]["num_cpus"] == 2
    assert init_calls[0]["include_dashboard"] is False
    status = json.loads((out / "nature_cnn" / "seed_0" / "status.json").read_text())
    assert status["state"] == "done" and status["pid"] != os.getpid()  # in a Ray worker

    # every trial done: no cluster is started at all
    during.clear()
    summary = compare(["nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides(),
                      executor=RayExecutor(num_cpus=2), on_result=on_result)
    assert during == [("done", True, False)]
    assert len(init_calls) == 1 and not ray.is_initialized()
    assert summary.rows[0].seeds_done == 1
