"""Real stop signals on real runs: SIGTERM/SIGHUP stop a compare like Ctrl-C, and it resumes.

Each test starts a real ``drivefx compare`` (tiny settings: 64x64 frames, 5 s
episodes, rollouts of 64 steps), waits until it trains past a checkpoint, sends a
real signal, and checks: the run exits within 10 s with 128 + the signal number,
the trial says ``interrupted`` (never ``running``), a checkpoint is there, no
process of the run is left, and the same command resumes from that checkpoint.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivefx_core.study.progress import study_progress

SETS = [
    "ppo.n_steps=64",
    "ppo.n_epochs=2",
    "eval.episodes=1",
    "eval.freq=64",
    "eval.periodic_episodes=1",
    "env.config.duration=5",
    "env.config.observation.observation_shape=[64, 64]",
    "train.checkpoint_freq=64",
    "train.torch_threads=1",
    "extractor.features_dim=32",
]


def stop_within_s(quiet_s: float = 10.0) -> float:
    """10 s on a quiet machine; stretched by how oversubscribed the cores are (read when asked).

    A stop is a checkpoint write and an exit of every process of the run: with
    other work queued on the cores (a 1-minute load average of 4 on 2 cores),
    it gets a half share of them and takes about twice as long.
    """
    cores = os.cpu_count() or 1
    return quiet_s * max(1.0, os.getloadavg()[0] / cores)


def _args(out: Path, steps: int, *extra: str) -> list[str]:
    sets = [a for s in SETS for a in ("--set", s)]
    return ["compare", "nature_cnn", "--steps", str(steps), "--seeds", "1", "--out", str(out),
            "--no-report", "--no-progress", *sets, *extra]


def _env() -> dict[str, str]:
    env = {**os.environ, "DRIVEFX_NO_PROGRESS": "1", "SDL_VIDEODRIVER": "offscreen"}
    env.pop("SDL_NO_SIGNAL_HANDLERS", None)  # drivefx itself must keep SDL's handler out
    return env


def _start(args: list[str]) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("drivefx")
    # own session: the test can find (and finally kill) every process of the run; SIGHUP at
    # its default, as from a terminal, even when the suite itself runs under nohup (drivefx
    # keeps an inherited SIG_IGN on purpose, so the run would ignore the test's SIGHUP)
    return subprocess.Popen([str(exe), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))


def _status(trial: Path) -> dict:
    try:
        return json.loads((trial / "status.json").read_text())
    except (OSError, ValueError):
        return {}


def _checkpoint_steps(trial: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in (trial / "checkpoints").glob("step_*.zip"))


def _wait_training(proc: subprocess.Popen, trial: Path, past: int, timeout: float = 240) -> dict:
    """Wait until the trial trains past ``past`` steps with a checkpoint on disk."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        st = _status(trial)
        if st.get("phase") == "training" and int(st.get("timesteps") or 0) >= past \
                and _checkpoint_steps(trial):
            return st
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it could be stopped: {proc.communicate()}")
        time.sleep(0.05)
    pytest.fail("the trial never reached the training phase")


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (zombies excluded)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def _stop(proc: subprocess.Popen, sig: int, *, group: bool) -> tuple[float, str]:
    """Send ``sig`` (to the whole session like ``timeout``, or to the run only, like ``kill``)."""
    t0 = time.monotonic()
    (os.killpg if group else os.kill)(proc.pid, sig)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return time.monotonic() - t0, err


def _no_process_left(sid: int, within: float = 10.0) -> list[int]:
    deadline = time.time() + within
    while (left := _session_pids(sid)) and time.time() < deadline:
        time.sleep(0.1)
    for pid in left:  # never leave anything behind, even when the test fails
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return left


def _drivefx_status(out: Path) -> dict:
    """What ``drivefx status --json`` says of the study ``out``, run beside (or after) its compare."""
    exe = Path(sys.executable).with_name("drivefx")
    proc = subprocess.run([str(exe), "status", str(out), "--json"], capture_output=True, text=True,
                          env=_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _check_interrupted(trial: Path, signame: str) -> dict:
    st = _status(trial)
    assert st["state"] == "interrupted", st
    assert signame in st["error"] and "rerun the same command to resume" in st["error"], st
    return st


def _progress_rows(trial: Path) -> list[dict[str, str]]:
    """progress.csv's rows that logged the training time (rows are only ever appended)."""
    import csv

    with (trial / "progress.csv").open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if r.get("time/train_seconds")]


