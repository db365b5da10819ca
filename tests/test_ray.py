"""``--executor ray`` for real: a local Ray cluster (2 CPUs), real trials, a real SIGKILL.

Same tiny settings as tests/test_study.py (64x64 frames, 5 s episodes, a few
hundred steps). One cluster for the module; every trial is a Ray task.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import assert_one_line_error, make_plugin_dist
from test_study import _overrides, _set_args

from drivefx_core.errors import ConfigError, DrivefxError
from drivefx_core.executors import make_executor
from drivefx_core.executors.ray_executor import (
    ProgressBoard,
    RayExecutor,
    _run_trial_task,
    gpu_share,
    read_progress,
    shared_anchor,
    worker_env,
)
from drivefx_core.study import compare, plan_study
from drivefx_core.trial import checkpoints

pytestmark = pytest.mark.slow  # trains PPO for real

STEPS = 128
RAY_NICENESS = "RAY_worker_niceness"  # Ray's own spelling


@pytest.fixture(scope="module")
def cluster():
    """A real local Ray cluster for the module (the tests without Ray need none)."""
    ray = pytest.importorskip("ray")
    # at drivefx's own priority, as RayExecutor starts a local cluster: Ray's default nice 15
    # leaves these trials almost no CPU on a busy machine
    previous = os.environ.get(RAY_NICENESS)
    os.environ[RAY_NICENESS] = "0"
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    try:
        yield ray
    finally:
        ray.shutdown()
        if previous is None:
            os.environ.pop(RAY_NICENESS, None)
        else:
            os.environ[RAY_NICENESS] = previous


def _cli():
    from drivefx_core.cli.main import cli

    return cli


def _files(root: Path) -> list[str]:
    """Every file under ``root``, TensorBoard event names (time, host, pid) normalised.

    ``report/`` and ``media/`` are left out: the CLI's compare writes them afterwards (the
    report, and the episodes it shows), whatever the executor.
    """
    names = []
    for p in root.rglob("*"):
        if p.is_file() and p.relative_to(root).parts[0] not in ("report", "media"):
            rel = str(p.relative_to(root))
            names.append(re.sub(r"events\.out\.tfevents\..*$", "events.out.tfevents.*", rel))
    return sorted(names)


def _close(a, b, rel=1e-4) -> bool:
    """Equal structures; numbers (also numeric strings, as in CSV rows) equal to ``rel``."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rel) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_close(x, y, rel) for x, y in zip(a, b, strict=True))
    if isinstance(a, str) and isinstance(b, str):
        try:
            a, b = float(a), float(b)
        except ValueError:
            return a == b
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float):
        return a == b
    return math.isclose(a, b, rel_tol=rel, abs_tol=1e-12)


