"""Run a study's trials N at a time on this machine (``drivefx compare --jobs N``).

Each trial runs in a fresh Python process (``python -m drivefx_core.executors.pool``)
that calls :func:`drivefx_core.trial.run_trial`, so its folder is exactly that of a
sequential run, and the two resume each other's studies. Why a process per trial and
not threads: torch, pygame and highway-env keep global state; a fresh process also
returns all its memory when the trial ends.

Threads: the cores are shared out, ``torch_threads = max(1, cores // jobs)`` per job
(``train.torch_threads``, if set, still wins), and OpenMP is told not to spin: torch's
CPU build uses GNU libgomp, whose idle threads busy-wait for a while after each
parallel region. With two trials on two cores that spinning steals the other trial's
core (docs/performance.md measures it), so every job gets ``OMP_WAIT_POLICY=PASSIVE``
and ``GOMP_SPINCOUNT=0`` in its environment, set before torch is imported. A value
the user exported already is kept.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from drivefx_core.errors import ConfigError, first_line
from drivefx_core.interrupt import received
from drivefx_core.provenance import atomic_write_json, read_json
from drivefx_core.trial import (
    TrialResult,
    TrialSpec,
    finished_result,
    read_result,
    run_trial,
)
from drivefx_core.trialfolder import TrialFolder

#: set in every job's environment unless already set (why: the module doc)
OPENMP_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0"}
POLL_S = 0.2
STOP_GRACE_S = 30.0


def cpu_count() -> int:
    """CPUs this process may use (the affinity mask where the OS has one)."""
    with contextlib.suppress(AttributeError, OSError):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def resolve_jobs(jobs: int | str | None, n_envs: int = 1) -> int:
    """A jobs count: an integer >= 1, or ``auto`` = cores // n_envs (at least 1)."""
    if jobs is None:
        return 1
    if isinstance(jobs, str) and jobs.strip().lower() == "auto":
        return max(1, cpu_count() // max(1, int(n_envs)))
    try:
        n = int(str(jobs).replace("_", "")) if isinstance(jobs, str) else int(jobs)
    except (TypeError, ValueError):
        n = 0
    if isinstance(jobs, bool) or n < 1:
        raise ConfigError(f"--jobs must be a positive integer or auto, got {jobs!r}.")
    return n


def job_env(threads: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of one job: thread caps, passive OpenMP, offscreen SDL, no progress bars."""
    env = dict(os.environ if base is None else base)
    for key, value in OPENMP_ENV.items():
        env.setdefault(key, value)
    for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(key, str(threads))
    if env.get("SDL_VIDEODRIVER") in (None, "", "dummy"):  # dummy draws all-black frames
        env["SDL_VIDEODRIVER"] = "offscreen"
    env["DRIVEFX_NO_PROGRESS"] = "1"
    return env


class LocalPoolExecutor:
    """Run up to ``jobs`` trials at once, each in a fresh process on this machine.

    :param jobs: trials at the same time (>= 1).
    :param threads: torch threads per job (default ``max(1, cores // jobs)``).
    :param python: the interpreter of the jobs (default this one).
    """

    def __init__(self, jobs: int, threads: int | None = None, python: str | None = None) -> None:
        self.jobs = resolve_jobs(jobs)
        self.threads = int(threads) if threads else max(1, cpu_count() // self.jobs)
        self.python = python or sys.executable

    def _start(self, spec: TrialSpec, workdir: Path, k: int) -> tuple[subprocess.Popen, Path]:
        spec_path, result_path = workdir / f"spec_{k}.json", workdir / f"result_{k}.json"
        spec = replace(spec, out=str(Path(spec.out).resolve()), progress=False)
        spec_path.write_text(json.dumps(spec.to_dict()), encoding="utf-8")
        cmd = [self.python, "-m", "drivefx_core.executors.pool", str(spec_path), str(result_path),
               str(self.threads)]
        return subprocess.Popen(cmd, env={**job_env(self.threads), PARENT_ENV: str(os.getpid())}), result_path

    def _collect(self, proc: subprocess.Popen, result_path: Path, spec: TrialSpec) -> TrialResult:
        data = read_json(result_path)
        if isinstance(data, dict) and "error_outside_trial" in data:  # e.g. a settings clash:
            res = read_result(spec.out, spec.label, spec.extractor, spec.seed)  # folder left as is
            res.out, res.state, res.error = spec.out, "failed", data["error_outside_trial"]
            return res
        if isinstance(data, dict) and proc.returncode == 0:
            res = TrialResult(**data)
            res.out = spec.out
            return res
        return _failed(spec, f"the trial's process exited with status {proc.returncode} and no result; "
                             "rerun to resume from its last checkpoint")

    def run(
        self, specs: Sequence[TrialSpec], on_result: Callable[[TrialResult], None] | None = None
    ) -> list[TrialResult]:
        results: list[TrialResult | None] = [None] * len(specs)
        todo: list[int] = []
        for i, spec in enumerate(specs):
            res = finished_result(spec)  # what run_trial would do, without a process
            if res is None:
                todo.append(i)
                continue
            results[i] = res
            if on_result is not None:
                on_result(res)
        workdir = Path(tempfile.mkdtemp(prefix="drivefx-jobs-"))
        running: dict[int, tuple[subprocess.Popen, Path]] = {}
        try:
            while todo or running:
                while todo and len(running) < self.jobs:
                    i = todo.pop(0)
                    running[i] = self._start(specs[i], workdir, i)
                    # the jobs draw no progress bars: say what runs where
                    print(f"  started {specs[i].description or specs[i].label + ' seed ' + str(specs[i].seed)} "
                          f"(pid {running[i][0].pid}, {self.threads} torch thread(s))", file=sys.stderr, flush=True)
                for i, (proc, result_path) in list(running.items()):
                    if proc.poll() is None:
                        continue
                    del running[i]
                    res = self._collect(proc, result_path, specs[i])
                    results[i] = res
                    if on_result is not None:
                        on_result(res)
                time.sleep(POLL_S)
        except BaseException:
            _stop(proc for proc, _ in running.values())  # they resume on a rerun
            raise
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
        return [r for r in results if r is not None]


def _stop(procs: Any) -> None:
    """Stop the jobs like the run was stopped (each trial records itself interrupted).

    A stop signal this process caught (SIGTERM, SIGHUP: ``kill``, ``timeout``, Slurm)
    reached only this process: it is passed on to the jobs at once. A Ctrl-C on the
    terminal reached the jobs already; they get a few seconds before SIGTERM. Jobs
    still alive after a grace period are killed.
    """
    procs = list(procs)
    if received() is None:
        deadline = time.monotonic() + 5.0  # a Ctrl-C on the terminal reached them already
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            time.sleep(POLL_S)
    procs = [p for p in procs if p.poll() is None]
    for p in procs:
        # SIGTERM, not SIGINT: a job started from a background shell job ignores SIGINT
        # (POSIX shells start them so); every job handles SIGTERM like Ctrl-C
        with contextlib.suppress(OSError):
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _failed(spec: TrialSpec, error: str) -> TrialResult:
    """A trial whose process died without a result: record it in its folder, if it has one."""
    folder = Path(spec.out)
    TrialFolder(folder).record_failed(error)
    res = read_result(folder, spec.label, spec.extractor, spec.seed)
    res.out, res.state, res.error = spec.out, "failed", error
    return res


PARENT_ENV = "DRIVEFX_POOL_PARENT"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _stop_with_parent() -> None:
    """Ask the kernel for SIGTERM when the pool's process dies (Linux), and check it is alive.

    Why: when the run is killed outright (SIGKILL, the OOM killer) its jobs would train on
    as orphans, and a rerun would start the same trial again in the same folder: two
    writers. With the parent-death signal each job stops like on any SIGTERM (marked
    interrupted, checkpoint when quick) and the rerun resumes it. Elsewhere: a no-op.
    """
    parent = os.environ.get(PARENT_ENV)
    if not sys.platform.startswith("linux") or not parent:
        return
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != int(parent):  # the pool died before the request was in place
        os.kill(os.getpid(), signal.SIGTERM)


def _job_main(argv: Sequence[str]) -> int:
    """One job: ``SPEC_JSON RESULT_JSON THREADS``; torch is first imported here (env already set)."""
    spec_path, result_path, threads = argv
    _stop_with_parent()
    import torch

    torch.set_num_threads(max(1, int(threads)))  # train.torch_threads, if set, still wins

    spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    try:
        res = run_trial(spec)  # handles SIGTERM/SIGHUP itself (drivefx_core.interrupt)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # outside run_trial's own net (it records failures inside a trial)
        first = first_line(exc)
        atomic_write_json(Path(result_path), {"error_outside_trial": f"{type(exc).__name__}: {first}"})
        return 1
    atomic_write_json(Path(result_path), asdict(res))
    return 0


if __name__ == "__main__":
    sys.exit(_job_main(sys.argv[1:]))


__all__ = ["OPENMP_ENV", "LocalPoolExecutor", "cpu_count", "job_env", "resolve_jobs"]