def test_sigterm_stops_a_real_compare_and_its_env_workers_and_the_rerun_resumes(tmp_path):
    """``kill PID`` reaches the run only: its two SubprocVecEnv workers must end too."""
    out = tmp_path / "study"
    trial = out / "nature_cnn" / "seed_0"
    # one periodic evaluation, not one every 64 steps: the rerun trains on to 768 steps
    args = _args(out, 768, "--set", "train.n_envs=2", "--set", "ppo.n_steps=32", "--set", "eval.freq=384")
    proc = _start(args)
    _wait_training(proc, trial, past=128)
    assert len(_session_pids(proc.pid)) >= 3  # the run and its env workers
    # what drivefx status reads, beside the run (in this process: the CLI's start-up would outlast
    # this tiny trial)
    seen = study_progress(out)
    assert seen.runner_pid == proc.pid and seen.trials[0].state == "running", seen
    assert seen.trials[0].timesteps >= 128
    live = seen.trials[0].train_seconds  # the training time so far: progress.csv's latest row, not
    logged = {float(r["time/train_seconds"]) for r in _progress_rows(trial)}  # the last checkpoint's
    assert live is not None and live > 0 and live in logged, (live, sorted(logged))
    took, err = _stop(proc, signal.SIGTERM, group=False)
    assert took < stop_within_s(), (took, err)
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, err)
    assert "Traceback" not in err and "Stopped by SIGTERM" in err, err
    st = _check_interrupted(trial, "SIGTERM")
    stopped_at = _checkpoint_steps(trial)[-1]
    assert stopped_at >= 128 and st["timesteps"] == stopped_at
    assert not (out / "study.lock").exists()  # the lock was released
    assert _no_process_left(proc.pid) == []
    seen = _drivefx_status(out)  # says so, and gives the command that resumes it
    assert seen["runner_pid"] is None and seen["command"] == f"drivefx {shlex.join(args)}", seen
    assert seen["trials"][0]["state"] == "interrupted" and seen["trials"][0]["checkpoint"] == stopped_at
    # the same command resumes from the checkpoint written when it was stopped
    rerun = _start(args)
    _, err = rerun.communicate(timeout=240)
    assert rerun.returncode == 0, err
    st = _status(trial)
    assert st["state"] == "done" and st["resumed_from"] == stopped_at and st["attempts"] == 2
    assert st["train_seconds"] > live  # both attempts' training, the live reading's included
    assert _drivefx_status(out)["counts"]["done"] == 1


def test_sighup_to_the_whole_run_stops_it(tmp_path):
    """A signal to every process of the run, as a closed terminal (or ``timeout``) sends."""
    out = tmp_path / "study"
    trial = out / "nature_cnn" / "seed_0"
    proc = _start(_args(out, 1280))
    _wait_training(proc, trial, past=128)
    took, err = _stop(proc, signal.SIGHUP, group=True)
    assert took < stop_within_s(), (took, err)
    assert proc.returncode == 128 + signal.SIGHUP, (proc.returncode, err)
    assert "Traceback" not in err and "Stopped by SIGHUP" in err, err
    _check_interrupted(trial, "SIGHUP")
    assert _no_process_left(proc.pid) == []


# more steps than the test ever trains: the stop must land mid-training however fast the
# machine (1472 steps finished before Ray's cancellation on a quiet machine once the native
# simulation got faster; 448 did on a loaded one), and the rerun is stopped once it resumed
RAY_STEPS = 1_000_000