def test_ray_study_matches_a_local_run_and_a_rerun_skips_it(cluster, tmp_path):
    ray_out, local_out = tmp_path / "ray", tmp_path / "local"
    args = ["compare", "nature_cnn", "sam_msnet", "--steps", str(STEPS), "--seeds", "1",
            "--out", str(ray_out), "--executor", "ray", *_set_args()]
    t0 = time.perf_counter()
    res = CliRunner().invoke(_cli(), args)
    ray_s = time.perf_counter() - t0
    assert res.exit_code == 0, res.output
    assert res.output.count("  done    ") == 2 and "[trained]" in res.output
    t0 = time.perf_counter()
    local = compare(["nature_cnn", "sam_msnet"], steps=STEPS, seeds=1, out=local_out,
                    overrides=_overrides())
    print(f"ray {ray_s:.1f} s, local {time.perf_counter() - t0:.1f} s")

    # the same folder layout and files, trial by trial
    assert _files(ray_out) == _files(local_out)
    assert "nature_cnn/seed_0/model.zip" in _files(ray_out)
    assert not (ray_out / "study.lock").exists()
    for trial in ("nature_cnn/seed_0", "sam_msnet/seed_0"):
        a, b = (json.loads((d / trial / "config.json").read_text()) for d in (ray_out, local_out))
        assert a == b
        sa, sb = (json.loads((d / trial / "status.json").read_text()) for d in (ray_out, local_out))
        assert sorted(sa) == sorted(sb) and sa["state"] == "done" and sa["attempts"] == 1
        assert sa["pid"] != os.getpid()  # it ran in a Ray worker
        # same seeds, one torch thread each: the same policy and races. Exact when run
        # alone; once, in a full suite on a loaded machine, one return differed by 7e-6
        # (relative; same steps and outcomes), cause not found: returns to 1e-4.
        ea, eb = (json.loads((d / trial / "evaluation.json").read_text()) for d in (ray_out, local_out))
        assert _close(ea["per_episode"], eb["per_episode"]), (trial, ea["per_episode"], eb["per_episode"])
        assert _close(ea["mean_return"], eb["mean_return"]), trial

    # the same summary format; equal numbers apart from the training times
    with open(ray_out / "summary.csv") as fh:
        ray_rows = list(csv.DictReader(fh))
    with open(local_out / "summary.csv") as fh:
        local_rows = list(csv.DictReader(fh))
    assert list(ray_rows[0]) == list(local_rows[0])
    for r in (*ray_rows, *local_rows):
        r.pop("train_time_s_mean")
    assert _close(ray_rows, local_rows), (ray_rows, local_rows)
    assert _close([r.return_mean for r in local.rows],
                  [float(r["return_mean"]) for r in ray_rows if r["kind"] == "arm"])
    md = (ray_out / "summary.md").read_text().splitlines()
    assert md[:6] == (local_out / "summary.md").read_text().splitlines()[:6]

    # rerun: nothing is submitted, nothing changes
    before = {p: p.stat().st_mtime_ns for p in ray_out.rglob("*") if p.is_file() and "seed_" in str(p)}
    res = CliRunner().invoke(_cli(), args)
    assert res.exit_code == 0, res.output
    assert res.output.count("skipped (done before)") == 2 and "0 to run" in res.output
    assert {p: p.stat().st_mtime_ns for p in before} == before

    # what the live table reads from a trial folder
    p = read_progress(ray_out / "sam_msnet" / "seed_0")
    assert p["state"] == "done" and p["steps"] == p["total"] == STEPS and p["steps_per_s"] > 0


def test_killed_worker_is_retried_and_the_trial_resumes(cluster, tmp_path):
    out = tmp_path / "killed"
    over = {**_overrides(), "ppo.n_steps": 32, "train.checkpoint_freq": 32, "eval.freq": 0}
    victim = out / "nature_cnn" / "seed_0"
    killed: dict = {}

    def killer():
        # until the victim trains with a checkpoint: under load Ray may start it minutes late
        deadline = time.time() + 800
        while time.time() < deadline and not killed:
            status = read_progress(victim)
            if status["state"] == "running" and status["pid"] and checkpoints(victim):
                killed.update(pid=status["pid"], at=status["steps"], attempts=status["attempts"])
                os.kill(status["pid"], signal.SIGKILL)
                return
            time.sleep(0.02)

    buf = io.StringIO()
    from rich.console import Console

    console = Console(file=buf, force_terminal=True, width=140)
    executor = RayExecutor(progress=True, console=console, poll_s=0.2)
    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    results = []
    summary = compare(["nature_cnn"], steps=480, seeds=2, out=out, overrides=over,
                      executor=executor, on_result=results.append)
    thread.join(5)
    assert killed, "the trial finished before it could be killed"
    assert killed["pid"] != os.getpid() and killed["attempts"] == 1
    # every trial present and done; the killed one ran twice and resumed from its checkpoint
    assert summary.missing == [] and summary.rows[0].seeds_done == 2
    assert [r.state for r in results] == ["done", "done"]
    status = json.loads((victim / "status.json").read_text())
    assert status["state"] == "done" and status["attempts"] == 2 and status["pid"] != killed["pid"]
    assert status["resumed_from"] >= 32 and status["timesteps"] == 480
    with open(victim / "progress.csv") as fh:
        steps = [int(float(r["time/total_timesteps"])) for r in csv.DictReader(fh)]
    assert steps == list(range(32, 481, 32))  # logs stitched: no gap, no duplicate
    other = json.loads((out / "nature_cnn" / "seed_1" / "status.json").read_text())
    assert other["state"] == "done" and other["attempts"] == 1
    # the live table was drawn while the trials ran
    text = buf.getvalue()
    assert "steps/s" in text and "running (training)" in text and "nature_cnn seed 0" in text
    assert executor.board is not None and executor.board.rows[0].attempt == 2