@pytest.mark.timeout(600)
def test_sigterm_stops_a_ray_compare_and_a_local_rerun_resumes(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "study"
    trial = out / "nature_cnn" / "seed_0"
    proc = _start(_args(out, RAY_STEPS, "--executor", "ray"))
    _wait_training(proc, trial, past=128, timeout=480)  # a Ray cluster starts first
    took, err = _stop(proc, signal.SIGTERM, group=False)
    assert took < stop_within_s(), (took, err)
    assert proc.returncode == 143, (proc.returncode, err)
    assert "Traceback" not in err, err
    _check_interrupted(trial, "")  # the task was cancelled: KeyboardInterrupt inside it
    assert _checkpoint_steps(trial)
    assert _no_process_left(proc.pid, within=20) == []  # Ray's own processes included
    stopped_at = max(_checkpoint_steps(trial))
    rerun = _start(_args(out, RAY_STEPS))  # either executor resumes the other's study
    st = _wait_training(rerun, trial, past=stopped_at + 64, timeout=240)
    assert st["resumed_from"] == stopped_at, st  # from the Ray run's last checkpoint, not from 0
    _, err = _stop(rerun, signal.SIGTERM, group=False)
    assert rerun.returncode == 143 and "Traceback" not in err, err
    assert _no_process_left(rerun.pid) == []


@pytest.mark.timeout(600)  # starts its own Ray cluster: slow on a loaded machine
def test_sigterm_to_a_ray_worker_marks_the_trial_and_ray_retries_it(tmp_path):
    """Ray stops a worker with SIGTERM (a node drained, ``ray stop``): the trial records it,
    checkpoints, and the retried task resumes from that checkpoint."""
    ray = pytest.importorskip("ray")
    from drivefx_core.config import parse_value
    from drivefx_core.executors.ray_executor import RayExecutor
    from drivefx_core.study import compare

    out = tmp_path / "study"
    trial = out / "nature_cnn" / "seed_0"
    over = {k: parse_value(v) for k, _, v in (s.partition("=") for s in SETS)}
    seen: dict = {}

    def stopper():
        deadline = time.time() + 480
        while time.time() < deadline:
            st = _status(trial)
            if st.get("phase") == "training" and int(st.get("timesteps") or 0) >= 128 \
                    and _checkpoint_steps(trial) and st.get("pid"):
                seen.update(pid=st["pid"])
                os.kill(st["pid"], signal.SIGTERM)
                while _status(trial).get("state") == "running" and time.time() < deadline:
                    time.sleep(0.02)
                seen.update(after=_status(trial))
                return
            time.sleep(0.05)

    import threading

    ray.init(num_cpus=1, include_dashboard=False, logging_level="warning")
    try:
        thread = threading.Thread(target=stopper, daemon=True)
        thread.start()
        results = []
        compare(["nature_cnn"], steps=384, seeds=1, out=out, overrides=over,
                executor=RayExecutor(), on_result=results.append)
        thread.join(10)
    finally:
        ray.shutdown()
    assert seen.get("after"), "the worker was not stopped"
    assert seen["after"]["state"] == "interrupted" and "SystemExit" in seen["after"]["error"], seen
    st = _status(trial)
    assert results[0].state == "done" and st["attempts"] == 2 and st["resumed_from"] >= 128


def test_sigterm_stops_parallel_jobs_started_from_a_background_shell(tmp_path):
    """``--jobs 2`` run as ``cmd &`` from a script: its jobs ignore SIGINT (POSIX shells start
    background jobs so), so a SIGTERM to the run must reach them as SIGTERM, at once."""
    out = tmp_path / "study"
    trials = [out / "nature_cnn" / f"seed_{s}" for s in (0, 1)]
    args = _args(out, 1280, "--jobs", "2")
    args[args.index("--seeds") + 1] = "2"
    exe = Path(sys.executable).with_name("drivefx")
    proc = subprocess.Popen(
        [str(exe), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    for trial in trials:
        _wait_training(proc, trial, past=128)
    took, err = _stop(proc, signal.SIGTERM, group=False)
    assert took < stop_within_s(), (took, err)
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, err)
    for trial in trials:
        _check_interrupted(trial, "SIGTERM")
    assert _no_process_left(proc.pid) == []


def test_jobs_stop_when_the_run_is_killed_outright(tmp_path):
    """SIGKILL (or the OOM killer) on a ``--jobs 2`` run: its jobs must not train on as orphans
    (a rerun would start the same trial twice in one folder). They get the parent-death
    SIGTERM, mark themselves interrupted, and the rerun resumes them."""
    out = tmp_path / "study"
    trials = [out / "nature_cnn" / f"seed_{s}" for s in (0, 1)]
    args = _args(out, 1280, "--jobs", "2")
    args[args.index("--seeds") + 1] = "2"
    proc = _start(args)
    for trial in trials:
        _wait_training(proc, trial, past=128)
    os.kill(proc.pid, signal.SIGKILL)  # the run only, as the OOM killer would
    proc.communicate(timeout=60)
    assert _no_process_left(proc.pid, within=stop_within_s()) == []
    for trial in trials:
        _check_interrupted(trial, "SIGTERM")
    # its lock file outlives it, but status (like a rerun) knows that nobody holds it
    assert (out / "study.lock").exists()
    seen = _drivefx_status(out)
    assert seen["runner_pid"] is None and seen["counts"]["interrupted"] == 2, seen


def test_sigterm_stops_a_parallel_robustness_run_at_once_and_the_rerun_reuses_its_cells(
        tiny_robust_study, tmp_path):
    """``drivefx robustness --jobs 2`` used to compute every queued trial's cells after a
    SIGTERM (the process pool's exit waits for them): it must stop within the deadline,
    leave no worker behind, keep the cells written so far, and the rerun reuse them."""
    import shutil

    from drivefx_core.robustness.matrix import plan_robustness, run_robustness
    from tests.tiny_studies import N_CONDITIONS, REPS

    study = tmp_path / "study"
    shutil.copytree(tiny_robust_study, study, ignore=shutil.ignore_patterns("robustness", "report"))
    # --quick (level 2 of each perturbation, 13 conditions): the stop and the reuse are the
    # same on fewer cells, and the rerun that finishes the matrix costs a third
    plan = plan_robustness(study, quick=True)
    total = len(list(study.glob("*/seed_*/model.zip"))) * len(plan.conditions)
    assert len(plan.conditions) < N_CONDITIONS
    cells = study / "robustness" / "cells"
    proc = _start(["robustness", str(study), "--jobs", "2", "--no-report", "--quick"])
    deadline = time.time() + 300
    while len(list(cells.rglob("*.json"))) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before it could be stopped: {proc.communicate()}"
    seconds, err = _stop(proc, signal.SIGTERM, group=False)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert seconds < stop_within_s(), f"took {seconds:.1f} s to stop"
    assert not _no_process_left(proc.pid), "a robustness worker outlived the run"
    lines = [ln for ln in err.splitlines() if ln.strip() and "Warning" not in ln and "gymnasium.make" not in ln]
    assert lines[-1] == "Stopped by SIGTERM: finished cells are kept; rerun the same command to resume.", err
    kept = len(list(cells.rglob("*.json")))
    assert 2 <= kept < total, (kept, total)
    record = run_robustness(plan_robustness(study, quick=True), jobs=2, reps=REPS, examples=False)
    assert record["run"]["cached"] == kept and record["run"]["computed"] == total - kept, record["run"]