def test_a_worker_lost_more_than_max_retries_is_failed_then_a_rerun_resumes(cluster, tmp_path):
    out = tmp_path / "lost"
    over = {**_overrides(), "ppo.n_steps": 32, "train.checkpoint_freq": 32, "eval.freq": 0}
    trial = out / "nature_cnn" / "seed_0"
    killed: list = []

    def killer():
        # until the victim trains with a checkpoint: under load Ray may start it minutes late
        deadline = time.time() + 800
        while time.time() < deadline:
            status = read_progress(trial)
            if status["state"] == "running" and status["pid"] and checkpoints(trial):
                killed.append(status["pid"])
                os.kill(status["pid"], signal.SIGKILL)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    summary = compare(["nature_cnn"], steps=320, seeds=1, out=out, overrides=over,
                      executor=RayExecutor(max_retries=0))
    thread.join(5)
    assert killed
    [missing] = summary.missing
    assert missing["state"] == "failed" and "Ray lost the trial's worker 1 time(s)" in missing["error"]
    assert "rerun to resume" in missing["error"]
    assert json.loads((trial / "status.json").read_text())["state"] == "failed"
    # the same study again: it resumes from the checkpoint the lost worker left
    results = []
    summary = compare(["nature_cnn"], steps=320, seeds=1, out=out, overrides=over,
                      executor=RayExecutor(), on_result=results.append)
    assert summary.missing == [] and results[0].resumed_from and results[0].resumed_from >= 32
    status = json.loads((trial / "status.json").read_text())
    assert status["state"] == "done" and status["attempts"] == 2 and status["error"] is None


BOOM = """
import torch
from torch import nn
from drivefx_core import ExtractorSpec, hookimpl


class Boom(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv2d(c, 4, 8, 8)

    def forward(self, x):
        if torch.is_grad_enabled():  # builds and acts fine; the first update raises
            raise RuntimeError("boom: this extractor cannot be trained")
        return self.conv(x)


@hookimpl
def register_extractors(register):
    register(ExtractorSpec(name="boom", family="test", summary="raises when trained",
                           factory=lambda ctx: Boom(ctx.in_channels)))
"""


def test_a_trial_that_raises_is_reported_failed_not_retried(cluster, tmp_path, monkeypatch):
    from drivefx_core.registry import reset_registry

    site = make_plugin_dist(tmp_path / "site", "drivefx-boom", "drivefx_boom", BOOM, ep_name="boom")
    monkeypatch.syspath_prepend(str(site))  # the driver validates it...
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")])))
    reset_registry()  # ...and the workers load it through PYTHONPATH (runtime_env env_vars)
    try:
        out = tmp_path / "boom"
        results = []
        summary = compare(["boom", "nature_cnn"], steps=64, seeds=1, out=out, overrides=_overrides(),
                          executor="ray", on_result=results.append)
    finally:
        reset_registry()
    assert sorted((r.label, r.state) for r in results) == [("boom", "failed"), ("nature_cnn", "done")]
    assert [(m["label"], m["state"]) for m in summary.missing] == [("boom", "failed")]
    assert "RuntimeError: boom: this extractor cannot be trained" in summary.missing[0]["error"]
    assert summary.row("nature_cnn").seeds_done == 1 and summary.row("boom").seeds_done == 0
    md = (out / "summary.md").read_text()
    assert "boom seed 0 (boom/seed_0): failed: RuntimeError: boom" in md
    status = json.loads((out / "boom" / "seed_0" / "status.json").read_text())
    assert status["state"] == "failed" and status["attempts"] == 1  # not retried
    assert "boom: this extractor cannot be trained" in (out / "boom" / "seed_0" / "error.txt").read_text()
    with open(out / "summary.csv") as fh:
        rows = {r["extractor"]: r for r in csv.DictReader(fh)}
    assert rows["boom"]["not_done"] == "seed 0: failed" and rows["nature_cnn"]["seeds_done"] == "1"


def test_without_ray_the_cli_refuses_in_one_line_before_training(tmp_path):
    out = tmp_path / "never"
    code = ("import sys; sys.modules['ray'] = None; from drivefx_core.cli.main import cli; "
            "cli(prog_name='drivefx')")
    proc = subprocess.run(
        [sys.executable, "-c", code, "compare", "nature_cnn", "--steps", "64", "--out", str(out),
         "--executor", "ray"], capture_output=True, text=True, timeout=120)
    line = assert_one_line_error(proc, "--executor ray needs Ray", "pip install 'drivefx[ray]'")
    assert line.startswith("Error: ")
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--executor", "rey"], "unknown executor 'rey'. Did you mean: ray"),
        (["--address", "auto"], "--address needs --executor ray"),
        (["--gpus-per-trial", "0.5"], "--gpus-per-trial needs --executor ray"),
        (["--executor", "ray", "--cpus-per-trial", "0"], "--cpus-per-trial must be a positive number"),
        (["--executor", "ray", "--gpus-per-trial", "lots"], "--gpus-per-trial must be a number >= 0"),
        (["--executor", "ray", "--gpus-per-trial", "1.5"], "--gpus-per-trial must be 0, a fraction"),
    ],
)
def test_executor_options_are_checked_before_training(tmp_path, extra, needle):
    out = tmp_path / "never"
    res = CliRunner().invoke(_cli(), ["compare", "nature_cnn", "--steps", "64", "--out", str(out), *extra])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert not out.exists()


def test_resources_env_and_gpu_share(cluster, tmp_path, monkeypatch):
    ray = cluster
    plan = plan_study(["nature_cnn"], steps=64, seeds=1, out=tmp_path / "s",
                      overrides={**_overrides(), "train.n_envs": 3})
    ex = RayExecutor()
    assert ex._resources(ray, plan.specs, started=False) == [(3.0, 0.0)]  # n_envs CPUs, no GPU here
    with pytest.raises(ConfigError, match="needs 3 CPU"):
        ex._resources(ray, plan.specs, started=True)  # our own 2-CPU cluster could never run it
    gpu_ex = RayExecutor(cpus_per_trial=1, gpus_per_trial=0.25)
    assert gpu_ex._resources(ray, plan.specs, started=False) == [(1.0, 0.25)]
    with pytest.raises(ConfigError, match="needs 0.25 GPU"):
        gpu_ex._resources(ray, plan.specs, started=True)
    assert gpu_share(0, 16, 1, 8) == 0.0
    assert gpu_share(1, 16, 2, 8) == 0.12  # 8 trials at once share one GPU
    assert gpu_share(4, 8, 1, 2) == 1.0  # never more than one GPU per trial
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # would render black frames: replaced
    monkeypatch.setenv("DRIVEFX_PLUGINS", "drivefx,example")
    env = worker_env()
    assert env["SDL_VIDEODRIVER"] == "offscreen" and env["DRIVEFX_PLUGINS"] == "drivefx,example"
    assert env["DRIVEFX_NO_PROGRESS"] == "1"
    assert ex.job_runtime_env() is None  # a local cluster shares this install
    shipped = RayExecutor(address="auto").job_runtime_env()["py_modules"]
    assert [Path(p).name for p in shipped] == ["drivefx_core", "drivefx_plugins"]
    assert all(Path(p, "__init__.py").is_file() for p in shipped)
    assert ex.task_runtime_env()["env_vars"]["SDL_VIDEODRIVER"] == "offscreen"
    assert isinstance(make_executor("ray"), RayExecutor)
    board = ProgressBoard(plan.specs)
    assert [(r.state, r.steps, r.total) for r in board.rows] == [("queued", 0, 64)]
    with pytest.raises(DrivefxError):
        make_executor("ray", cpus_per_trial="-1")


def test_a_node_without_the_shared_study_folder_refuses_the_trial(tmp_path):
    study = tmp_path / "study"
    study.mkdir()
    assert shared_anchor(study / "nature_cnn" / "seed_0") == str(study)  # what the driver sends
    spec = plan_study(["nature_cnn"], steps=64, seeds=1, out=study, overrides=_overrides()).specs[0]
    elsewhere = str(tmp_path / "not-mounted-here")  # what a node without the shared disk sees
    with pytest.raises(DrivefxError, match="must be on storage every node mounts"):
        _run_trial_task(spec.to_dict(), 1, elsewhere)
    assert not Path(spec.out).exists()
